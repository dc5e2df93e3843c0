"""openpi's websocket wire format, decoded defensively (the bytes come from the network).

Messages are msgpack maps. A numpy array travels as a map {b"__ndarray__": True, b"data": raw
bytes, b"dtype": numpy dtype string ("<f4"), b"shape": [...]}, a numpy scalar as
{b"__npgeneric__": True, b"data": value, b"dtype": ...}; openpi_client.msgpack_numpy writes
exactly this, so its clients and ours interoperate.

Unlike openpi's own decoder, this one refuses every dtype kind but bool, int, uint and float
(object arrays would read pointers out of the buffer; structured, string, complex and time
kinds have no use here), checks that the byte count matches shape x itemsize before building an
array, and bounds the number of dims; each refusal is a `WireError` naming what was wrong.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ALLOWED_DTYPE_KINDS = ("b", "i", "u", "f")
MAX_NDIM = 8  # arrays of more dims are refused (nothing we exchange has more than 4)


class WireError(ValueError):
    """A message that does not decode into what the server accepts."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in ALLOWED_DTYPE_KINDS:
        raise WireError(f"cannot send dtype {obj.dtype} (kind {obj.dtype.kind!r}); allowed kinds "
                        f"{ALLOWED_DTYPE_KINDS}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
                b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays and scalars in openpi's encoding."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def _dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    if not isinstance(value, str) or len(value) > 8:
        raise WireError(f"array dtype must be a short numpy dtype string like '<f4', got "
                        f"{value!r:.40}")
    try:
        dtype = np.dtype(value)
    except TypeError as error:
        raise WireError(f"unknown dtype {value!r}: {error}") from None
    if dtype.kind not in ALLOWED_DTYPE_KINDS:
        raise WireError(f"dtype {value!r} (kind {dtype.kind!r}) is refused; allowed kinds "
                        f"{ALLOWED_DTYPE_KINDS} (bool, int, uint, float)")
    return dtype


def _decode_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
                isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
            raise WireError(f"array shape must be a list of at most {MAX_NDIM} non-negative "
                            f"ints, got {shape!r:.80}")
        if not isinstance(data, bytes):
            raise WireError(f"array data must be bytes, got {type(data).__name__}")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise WireError(f"array of shape {list(shape)} and dtype {dtype.str} needs "
                            f"{expected} bytes, the message has {len(data)}")
        # A copy, writable and aligned, independent of the message buffer.
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if b"__npgeneric__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if not isinstance(value, (bool, int, float)):
            raise WireError(f"numpy scalar data must be a number, got {type(value).__name__}")
        try:
            return dtype.type(value)
        except (OverflowError, ValueError) as error:
            raise WireError(f"numpy scalar {value!r} does not fit {dtype.str}: {error}") from None
    return obj


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode one message; any malformed input raises `WireError` (never another exception
    type, so a server can answer every bad message the same way)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary frame, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_decode_hook, raw=False,
                               strict_map_key=False)
    except WireError:
        raise
    except Exception as error:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise WireError(f"malformed msgpack: {type(error).__name__}: {error}") from None
