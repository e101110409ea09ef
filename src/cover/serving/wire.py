"""The openpi wire codec (msgpack + numpy), decoded without trusting the sender.

Frames use openpi_client.msgpack_numpy's layout: an array is the map {b"__ndarray__": True, b"data": bytes,
b"dtype": str, b"shape": [...]} and a numpy scalar {b"__npgeneric__": True, b"data": x, b"dtype": str}.
openpi's decoder hands these fields straight to `np.ndarray(buffer=..., dtype=...)`, so an object dtype
builds an array of pointers out of the sender's bytes (a crash, or worse, when read). Here every array is
checked BEFORE numpy sees it: the dtype must be boolean, integer or floating (no object, void, complex,
string or datetime), the shape a short list of non-negative ints, and the byte length exactly
prod(shape) × itemsize. Anything else raises `WireError`, which the server answers with an error frame.
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np

MAX_NDIM = 8  # no observation needs more; bounds the shape a sender can make numpy compute
_DTYPE = re.compile(r"^[<>|=]?(b1|[iu][1248]|f[248])$")  # bool, (u)int8..64, float16..64
_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"


class WireError(ValueError):
    """A frame that does not decode to a safe request (names the field and what was wrong)."""


def _dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str) or not _DTYPE.match(value):
        raise WireError(
            f"array dtype {value!r} is not allowed; send bool, int8..int64, uint8..uint64 or float16..float64 "
            "(object, void, complex, string and datetime arrays are refused)"
        )
    return np.dtype(value)


def _array(obj: dict[Any, Any]) -> np.ndarray:
    dtype = _dtype(obj.get(b"dtype"))
    shape, data = obj.get(b"shape"), obj.get(b"data")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM:
        raise WireError(f"array shape must be a list of at most {MAX_NDIM} ints, got {shape!r:.80}")
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise WireError(f"array shape must hold non-negative ints, got {shape!r:.80}")
    if not isinstance(data, bytes):
        raise WireError(f"array data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            f"array of shape {tuple(shape)} and dtype {dtype.str} needs {expected} bytes, the frame holds "
            f"{len(data)}"
        )
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)  # read-only view of the frame's bytes
    except ValueError as err:  # e.g. (0, 2**62): zero bytes, but more elements than numpy can index
        raise WireError(f"array shape {tuple(shape)} is not allowed: {err}") from err


def _scalar(obj: dict[Any, Any]) -> np.generic:
    dtype = _dtype(obj.get(b"dtype"))
    value = obj.get(b"data")
    if not isinstance(value, (bool, int, float)):
        raise WireError(f"numpy scalar data must be a number, got {type(value).__name__}")
    try:
        return dtype.type(value)
    except (OverflowError, ValueError) as err:
        raise WireError(f"numpy scalar {value!r:.40} does not fit dtype {dtype.str}: {err}") from err


def _hook(obj: dict[Any, Any]) -> Any:
    if _ARRAY in obj:
        return _array(obj)
    if _SCALAR in obj:
        return _scalar(obj)
    return obj


def unpackb(data: bytes) -> Any:
    """Decode one frame; WireError (or msgpack's own ValueError subclasses) for anything unsafe or malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary msgpack frame, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_hook)
    except WireError:
        raise
    except Exception as err:  # msgpack raises ExtraData, FormatError, StackError, ValueError, TypeError, ...
        raise WireError(f"frame is not valid msgpack ({type(err).__name__}: {err})") from err


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in "biuf":
        raise TypeError(f"cannot send an array of dtype {obj.dtype}; convert it to a numeric dtype")
    if isinstance(obj, np.ndarray):
        return {_ARRAY: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Encode a result or request in openpi's layout (the stock client decodes it)."""
    return msgpack.packb(obj, default=_pack_default)
