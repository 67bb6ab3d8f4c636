"""The one conversion from torch to numpy (runtime/arrays.py), and that nothing else converts."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.arrays import to_numpy

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("runtime", "builders", "profiling", "rmuscle_cli", "examples")


def test_bfloat16_tensors_leave_as_float32_or_the_asked_dtype():
    t = torch.tensor([[1.5, -2.25], [3.0, 0.125]], dtype=torch.bfloat16)
    with pytest.raises(TypeError, match="BFloat16"):  # what a bare call does on a bf16 model tensor
        t.numpy()
    out = to_numpy(t)
    assert out.dtype == np.float32 and out.tolist() == [[1.5, -2.25], [3.0, 0.125]]
    assert to_numpy(t, np.float16).dtype == np.float16
    assert to_numpy(t.requires_grad_()).dtype == np.float32  # detached
    with torch.inference_mode():
        assert to_numpy(torch.ones(2, dtype=torch.bfloat16) * 2).tolist() == [2.0, 2.0]


def test_integer_and_bool_tensors_keep_their_dtype_unless_told():
    assert to_numpy(torch.arange(3)).dtype == np.int64
    assert to_numpy(torch.arange(3), np.int32).dtype == np.int32
    assert to_numpy(torch.tensor([True, False])).dtype == np.bool_
    with pytest.raises(TypeError, match="complex64"):
        to_numpy(torch.ones(1), np.complex64)


def _bare_numpy_calls(path: Path) -> list[int]:
    tree = ast.parse(path.read_text(), str(path))
    return [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
            and n.func.attr == "numpy" and not n.args]


def test_no_bare_numpy_call_outside_the_helper():
    """`.numpy()` on a tensor of a bf16 model raises; every tensor leaves through runtime.arrays.to_numpy."""
    found = {str(p.relative_to(ROOT)): lines for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))
             if p != ROOT / "runtime" / "arrays.py" and (lines := _bare_numpy_calls(p))}
    assert not found, f"bare .numpy() calls (use runtime.arrays.to_numpy): {found}"


def test_the_scan_finds_a_bare_call(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f(t):\n    return t.float().numpy()\n")
    assert _bare_numpy_calls(f) == [2]
