"""The OASIS wire protocol v1: the message types, the single source of truth. See docs/protocol.md.

Each message is a frozen dataclass whose fields, in order, are the keys of its msgpack map; their annotations
(or ``wire_field``) say what each one holds. :mod:`oasis_client.codec` encodes and checks them all, field by
field (msgpack, numpy arrays in openpi's layout); its ``packb``, ``unpackb``, ``ErrorCode`` and
``ProtocolError`` are part of this module's interface, so callers need only ``wire``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oasis_client.codec import ErrorCode, ProtocolError, brief, packb, unpackb
from oasis_client.fields import Decoding, Float, FloatArray, Int, Kind, ListOf, MapOf, Message, Text, wire_field

PROTOCOL_VERSION = 1


# --- values particular to these messages ----------------------------------------------------------------


@dataclass(frozen=True)
class Jpeg:
    """A JPEG-compressed camera image (the server decodes it)."""

    data: bytes


Image = np.ndarray | Jpeg


class _Images(Kind):
    """Camera name -> an image: an array as sent (the server checks HxWx3 uint8) or ``{jpeg: bytes}``."""

    what = "map of camera name to image"
    code = ErrorCode.BAD_OBSERVATION

    def decode(self, value: Any, name: str, at: Decoding) -> dict[str, Image]:
        if not isinstance(value, dict) or not value:
            raise ProtocolError(self.code, f"'{name}' must be a non-empty map of camera name to image", at.seq)
        images: dict[str, Image] = {}
        for camera, image in value.items():
            if not isinstance(camera, str):
                raise ProtocolError(self.code, f"camera names must be strings, got {brief(camera)}", at.seq)
            if isinstance(image, np.ndarray):
                images[camera] = image
            elif isinstance(image, dict) and isinstance(image.get("jpeg"), bytes):
                images[camera] = Jpeg(image["jpeg"])
            else:
                raise ProtocolError(
                    self.code,
                    f"image '{camera}' must be an HxWx3 uint8 array or {{jpeg: bytes}}, got {type(image).__name__}",
                    at.seq,
                )
        return images

    def encode(self, value: Any) -> dict[str, Any]:
        return {camera: {"jpeg": image.data} if isinstance(image, Jpeg) else image for camera, image in value.items()}


class _ProtocolVersion(Int):
    """The server hello's ``protocol``: this client speaks one version and refuses any other."""

    def decode(self, value: Any, name: str, at: Decoding) -> int:
        version = super().decode(value, name, at)
        if version != PROTOCOL_VERSION:
            raise ProtocolError(
                self.code, f"server speaks protocol {version}, this client speaks {PROTOCOL_VERSION}", at.seq
            )
        return version


def _camera_matrices(value: Kind, size: int) -> MapOf:
    return MapOf(value, keys="camera names", values=f"{size}x{size} matrices")


_NAME = Text(256)  # names and ids: client, robot, episode, recording

# --- messages: each one's fields, in order, are its map's keys (fields.encode_fields / decode_fields) -------


@dataclass(frozen=True)
class ServerHello(Message):
    """The server's first frame: what the served policy expects and returns."""

    server: str
    model: dict[str, Any]  # {name, sha256 (of the checkpoint file), params}
    chunk_size: int
    state_dim: int
    action_dim: int
    cameras: list[str] = wire_field(what="list of names")
    image_size: list[int] = wire_field(what="[h, w]")  # [height, width] the model sees
    rate_hz: float
    action_space: dict[str, Any]  # {frame: "ee"|"base", rotation: "axis_angle", gripper: {open, close}}
    trajectory_frame: str
    max_frame_bytes: int
    # camera -> 4x4 world_from_camera, and 3x3 K at image_size
    extrinsics: dict[str, list[list[float]]] = wire_field(
        _camera_matrices(ListOf(ListOf(Float())), 4), default_factory=dict
    )
    intrinsics: dict[str, list[list[float]]] = wire_field(
        _camera_matrices(ListOf(ListOf(Float())), 3), default_factory=dict
    )
    # The server's Rerun recording when it visualises (``--rerun``), so the robot can log into the same one.
    # Absent from the frame when off; clients that predate it ignore the key.
    rerun_recording_id: str | None = wire_field(_NAME, default=None, omit_default=True)
    # The openpi endpoint's observation keys ({keys, images: {key: camera}, state, layout, prompt}).
    openpi: dict[str, Any] = field(default_factory=dict)
    # read first, so that another version is refused as such (not for a field it lacks)
    protocol: int = wire_field(_ProtocolVersion(), default=PROTOCOL_VERSION, first=True, required=True)
    type: str = field(default="hello", init=False)


