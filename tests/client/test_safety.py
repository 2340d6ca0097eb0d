"""Safety: chunk validation, per-step clamps, workspace box, gripper debounce, watchdog (fake clock)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from oasis_client import se3
from oasis_client.safety import Safety, SafetyConfig, Watchdog

CONFIG = SafetyConfig(
    max_step_translation_m=0.02,
    max_step_rotation_rad=0.1,
    workspace_min=[0.2, -0.4, 0.05],
    workspace_max=[0.8, 0.4, 0.6],
    gripper_debounce_ticks=3,
    watchdog_s=0.5,
)


def pose(position, rotvec=(math.pi, 0.0, 0.0)) -> np.ndarray:
    return se3.pose_to_matrix(np.concatenate([position, rotvec]))


HOME = pose([0.5, 0.0, 0.3])


def good_chunk() -> SimpleNamespace:
    targets = np.zeros((8, 7), np.float32)
    targets[:, :3] = [0.5, 0.0, 0.3]
    zeros = np.zeros((8, 7), np.float32)
    return SimpleNamespace(targets=targets, actions=zeros, trajectory=np.zeros((8, 6), np.float32))


# --- check_chunk -----------------------------------------------------------------------------------------------


def test_good_chunk_passes():
    assert Safety(CONFIG).check_chunk(good_chunk()) is None


@pytest.mark.parametrize("field", ["targets", "actions", "trajectory"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_anywhere_is_refused(field, bad):
    chunk = good_chunk()
    getattr(chunk, field)[5, 2] = bad
    reason = Safety(CONFIG).check_chunk(chunk)
    assert reason is not None and field in reason and "NaN/inf" in reason and "step 5" in reason


@pytest.mark.parametrize(
    "field,shape", [("targets", (8, 6)), ("actions", (7, 7)), ("trajectory", (8, 7)), ("targets", (56,))]
)
def test_wrong_shape_is_refused(field, shape):
    chunk = good_chunk()
    setattr(chunk, field, np.zeros(shape, np.float32))
    reason = Safety(CONFIG).check_chunk(chunk)
    assert reason is not None and field in reason and str(shape) in reason


def test_non_numeric_is_refused():
    chunk = good_chunk()
    chunk.actions = np.array([["a"] * 7] * 8)
    assert "not a numeric array" in Safety(CONFIG).check_chunk(chunk)


# --- clamp: step limits ----------------------------------------------------------------------------------------


def test_small_step_passes_unchanged():
    safety = Safety(CONFIG)
    target = pose([0.51, 0.0, 0.3])
    out, gripper, events = safety.clamp(target, 0.0, HOME)
    np.testing.assert_allclose(out, target, atol=1e-12)
    assert gripper == 0.0 and events == []


def test_translation_step_is_shortened_along_its_direction():
    safety = Safety(CONFIG)
    out, _, events = safety.clamp(pose([0.6, 0.0, 0.3]), 0.0, HOME)
    np.testing.assert_allclose(out[:3, 3], [0.52, 0.0, 0.3], atol=1e-12)
    assert [e.rule for e in events] == ["step_translation"]
    assert "100.0 mm exceeds 20.0 mm" in events[0].reason


def test_rotation_step_is_shortened_about_the_same_axis():
    safety = Safety(CONFIG)
    turn = se3.so3_exp(np.array([0.0, 0.0, 0.5]))  # 0.5 rad about the EE z axis
    target = HOME.copy()
    target[:3, :3] = HOME[:3, :3] @ turn
    out, _, events = safety.clamp(target, 0.0, HOME)
    relative = se3.so3_log(HOME[:3, :3].T @ out[:3, :3])
    np.testing.assert_allclose(relative, [0.0, 0.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(out[:3, 3], HOME[:3, 3])
    assert [e.rule for e in events] == ["step_rotation"]


def test_limits_are_relative_to_the_last_commanded_pose_not_the_measured_one():
    safety = Safety(CONFIG)
    far = pose([0.7, 0.0, 0.3])
    first, _, _ = safety.clamp(far, 0.0, HOME)
    # The arm has not moved (measured = HOME), yet the next step continues from the commanded 0.52.
    second, _, _ = safety.clamp(far, 0.0, HOME)
    np.testing.assert_allclose(first[:3, 3], [0.52, 0, 0.3], atol=1e-12)
    np.testing.assert_allclose(second[:3, 3], [0.54, 0, 0.3], atol=1e-12)
    np.testing.assert_allclose(safety.last_commanded_pose, second)
    safety.forget_reference()
    third, _, _ = safety.clamp(far, 0.0, HOME)
    np.testing.assert_allclose(third[:3, 3], [0.52, 0, 0.3], atol=1e-12)


def test_random_targets_never_exceed_the_limits():
    rng = np.random.default_rng(0)
    safety = Safety(CONFIG)
    previous = HOME
    for _ in range(200):
        target = pose(rng.uniform(-1, 1.5, 3), rng.normal(size=3) * 2)
        out, _, _ = safety.clamp(target, 0.0, HOME)
        assert np.linalg.norm(out[:3, 3] - previous[:3, 3]) <= CONFIG.max_step_translation_m + 1e-12
        assert se3.rotation_angle(previous[:3, :3].T @ out[:3, :3]) <= CONFIG.max_step_rotation_rad + 1e-9
        np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-9)
        previous = out


# --- clamp: workspace, non-finite targets ---------------------------------------------------------------------


def test_workspace_box_clips_each_axis():
    safety = Safety(CONFIG)
    edge = pose([0.79, 0.39, 0.06])
    out, _, events = safety.clamp(pose([0.85, 0.5, 0.0]), 0.0, edge)
    np.testing.assert_allclose(out[:3, 3], [0.8, 0.4, 0.05], atol=1e-12)
    assert [e.rule for e in events] == ["workspace"]
    assert "outside workspace" in events[0].reason


def test_workspace_then_step_from_outside_moves_back_one_step():
    safety = Safety(CONFIG)
    outside = pose([0.9, 0.0, 0.3])  # the arm starts beyond x_max = 0.8
    out, _, events = safety.clamp(outside, 0.0, outside)
    np.testing.assert_allclose(out[:3, 3], [0.88, 0.0, 0.3], atol=1e-12)
    assert {e.rule for e in events} == {"workspace", "step_translation"}


def test_non_finite_target_holds_the_reference():
    safety = Safety(CONFIG)
    target = pose([0.51, 0, 0.3])
    target[0, 3] = np.nan
    out, _, events = safety.clamp(target, 0.0, HOME)
    np.testing.assert_allclose(out, HOME)
    assert [e.rule for e in events] == ["non_finite_target"]


def test_non_finite_measured_pose_is_an_error():
    bad = HOME.copy()
    bad[2, 3] = np.inf
    with pytest.raises(ValueError, match="current_pose"):
        Safety(CONFIG).clamp(HOME, 0.0, bad)


def test_invalid_config_is_refused():
    with pytest.raises(ValueError, match="workspace_min"):
        Safety(SafetyConfig(workspace_min=[1, 0, 0], workspace_max=[0, 1, 1]))
    with pytest.raises(ValueError, match="positive"):
        Safety(SafetyConfig(max_step_translation_m=0.0))


# --- gripper debounce ------------------------------------------------------------------------------------------


def test_gripper_change_must_persist_n_ticks():
    safety = Safety(CONFIG)
    outputs, rules = [], []
    for command in [0.0, 0.9, 0.9, 0.9, 0.9]:
        _, gripper, events = safety.clamp(HOME, command, HOME)
        outputs.append(gripper)
        rules.append([e.rule for e in events])
    assert outputs == [0.0, 0.0, 0.0, 1.0, 1.0]
    assert rules == [[], ["gripper_debounce"], ["gripper_debounce"], [], []]


def test_gripper_flicker_never_reaches_the_arm():
    safety = Safety(CONFIG)
    outputs = [safety.clamp(HOME, command, HOME)[1] for command in [0.1, 0.8, 0.7, 0.2, 0.9, 0.3, 0.6, 0.6, 0.1]]
    assert outputs == [0.0] * 9


def test_gripper_first_command_is_debounced_against_the_measured_state():
    safety = Safety(CONFIG)
    _, gripper, events = safety.clamp(HOME, 0.0, HOME, current_gripper=1.0)
    assert gripper == 1.0 and events[0].rule == "gripper_debounce" and "open held back (1/3" in events[0].reason


def test_gripper_non_finite_keeps_the_state():
    safety = Safety(CONFIG)
    safety.clamp(HOME, 1.0, HOME, current_gripper=1.0)
    _, gripper, events = safety.clamp(HOME, float("nan"), HOME)
    assert gripper == 1.0 and events[0].rule == "non_finite_target"


# --- watchdog --------------------------------------------------------------------------------------------------


def test_watchdog_waits_for_the_first_chunk():
    assert Watchdog(0.5).reason(10.0) == "waiting for the first chunk"


def test_watchdog_trips_when_no_fresh_chunk_comes():
    dog = Watchdog(0.5)
    dog.refresh(10.0)
    assert dog.reason(10.5) is None
    reason = dog.reason(10.6)
    assert reason is not None and reason.startswith("watchdog") and "600 ms" in reason
    dog.refresh(10.65)
    assert dog.reason(10.7) is None


def test_watchdog_trips_past_the_horizon():
    dog = Watchdog(0.5)
    dog.refresh(10.0, horizon_end=10.3)
    assert dog.reason(10.3) is None
    assert dog.reason(10.35).startswith("chunk past horizon")


def test_watchdog_link_lost_wins_until_restored():
    dog = Watchdog(0.5)
    dog.refresh(10.0)
    dog.link_lost("server closed with 1011")
    assert dog.reason(10.1) == "link lost: server closed with 1011"
    assert dog.link_reason() == "link lost: server closed with 1011"
    dog.link_restored()
    assert dog.reason(10.1) is None and dog.link_reason() is None


def test_watchdog_reset_forgets_the_plan():
    dog = Watchdog(0.5)
    dog.refresh(10.0)
    dog.reset()
    assert dog.reason(10.1) == "waiting for the first chunk"
    with pytest.raises(ValueError, match="timeout_s"):
        Watchdog(0.0)
