"""Mutated request frames for the server's fuzz test and `bench serve --load`'s fuzz loop."""

from __future__ import annotations

import numpy as np


def mutate(good: bytes, rng: np.random.Generator, i: int) -> bytes:
    """The i-th mutation of a valid frame: flipped bytes, a truncation, garbage spliced into the
    header region, or a small random frame, in turn."""
    m = bytearray(good)
    kind = i % 4
    if kind == 0:
        for pos in rng.integers(0, len(m), 4):
            m[pos] ^= int(rng.integers(1, 256))
    elif kind == 1:
        m = m[: int(rng.integers(1, len(m)))]
    elif kind == 2:
        pos = int(rng.integers(0, 200))
        m[pos:pos] = rng.integers(0, 256, int(rng.integers(1, 16))).astype(np.uint8).tobytes()
    else:
        m = bytearray(rng.integers(0, 256, int(rng.integers(1, 64))).astype(np.uint8).tobytes())
    return bytes(m)
