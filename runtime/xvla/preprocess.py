"""X-VLA's input transforms, LeRobot's XVLAPolicy pre-processing natively: the views resized with padding and
ImageNet-normalised, the prompt tokenized by BART's tokenizer to its max length, the state normalised and padded
into proprio."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from runtime.errors import CheckpointError
from runtime.observation import STATE_KEY, Observation
from runtime.xvla.family import XVLA_TOKENIZER  # noqa: F401  (where the tokenizer ships)
from runtime.xvla.config import XVLAConfig



# ----------------------------------------------------------------------------- observations
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def resize_with_pad(img: Tensor, size: int) -> Tensor:
    """[B, 3, h, w] → [B, 3, size, size]: bilinear, aspect kept, zero padding on the left and top, as
    LeRobot's XVLAPolicy does it (after the ImageNet normalisation, so padding is the mean colour's 0)."""
    h, w = img.shape[2:]
    if (h, w) == (size, size):
        return img
    ratio = max(w / size, h / size)
    rh, rw = max(1, int(h / ratio)), max(1, int(w / ratio))  # a 1×4096 frame keeps a row, never 0
    out = F.interpolate(img, size=(rh, rw), mode="bilinear", align_corners=False)
    return F.pad(out, (max(0, size - rw), 0, max(0, size - rh), 0), value=0.0)


def image_input(cfg: XVLAConfig, views: list[Tensor | None]) -> tuple[Tensor, Tensor]:
    """Per camera uint8 [B, H, W, 3] (None: absent) → (image_input [B, V, 3, S, S], image_mask [B, V]),
    LeRobot's X-VLA pre-processing: ÷255, ImageNet normalisation, resize with padding, absent and
    missing views zero with a False mask, up to `num_image_views`."""
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    present = [v for v in views if v is not None]
    if not present:
        raise ValueError("X-VLA needs at least one camera view")
    B, S = present[0].shape[0], cfg.image_size
    imgs, masks = [], []
    for v in views[: cfg.num_image_views]:
        if v is None:
            imgs.append(torch.zeros(B, 3, S, S))
            masks.append(torch.zeros(B, dtype=torch.bool))
            continue
        x = (v.permute(0, 3, 1, 2).float() / 255.0 - mean) / std  # [B, 3, H, W]
        imgs.append(resize_with_pad(x, S))
        masks.append(torch.ones(B, dtype=torch.bool))
    while len(imgs) < cfg.num_image_views:
        imgs.append(torch.zeros(B, 3, S, S))
        masks.append(torch.zeros(B, dtype=torch.bool))
    return torch.stack(imgs, dim=1), torch.stack(masks, dim=1)


def proprio_input(cfg: XVLAConfig, state: Tensor) -> Tensor:
    """Normalised state [B, Ds] → proprio [B, dim_proprio]: zero-padded or cut, as LeRobot's `pad_vector`."""
    out = state.new_zeros(state.shape[0], cfg.dim_proprio)
    n = min(state.shape[-1], cfg.dim_proprio)
    out[:, :n] = state[:, :n]
    return out


# ----------------------------------------------------------------------------- tokenizer
def load_bart_tokenizer(path) -> Any:
    """X-VLA's prompt tokenizer (BART's byte-level BPE): a directory or files holding `vocab.json` +
    `merges.txt`, or a `tokenizer.json`. Nothing is downloaded and nothing stands in for it."""
    from transformers import BartTokenizerFast, PreTrainedTokenizerFast

    p = Path(path)
    d = p if p.is_dir() else p.parent
    named = p.is_dir() or (p.is_file() and p.name in ("tokenizer.json", "vocab.json", "merges.txt"))
    if named and (d / "tokenizer.json").is_file() and (p.is_dir() or p.name == "tokenizer.json"):
        return PreTrainedTokenizerFast(tokenizer_file=str(d / "tokenizer.json"), bos_token="<s>", eos_token="</s>",
                                       pad_token="<pad>", unk_token="<unk>")
    if named and (d / "vocab.json").is_file() and (d / "merges.txt").is_file():
        return BartTokenizerFast(vocab_file=str(d / "vocab.json"), merges_file=str(d / "merges.txt"))
    raise CheckpointError(f"{path}: no BART tokenizer there (vocab.json + merges.txt, or tokenizer.json); X-VLA's "
                          "checkpoints do not include it: pass --tokenizer PATH to facebook/bart-large's files")


def tokenize_prompts(tokenizer, prompts: list[str], max_length: int) -> Tensor:
    """Prompts → input_ids [B, max_length], padded on the right to max_length, as LeRobot's XVLA
    processor does (`pad_language_to="max_length"`, `tokenizer_padding_side="right"`)."""
    enc = tokenizer(prompts, max_length=max_length, padding="max_length", truncation=True, return_tensors="pt")
    return enc["input_ids"].long()




@dataclass
class XVLAInputs:
    input_ids: torch.Tensor  # int64 [B, L]
    image_input: torch.Tensor  # [B, V, 3, S, S] ImageNet-normalised
    image_mask: torch.Tensor  # bool [B, V]
    domain_id: torch.Tensor  # int64 [B]
    proprio: torch.Tensor  # [B, dim_proprio]


def xvla_inputs(bundle, observations: list[Observation]) -> XVLAInputs:
    """Observations → X-VLA's inputs, LeRobot's pre-processing: the cameras in the checkpoint's order,
    the prompt tokenized to max length, the state normalised (the checkpoint's statistics) and padded."""
    from runtime.xvla.preprocess import image_input, proprio_input, tokenize_prompts

    cfg = bundle.cfg
    views = [torch.from_numpy(np.stack([o.images[cam] for o in observations])) for cam in bundle.spec.cameras]
    images, mask = image_input(cfg, views)
    ids = tokenize_prompts(bundle.tokenizer, [o.prompt for o in observations], cfg.tokenizer_max_length)
    state = np.stack([bundle.normalizer.normalize(STATE_KEY.replace("/", "."), o.state) for o in observations])
    proprio = proprio_input(cfg, torch.from_numpy(state.astype(np.float32)))
    domain = torch.full((len(observations),), int(bundle.meta.get("domain_id", 0)), dtype=torch.long)
    return XVLAInputs(ids, images, mask, domain, proprio)
