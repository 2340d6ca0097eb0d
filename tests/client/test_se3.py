"""Property tests for the SE(3) module (oasis_client.se3), the one the client, training and the policy share."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from oasis_client import se3

settings.register_profile("se3", max_examples=60, deadline=None)
settings.load_profile("se3")

finite = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def unit_axes(draw: st.DrawFn) -> np.ndarray:
    v = np.array([draw(finite), draw(finite), draw(finite)])
    norm = np.linalg.norm(v)
    if norm < 1e-3:
        v, norm = np.array([0.0, 0.0, 1.0]), 1.0
    return v / norm


def rotvecs(min_angle: float, max_angle: float) -> st.SearchStrategy[np.ndarray]:
    return st.builds(lambda axis, angle: axis * angle, unit_axes(), st.floats(min_angle, max_angle))


@st.composite
def poses(draw: st.DrawFn, max_angle: float = math.pi - 1e-3) -> np.ndarray:
    position = np.array([draw(st.floats(-2.0, 2.0)) for _ in range(3)])
    return se3.pose_to_matrix(np.concatenate([position, draw(rotvecs(0.0, max_angle))]))


@st.composite
def pose_sequences(draw: st.DrawFn, length: int = 9) -> np.ndarray:
    return np.stack([draw(poses()) for _ in range(length)])


@st.composite
def action_chunks(draw: st.DrawFn, horizon: int = 8) -> np.ndarray:
    """Relative motions well inside the log's domain (rotation angle < pi)."""
    steps = []
    for _ in range(horizon):
        translation = [draw(st.floats(-0.1, 0.1)) for _ in range(3)]
        steps.append(np.concatenate([translation, draw(rotvecs(0.0, 3.0))]))
    return np.stack(steps)


def assert_is_rotation(rot: np.ndarray) -> None:
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)


# ---------------------------------------------------------------- SO(3)


@given(rotvecs(0.0, 10.0))
def test_exp_is_a_rotation(rotvec: np.ndarray) -> None:
    assert_is_rotation(se3.so3_exp(rotvec))


@given(rotvecs(0.0, math.pi - 1e-6))
def test_log_inverts_exp_below_pi(rotvec: np.ndarray) -> None:
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(rotvec)), rotvec, atol=1e-9)


@given(rotvecs(0.0, 1e-6))
def test_exp_log_exact_near_identity(rotvec: np.ndarray) -> None:
    rot = se3.so3_exp(rotvec)
    assert np.all(np.isfinite(rot))
    assert_is_rotation(rot)
    # The skew part carries sin(theta)/theta * v: it must keep full relative precision, even at theta = 0.
    np.testing.assert_allclose(se3.vee(rot), rotvec, rtol=1e-12, atol=1e-20)
    # arccos of the trace would lose ~1e-8 absolute here; the log must stay relatively exact.
    np.testing.assert_allclose(se3.so3_log(rot), rotvec, rtol=1e-9, atol=1e-20)


@given(rotvecs(math.pi - 1e-6, math.pi - 1e-12))
def test_log_near_pi_keeps_the_axis_sign(rotvec: np.ndarray) -> None:
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(rotvec)), rotvec, atol=1e-8)


@given(unit_axes())
@example(np.array([0.52615602, 0.60131516, -0.60131516]) / np.linalg.norm([0.52615602, 0.60131516, 0.60131516]))
def test_log_at_exactly_pi(axis: np.ndarray) -> None:  # (the example: two components of equal size, from a CI run)
    rot = se3.so3_exp(math.pi * axis)
    logged = se3.so3_log(rot)
    np.testing.assert_allclose(np.linalg.norm(logged), math.pi, atol=1e-12)
    np.testing.assert_allclose(se3.so3_exp(logged), rot, atol=1e-12)
    assert np.allclose(logged, math.pi * axis, atol=1e-7) or np.allclose(logged, -math.pi * axis, atol=1e-7)
    # +pi*a and -pi*a are the same rotation: the result must not depend on which one was given.
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(-math.pi * axis)), logged, atol=1e-7)
    largest = np.abs(logged) >= np.abs(logged).max() - 1e-9  # components that tie (|a_i| = |a_j|) may be either
    assert np.any(logged[largest] > 0)


