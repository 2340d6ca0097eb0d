"""The heads' gap and the chunk-to-chunk agreement (oasis_server.consistency) on poses whose answer is known."""

from __future__ import annotations

import numpy as np

from oasis_client import se3, wire
from oasis_server.consistency import chunk_shift, consistency, heads_gap


def agreeing_heads(base_from_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An 8-step camera-frame path and the base-frame targets that describe the same motion."""
    steps = np.linspace(0.0, 1.0, 8)
    trajectory = np.stack([0.1 * steps, -0.05 * steps, 0.6 - 0.1 * steps, 0.2 * steps, 0.1 + 0 * steps, 0 * steps], 1)
    poses = se3.matrix_to_pose(base_from_camera @ se3.pose_to_matrix(trajectory))
    return trajectory.astype(np.float32), np.concatenate([poses, np.zeros((8, 1))], axis=1).astype(np.float32)


def test_heads_that_agree_have_no_gap_and_a_moved_camera_shows_as_its_offset() -> None:
    extrinsic = se3.pose_to_matrix(np.array([-0.15, 0.0, 0.7, 2.3, 0.0, 0.0]))
    trajectory, targets = agreeing_heads(extrinsic)
    position, rotation = heads_gap(trajectory, targets, extrinsic)
    assert position.max() < 1e-6 and rotation.max() < 1e-3
    # the same heads read through a camera 3 cm to the side and turned 5 degrees about its optical axis
    moved = extrinsic @ se3.pose_to_matrix(np.array([0.03, 0.0, 0.0, 0.0, 0.0, np.deg2rad(5)]))
    position, rotation = heads_gap(trajectory, targets, moved)
    assert np.all(position > 0.03) and np.allclose(rotation, np.deg2rad(5), atol=1e-4)


def test_a_chunk_is_compared_with_the_previous_one_over_the_steps_both_cover() -> None:
    extrinsic = np.eye(4)
    trajectory, targets = agreeing_heads(extrinsic)
    later = targets.copy()
    later[:, :3] = np.concatenate([targets[2:, :3], targets[-1:, :3] + [[0.0, 0.0, 0.01]] * 2])  # 2 steps on
    figures = consistency(trajectory, later, extrinsic, previous=(targets, chunk_shift(10.0, 10.2, 10.0)))
    assert figures.shared_steps == 6 and figures.previous_m is not None and figures.previous_m < 1e-6
    assert consistency(trajectory, later, extrinsic, previous=(targets, 8)).previous_m is None
    assert isinstance(figures, wire.Consistency) and figures.position_max_m >= figures.position_mean_m > 0
    assert chunk_shift(10.0, 9.9, 10.0) == 0  # a clock step back never compares the future
