"""Which LeRobot wrote a checkpoint, from its files alone (no torch), and what that changes at a call.

LeRobot changed π0.5's inference between 0.4 and 0.6 without changing the checkpoint's layout much:

* state prompt (0.5.0): the normalised state is discretised *unpadded* (only the robot's dimensions go
  into the prompt); 0.4 padded it to `max_state_dim` first. No version clips it before binning.
* resize-with-pad (0.5.0): padding is 0 in [0, 1] pixel space (-1 at SigLIP's input); 0.4 padded with -1
  (-3 at SigLIP's input).
* bf16 (0.5.0): the whole vision tower and the projector stay float32; 0.4 kept only its embeddings.
* embeddings (transformers 5, LeRobot 0.5.0 on): `embed_tokens` and `lm_head` are saved apart and a
  fine-tune trains `embed_tokens`; 0.4 tied them and saved `lm_head` only.
* relative actions (0.5.1): the postprocessor's `absolute_actions_processor` adds the call's raw state to
  the unnormalised chunk on the joints its paired `relative_actions_processor` does not exclude.

The files that tell: `model.safetensors` holding `embed_tokens` apart from `lm_head` (transformers 5:
0.5 or later; `lm_head` alone: 0.4), `config.json`'s `use_relative_actions` (0.5.1 on) and
`pretrained_revision` (0.6 on), the `relative_actions_processor` step in `policy_preprocessor.json`
(0.5.1 on). They bound the version from below and above; when the bounds meet, that is the version.
When they contradict each other, the load is refused naming the contradiction and `--lerobot-version`.
"""

from __future__ import annotations

import json
import struct
from dataclasses import asdict, dataclass
from pathlib import Path

from runtime.errors import BadInputError, CheckpointError
from runtime.sources import CONFIG_FILE

VERSIONS = ("0.4", "0.5", "0.6")
FLAG = "--lerobot-version"
PREPROCESSOR, POSTPROCESSOR = "policy_preprocessor.json", "policy_postprocessor.json"

PI05_LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"
PI05_EMBED = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"


@dataclass(frozen=True)
class LeRobotFormat:
    """What the LeRobot that wrote a checkpoint does at inference, as named properties of the loaded bundle."""

    version: str  # "0.4" | "0.5" | "0.6"
    evidence: str  # what decided it, for inspect and the metadata frame
    state_prompt: str = "padded"  # "padded" to max_state_dim (0.4) | "unpadded" (0.5 on)
    pad_value: float = -1.0  # resize-with-pad's fill in [0, 1] pixel space: -1.0 (0.4) | 0.0 (0.5 on)
    vision_fp32: bool = False  # bf16 runs keep the vision tower and projector in fp32 (0.5 on)
    embedding: str = "lm_head"  # which saved matrix embeds the prompt: "lm_head" (tied) | "embed_tokens" | X-VLA's "shared"
    relative_joints: tuple[bool, ...] | None = None  # per action dim: state added back; None: absolute actions
    key_layout: str = "lerobot"  # X-VLA: "vendored-florence2" (LeRobot 0.4 to 0.6.0); π0.5: one layout throughout

    def as_dict(self) -> dict:
        d = asdict(self)
        d["relative_joints"] = list(self.relative_joints) if self.relative_joints is not None else None
        return d


