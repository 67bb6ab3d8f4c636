"""Every pack column's name, once: writers, readers and checks use these constants (docs/pack_format.md).

The columns every family stores are `COMMON_COLUMNS` (dtype, shape as attribute names; N = entries); each
family's `pack_schema` (runtime/<family>/family.py) adds its own from the names below.
"""

from __future__ import annotations

STATE = "entries/state"
HISTORY = "entries/history"
EPISODE = "entries/episode"
STEP = "entries/step"
FRAME = "entries/frame"
REGION = "entries/region"
CLUSTER = "entries/cluster"
INITIAL = "entries/initial"
NOISE_SEED = "entries/noise_seed"
FEATURES = "entries/features"  # the retrieval key, laid out per family
IMG_MASKS = "entries/img_masks"  # π0.5
TOKENS = "entries/tokens"  # π0.5
TOKEN_MASK = "entries/token_mask"  # π0.5
MASKS = "masks/indices"  # π0.5: ranked neuron masks
PROPRIO = "entries/proprio"  # X-VLA; GR00T: the normalised state row
DOMAIN = "entries/domain"  # X-VLA
EMBODIMENT = "entries/embodiment"  # GR00T: the action head's per-embodiment index

COMMON_COLUMNS: dict[str, tuple[str, tuple[str, ...]]] = {
    STATE: ("float32", ("N", "state_dim")),
    HISTORY: ("float32", ("N", "history_len", "state_dim")),
    EPISODE: ("int32", ("N",)),
    STEP: ("int32", ("N",)),
    FRAME: ("int32", ("N",)),
    REGION: ("int32", ("N",)),
    CLUSTER: ("int32", ("N",)),
    INITIAL: ("bool", ("N",)),
    NOISE_SEED: ("int64", ("N",)),
}


def field(column: str) -> str:
    """A column's key in `Pack.entry(i)`'s dict: its name without the `entries/` prefix."""
    return column.split("/", 1)[1] if column.startswith("entries/") else column
