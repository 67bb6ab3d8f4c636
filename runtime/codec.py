"""The wire codec: msgpack with numpy arrays, exactly as openpi-client encodes them.

Arrays travel as `{b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str, b"shape": shape}`
and numpy scalars as `{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}`. msgpack,
not pickle: decoding never runs code. A peer can lie, so `unpackb` checks every array: only
bool/int/uint/float dtypes, a shape of non-negative ints, data exactly shape × itemsize bytes,
and a total size cap.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from runtime.errors import BadInputError

ALLOWED_KINDS = ("b", "i", "u", "f")
MAX_ARRAY_BYTES = 64 << 20


class CodecError(BadInputError):
    """A frame is not valid msgpack or holds an array that does not add up."""


def clip(value, limit: int = 80) -> str:
    """An input's repr for an error message, at most `limit` characters: errors never echo much of the input."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 1] + "…"

def _pack(obj):
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise CodecError(f"cannot send dtype {obj.dtype}: only bool, int, uint and float arrays travel")
        if isinstance(obj, np.ndarray):
            return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                    b"shape": list(obj.shape)}
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _dtype(raw) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    try:
        dt = np.dtype(str(raw))
    except TypeError:
        raise CodecError(f"unknown dtype {clip(raw)}") from None
    if dt.kind not in ALLOWED_KINDS:
        raise CodecError(f"dtype {dt} is not accepted (only bool, int, uint, float)")
    return dt


def _unpack(obj: dict):
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise CodecError(f"array shape {clip(shape)} is not a list of non-negative ints")
        if not isinstance(data, bytes):
            raise CodecError("array data is not bytes")
        need = math.prod(shape) * dt.itemsize
        if need > MAX_ARRAY_BYTES:
            raise CodecError(f"array of {need} bytes exceeds the {MAX_ARRAY_BYTES}-byte limit")
        if need != len(data):
            raise CodecError(f"array says shape {clip(list(shape))} {dt} ({need} bytes) but carries {len(data)} bytes")
        return np.frombuffer(data, dtype=dt).reshape(shape).copy()
    if b"__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        try:
            return dt.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as exc:
            raise CodecError(f"scalar {clip(obj.get(b'data'))} does not fit {dt}") from exc
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack)


MAX_MAP_LEN = 256  # keys in any one map of a request (an observation has a dozen): checked from the header
MAX_ARRAY_LEN = 4096  # items in any one msgpack list (shapes, openpi's lists)


def unpackb(data: bytes, max_bytes: int | None = None):
    """One frame → Python values. Maps and lists are bounded before their items are read, so a frame of 10⁶
    keys is refused at its header instead of being decoded."""
    if max_bytes is not None and len(data) > max_bytes:
        raise CodecError(f"frame of {len(data)} bytes exceeds the {max_bytes}-byte limit")
    try:
        return msgpack.unpackb(data, object_hook=_unpack, strict_map_key=False, max_map_len=MAX_MAP_LEN,
                               max_array_len=MAX_ARRAY_LEN)
    except CodecError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise CodecError(f"frame is not valid msgpack ({type(exc).__name__})") from exc
