"""GR00T N1.6's model inputs from one robot observation, as Isaac-GR00T's `Gr00tN1d6Processor` (eval mode) and Eagle's
`Eagle3_VLProcessor` make them, read from the checkpoint's files.

Per camera frame [H, W, 3] uint8:
1. the processor config's eval transform: with `use_albumentations`, the smallest side resized to
   `shortest_image_edge` (OpenCV's area filter; albumentations' SmallestMaxSize), a centred crop of `crop_fraction`
   of each side, the smallest side resized again; else letterboxed to a square with black bars, resized to
   `image_target_size`, centre-cropped to `image_crop_size` and resized back (torchvision, bilinear, antialiased);
2. Eagle's `smart_resize`: each side rounded to a multiple of 28 (pixel count kept within [4, 4096] · 28²), resized
   with PIL's default (bicubic) filter — native aspect, so a 256² frame gives 252² and 81 image tokens;
3. x / 255, then (x − 0.5) / 0.5, channels first.
The prompt: the instruction (formalised as the processor config says) and the frames rendered by the tokenizer's
chat template as one user turn, no generation prompt, as transformers' `apply_chat_template` renders it; each
`<image-k>` the template writes becomes `<image k><img>` + `<IMG_CONTEXT>` × (pixels / 28²) + `</img>`; the
tokenizer's `tokenizer.json` encodes it.

The tokenizer and chat template are Eagle-Block2A-2B-v2's (in Isaac-GR00T, `gr00t/model/modules/nvidia/
Eagle-Block2A-2B-v2`): a directory with `tokenizer.json` and the template in `tokenizer_config.json`,
`chat_template.jinja` or `chat_template.json`; the checkpoint directory itself when it holds them.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.arrays import to_numpy
from runtime.errors import CheckpointError, ObservationError
from runtime.groot.processor import CONFIG_FILE, GrootProcessor, read_json

IMAGE_FACTOR, MIN_PIXELS, MAX_PIXELS, MAX_SIDE, MAX_RATIO = 28, 4 * 28 * 28, 4096 * 28 * 28, 500 * 14, 200
PIXELS_PER_TOKEN = 28 * 28
IMAGE_TOKEN, IMAGE_START, IMAGE_END = "<IMG_CONTEXT>", "<img>", "</img>"
_PLACEHOLDER = re.compile(r"<image-(\d+)>")


@dataclass(frozen=True)
class ImageSettings:
    """The processor config's eval-time image transform."""

    albumentations: bool
    target: tuple[int, int] | None  # image_target_size [h, w]
    crop: tuple[int, int] | None  # image_crop_size [h, w]
    shortest_edge: int | None
    crop_fraction: float | None

    @classmethod
    def from_kwargs(cls, kw: dict, where: Path) -> ImageSettings:
        pair = (lambda v: None if v is None else (int(v[0]), int(v[1])))
        s = cls(bool(kw.get("use_albumentations", False)), pair(kw.get("image_target_size")),
                pair(kw.get("image_crop_size")), kw.get("shortest_image_edge"), kw.get("crop_fraction"))
        if s.albumentations and s.shortest_edge is None and s.target is None:
            raise CheckpointError(f"{where} sets neither shortest_image_edge nor image_target_size; re-export it")
        if s.albumentations and s.crop_fraction is None and (s.crop is None or s.target is None):
            raise CheckpointError(f"{where} sets neither crop_fraction nor image_crop_size/image_target_size")
        if not s.albumentations and (s.target is None or s.crop is None):
            raise CheckpointError(f"{where} has no image_target_size/image_crop_size for its torchvision transform; "
                                  "re-export it")
        return s


def smart_resize(height: int, width: int) -> tuple[int, int]:
    """Eagle's size rule: sides rounded to multiples of 28, the pixel count kept in [MIN_PIXELS, MAX_PIXELS]."""
    if max(height, width) / min(height, width) > MAX_RATIO:
        raise ObservationError(f"a {width}×{height} frame is more than {MAX_RATIO}:1; GR00T's processor refuses it")
    h = min(max(IMAGE_FACTOR, round(height / IMAGE_FACTOR) * IMAGE_FACTOR), MAX_SIDE)
    w = min(max(IMAGE_FACTOR, round(width / IMAGE_FACTOR) * IMAGE_FACTOR), MAX_SIDE)
    if h * w > MAX_PIXELS:
        beta = math.sqrt(h * w / MAX_PIXELS)
        h, w = math.floor(h / beta / IMAGE_FACTOR) * IMAGE_FACTOR, math.floor(w / beta / IMAGE_FACTOR) * IMAGE_FACTOR
    elif h * w < MIN_PIXELS:
        beta = math.sqrt(MIN_PIXELS / (height * width))
        h, w = math.ceil(height * beta / IMAGE_FACTOR) * IMAGE_FACTOR, math.ceil(width * beta / IMAGE_FACTOR) * IMAGE_FACTOR
    return h, w