def test_log_of_half_turns_about_coordinate_axes() -> None:
    for i, rot in enumerate([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]):
        expected = np.zeros(3)
        expected[i] = math.pi
        np.testing.assert_allclose(se3.so3_log(rot), expected, atol=1e-15)
    np.testing.assert_array_equal(se3.so3_log(np.eye(3)), np.zeros(3))


@given(rotvecs(0.0, math.pi))
def test_fold_rotvec_keeps_the_rotation(rotvec: np.ndarray) -> None:
    folded = se3.fold_rotvec(rotvec)
    np.testing.assert_allclose(se3.so3_exp(folded), se3.so3_exp(rotvec), atol=1e-12)
    assert np.linalg.norm(folded) <= math.pi + 0.5 + 1e-12
    if np.linalg.norm(rotvec) < math.pi - 0.5 or rotvec[0] >= 0.0:
        np.testing.assert_array_equal(folded, rotvec)


def test_fold_rotvec_is_continuous_for_a_gripper_pointing_down() -> None:
    # A half turn about x, and 1 mrad either side of it: so3_log's vector jumps from ~+pi x to ~-pi x.
    down = np.diag([1.0, -1.0, -1.0])
    tilts = [se3.so3_exp(np.array([tilt, 0.0, 0.0])) @ down for tilt in (-1e-3, 0.0, 1e-3)]
    raw = se3.so3_log(np.stack(tilts))
    assert np.ptp(raw[:, 0]) > 6.0  # the jump the fold removes
    folded = se3.fold_rotvec(raw)
    assert np.abs(np.diff(folded, axis=0)).max() < 2e-3


def test_unwrap_rotvec_keeps_a_sweep_through_a_half_turn_continuous() -> None:
    # A tool seen from a top-down camera turning 1.2 rad either side of a half-turn about the camera's z:
    # so3_log jumps from ~+pi z to ~-pi z in the middle; around the mean rotation it does not.
    angles = np.linspace(math.pi - 1.2, math.pi + 1.2, 41)
    rots = se3.so3_exp(angles[:, None] * np.array([0.0, 0.0, 1.0]))
    raw = se3.so3_log(rots)
    assert np.abs(np.diff(raw, axis=0)).max() > 6.0  # the jump
    center = se3.so3_log(se3.mean_rotation(rots))
    unwrapped = se3.unwrap_rotvec(raw, center)
    np.testing.assert_allclose(se3.so3_exp(unwrapped), rots, atol=1e-12)
    assert np.abs(np.diff(unwrapped, axis=0)).max() < 0.07
    np.testing.assert_allclose(np.abs(unwrapped[:, 2]), angles, atol=1e-12)


@given(rotvecs(0.0, 2.0))
def test_unwrap_rotvec_leaves_rotations_near_the_center_alone(rotvec: np.ndarray) -> None:
    # Far from a half-turn both ways of writing a rotation are 2 pi - 2 theta apart: the log's own is nearer.
    np.testing.assert_array_equal(se3.unwrap_rotvec(rotvec, np.zeros(3)), rotvec)


def test_mean_rotation_of_rotations_about_one_axis_is_their_middle() -> None:
    rots = se3.so3_exp(np.array([[0.0, 0.0, a] for a in (2.6, 3.0, -2.9)]))  # -2.9 is 3.383 the other way
    np.testing.assert_allclose(
        se3.rotation_angle(se3.mean_rotation(rots).T @ se3.so3_exp(np.array([0, 0, 2.994]))), 0.0, atol=2e-3
    )


