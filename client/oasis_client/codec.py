"""The wire's msgpack codec: numpy arrays in openpi's layout, refused frames as :class:`ProtocolError`.

One binary WebSocket frame carries one msgpack map. numpy arrays travel in openpi's layout (a map with the
binary keys ``__ndarray__``, ``data``, ``dtype``, ``shape``), so one codec serves the native endpoint and the
openpi-compatible one. Decoding never allocates from a size the sender claims and never unpickles anything.
The messages in those maps are encoded and checked field by field in :mod:`oasis_client.fields`.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Any

import msgpack
import numpy as np

MAX_DEPTH = 16  # containers inside containers; real messages use at most 4
MAX_NDIM = 8
# Booleans, integers, floats and fixed-width strings. Objects (pickle), void/structured, complex and
# datetimes never cross the wire.
_ALLOWED_DTYPE_KINDS = frozenset("biufUS")


class ErrorCode(str, Enum):
    """The ``code`` of an error frame."""

    BAD_MESSAGE = "bad_message"
    BAD_OBSERVATION = "bad_observation"
    NO_INSTRUCTION = "no_instruction"
    TOO_LARGE = "too_large"
    BUSY = "busy"
    INTERNAL = "internal"


class ProtocolError(ValueError):
    """A frame that breaks the protocol; carries the error code and, when known, the frame's ``seq``."""

    def __init__(self, code: ErrorCode, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.seq = seq


def _encode_numpy(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind not in _ALLOWED_DTYPE_KINDS or dtype.fields is not None or dtype.itemsize == 0:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"dtype {dtype.str!r} is not allowed on the wire")


def _get(d: dict, key: str) -> Any:
    """openpi sends binary keys; some clients send str keys. Accept both (encode binary)."""
    if key in d:
        return d[key]
    return d.get(key.encode())


def brief(value: Any, limit: int = 40) -> str:
    """A received value for an error message: short whatever was sent (never the repr of a huge or deep value)."""
    if isinstance(value, (str, bytes)):
        text = repr(value[:limit])
        return text if len(value) <= limit else f"{text}... ({len(value)} long)"
    if value is None or isinstance(value, (bool, int, float)):
        return repr(value)[:limit]
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype.str} and shape {list(value.shape)}"
    if isinstance(value, (dict, list)):
        return f"a {'map' if isinstance(value, dict) else 'list'} of {len(value)}"
    return type(value).__name__


Place = tuple[Any, ...]  # keys and list indices from the frame's top to a value


def _named(what: str, path: Place) -> str:
    """``what`` and where in the frame it sits, for error messages: "array 'images.wrist'"."""
    if not path:
        return what
    names = [k.decode("utf-8", "replace") if isinstance(k, bytes) else str(k) for k in path]
    return f"{what} {brief('.'.join(names), 80)}"


def _refused(what: str, path: Place, problem: str) -> ProtocolError:
    # the place is only spelled out for a refusal: decoding a valid frame stays cheap
    return ProtocolError(ErrorCode.BAD_MESSAGE, _named(what, path) + problem)


def _parse_dtype(raw: Any, what: str, path: Place) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str) or len(raw) > 16:
        raise _refused(what, path, f": dtype must be a short string like '<f4', got {brief(raw)}")
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError):
        raise _refused(what, path, f": dtype {raw!r} is not a numpy dtype") from None
    _check_dtype(dtype)
    return dtype


def _decode_ndarray(d: dict, path: Place) -> np.ndarray:
    dtype = _parse_dtype(_get(d, "dtype"), "array", path)
    shape = _get(d, "shape")
    data = _get(d, "data")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise _refused("array", path, f": shape must be a list of at most {MAX_NDIM} ints, got {brief(shape)}")
    for n in shape:
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise _refused("array", path, f": shape must hold non-negative ints, got {brief(n)}")
    if not isinstance(data, bytes):
        raise _refused("array", path, f": data must be bytes, got {type(data).__name__}")
    # Python ints do not overflow: a shape claiming gigabytes is refused here, before anything is allocated.
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise _refused(
            "array", path, f" of shape {shape} and dtype {dtype.str} needs {expected} bytes, data has {len(data)}"
        )
    # A read-only view of the frame's bytes: no copy.
    return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))


def _decode_npgeneric(d: dict, path: Place) -> np.generic:
    dtype = _parse_dtype(_get(d, "dtype"), "numpy scalar", path)
    value = _get(d, "data")
    if not isinstance(value, (bool, int, float, str, bytes)):
        raise _refused("numpy scalar", path, f": data must be a number, got {type(value).__name__}")
    try:
        return dtype.type(value)
    except (TypeError, ValueError, OverflowError):
        raise _refused("numpy scalar", path, f": data {brief(value)} does not fit dtype {dtype.str}") from None


def _from_envelope(d: dict, path: Place) -> Any:
    """An array or numpy scalar map as numpy; the map unchanged when it is neither."""
    if _get(d, "__ndarray__") is True:
        return _decode_ndarray(d, path)
    if _get(d, "__npgeneric__") is True:
        return _decode_npgeneric(d, path)
    return d


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(ErrorCode.BAD_MESSAGE, f"msgpack extension type {code} is not part of the protocol")


def _decode_arrays(obj: Any, limit: int) -> Any:
    """Check the nesting depth and turn array maps into numpy, without recursion (a frame may nest deep)."""
    if isinstance(obj, dict):
        obj = _from_envelope(obj, ())
    stack: list[tuple[Any, int, Place]] = [(obj, 1, ())] if isinstance(obj, (dict, list)) else []
    while stack:
        container, depth, path = stack.pop()
        for key, child in container.items() if isinstance(container, dict) else enumerate(container):
            if isinstance(child, dict):
                decoded = _from_envelope(child, (*path, key))
                if decoded is not child:
                    container[key] = decoded  # replaces a value, so iterating on is safe
                    continue
            if isinstance(child, (dict, list)):
                if depth + 1 > limit:
                    raise ProtocolError(ErrorCode.BAD_MESSAGE, f"message nests containers deeper than {limit} levels")
                stack.append((child, depth + 1, (*path, key)))
    return obj


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (maps, lists, scalars, bytes, numpy arrays) in openpi's msgpack layout."""
    return msgpack.packb(obj, default=_encode_numpy, use_bin_type=True)


def unpackb(data: bytes, max_depth: int = MAX_DEPTH) -> Any:
    """Decode one frame; arrays come back as read-only views. Raises ``ProtocolError`` for anything malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"a frame must be bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(data, ext_hook=_refuse_ext, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except msgpack.exceptions.StackError:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"message nests containers deeper than {max_depth} levels") from None
    except msgpack.exceptions.ExtraData:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, "frame holds more than one msgpack value") from None
    except (ValueError, TypeError, msgpack.exceptions.UnpackException) as e:
        # msgpack signals truncated or invalid bytes, bad UTF-8 and non-string keys with these
        raise ProtocolError(
            ErrorCode.BAD_MESSAGE, f"frame is not valid msgpack: {str(e) or type(e).__name__}"
        ) from None
    return _decode_arrays(obj, max_depth)
