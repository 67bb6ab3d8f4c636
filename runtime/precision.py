"""The precision a model runs in: `--dtype float32|bfloat16|auto` on every command that runs one.

`auto` picks bfloat16 where matmuls run natively in it (a CPU with AMX-BF16 or AVX512-BF16,
read from the CPU's own flags, or a CUDA device) and float32 elsewhere: without native support
oneDNN emulates bf16 GEMMs, which is slower than float32. Whatever the choice, norms, softmax
and the flow update run in float32 (runtime/pi05/model.py). `RMUSCLE_NATIVE_BF16=0|1` overrides the
detection (a VM whose flags are wrong; tests that must not depend on the machine they run on).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

from runtime.errors import BadInputError

DTYPES = ("float32", "bfloat16")
CHOICES = ("auto", *DTYPES)
NATIVE_ENV = "RMUSCLE_NATIVE_BF16"


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def native_bf16(device: str = "cpu") -> str | None:
    """What runs bf16 matmuls natively here ("AMX-BF16", "AVX512-BF16", "CUDA"), or None."""
    forced = os.environ.get(NATIVE_ENV)
    if forced is not None:
        if forced not in ("0", "1"):
            raise BadInputError(f"{NATIVE_ENV}={forced!r}: set it to 1 (native bf16) or 0 (none), or unset it")
        return f"{NATIVE_ENV}=1" if forced == "1" else None
    if str(device).startswith("cuda"):
        return "CUDA"
    flags = _cpu_flags()
    if "amx_bf16" in flags:
        return "AMX-BF16"
    if "avx512_bf16" in flags:
        return "AVX512-BF16"
    if not flags:  # no /proc/cpuinfo (not Linux): torch's own probe of the CPU
        import torch

        probe = getattr(torch._C, "_cpu", None)
        if probe is not None and getattr(probe, "_is_amx_tile_supported", lambda: False)():
            return "AMX"
        if probe is not None and getattr(probe, "_is_avx512_bf16_supported", lambda: False)():
            return "AVX512-BF16"
    return None


@dataclass(frozen=True)
class Precision:
    dtype: str  # "float32" | "bfloat16": what the model runs in
    requested: str  # what the user asked for ("auto" included)
    reason: str  # why, in a few words

    def describe(self) -> str:
        return f"{self.dtype} ({self.reason})"

    def as_dict(self) -> dict:
        return asdict(self)


def resolve(choice: str | None = "auto", device: str = "cpu") -> Precision:
    """`--dtype` → the precision to run in."""
    choice = "auto" if choice is None else str(choice)
    if choice not in CHOICES:
        raise BadInputError(f"--dtype {choice!r}: choose one of {', '.join(CHOICES)}")
    native = native_bf16(device)
    if choice == "auto":
        if native:
            return Precision("bfloat16", choice, f"auto: native bf16 matmul, {native}")
        return Precision("float32", choice, "auto: this CPU has no native bf16 matmul (no AMX-BF16 or AVX512-BF16)")
    if choice == "bfloat16" and not native:
        return Precision(choice, choice, "asked for; this CPU emulates bf16 matmul, slower than float32")
    return Precision(choice, choice, "asked for")