def test_fold_rotvec_folds_a_half_turn_that_went_through_float32() -> None:
    # Datasets store states as float32: -pi reads back as -3.1415927, a hair past pi, and must still fold.
    stored = np.array([-math.pi, 0.0, 0.0], dtype=np.float32).astype(np.float64)
    assert np.linalg.norm(stored) > math.pi
    np.testing.assert_allclose(se3.fold_rotvec(stored), [math.pi, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(se3.fold_rotvec(stored.astype(np.float32)), [math.pi, 0.0, 0.0], atol=1e-6)


@given(st.lists(rotvecs(0.0, math.pi), min_size=1, max_size=6))
def test_so3_is_batched(rotvec_list: list[np.ndarray]) -> None:
    batch = np.stack(rotvec_list).reshape(len(rotvec_list), 1, 3)
    rots = se3.so3_exp(batch)
    assert rots.shape == (len(rotvec_list), 1, 3, 3)
    for i, rotvec in enumerate(rotvec_list):
        np.testing.assert_array_equal(rots[i, 0], se3.so3_exp(rotvec))
        np.testing.assert_array_equal(se3.so3_log(rots)[i, 0], se3.so3_log(rots[i, 0]))


@given(rotvecs(0.0, math.pi))
def test_rotation_angle(rotvec: np.ndarray) -> None:
    np.testing.assert_allclose(se3.rotation_angle(se3.so3_exp(rotvec)), np.linalg.norm(rotvec), atol=1e-9)


@given(poses())
def test_quaternion_round_trip(T: np.ndarray) -> None:
    rot = T[:3, :3]
    quat = se3.quat_from_matrix(rot)
    np.testing.assert_allclose(np.linalg.norm(quat), 1.0, atol=1e-12)
    assert quat[3] >= 0
    np.testing.assert_allclose(se3.matrix_from_quat(quat), rot, atol=1e-12)
    np.testing.assert_allclose(se3.matrix_from_quat(-3.0 * quat), rot, atol=1e-12)


def test_quaternion_known_value() -> None:
    quat = se3.quat_from_matrix(se3.so3_exp(np.array([0.0, 0.0, math.pi / 2])))
    np.testing.assert_allclose(quat, [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)


# ---------------------------------------------------------------- SE(3)


@given(poses(), poses(), poses())
def test_compose_and_inverse(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    np.testing.assert_allclose(se3.compose(A, se3.inverse(A)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.compose(se3.inverse(A), A), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(se3.inverse(A)), A, atol=1e-12)
    np.testing.assert_allclose(se3.inverse(se3.compose(A, B)), se3.compose(se3.inverse(B), se3.inverse(A)), atol=1e-12)
    np.testing.assert_allclose(se3.compose(se3.compose(A, B), C), se3.compose(A, se3.compose(B, C)), atol=1e-11)
    np.testing.assert_allclose(se3.inverse(A), np.linalg.inv(A), atol=1e-11)


@given(poses())
def test_pose6_round_trip(T: np.ndarray) -> None:
    np.testing.assert_allclose(se3.pose_to_matrix(se3.matrix_to_pose(T)), T, atol=1e-12)
    assert_is_rotation(T[:3, :3])
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("frame", ["ee", "base"])
@given(sequence=pose_sequences())
def test_apply_actions_inverts_relative_actions(frame: str, sequence: np.ndarray) -> None:
    actions = se3.relative_actions(sequence, frame=frame)
    assert actions.shape == (8, 6)
    np.testing.assert_allclose(se3.apply_actions(sequence[0], actions, frame=frame), sequence[1:], atol=1e-10)


@pytest.mark.parametrize("frame", ["ee", "base"])
@given(start=poses(), actions=action_chunks())
def test_relative_actions_inverts_apply_actions(frame: str, start: np.ndarray, actions: np.ndarray) -> None:
    sequence = np.concatenate([start[None], se3.apply_actions(start, actions, frame=frame)])
    np.testing.assert_allclose(se3.relative_actions(sequence, frame=frame), actions, atol=1e-9)


def test_action_frames_on_a_known_motion() -> None:
    # The end effector is yawed 90 degrees; it moves 1 cm along its own x axis (= base +y) and yaws 0.1 more.
    start = se3.pose_to_matrix(np.array([0.5, 0.0, 0.3, 0.0, 0.0, math.pi / 2]))
    end = se3.pose_to_matrix(np.array([0.5, 0.01, 0.3, 0.0, 0.0, math.pi / 2 + 0.1]))
    np.testing.assert_allclose(
        se3.relative_actions(np.stack([start, end]), "ee"), [[0.01, 0, 0, 0, 0, 0.1]], atol=1e-15
    )
    np.testing.assert_allclose(
        se3.relative_actions(np.stack([start, end]), "base"), [[0, 0.01, 0, 0, 0, 0.1]], atol=1e-15
    )
    # A pitch about the end effector's own y axis is a rotation about base -x once the frame is yawed 90 degrees.
    pitched = start @ se3.pose_to_matrix(np.array([0, 0, 0, 0, 0.2, 0]))
    np.testing.assert_allclose(se3.relative_actions(np.stack([start, pitched]), "ee")[0, 3:], [0, 0.2, 0], atol=1e-15)
    np.testing.assert_allclose(
        se3.relative_actions(np.stack([start, pitched]), "base")[0, 3:], [-0.2, 0, 0], atol=1e-15
    )


@given(pose_sequences(length=4), pose_sequences(length=4))
def test_relative_actions_are_batched(first: np.ndarray, second: np.ndarray) -> None:
    batch = np.stack([first, second])
    for frame in ("ee", "base"):
        actions = se3.relative_actions(batch, frame)
        assert actions.shape == (2, 3, 6)
        np.testing.assert_array_equal(actions[1], se3.relative_actions(second, frame))
        np.testing.assert_allclose(se3.apply_actions(batch[:, 0], actions, frame), batch[:, 1:], atol=1e-10)


@given(poses(), poses())
def test_interpolate_endpoints_and_geodesic_midpoint(T_a: np.ndarray, T_b: np.ndarray) -> None:
    np.testing.assert_allclose(se3.interpolate(T_a, T_b, 0.0), T_a, atol=1e-12)
    np.testing.assert_allclose(se3.interpolate(T_a, T_b, 1.0), T_b, atol=1e-10)
    mid = se3.interpolate(T_a, T_b, 0.5)
    assert_is_rotation(mid[:3, :3])
    np.testing.assert_allclose(mid[:3, 3], 0.5 * (T_a[:3, 3] + T_b[:3, 3]), atol=1e-12)
    total = se3.rotation_angle(T_a[:3, :3].T @ T_b[:3, :3])
    to_mid = se3.rotation_angle(T_a[:3, :3].T @ mid[:3, :3])
    from_mid = se3.rotation_angle(mid[:3, :3].T @ T_b[:3, :3])
    np.testing.assert_allclose([to_mid, from_mid], [0.5 * total, 0.5 * total], atol=1e-9)
    quarters = se3.interpolate(T_a, T_b, np.array([0.0, 0.25, 1.0]))
    assert quarters.shape == (3, 4, 4)
    np.testing.assert_allclose(quarters[1], se3.interpolate(T_a, T_b, 0.25), atol=1e-12)


@given(poses(), pose_sequences(length=5))
def test_world_to_camera(base_from_camera: np.ndarray, sequence: np.ndarray) -> None:
    in_camera = se3.world_to_camera(sequence, base_from_camera)
    np.testing.assert_allclose(se3.world_to_camera(base_from_camera, base_from_camera), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.camera_to_world(in_camera, base_from_camera), sequence, atol=1e-10)
    # Positions follow the point transform p_cam = R_bc^T (p_base - t_bc).
    rot_bc, t_bc = base_from_camera[:3, :3], base_from_camera[:3, 3]
    np.testing.assert_allclose(in_camera[:, :3, 3], (sequence[:, :3, 3] - t_bc) @ rot_bc, atol=1e-10)
    # End-effector-frame actions do not depend on the frame the poses are expressed in.
    np.testing.assert_allclose(se3.relative_actions(in_camera, "ee"), se3.relative_actions(sequence, "ee"), atol=1e-8)


def test_opencv_camera_axes() -> None:
    # Camera 1 m in front of the base looking back along base -x, image "down" = base -z (OpenCV axes).
    base_from_camera = np.eye(4)
    base_from_camera[:3, :3] = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    base_from_camera[:3, 3] = [1.0, 0.0, 0.0]
    ee = se3.pose_to_matrix(np.array([0.2, 0.0, 0.1, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(se3.world_to_camera(ee, base_from_camera)[:3, 3], [0.0, -0.1, 0.8], atol=1e-15)


def test_shape_and_frame_errors() -> None:
    with pytest.raises(ValueError, match=r"so3_exp: expected shape \(\.\.\., 3\)"):
        se3.so3_exp(np.zeros(4))
    with pytest.raises(ValueError, match="inverse"):
        se3.inverse(np.eye(3))
    with pytest.raises(ValueError, match="frame must be 'ee' or 'base'"):
        se3.relative_actions(np.stack([np.eye(4)] * 2), frame="world")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least 2 poses"):
        se3.relative_actions(np.eye(4)[None])
    with pytest.raises(ValueError, match="zero quaternion"):
        se3.matrix_from_quat(np.zeros(4))
