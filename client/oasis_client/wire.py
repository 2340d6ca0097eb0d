"""The OASIS wire protocol v1: the msgpack codec and the message types. The single source of truth.

One binary WebSocket frame carries one msgpack map. numpy arrays travel in openpi's layout (a map with the
binary keys ``__ndarray__``, ``data``, ``dtype``, ``shape``), so one codec serves the native endpoint and the
openpi-compatible one. Decoding never allocates from a size the sender claims and never unpickles anything.
See docs/protocol.md for the message sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_INSTRUCTION_CHARS = 4096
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

    def to_error(self, fatal: bool = False) -> Error:
        return Error(code=self.code.value, message=self.message, seq=self.seq, fatal=fatal)


# --- codec ------------------------------------------------------------------------------------------------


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


def _brief(value: Any, limit: int = 40) -> str:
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
    return f"{what} {_brief('.'.join(names), 80)}"


def _refused(what: str, path: Place, problem: str) -> ProtocolError:
    # the place is only spelled out for a refusal: decoding a valid frame stays cheap
    return ProtocolError(ErrorCode.BAD_MESSAGE, _named(what, path) + problem)


def _parse_dtype(raw: Any, what: str, path: Place) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str) or len(raw) > 16:
        raise _refused(what, path, f": dtype must be a short string like '<f4', got {_brief(raw)}")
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
        raise _refused("array", path, f": shape must be a list of at most {MAX_NDIM} ints, got {_brief(shape)}")
    for n in shape:
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise _refused("array", path, f": shape must hold non-negative ints, got {_brief(n)}")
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
        raise _refused("numpy scalar", path, f": data {_brief(value)} does not fit dtype {dtype.str}") from None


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


# --- message fields ---------------------------------------------------------------------------------------


def _require(d: dict, key: str, kind: str, seq: int | None = None, code: ErrorCode = ErrorCode.BAD_MESSAGE) -> Any:
    if key not in d:
        raise ProtocolError(code, f"{d.get('type', 'message')} is missing '{key}' ({kind})", seq)
    return d[key]


def _int(value: Any, name: str, seq: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be an int, got {type(value).__name__}", seq)
    return int(value)


def _float(value: Any, name: str, seq: int | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a number, got {type(value).__name__}", seq)
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be finite, got {value}", seq)
    return value


def _str(value: Any, name: str, seq: int | None = None, max_chars: int = MAX_INSTRUCTION_CHARS) -> str:
    if not isinstance(value, str):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a string, got {type(value).__name__}", seq)
    if len(value) > max_chars:
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' has {len(value)} characters, at most {max_chars}", seq)
    return value


def _map(value: Any, name: str) -> dict:
    if not isinstance(value, dict):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a map, got {_brief(value)}")
    return dict(value)


def _optional_map(d: dict, key: str) -> dict:
    value = d.get(key)
    return {} if value is None else _map(value, key)


def _list(value: Any, name: str) -> list:
    if not isinstance(value, list):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a list, got {_brief(value)}")
    return value


def _float_array(
    value: Any,
    name: str,
    shape: tuple[int | None, ...],
    seq: int | None = None,
    code: ErrorCode = ErrorCode.BAD_MESSAGE,
    dtype: type = np.float32,
) -> np.ndarray:
    """A finite float array of the given shape (None = any length) from an array or nested list."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ProtocolError(code, f"'{name}' must be numeric, got dtype {value.dtype.str}", seq)
        with np.errstate(over="ignore"):  # overflow becomes inf, refused below
            array = value.astype(dtype)
    elif isinstance(value, list):
        try:
            array = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError, OverflowError):
            raise ProtocolError(code, f"'{name}' must be a numeric array", seq) from None
    else:
        raise ProtocolError(code, f"'{name}' must be an array, got {type(value).__name__}", seq)
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        want_text = "x".join("N" if n is None else str(n) for n in shape)
        raise ProtocolError(code, f"'{name}' must have shape {want_text}, got {list(array.shape)}", seq)
    if not np.isfinite(array).all():
        raise ProtocolError(code, f"'{name}' holds NaN or inf", seq)
    return array


# --- messages ---------------------------------------------------------------------------------------------


@dataclass
class Jpeg:
    """A JPEG-compressed camera image (the server decodes it)."""

    data: bytes