def eval_transform(frame: np.ndarray, s: ImageSettings) -> np.ndarray:
    """The processor's deterministic eval transform: [H, W, 3] uint8 → [H', W', 3] uint8."""
    if s.albumentations:
        import cv2

        edge = s.shortest_edge if s.shortest_edge is not None else s.target[0]
        fraction = s.crop_fraction if s.crop_fraction is not None else s.crop[0] / s.target[0]

        def smallest_side(img: np.ndarray) -> np.ndarray:
            h, w = img.shape[:2]
            scale = edge / float(min(w, h))
            if scale == 1.0:
                return img
            return cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)

        img = smallest_side(np.ascontiguousarray(frame))
        h, w = img.shape[:2]
        ch, cw = max(1, int(h * fraction)), max(1, int(w * fraction))
        top, left = (h - ch) // 2, (w - cw) // 2
        return smallest_side(np.ascontiguousarray(img[top:top + ch, left:left + cw]))
    import torch
    from torchvision.transforms.v2 import functional as F

    img = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)
    h, w = img.shape[-2:]
    if h != w:  # letterbox: black bars to a square, the image centred
        side = max(h, w)
        top, left = (side - h) // 2, (side - w) // 2
        img = F.pad(img, [left, top, side - w - left, side - h - top], fill=0)
    img = F.resize(img, list(s.target), antialias=True)
    img = F.center_crop(img, list(s.crop))
    img = F.resize(img, list(s.target), antialias=True)
    return to_numpy(img.permute(1, 2, 0))  # uint8 stays uint8


def _template(where: Path, tokenizer_config: dict) -> str | None:
    if (where / "chat_template.jinja").is_file():
        return (where / "chat_template.jinja").read_text()
    if (where / "chat_template.json").is_file():
        template = read_json(where / "chat_template.json", "chat template").get("chat_template")
        if isinstance(template, str):
            return template
    template = tokenizer_config.get("chat_template")
    return template if isinstance(template, str) else None


def render_chat(template: str, conversation: list[dict], special: dict[str, str]) -> str:
    """A chat template rendered as transformers' `apply_chat_template` renders it (its Jinja environment)."""
    from jinja2 import ext
    from jinja2.exceptions import TemplateError
    from jinja2.sandbox import ImmutableSandboxedEnvironment

    def raise_exception(message):
        raise TemplateError(message)

    env = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True, extensions=[ext.loopcontrols])
    env.filters["tojson"] = lambda x, indent=None, separators=None, sort_keys=False: json.dumps(
        x, ensure_ascii=False, indent=indent, separators=separators, sort_keys=sort_keys)
    env.globals["raise_exception"] = raise_exception
    env.globals["strftime_now"] = lambda fmt: __import__("datetime").datetime.now().strftime(fmt)
    return env.from_string(template).render(messages=conversation, tools=None, documents=None,
                                            add_generation_prompt=False, **special)


@dataclass
class GrootInputs:
    """One call's model inputs (torch tensors), batch 1."""

    input_ids: object  # [1, N] int64
    attention_mask: object  # [1, N] bool
    images: object  # [n, 3, H, W] float32, the cameras in the config's order
    state: object  # [1, 1, max_state_dim] float32
    embodiment_id: object  # [1] int64
    text: str  # the prompt as rendered, image tokens expanded


