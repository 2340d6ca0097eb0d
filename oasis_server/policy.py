"""Policy: numpy in, numpy out. The only door from the server to the model.

(Interface fixed first so the server can be built against it; the implementation lands with the model.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass
class Observation:
    """One frame as the policy sees it."""

    images: dict[str, np.ndarray]  # camera name -> HxWx3 uint8 (any size; resized in preprocess)
    state: np.ndarray  # float32 (state_dim,): position (3), axis-angle (3), gripper (1); base frame
    instruction: str


@dataclass
class PolicyOutput:
    """One action chunk."""

    actions: np.ndarray  # float32 (H, action_dim): 6-DoF relative motion + gripper, un-normalised
    trajectory: np.ndarray  # float32 (H, 6): camera-frame end-effector poses (position, axis-angle)
    targets: np.ndarray  # float32 (H, 7): absolute base-frame poses composed from state + actions, + gripper
    preprocess_ms: float = 0.0
    model_ms: float = 0.0  # the batch's forward time (shared by every item of a batch)
    postprocess_ms: float = 0.0


@dataclass
class PolicyMetadata:
    """What a client needs to know about the served policy (becomes the hello)."""

    name: str
    sha256: str
    params: int
    cameras: list[str]
    image_size: tuple[int, int]
    chunk_size: int
    state_dim: int
    action_dim: int
    action_space: dict[str, Any]  # {frame: "ee"|"base", rotation: "axis_angle", gripper: {open, close}}
    trajectory_frame: str
    extrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 4x4 world_from_camera
    intrinsics: dict[str, list[list[float]]] = field(default_factory=dict)  # camera -> 3x3 K at image_size


class PolicyLike(Protocol):
    """Anything the server can serve: the real Policy, or a benchmark stand-in."""

    metadata: PolicyMetadata

    def infer(self, batch: list[Observation]) -> list[PolicyOutput]: ...