Image = np.ndarray | Jpeg


@dataclass
class ServerHello:
    """The server's first frame: what the served policy expects and returns."""

    server: str
    model: dict[str, Any]  # {name, sha256 (of the checkpoint file), params}
    chunk_size: int
    state_dim: int
    action_dim: int
    cameras: list[str]
    image_size: list[int]  # [height, width] the model sees
    rate_hz: float
    action_space: dict[str, Any]  # {frame: "ee"|"base", rotation: "axis_angle", gripper: {open, close}}
    trajectory_frame: str
    max_frame_bytes: int
    extrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 4x4 world_from_camera
    intrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 3x3 K at image_size
    # The server's Rerun recording when it visualises (``--rerun``), so the robot can log into the same one.
    # Absent from the frame when off; clients that predate it ignore the key.
    rerun_recording_id: str | None = None
    # The openpi endpoint's observation keys ({keys, images: {key: camera}, state, layout, prompt}).
    openpi: dict[str, Any] = field(default_factory=dict)
    protocol: int = PROTOCOL_VERSION
    type: str = field(default="hello", init=False)

    def to_dict(self) -> dict[str, Any]:
        d = _dataclass_dict(self)
        if self.rerun_recording_id is None:
            del d["rerun_recording_id"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ServerHello:
        protocol = _int(_require(d, "protocol", "int"), "protocol")
        if protocol != PROTOCOL_VERSION:
            raise ProtocolError(
                ErrorCode.BAD_MESSAGE, f"server speaks protocol {protocol}, this client speaks {PROTOCOL_VERSION}"
            )
        cameras = _require(d, "cameras", "list of names")
        if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, "'cameras' must be a list of names")
        recording_id = d.get("rerun_recording_id")
        if recording_id is not None:
            recording_id = _str(recording_id, "rerun_recording_id", max_chars=256)
        return cls(
            server=_str(_require(d, "server", "str"), "server"),
            model=_map(_require(d, "model", "map"), "model"),
            chunk_size=_int(_require(d, "chunk_size", "int"), "chunk_size"),
            state_dim=_int(_require(d, "state_dim", "int"), "state_dim"),
            action_dim=_int(_require(d, "action_dim", "int"), "action_dim"),
            cameras=list(cameras),
            image_size=[_int(n, "image_size") for n in _list(_require(d, "image_size", "[h, w]"), "image_size")],
            rate_hz=_float(_require(d, "rate_hz", "float"), "rate_hz"),
            action_space=_map(_require(d, "action_space", "map"), "action_space"),
            trajectory_frame=_str(_require(d, "trajectory_frame", "str"), "trajectory_frame"),
            max_frame_bytes=_int(_require(d, "max_frame_bytes", "int"), "max_frame_bytes"),
            extrinsics=_optional_map(d, "extrinsics"),
            intrinsics=_optional_map(d, "intrinsics"),
            rerun_recording_id=recording_id,
            openpi=_optional_map(d, "openpi"),
            protocol=protocol,
        )


@dataclass
class ClientHello:
    """Optional first frame from the client: who it is (logged by the server)."""

    client: str
    robot: str
    control_hz: float
    camera_extrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> 4x4 base_from_camera
    type: str = field(default="hello", init=False)

    def to_dict(self) -> dict[str, Any]:
        return _dataclass_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClientHello:
        raw_extrinsics = d.get("camera_extrinsics")
        if raw_extrinsics is None:
            raw_extrinsics = {}
        if not isinstance(raw_extrinsics, dict):
            raise ProtocolError(
                ErrorCode.BAD_MESSAGE,
                f"'camera_extrinsics' must map camera names to 4x4 matrices, got {_brief(raw_extrinsics)}",
            )
        return cls(
            client=_str(_require(d, "client", "str"), "client", max_chars=256),
            robot=_str(_require(d, "robot", "str"), "robot", max_chars=256),
            control_hz=_float(_require(d, "control_hz", "float"), "control_hz"),
            camera_extrinsics={
                _str(name, "camera name", max_chars=256): _float_array(
                    m, f"camera_extrinsics.{name}", (4, 4), dtype=np.float64
                )
                for name, m in raw_extrinsics.items()
            },
        )


