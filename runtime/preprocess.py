"""Prompt, state bins, tokenizers and normaliser statistics (LeRobot's pi05 processor, natively).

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
from typing import Protocol

import numpy as np

from runtime.errors import BadInputError, CheckpointError

ASSETS = Path(__file__).parent / "assets"
TINY_TOKENIZER = ASSETS / "tiny_tokenizer.json"
# X-VLA's tokenizer for the workstation: BART's layout, trained on its instructions (builders/xvla_tokenizer.py)
XVLA_TOKENIZER = ASSETS / "xvla_tokenizer" / "tokenizer.json"


# ----------------------------------------------------------------------------- prompt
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


# ----------------------------------------------------------------------------- tokenizers
class Tokenizer(Protocol):
    vocab_size: int
    pad_id: int

    def encode(self, text: str) -> list[int]: ...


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


# ----------------------------------------------------------------------------- normaliser
MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES")


@dataclass
class Normalizer:
    """Per-feature statistics and modes, with LeRobot's formulas (eps 1e-8)."""

    stats: dict[str, dict[str, np.ndarray]]
    modes: dict[str, str]  # feature key → mode
    eps: float = 1e-8

    def _apply(self, key: str, x: np.ndarray, inverse: bool) -> np.ndarray:
        mode = self.modes.get(key, "IDENTITY")
        if mode == "IDENTITY" or key not in self.stats:
            return x
        s = self.stats[key]
        if mode == "MEAN_STD":
            return x * s["std"] + s["mean"] if inverse else (x - s["mean"]) / (s["std"] + self.eps)
        lo, hi = (s["min"], s["max"]) if mode == "MIN_MAX" else (s["q01"], s["q99"])
        denom = np.where(hi - lo == 0, self.eps, hi - lo)
        return (x + 1.0) * denom / 2.0 + lo if inverse else 2.0 * (x - lo) / denom - 1.0

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        return self._apply(key, np.asarray(x, dtype=np.float32), inverse=False).astype(np.float32)

    def unnormalize(self, key: str, x: np.ndarray) -> np.ndarray:
        return self._apply(key, np.asarray(x, dtype=np.float32), inverse=True).astype(np.float32)

    def to_flat(self) -> dict[str, np.ndarray]:
        return {f"{k}.{s}": v for k, d in self.stats.items() for s, v in d.items()}

    @classmethod
    def from_flat(cls, flat: dict[str, np.ndarray], modes: dict[str, str]) -> Normalizer:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for name, v in flat.items():
            key, stat = name.rsplit(".", 1)
            stats.setdefault(key, {})[stat] = np.asarray(v, dtype=np.float32)
        return cls(stats, modes)

    @classmethod
    def identity(cls) -> Normalizer:
        return cls({}, {})


def feature_modes(lerobot_conf: dict) -> dict[str, str]:
    """Feature key → mode from a LeRobot config.json's `normalization_mapping` (by feature type)."""
    by_type = lerobot_conf.get("normalization_mapping") or {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}
    feats = {**(lerobot_conf.get("input_features") or {}), **(lerobot_conf.get("output_features") or {})}
    return {k: by_type.get(f.get("type"), "IDENTITY") for k, f in feats.items()}


NEEDED_STATS = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99")}


def preprocessor_steps(ckpt_dir: Path) -> list[dict]:
    """The steps of LeRobot's `policy_preprocessor.json` beside a checkpoint (none when it is absent)."""
    pipe = Path(ckpt_dir) / "policy_preprocessor.json"
    if not pipe.is_file():
        return []
    try:
        return list(json.loads(pipe.read_text()).get("steps", []))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{pipe} is not valid JSON ({exc}); re-save the processor") from exc


def load_normalizer(ckpt_dir: Path, lerobot_conf: dict) -> Normalizer:
    """Statistics from LeRobot's `policy_preprocessor.json` normaliser step. A config that normalises a
    feature without statistics for it is refused: running un-normalised would be silently wrong."""
    from safetensors.numpy import load_file

    modes = feature_modes(lerobot_conf)
    pipe = ckpt_dir / "policy_preprocessor.json"
    norm = Normalizer({}, modes)
    for step in preprocessor_steps(ckpt_dir):
        if step.get("registry_name") == "normalizer_processor" and step.get("state_file"):
            f = ckpt_dir / step["state_file"]
            if not f.is_file():
                raise CheckpointError(f"{pipe} names {f.name}, which is missing; copy the whole checkpoint directory")
            norm = Normalizer.from_flat(load_file(str(f)), modes)
            break
    lacking = [f"{key} ({mode}: {', '.join(s for s in NEEDED_STATS[mode] if s not in norm.stats.get(key, {}))})"
               for key, mode in modes.items() if mode in NEEDED_STATS
               and any(s not in norm.stats.get(key, {}) for s in NEEDED_STATS[mode])]
    if lacking:
        raise CheckpointError(f"{ckpt_dir}'s config normalises {'; '.join(lacking)} but the checkpoint holds no such "
                              "statistics (LeRobot saves them in policy_preprocessor*.json/.safetensors beside the "
                              "weights); copy the whole directory LeRobot saved")
    return norm
