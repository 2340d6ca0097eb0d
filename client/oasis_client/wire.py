"""The OASIS wire protocol v1: the message types, the single source of truth. See docs/protocol.md.

Frames are encoded by :mod:`oasis_client.codec` (msgpack, numpy arrays in openpi's layout); its ``packb``,
``unpackb``, ``ErrorCode`` and ``ProtocolError`` are part of this module's interface, so callers need only ``wire``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oasis_client.codec import ErrorCode, ProtocolError, brief, packb, unpackb

PROTOCOL_VERSION = 1
MAX_INSTRUCTION_CHARS = 4096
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
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a map, got {brief(value)}")
    return dict(value)


def _optional_map(d: dict, key: str) -> dict:
    value = d.get(key)
    return {} if value is None else _map(value, key)


def _list(value: Any, name: str) -> list:
    if not isinstance(value, list):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, f"'{name}' must be a list, got {brief(value)}")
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
                f"'camera_extrinsics' must map camera names to 4x4 matrices, got {brief(raw_extrinsics)}",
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
                raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"camera names must be strings, got {brief(name)}", seq)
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
    def from_protocol_error(cls, error: ProtocolError, fatal: bool = False) -> Error:
        """The error frame that answers a refused frame."""
        return cls(code=error.code.value, message=error.message, seq=error.seq, fatal=fatal)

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
            ErrorCode.BAD_MESSAGE, f"unknown message type {brief(kind)}; expected one of {sorted(types)}", seq
        )
    return types[kind].from_dict(obj)


def decode_client_message(data: bytes) -> ClientMessage:
    """What the server receives. Raises ``ProtocolError`` naming the problem."""
    return _decode(data, _CLIENT_TYPES)


def decode_server_message(data: bytes) -> ServerMessage:
    """What the client receives. Raises ``ProtocolError`` naming the problem."""
    return _decode(data, _SERVER_TYPES)