@dataclass
class Reset:
    """Client: start an episode with this instruction (bumps the session's epoch)."""

    instruction: str
    episode: str | None = None
    type: str = field(default="reset", init=False)

    def to_dict(self) -> dict[str, Any]:
        return _dataclass_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Reset:
        episode = d.get("episode")
        return cls(
            instruction=_str(_require(d, "instruction", "str"), "instruction"),
            episode=None if episode is None else _str(episode, "episode", max_chars=256),
        )


@dataclass
class ResetAck:
    """Server: the episode started; chunks of earlier epochs are stale."""

    epoch: int
    instruction: str
    type: str = field(default="reset", init=False)

    def to_dict(self) -> dict[str, Any]:
        return _dataclass_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResetAck:
        return cls(
            epoch=_int(_require(d, "epoch", "int"), "epoch"),
            instruction=_str(_require(d, "instruction", "str"), "instruction"),
        )


@dataclass
class Obs:
    """Client: one frame. ``t`` is the client's monotonic capture time, echoed back untouched."""

    seq: int
    t: float
    images: dict[str, Image]
    state: np.ndarray  # float32 (state_dim,)
    instruction: str | None = None
    sync: bool = False
    type: str = field(default="obs", init=False)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": self.type,
            "seq": self.seq,
            "t": self.t,
            "images": {
                name: {"jpeg": image.data} if isinstance(image, Jpeg) else image for name, image in self.images.items()
            },
            "state": np.asarray(self.state, dtype=np.float32),
        }
        if self.instruction is not None:
            d["instruction"] = self.instruction
        if self.sync:
            d["sync"] = True
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Obs:
        seq = _int(_require(d, "seq", "int"), "seq")
        t = _float(_require(d, "t", "float"), "t", seq)
        raw_images = _require(d, "images", "map of camera name to image", seq, ErrorCode.BAD_OBSERVATION)
        if not isinstance(raw_images, dict) or not raw_images:
            raise ProtocolError(
                ErrorCode.BAD_OBSERVATION, "'images' must be a non-empty map of camera name to image", seq
            )
        images: dict[str, Image] = {}
        for name, image in raw_images.items():
            if not isinstance(name, str):
                raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"camera names must be strings, got {_brief(name)}", seq)
            if isinstance(image, np.ndarray):
                images[name] = image
            elif isinstance(image, dict) and isinstance(image.get("jpeg"), bytes):
                images[name] = Jpeg(image["jpeg"])
            else:
                raise ProtocolError(
                    ErrorCode.BAD_OBSERVATION,
                    f"image '{name}' must be an HxWx3 uint8 array or {{jpeg: bytes}}, got {type(image).__name__}",
                    seq,
                )
        state = _float_array(
            _require(d, "state", "float32 array", seq, ErrorCode.BAD_OBSERVATION),
            "state",
            (None,),
            seq,
            ErrorCode.BAD_OBSERVATION,
        )
        instruction = d.get("instruction")
        sync = d.get("sync", False)
        if not isinstance(sync, bool):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'sync' must be a bool, got {type(sync).__name__}", seq)
        return cls(
            seq=seq,
            t=t,
            images=images,
            state=state,
            instruction=None if instruction is None else _str(instruction, "instruction", seq),
            sync=sync,
        )


@dataclass
class Timing:
    """Where a chunk's time went on the server, in milliseconds (``server_ms``: frame arrival to reply)."""

    queue_ms: float
    preprocess_ms: float
    model_ms: float
    postprocess_ms: float
    server_ms: float

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: Any) -> Timing:
        if not isinstance(d, dict):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, "'timing' must be a map")
        return cls(**{name: _float(_require(d, name, "float"), f"timing.{name}") for name in cls.__dataclass_fields__})


