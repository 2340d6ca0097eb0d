"""How far OASIS's two answers for one frame disagree, and how far a chunk moved from the session's previous one.

OASIS predicts the end-effector path twice: as camera-frame poses (the trajectory head) and as relative actions,
which the Policy composes with the state into absolute base-frame targets. Through the trajectory camera's
extrinsic both describe the same motion, so their gap, step by step, says how much the policy trusts itself: a
scene unlike the training data, a camera bumped after calibration or a swapped camera pull the two heads apart.
numpy only (and the client's se3 and wire), so the server, the calibration and the benchmarks share it.
"""

from __future__ import annotations

import numpy as np

from oasis_client import se3
from oasis_client.wire import Consistency


def heads_gap(
    trajectory: np.ndarray, targets: np.ndarray, base_from_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(H, 6) camera-frame poses, (H, 7) base-frame targets (+ gripper), 4x4 base_from_camera -> the position gap
    (H,) in metres and the rotation gap (H,) in radians, step by step."""
    from_trajectory = np.asarray(base_from_camera, np.float64) @ se3.pose_to_matrix(np.asarray(trajectory, np.float64))
    from_actions = se3.pose_to_matrix(np.asarray(targets, np.float64)[:, :6])
    position = np.linalg.norm(from_trajectory[:, :3, 3] - from_actions[:, :3, 3], axis=-1)
    relative = np.einsum("hji,hjk->hik", from_trajectory[:, :3, :3], from_actions[:, :3, :3])
    return position.astype(np.float32), se3.rotation_angle(relative).astype(np.float32)


def chunk_shift(previous_t: float, t: float, control_hz: float) -> int:
    """Control steps between two frames' capture times: the new chunk's step k is the previous chunk's k + shift."""
    return max(0, round((t - previous_t) * control_hz))


def previous_gap(previous_targets: np.ndarray, targets: np.ndarray, shift: int) -> tuple[float | None, int]:
    """Mean position gap (m) between the new chunk's targets and the previous chunk's over the steps both cover,
    and how many steps that is (0 and None when the previous chunk has none left)."""
    shared = len(targets) - shift
    if shared <= 0:
        return None, 0
    gap = np.linalg.norm(previous_targets[shift:, :3] - targets[:shared, :3], axis=-1)
    return float(gap.mean()), shared


def consistency(
    trajectory: np.ndarray,
    targets: np.ndarray,
    base_from_camera: np.ndarray,
    previous: tuple[np.ndarray, int] | None = None,
) -> Consistency:
    """A chunk's figures (``wire.Consistency``); ``previous``: the session's previous chunk's targets and the
    control steps since its frame."""
    position, rotation = heads_gap(trajectory, targets, base_from_camera)
    previous_m, shared = (None, 0) if previous is None else previous_gap(previous[0], targets, previous[1])
    return Consistency(
        position_m=position,
        rotation_rad=rotation,
        position_mean_m=float(position.mean()),
        position_max_m=float(position.max()),
        rotation_mean_rad=float(rotation.mean()),
        rotation_max_rad=float(rotation.max()),
        previous_m=previous_m,
        shared_steps=shared,
    )