class GrootPreprocessor:
    """A checkpoint's processing: state/action normalisation (runtime.groot.processor), images and prompt."""

    def __init__(self, processor: GrootProcessor, images: ImageSettings, tokenizer, template: str,
                 special: dict[str, str]):
        self.processor, self.image_settings, self.tokenizer = processor, images, tokenizer
        self.template, self.special = template, special
        self.image_token_id = tokenizer.token_to_id(IMAGE_TOKEN)

    @classmethod
    def from_dir(cls, checkpoint: str | Path, tokenizer: str | Path | None = None) -> GrootPreprocessor:
        from tokenizers import Tokenizer

        checkpoint = Path(checkpoint)
        processor = GrootProcessor.from_dir(checkpoint)
        where = Path(tokenizer) if tokenizer is not None else checkpoint
        fix = ("pass --tokenizer DIR, Eagle-Block2A-2B-v2's directory (Isaac-GR00T's "
               "gr00t/model/modules/nvidia/Eagle-Block2A-2B-v2)")
        if not (where / "tokenizer.json").is_file():
            raise CheckpointError(f"{where / 'tokenizer.json'} is missing: GR00T's prompt needs Eagle's tokenizer; {fix}")
        tokenizer_config = (read_json(where / "tokenizer_config.json", "tokenizer config")
                            if (where / "tokenizer_config.json").is_file() else {})
        template = _template(where, tokenizer_config)
        if template is None:
            raise CheckpointError(f"{where} holds no chat template (chat_template.jinja, chat_template.json or "
                                  f"tokenizer_config.json's chat_template); {fix}")
        tok = Tokenizer.from_file(str(where / "tokenizer.json"))
        for t in (IMAGE_TOKEN, IMAGE_START, IMAGE_END):
            if tok.token_to_id(t) is None:
                raise CheckpointError(f"{where / 'tokenizer.json'} has no {t} token: it is not Eagle's tokenizer; {fix}")
        special = {}  # the special tokens a template may name
        for name in ("bos_token", "eos_token", "pad_token", "unk_token"):
            value = tokenizer_config.get(name)
            value = value.get("content") if isinstance(value, dict) else value
            if isinstance(value, str):
                special[name] = value
        return cls(processor, ImageSettings.from_kwargs(processor.kwargs, checkpoint / CONFIG_FILE), tok, template,
                   special)

    def frames(self, frames: list[np.ndarray]) -> list[np.ndarray]:
        """Camera frames [H, W, 3] uint8 → the frames the vision tower sees, [H', W', 3] uint8 (multiples of 28)."""
        from PIL import Image

        out = []
        for f in frames:
            f = np.asarray(f)
            if f.ndim != 3 or f.shape[-1] != 3 or f.dtype != np.uint8:
                raise ObservationError(f"a camera frame must be [H, W, 3] uint8, not {list(f.shape)} {f.dtype}")
            img = Image.fromarray(eval_transform(f, self.image_settings))
            h, w = smart_resize(img.height, img.width)
            out.append(np.asarray(img.resize((w, h))))
        return out

    def prompt(self, text: str, frames: list[np.ndarray]) -> str:
        """The rendered prompt for `frames` (already through `frames()`), image tokens expanded."""
        language = self.processor.prompt(text)
        conversation = [{"role": "user", "content": [{"type": "text", "text": language},
                                                     *({"type": "image", "image": None} for _ in frames)]}]
        rendered = render_chat(self.template, conversation, self.special)

        def expand(match: re.Match) -> str:
            k = int(match.group(1))
            if not 1 <= k <= len(frames):
                raise CheckpointError(f"the chat template wrote <image-{k}> for {len(frames)} frames")
            h, w = frames[k - 1].shape[:2]
            return f"<image {k}>{IMAGE_START}{IMAGE_TOKEN * (h * w // PIXELS_PER_TOKEN)}{IMAGE_END}"

        expanded = _PLACEHOLDER.sub(expand, rendered)
        if expanded.count(IMAGE_START) != len(frames):
            raise CheckpointError(f"the chat template placed {expanded.count(IMAGE_START)} of {len(frames)} frames; "
                                  "it is not Eagle's")
        return expanded

    def __call__(self, frames: list[np.ndarray], text: str, state: np.ndarray | dict, embodiment: str) -> GrootInputs:
        import torch

        emb = self.processor.embodiment(embodiment)
        if emb.video and len(frames) != len(emb.video):
            raise ObservationError(f"embodiment {embodiment!r} sees {len(emb.video)} cameras "
                                   f"({', '.join(emb.video)}), the observation has {len(frames)}")
        seen = self.frames(frames)
        if len({f.shape for f in seen}) > 1:
            raise ObservationError("the cameras' frames differ in size after GR00T's transform "
                                   f"({', '.join('×'.join(map(str, f.shape[1::-1])) for f in seen)}); "
                                   "rMuscle runs one size per call")
        text = self.prompt(text, seen)
        ids = self.tokenizer.encode(text).ids
        groups = state if isinstance(state, dict) else self.processor.split_state(embodiment, state)
        pixels = torch.from_numpy(np.stack(seen)).permute(0, 3, 1, 2).float()
        return GrootInputs(input_ids=torch.tensor([ids], dtype=torch.long),
                           attention_mask=torch.ones(1, len(ids), dtype=torch.bool),
                           images=(pixels - 127.5) / 127.5,
                           state=torch.from_numpy(self.processor.state(embodiment, groups))[None, None],
                           embodiment_id=torch.tensor([emb.index], dtype=torch.long), text=text)
