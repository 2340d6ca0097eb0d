"""The Robot protocol every adapter implements (LeRobot-like), and the per-robot config."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from oasis_client.cameras import Frame
from oasis_client.config_types import load_strict
from oasis_client.monitor import MonitorConfig
from oasis_client.safety import SafetyConfig


@dataclass
class CameraConfig:
    """A camera as the policy needs it: its name on the wire and its calibration."""

    name: str
    width: int = 224
    height: int = 224
    intrinsics: list[list[float]] | None = None  # 3x3 K in pixels at width x height
    extrinsic: list[list[float]] | None = None  # 4x4 base_from_camera (OpenCV camera axes: x right, y down, z forward)
    device: str | int | None = None  # OpenCV index / path for real cameras; None for simulated ones
    reconnect: bool = False  # reopen the device when it stops delivering (the arm holds meanwhile)


@dataclass
class RobotConfig:
    """One robot: rates, limits, cameras and adapter-specific settings."""

    robot: str  # "mock" | "franka" | "kinova"
    control_hz: float = 20.0
    cameras: list[CameraConfig] = field(default_factory=list)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    monitor: MonitorConfig | None = None  # the consistency monitor; absent: off
    # The pose the operator's "home" moves to: [x, y, z, rx, ry, rz] (metres, axis-angle), base frame; absent: none.
    home: list[float] | None = None
    # Checked by the adapter, against its settings dataclass (load_strict(..., "adapter")).
    adapter: dict[str, Any] = field(default_factory=dict)  # e.g. {host: ..., dynamics_factor: ...}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotConfig:
        config = load_strict(cls, d)  # cameras, safety and monitor too, key by key
        age = config.safety.max_frame_age_s
        if not age > 0:
            raise ValueError(f"robot config: safety.max_frame_age_s must be a positive number of seconds, got {age!r}")
        if config.monitor is not None:
            config.monitor.check()
        if config.home is not None:
            _check_home(config.home, config.safety)
        return config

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


def _check_home(home: list[float], safety: SafetyConfig) -> None:
    """ValueError naming the problem when ``home`` is not a pose the safety box allows."""
    if len(home) != 6 or not all(math.isfinite(v) for v in home):
        raise ValueError(f"home: expected 6 finite numbers [x, y, z, rx, ry, rz], got {home!r}")
    low, high = safety.workspace_min, safety.workspace_max
    if not all(lo <= v <= hi for v, lo, hi in zip(home[:3], low, high)):
        raise ValueError(f"home: position {home[:3]} lies outside the safety workspace {low} .. {high}")


@dataclass
class RobotObservation:
    """What the robot reports each tick.

    ``timestamp`` is when the state was measured, and stays the chunk anchor: a chunk's targets are absolute poses
    planned from this state, so its steps count control ticks from here. The images are older (a camera delivers
    at its own rate), and how much older is ``frames_captured_at``: the executor holds the arm when the oldest frame
    is past ``safety.max_frame_age_s``, which also bounds how far images and state can be apart in a frame sent.
    """

    images: dict[str, np.ndarray]  # camera name -> HxWx3 uint8 RGB
    pose: np.ndarray  # (4, 4) base_from_ee, measured
    gripper: float  # 0 = open, 1 = closed
    timestamp: float  # time.monotonic() when the state was read
    frames_captured_at: dict[str, float] = field(default_factory=dict)  # camera name -> its frame's capture time

    @property
    def state(self) -> np.ndarray:
        """float32 (7,): position, axis-angle, gripper: the policy's state vector."""
        from oasis_client.se3 import matrix_to_pose

        return np.concatenate([matrix_to_pose(self.pose), [self.gripper]]).astype(np.float32)


class RobotError(RuntimeError):
    """The arm cannot be driven (not reachable, refused, faulted); the message names the arm and what happened."""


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


def read_frames(cameras: Mapping[str, FrameSource]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """The newest RGB frame of each camera and its capture time; a camera without a frame yet is an error.

    A frame is returned however old it is: the capture times let the executor refuse it (and hold the arm).
    """
    images, captured_at = {}, {}
    for name, source in cameras.items():
        frame = source.latest()
        if frame is None:
            raise RuntimeError(f"camera {name!r} has not delivered a frame yet")
        images[name], captured_at[name] = frame
    return images, captured_at


def check_camera_names(config: RobotConfig, cameras: Mapping[str, FrameSource]) -> None:
    """The injected sources must be exactly the configured cameras (names are the policy's inputs)."""
    configured = {c.name for c in config.cameras}
    if configured != set(cameras):
        raise ValueError(
            f"{config.robot}: configured cameras {sorted(configured)} but got sources for {sorted(cameras)}"
        )
