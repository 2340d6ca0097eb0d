"""The Robot protocol every adapter implements (LeRobot-like), and the per-robot config."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from collections.abc import Mapping
from typing import Any, Protocol, TypeVar

import numpy as np

from oasis_client.cameras import Frame
from oasis_client.config_types import check_types


_Settings = TypeVar("_Settings")


def adapter_settings(cls: type[_Settings], adapter: Mapping[str, Any], robot: str) -> _Settings:
    """Build an adapter's settings dataclass from the config's ``adapter:`` map, refusing keys it does not know."""
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = set(adapter) - known
    if unknown:
        raise ValueError(f"{robot} adapter: unknown keys {sorted(unknown)} (known: {sorted(known)})")
    check_types(cls, adapter, "adapter")
    return cls(**adapter)


@dataclass
class CameraConfig:
    """A camera as the policy needs it: its name on the wire and its calibration."""

    name: str
    width: int = 224
    height: int = 224
    intrinsics: list[list[float]] | None = None  # 3x3 K in pixels at width x height
    extrinsic: list[list[float]] | None = None  # 4x4 base_from_camera (OpenCV camera axes: x right, y down, z forward)
    device: str | int | None = None  # OpenCV index / path for real cameras; None for simulated ones


@dataclass
class SafetyConfig:
    """Limits applied to every command before it reaches the arm."""

    max_step_translation_m: float = 0.02  # per control tick
    max_step_rotation_rad: float = 0.15  # per control tick
    workspace_min: list[float] = field(default_factory=lambda: [-1.0, -1.0, 0.0])  # base frame, metres
    workspace_max: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    gripper_debounce_ticks: int = 3  # a gripper change must persist this many ticks
    watchdog_s: float = 0.5  # no fresh chunk within this window -> hold


@dataclass
class RobotConfig:
    """One robot: rates, limits, cameras and adapter-specific settings."""

    robot: str  # "mock" | "franka" | "kinova"
    control_hz: float = 20.0
    cameras: list[CameraConfig] = field(default_factory=list)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    adapter: dict[str, Any] = field(default_factory=dict)  # e.g. {host: ..., dynamics_factor: ...}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotConfig:
        d = dict(d)
        unknown = set(d) - {"robot", "control_hz", "cameras", "safety", "adapter"}
        if unknown:
            raise ValueError(f"robot config: unknown keys {sorted(unknown)}")
        if "robot" not in d:
            raise ValueError("robot config: missing key 'robot'")
        check_types(cls, d)  # every field, cameras' and safety's too, against its annotation
        cams = [CameraConfig(**c) for c in d.pop("cameras", [])]
        safety = SafetyConfig(**d.pop("safety", {}))
        return cls(cameras=cams, safety=safety, **d)

    @classmethod
    def from_yaml(cls, path: str | Path) -> RobotConfig:
        import yaml

        with open(path) as f:
            data = yaml.safe_load(f)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a robot config must be a YAML mapping")
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None


@dataclass
class RobotObservation:
    """What the robot reports each tick."""

    images: dict[str, np.ndarray]  # camera name -> HxWx3 uint8 RGB
    pose: np.ndarray  # (4, 4) base_from_ee, measured
    gripper: float  # 0 = open, 1 = closed
    timestamp: float  # time.monotonic() at capture

    @property
    def state(self) -> np.ndarray:
        """float32 (7,): position, axis-angle, gripper: the policy's state vector."""
        from oasis_client.se3 import matrix_to_pose

        return np.concatenate([matrix_to_pose(self.pose), [self.gripper]]).astype(np.float32)


class Robot(Protocol):
    """An arm the client can drive. Every command it receives has passed the safety checks."""

    config: RobotConfig

    def connect(self) -> None: ...

    def get_observation(self) -> RobotObservation: ...

    def send_target(self, pose: np.ndarray, gripper: float) -> None:
        """Move towards the absolute base-frame pose (4x4) and gripper command (0 open .. 1 closed)."""
        ...

    def hold(self, reason: str) -> None:
        """Stop moving and keep the current pose (never coast)."""
        ...

    def disconnect(self) -> None: ...


class FrameSource(Protocol):
    """What the adapters need of a camera (``oasis_client.cameras`` sources, or a synthetic one in tests)."""

    def latest(self) -> Frame | None: ...


def read_frames(cameras: Mapping[str, FrameSource]) -> dict[str, np.ndarray]:
    """The newest RGB frame of each camera; a camera without a frame yet is an error (never a stale policy input)."""
    images = {}
    for name, source in cameras.items():
        frame = source.latest()
        if frame is None:
            raise RuntimeError(f"camera {name!r} has not delivered a frame yet")
        images[name] = frame[0]
    return images


def check_camera_names(config: RobotConfig, cameras: Mapping[str, FrameSource]) -> None:
    """The injected sources must be exactly the configured cameras (names are the policy's inputs)."""
    configured = {c.name for c in config.cameras}
    if configured != set(cameras):
        raise ValueError(
            f"{config.robot}: configured cameras {sorted(configured)} but got sources for {sorted(cameras)}"
        )