@dataclass(frozen=True)
class ClientHello(Message):
    """Optional first frame from the client: who it is (logged by the server)."""

    client: str = wire_field(_NAME)
    robot: str = wire_field(_NAME)
    control_hz: float
    camera_extrinsics: dict[str, np.ndarray] = wire_field(  # camera -> 4x4 base_from_camera
        _camera_matrices(FloatArray((4, 4), np.float64), 4), default_factory=dict
    )
    type: str = field(default="hello", init=False)


@dataclass(frozen=True)
class Reset(Message):
    """Client: start an episode with this instruction (bumps the session's epoch)."""

    instruction: str
    episode: str | None = wire_field(_NAME, default=None)  # sent as nil when None
    type: str = field(default="reset", init=False)


@dataclass(frozen=True)
class ResetAck(Message):
    """Server: the episode started; chunks of earlier epochs are stale."""

    epoch: int
    instruction: str
    type: str = field(default="reset", init=False)


@dataclass(frozen=True)
class Obs(Message):
    """Client: one frame. ``t`` is the client's monotonic capture time, echoed back untouched."""

    type: str = field(default="obs", init=False)
    seq: int = wire_field(first=True)
    t: float
    images: dict[str, Image] = wire_field(_Images())
    state: np.ndarray = wire_field(  # float32 (state_dim,)
        FloatArray(("N",), code=ErrorCode.BAD_OBSERVATION, what="float32 array")
    )
    instruction: str | None = wire_field(default=None, omit_default=True)
    sync: bool = wire_field(default=False, omit_default=True)


@dataclass(frozen=True)
class Timing(Message):
    """Where a chunk's time went on the server, in milliseconds (``server_ms``: frame arrival to reply)."""

    queue_ms: float
    preprocess_ms: float
    model_ms: float
    postprocess_ms: float
    server_ms: float


@dataclass(frozen=True)
class Consistency(Message):
    """How far a chunk's two heads disagree: per step, the trajectory head's pose (through the trajectory camera's
    extrinsic) against the target composed from the actions, in metres and radians, with their means and maxima;
    and the mean distance of its targets from the session's previous chunk's over the ``shared_steps`` both
    cover (nil when there is no previous chunk this episode or it has no step left)."""

    position_m: np.ndarray = wire_field(FloatArray(("H",)))  # float32 (H,)
    rotation_rad: np.ndarray = wire_field(FloatArray(("H",)))  # float32 (H,)
    position_mean_m: float
    position_max_m: float
    rotation_mean_rad: float
    rotation_max_rad: float
    previous_m: float | None = None
    shared_steps: int = 0


@dataclass(frozen=True)
class Chunk(Message):
    """Server: the action chunk inferred from frame ``seq`` (``dropped``: frames superseded since the last chunk)."""

    type: str = field(default="chunk", init=False)
    seq: int = wire_field(first=True)
    t: float
    epoch: int
    # float32 (H, action_dim): relative motion + gripper
    actions: np.ndarray = wire_field(FloatArray(("H", "A")))
    trajectory: np.ndarray = wire_field(FloatArray(("H", 6)))  # float32 (H, 6): camera-frame poses
    targets: np.ndarray = wire_field(FloatArray(("H", 7)))  # float32 (H, 7): absolute base-frame poses + gripper
    timing: Timing
    dropped: int
    # Absent when the server cannot compare the heads (no extrinsic for the trajectory camera); clients that
    # predate it ignore the key.
    consistency: Consistency | None = wire_field(default=None, omit_default=True)


@dataclass(frozen=True)
class Error(Message):
    """Server: a frame was refused. ``fatal`` errors are followed by a close."""

    code: str = wire_field(Text(64))
    message: str = wire_field(Text(65536))
    seq: int | None = wire_field(default=None, omit_default=True)
    fatal: bool = False
    type: str = field(default="error", init=False)

    @classmethod
    def from_protocol_error(cls, error: ProtocolError, fatal: bool = False) -> Error:
        """The error frame that answers a refused frame."""
        return cls(code=error.code.value, message=error.message, seq=error.seq, fatal=fatal)


@dataclass(frozen=True)
class Ping(Message):
    """Client: a latency probe; ``t`` is echoed back."""

    t: float
    type: str = field(default="ping", init=False)


@dataclass(frozen=True)
class Pong(Message):
    """Server: the answer to a ping; ``server_time`` is the server's wall clock (seconds since the epoch)."""

    t: float
    server_time: float
    type: str = field(default="pong", init=False)


ClientMessage = ClientHello | Reset | Obs | Ping
ServerMessage = ServerHello | ResetAck | Chunk | Error | Pong

_CLIENT_TYPES: dict[str, type[Message]] = {"hello": ClientHello, "reset": Reset, "obs": Obs, "ping": Ping}
_SERVER_TYPES: dict[str, type[Message]] = {
    "hello": ServerHello,
    "reset": ResetAck,
    "chunk": Chunk,
    "error": Error,
    "pong": Pong,
}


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
