"""Nominal camera placements for a checkpoint made without a dataset (random init, import without heads).

A table-top arm's plausible cameras, written into ``oasis.cameras`` when nothing better is known. They stay
in the server: :func:`default_cameras` reads the model config, which the client must not import.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from oasis_server.model.config import OasisConfig


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 base_from_camera for a camera at ``eye`` looking at ``target`` with the base's +z up in the image.

    OpenCV camera axes: x right, y down, z forward. ``target - eye`` must not be vertical.
    """
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def pinhole_intrinsics(height: int, width: int, horizontal_fov_deg: float = 60.0) -> np.ndarray:
    """3x3 K of a square-pixel pinhole camera centred on the image."""
    focal = 0.5 * width / math.tan(math.radians(horizontal_fov_deg) / 2)
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def default_cameras(config: OasisConfig) -> dict[str, Any]:
    """Cameras of ``config`` with plausible placements for a table-top arm (base at the origin, z up).

    The trajectory camera looks at the workspace from in front of the robot; any other camera (the wrist)
    gets a nominal pose above the workspace looking down, since a moving camera has no fixed extrinsic.
    """
    names = list(config.cameras)
    front = look_at(np.array([1.0, 0.0, 0.5]), np.array([0.45, 0.0, 0.1]))
    above = look_at(np.array([0.35, 0.0, 0.55]), np.array([0.5, 0.0, 0.0]))
    trajectory = config.trajectory_frame
    return {
        "names": names,
        "trajectory_frame": trajectory,
        "extrinsics": {name: (front if name == trajectory else above).tolist() for name in names},
        "intrinsics": {name: pinhole_intrinsics(config.image_size, config.image_size).tolist() for name in names},
    }