def read_safetensors_header(f: Path) -> dict:
    """A safetensors file's header (8-byte length + JSON: each tensor's dtype, shape and offsets, and
    `__metadata__`) alone: no tensor is read; a truncated or corrupt file is refused in one line."""
    try:
        with open(f, "rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            if n > 100_000_000:
                raise ValueError(f"header length {n}")
            return json.loads(fh.read(n))
    except (OSError, struct.error, ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{f} is truncated or corrupt ({exc}); copy or download it again") from exc


def safetensors_header(f: Path) -> tuple[set[str], dict]:
    """(tensor names without the `model.` prefix, the `__metadata__` dict) from a safetensors file's header."""
    header = read_safetensors_header(f)
    return {k.removeprefix("model.") for k in header if k != "__metadata__"}, dict(header.get("__metadata__") or {})


def _steps(path: Path, name: str) -> list[dict] | None:
    f = path / name
    if not f.is_file():
        return None
    try:
        return list(json.loads(f.read_text()).get("steps", []))
    except (json.JSONDecodeError, AttributeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{f} is not a LeRobot processor pipeline ({exc}); re-save the processor") from exc


def _step(steps: list[dict] | None, registry_name: str) -> dict | None:
    return next((s for s in steps or [] if s.get("registry_name") == registry_name), None)


MARKER = "lerobot_version"  # safetensors metadata rMuscle's own exports carry (runtime/checkpoint.py)


@dataclass(frozen=True)
class Detected:
    version: str | None  # the version, when the files decide it
    evidence: str
    conflict: bool = False  # the files contradict each other
    needs_tensors: bool = False  # undecided until embed_tokens and lm_head are compared


def detect_version(path: Path, conf: dict, keys: set[str], metadata: dict,
                   embeddings_differ: bool | None = None) -> Detected:
    """Bound the version of a π0.5 checkpoint's LeRobot from below and above with every signal the files give.
    `embeddings_differ`: whether its saved `embed_tokens` differs from its `lm_head` (None: not compared yet, or
    not both saved)."""
    lo, hi, why = [], [], []  # bounds, as indices into VERSIONS
    if metadata.get(MARKER) in VERSIONS:
        i = VERSIONS.index(metadata[MARKER])
        lo.append(i), hi.append(i), why.append(f"written by rMuscle in LeRobot {metadata[MARKER]}'s layout")
    pending = False
    if PI05_EMBED not in keys:
        hi.append(0), why.append("lm_head saved alone (tied, transformers 4: LeRobot 0.4)")
    elif embeddings_differ:
        lo.append(1), why.append("embed_tokens saved apart from lm_head (untied, transformers 5: LeRobot >= 0.5)")
    elif embeddings_differ is None:
        pending = True
    else:
        why.append("embed_tokens saved equal to lm_head (tied: LeRobot 0.4, or 0.5.0 with the VLM frozen)")
    if "use_relative_actions" in conf or _step(_steps(path, PREPROCESSOR), "relative_actions_processor"):
        lo.append(1), why.append("relative-action settings (LeRobot >= 0.5.1)")
    else:
        hi.append(1)
    if "pretrained_revision" in conf:
        lo.append(2), why.append("config.json's pretrained_revision (LeRobot >= 0.6)")
    else:
        hi.append(1)
    low, high = max(lo, default=0), min(hi, default=len(VERSIONS) - 1)
    evidence = "; ".join(why) or "no version signal"
    if low > high:
        return Detected(None, evidence, conflict=True)
    if low < high:
        return Detected(None, evidence + f"; LeRobot {VERSIONS[low]} to {VERSIONS[high]} save it alike",
                        needs_tensors=pending)
    return Detected(VERSIONS[low], evidence)


def decide(path: Path, detected: Detected, override: str | None) -> tuple[str | None, str]:
    """(version, evidence): `--lerobot-version` settles it; else the files' answer, or a one-line refusal
    (none while the files may still decide once tensors are compared: the version is then None)."""
    if override is not None:
        check_override(override)
        return override, f"{FLAG} {override} (the files: {detected.evidence})"
    if detected.version is not None or detected.needs_tensors:
        return detected.version, detected.evidence
    what = "its files disagree" if detected.conflict else "its files do not say"
    raise CheckpointError(f"{path}: cannot tell which LeRobot wrote this checkpoint, {what} ({detected.evidence}); "
                          f"pass {FLAG} {'|'.join(VERSIONS)}")


def relative_joints(path: Path, conf: dict, action_dim: int) -> tuple[bool, ...] | None:
    """The joints whose predicted chunk is relative to the call's state, exactly as LeRobot's paired
    relative/absolute processor steps decide (`_build_mask`): every dim, less the names in `exclude_joints`
    matched as equal or substring (case-insensitive) against `action_names`. None: absolute actions."""
    post = _step(_steps(path, POSTPROCESSOR), "absolute_actions_processor")
    pre = _step(_steps(path, PREPROCESSOR), "relative_actions_processor")
    enabled = bool((post or {}).get("config", {}).get("enabled", False))
    if conf.get("use_relative_actions") and post is None:
        raise CheckpointError(f"{path / CONFIG_FILE} sets use_relative_actions but {POSTPROCESSOR} has no "
                              "absolute_actions_processor step: the chunk could not be turned back into targets; copy "
                              "the whole directory LeRobot saved")
    if not enabled:
        return None
    if pre is None:
        raise CheckpointError(f"{path / POSTPROCESSOR} converts relative actions back but {PREPROCESSOR} has no "
                              "relative_actions_processor step naming the joints (LeRobot refuses it too); copy the "
                              "whole directory LeRobot saved")
    cfg = pre.get("config") or {}
    exclude = [str(n).lower() for n in cfg.get("exclude_joints") or [] if n]
    names = cfg.get("action_names")
    if not exclude or names is None:
        return (True,) * action_dim
    mask = [not any(t == str(n).lower() or t in str(n).lower() for t in exclude) for n in names[:action_dim]]
    return tuple(mask + [True] * (action_dim - len(mask)))


def pi05_format(path: Path, conf: dict, keys: set[str], metadata: dict, action_dim: int,
                override: str | None = None, embeddings_differ: bool | None = None) -> LeRobotFormat:
    """A π0.5 checkpoint's format (refused in one line when undecidable). `override` is `--lerobot-version`."""
    version, evidence = decide(path, detect_version(path, conf, keys, metadata, embeddings_differ), override)
    if version is None:  # still pending: the caller compares the embeddings and asks again
        raise CheckpointError(f"{path}: compare embed_tokens with lm_head before deciding the format")
    new = version != "0.4"
    return LeRobotFormat(
        version=version, evidence=evidence, state_prompt="unpadded" if new else "padded",
        pad_value=0.0 if new else -1.0, vision_fp32=new,
        embedding="embed_tokens" if PI05_EMBED in keys else "lm_head",
        relative_joints=relative_joints(path, conf, action_dim),
    )


def xvla_format(path: Path, conf: dict, native_keys: bool, override: str | None = None) -> LeRobotFormat:
    """An X-VLA checkpoint's format: LeRobot 0.6.1 saves Florence-2 in transformers' native key layout (told by
    `native_keys`), 0.4 to 0.6.0 in the vendored one; `pretrained_revision` marks 0.6. Its inference is the same
    across them, so a version the files leave open (0.4 or 0.5) is reported as that range, not refused."""
    check_override(override)
    layout = "native-florence2" if native_keys else "vendored-florence2"
    if native_keys:
        version, evidence = "0.6", "native Florence-2 keys (LeRobot >= 0.6.1)"
    elif "pretrained_revision" in conf:
        version, evidence = "0.6", "vendored Florence-2 keys and config.json's pretrained_revision (LeRobot 0.6.0)"
    else:
        version, evidence = "0.4-0.5", "vendored Florence-2 keys, no pretrained_revision (LeRobot 0.4 to 0.5)"
    if override is not None:
        version, evidence = override, f"{FLAG} {override} (the files: {evidence})"
    return LeRobotFormat(version=version, evidence=evidence, state_prompt="none", pad_value=0.0,
                         embedding="shared", key_layout=layout)


def check_override(value: str | None) -> None:
    if value is not None and value not in VERSIONS:
        raise BadInputError(f"{FLAG} {value!r}: choose one of {', '.join(VERSIONS)}")
