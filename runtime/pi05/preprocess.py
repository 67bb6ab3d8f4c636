"""π0.5's input transforms (LeRobot's pi05 processor, natively): images resized with padding, the prompt with
the discretised state, tokenizers.

The pi05 prompt carries the discretised state: `"Task: <instr>, State: <b1 b2 …>;\\nAction: "`
with each normalised state dimension cut into 256 bins over [-1, 1] (LeRobot
`Pi05PrepareStateTokenizerProcessorStep`, openpi `PaligemmaTokenizer.tokenize`): padded to
`max_state_dim` first by LeRobot 0.4, only the robot's dimensions from 0.5 on.
"""

from __future__ import annotations

import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from runtime.errors import BadInputError
from runtime.observation import STATE_KEY, Observation, ObservationSpec
from runtime.pi05.family import TINY_TOKENIZER
from runtime.preprocess import Tokenizer



def discretize_state(state: np.ndarray, max_state_dim: int, padded: bool = True) -> np.ndarray:
    """Normalised state [B, Ds] → bin ids [B, max_state_dim] (zero-padded first: LeRobot 0.4) or [B, Ds]
    (`padded=False`: LeRobot >= 0.5). Not clipped, as no LeRobot clips: below -1 is bin -1, above 1 bin 255."""
    state = np.asarray(state, dtype=np.float32)
    if state.shape[-1] > max_state_dim:
        raise BadInputError(f"state has {state.shape[-1]} dims but the model takes at most {max_state_dim}")
    if padded:
        state = np.concatenate([state, np.zeros((*state.shape[:-1], max_state_dim - state.shape[-1]), np.float32)], -1)
    return np.digitize(state, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1


def build_prompt(task: str, state_bins: np.ndarray) -> str:
    cleaned = task.strip().replace("_", " ").replace("\n", " ")
    return f"Task: {cleaned}, State: {' '.join(map(str, state_bins.tolist()))};\nAction: "


@dataclass
class TinyTokenizer:
    """A small deterministic word-level tokenizer for the embedded model (no downloads).

    Pieces listed in the JSON file get their own ids; numbers 0..255 are single tokens (the
    state bins); any other word hashes (CRC-32) into the remaining ids, so every text encodes.
    """

    vocab_size: int
    pieces: dict[str, int]
    pad_id: int = 0
    bos_id: int = 2
    first_hashed: int = field(default=0)
    _split = re.compile(r"\d+|[a-z]+|[^\sa-z\d]|\n")

    @classmethod
    def load(cls, path: Path = TINY_TOKENIZER) -> TinyTokenizer:
        spec = json.loads(Path(path).read_text())
        pieces = {p: i for i, p in enumerate(spec["pieces"])}
        return cls(vocab_size=spec["vocab_size"], pieces=pieces, pad_id=pieces["<pad>"], bos_id=pieces["<bos>"],
                   first_hashed=len(pieces))

    def encode(self, text: str) -> list[int]:
        ids = [self.bos_id]
        span = self.vocab_size - self.first_hashed
        for piece in self._split.findall(text.lower()):
            idx = self.pieces.get(piece)
            ids.append(idx if idx is not None else self.first_hashed + zlib.crc32(piece.encode()) % span)
        return ids


@dataclass
class SentencePieceTokenizer:
    """The real PaliGemma tokenizer from its SentencePiece model file (bos prepended, as HF does)."""

    path: Path

    def __post_init__(self) -> None:
        try:
            import sentencepiece
        except ImportError as exc:  # pragma: no cover - declared dependency
            raise BadInputError("the sentencepiece package is needed for a .model tokenizer: pip install sentencepiece") from exc
        if not Path(self.path).is_file():
            raise BadInputError(f"tokenizer file {self.path} does not exist; pass the PaliGemma tokenizer.model path")
        self._sp = sentencepiece.SentencePieceProcessor(model_file=str(self.path))
        self.vocab_size = self._sp.get_piece_size()
        self.pad_id = self._sp.pad_id() if self._sp.pad_id() >= 0 else 0

    def encode(self, text: str) -> list[int]:
        return [self._sp.bos_id(), *self._sp.encode(text)]


def load_tokenizer(path: str | Path | None) -> Tokenizer:
    if path is None:
        return TinyTokenizer.load()
    path = Path(path)
    if path.suffix == ".json":
        return TinyTokenizer.load(path)
    return SentencePieceTokenizer(path)


def tokenize(prompts: list[str], tokenizer: Tokenizer, max_length: int) -> tuple[np.ndarray, np.ndarray]:
    """→ tokens int64 [B, L] right-padded/truncated to `max_length`, mask bool [B, L]."""
    tokens = np.full((len(prompts), max_length), tokenizer.pad_id, dtype=np.int64)
    mask = np.zeros((len(prompts), max_length), dtype=bool)
    for i, p in enumerate(prompts):
        ids = tokenizer.encode(p)[:max_length]
        tokens[i, : len(ids)] = ids
        mask[i, : len(ids)] = True
    return tokens, mask


@dataclass
class ModelInputs:
    images: list[torch.Tensor]  # per camera [B, 3, H, W] in [-1, 1]
    img_masks: list[torch.Tensor]  # per camera bool [B]
    tokens: torch.Tensor  # int64 [B, L]
    masks: torch.Tensor  # bool [B, L]

    def as_args(self):
        return self.images, self.img_masks, self.tokens, self.masks


def resize_with_pad(images: torch.Tensor, height: int, width: int, value: float = -1.0) -> torch.Tensor:
    """float [B, 3, H, W] in [0, 1] → [B, 3, height, width]: bilinear, aspect kept, centred padding.

    LeRobot's pi05 (`resize_with_pad_torch`, openpi's) on its float path pads with `value` while the image is
    still in [0, 1]: -1.0 in LeRobot 0.4 (-3 at SigLIP's input after the ×2−1), 0.0 from 0.5 on (-1)."""
    B, C, h, w = images.shape
    if (h, w) == (height, width):
        return images
    ratio = max(w / width, h / height)
    rh, rw = max(1, int(h / ratio)), max(1, int(w / ratio))  # a 1×4096 frame keeps a row, never 0
    out = F.interpolate(images, size=(rh, rw), mode="bilinear", align_corners=False).clamp(-1.0, 1.0)  # [B, 3, rh, rw]
    top, left = (height - rh) // 2, (width - rw) // 2
    return F.pad(out, (left, width - rw - left, top, height - rh - top), mode="constant", value=value)


def image_batch(frames: list[np.ndarray], size: int, pad_value: float = -1.0) -> torch.Tensor:
    """uint8 [H, W, 3] frames of one camera (any size, the same for all) → float [B, 3, size, size] in
    [-1, 1] (padding `pad_value`×2−1: the bundle's `format.pad_value`)."""
    x = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0  # [B, 3, H, W] in [0, 1]
    return resize_with_pad(x, size, size, pad_value) * 2.0 - 1.0


def prepare_inputs(bundle, observations: list[Observation]) -> ModelInputs:
    """Observations → model inputs: images resized with padding to [-1, 1] CHW, state normalised →
    bins → prompt → tokens."""
    size = bundle.cfg.vision.image_size
    images = [image_batch([o.images[cam] for o in observations], size, bundle.format.pad_value)
              for cam in bundle.spec.cameras]
    masks = [torch.ones(len(observations), dtype=torch.bool) for _ in bundle.spec.cameras]
    tokens, tmask = prompt_tokens(bundle, [o.state for o in observations], [o.prompt for o in observations])
    return ModelInputs(images, masks, torch.from_numpy(tokens), torch.from_numpy(tmask))


def prompt_tokens(bundle, states: list[np.ndarray], tasks: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Raw states + task texts → prompt tokens int64 [B, L] and mask bool [B, L] (state normalised,
    discretised into the prompt, tokenized)."""
    cfg = bundle.cfg
    state = np.stack([bundle.normalizer.normalize(STATE_KEY.replace("/", "."), s) for s in states])
    bins = discretize_state(state, cfg.max_state_dim, padded=bundle.format.state_prompt == "padded")
    prompts = [build_prompt(t, b) for t, b in zip(tasks, bins)]
    return tokenize(prompts, bundle.tokenizer, cfg.tokenizer_max_length)


def observation_spec(cfg, state_dim: int | None = None, cameras: tuple[str, ...] | None = None) -> ObservationSpec:
    """What a π0.5 of `cfg` takes from a robot: its cameras (cam0, cam1, … when none are named), SigLIP's input
    size, the state's size (the model's padded width when not given)."""
    cams = cameras or tuple(f"cam{i}" for i in range(cfg.num_cameras))
    return ObservationSpec(cams, cfg.vision.image_size, state_dim or cfg.max_state_dim)
