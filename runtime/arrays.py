"""The one way a tensor leaves torch for numpy (statistics, plots, zarr, msgpack, JSON).

numpy has no bfloat16, so a bare `.numpy()` on a tensor of a model running in bfloat16 raises
`TypeError: Got unsupported ScalarType BFloat16`. `to_numpy` converts to the destination's dtype
instead: float32 by default for floating tensors (statistics, plots, wire actions), the stored
dtype where a pack column says so; integer and bool tensors keep theirs unless told otherwise.
tests/runtime/test_arrays.py fails on any other `.numpy()` call in the package.
"""

from __future__ import annotations

import numpy as np

# numpy dtypes a tensor can be converted to (torch's names); torch is imported on first use, so the
# modules the CLI imports before parsing stay light
_TORCH_NAMES = {"float16": "float16", "float32": "float32", "float64": "float64", "int8": "int8",
                "int16": "int16", "int32": "int32", "int64": "int64", "uint8": "uint8", "bool": "bool"}


def to_numpy(t, dtype=None) -> np.ndarray:
    """`t` (a torch tensor: any device, any precision, grad or inference) → a numpy array of `dtype`.

    dtype None: float32 for floating tensors, the tensor's own dtype otherwise."""
    import torch

    t = t.detach()
    if dtype is None:
        target = torch.float32 if t.is_floating_point() else t.dtype
    else:
        name = _TORCH_NAMES.get(np.dtype(dtype).name)
        if name is None:
            raise TypeError(f"to_numpy: no torch dtype for numpy {np.dtype(dtype)}")
        target = getattr(torch, name)
    return t.to(device="cpu", dtype=target).numpy()