@dataclass
class Chunk:
    """Server: the action chunk inferred from frame ``seq`` (``dropped``: frames superseded since the last chunk)."""

    seq: int
    t: float
    epoch: int
    actions: np.ndarray  # float32 (H, action_dim): relative motion + gripper
    trajectory: np.ndarray  # float32 (H, 6): camera-frame poses
    targets: np.ndarray  # float32 (H, 7): absolute base-frame poses + gripper
    timing: Timing
    dropped: int
    type: str = field(default="chunk", init=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": self.type,
            "seq": self.seq,
            "t": self.t,
            "epoch": self.epoch,
            "actions": np.asarray(self.actions, dtype=np.float32),
            "trajectory": np.asarray(self.trajectory, dtype=np.float32),
            "targets": np.asarray(self.targets, dtype=np.float32),
            "timing": self.timing.to_dict(),
            "dropped": self.dropped,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Chunk:
        seq = _int(_require(d, "seq", "int"), "seq")
        actions = _float_array(_require(d, "actions", "float32 HxA", seq), "actions", (None, None), seq)
        horizon = actions.shape[0]
        return cls(
            seq=seq,
            t=_float(_require(d, "t", "float", seq), "t", seq),
            epoch=_int(_require(d, "epoch", "int", seq), "epoch", seq),
            actions=actions,
            trajectory=_float_array(_require(d, "trajectory", "float32 Hx6", seq), "trajectory", (horizon, 6), seq),
            targets=_float_array(_require(d, "targets", "float32 Hx7", seq), "targets", (horizon, 7), seq),
            timing=Timing.from_dict(_require(d, "timing", "map", seq)),
            dropped=_int(_require(d, "dropped", "int", seq), "dropped", seq),
        )


@dataclass
class Error:
    """Server: a frame was refused. ``fatal`` errors are followed by a close."""

    code: str
    message: str
    seq: int | None = None
    fatal: bool = False
    type: str = field(default="error", init=False)

    def to_dict(self) -> dict[str, Any]:
        d = _dataclass_dict(self)
        if self.seq is None:
            del d["seq"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Error:
        seq = d.get("seq")
        fatal = d.get("fatal", False)
        if not isinstance(fatal, bool):
            raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'fatal' must be a bool, got {type(fatal).__name__}")
        return cls(
            code=_str(_require(d, "code", "str"), "code", max_chars=64),
            message=_str(_require(d, "message", "str"), "message", max_chars=65536),
            seq=None if seq is None else _int(seq, "seq"),
            fatal=fatal,
        )


@dataclass
class Ping:
    """Client: a latency probe; ``t`` is echoed back."""

    t: float
    type: str = field(default="ping", init=False)

    def to_dict(self) -> dict[str, Any]:
        return _dataclass_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Ping:
        return cls(t=_float(_require(d, "t", "float"), "t"))


@dataclass
class Pong:
    """Server: the answer to a ping; ``server_time`` is the server's wall clock (seconds since the epoch)."""

    t: float
    server_time: float
    type: str = field(default="pong", init=False)

    def to_dict(self) -> dict[str, Any]:
        return _dataclass_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pong:
        return cls(
            t=_float(_require(d, "t", "float"), "t"),
            server_time=_float(_require(d, "server_time", "float"), "server_time"),
        )


ClientMessage = ClientHello | Reset | Obs | Ping
ServerMessage = ServerHello | ResetAck | Chunk | Error | Pong

_CLIENT_TYPES: dict[str, Any] = {"hello": ClientHello, "reset": Reset, "obs": Obs, "ping": Ping}
_SERVER_TYPES: dict[str, Any] = {"hello": ServerHello, "reset": ResetAck, "chunk": Chunk, "error": Error, "pong": Pong}


def _dataclass_dict(msg: Any) -> dict[str, Any]:
    return {name: getattr(msg, name) for name in msg.__dataclass_fields__}


def encode(msg: ClientMessage | ServerMessage) -> bytes:
    """One message -> one binary frame."""
    return packb(msg.to_dict())


def _decode(data: bytes, types: dict[str, Any]) -> Any:
    obj = unpackb(data)
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"a frame must hold a msgpack map, got {type(obj).__name__}")
    kind = obj.get("type")
    if not isinstance(kind, str) or kind not in types:
        seq = obj.get("seq") if isinstance(obj.get("seq"), int) else None
        raise ProtocolError(
            ErrorCode.BAD_MESSAGE, f"unknown message type {_brief(kind)}; expected one of {sorted(types)}", seq
        )
    return types[kind].from_dict(obj)


def decode_client_message(data: bytes) -> ClientMessage:
    """What the server receives. Raises ``ProtocolError`` naming the problem."""
    return _decode(data, _CLIENT_TYPES)


def decode_server_message(data: bytes) -> ServerMessage:
    """What the client receives. Raises ``ProtocolError`` naming the problem."""
    return _decode(data, _SERVER_TYPES)
