"""Simulated-time episodes through the runner's loop (oasis_client.sim.episodes): the expert, the zero-action
policy and an in-process policy reach the arm exactly as the loops they replaced drove it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from oasis_client import se3, wire
from oasis_client.clock import SimulatedClock
from oasis_client.executor import ChunkExecutor
from oasis_client.monitor import MonitorLimits
from oasis_client.robots.base import RobotConfig
from oasis_client.runner import EpisodeRunner
from oasis_client.safety import Safety
from oasis_client.sim.episodes import InProcessStream, run_expert, run_simulated, zero_action
from oasis_client.sim.robot import MockRobot

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "robot" / "mock.yaml"


@pytest.fixture
def robot() -> MockRobot:
    return MockRobot(RobotConfig.from_yaml(CONFIG), seed=0)


def reference_expert(robot: MockRobot) -> tuple[bool, int, np.ndarray]:
    """The expert baseline as it was written before the runner drove it: clamp its target, send, repeat."""
    safety = Safety(robot.config.safety)
    while not robot.episode_over:
        if robot.success():
            return True, robot.steps, robot.get_observation(render=False).pose
        obs = robot.get_observation(render=False)
        target, gripper = robot.expert_target(obs)
        pose, safe_gripper, _ = safety.clamp(target, gripper, obs.pose, obs.gripper)
        robot.send_target(pose, safe_gripper)
    return robot.success(), robot.steps, robot.get_observation(render=False).pose


@pytest.mark.parametrize("family", ["put_in_bowl", "push", "stack"])
def test_the_expert_through_the_runner_moves_the_arm_as_the_bare_loop_did(robot: MockRobot, family: str) -> None:
    robot.reset(task=family, seed=7)
    success, steps, pose = reference_expert(robot)
    assert success, "the reference episode must succeed for the comparison to mean something"

    instruction = robot.reset(task=family, seed=7)
    summary = run_expert(robot, instruction)
    assert summary.success and summary.stopped == "success"
    assert summary.steps == steps and summary.commands == steps and summary.hold_ticks == 0
    # Where the arm ended (the runner's final hold keeps it there): the chunk's axis-angle round trip costs
    # only float rounding.
    np.testing.assert_allclose(robot.get_observation(render=False).pose, pose, atol=1e-9)


def test_the_zero_action_policy_holds_the_arm_at_home_for_the_whole_episode(robot: MockRobot) -> None:
    instruction = robot.reset(task="push", seed=3)
    home = robot.get_observation(render=False).pose
    summary = run_simulated(robot, zero_action, instruction)
    assert summary.success is False and summary.stopped == "episode over"
    assert summary.steps == robot.settings.episode_steps and summary.commands == 0
    assert summary.hold_ticks == summary.steps and summary.frames_sent == summary.steps
    np.testing.assert_allclose(robot.get_observation(render=False).pose, home, atol=1e-12)


def test_an_in_process_policy_is_answered_within_the_tick_and_renders_only_what_it_is_sent(robot: MockRobot) -> None:
    instruction = robot.reset(task="stack", seed=1)
    seen: list[tuple[tuple[str, ...], float]] = []
    start = robot.get_observation(render=False).pose

    def still(images, state, instruction):  # answers "stay where you are" with the frame's own state
        seen.append((tuple(images), float(state[0])))
        return _Plan(np.tile(np.asarray(state, dtype=np.float64), (8, 1)))

    summary = run_simulated(robot, still, instruction, cameras=["cam_high"])
    assert summary.commands == summary.steps == robot.settings.episode_steps  # a chunk every tick, no hold
    assert summary.latencies_ms and max(summary.latencies_ms) == 0.0
    assert {names for names, _ in seen} == {("cam_high",)}
    np.testing.assert_allclose(robot.get_observation(render=False).pose[:3, 3], start[:3, 3], atol=1e-6)


class _Plan:
    def __init__(self, targets: np.ndarray) -> None:
        self.targets = targets
        self.actions = np.zeros((len(targets), 7))
        self.trajectory = np.zeros((len(targets), 6))


def test_a_simulated_clock_needs_a_robot_whose_world_advances_on_each_command(robot: MockRobot) -> None:
    manual = MockRobot(dataclasses.replace(robot.config, adapter={**robot.config.adapter, "advance_on_command": False}))
    executor = ChunkExecutor(manual.config.control_hz)
    with pytest.raises(ValueError, match="simulated clock needs a simulated robot that advances on each command"):
        EpisodeRunner(manual, InProcessStream(zero_action), executor, "x", simulated=True, clock=SimulatedClock(10.0))
    with pytest.raises(ValueError, match="advance_on_command must be off"):
        EpisodeRunner(robot, InProcessStream(zero_action), executor, "x", simulated=True)
    with pytest.raises(ValueError, match="success_ticks must be at least 1"):
        EpisodeRunner(
            robot,
            InProcessStream(zero_action),
            executor,
            "x",
            simulated=True,
            clock=SimulatedClock(10.0),
            success_ticks=0,
        )


@dataclasses.dataclass
class _ComparedPlan:
    actions: np.ndarray
    trajectory: np.ndarray
    targets: np.ndarray
    consistency: wire.Consistency


def test_an_in_process_plans_consistency_reaches_the_monitor(robot: MockRobot) -> None:
    """Plans that carry the server's figures drive the consistency monitor as served chunks do: far-apart heads
    from tick 5 on hold the arm, named, and counted in the summary."""
    instruction = robot.reset(task="push", seed=3)
    start = robot.get_observation(render=False).pose
    robot.settings.episode_steps = 20

    def policy(images: object, state: np.ndarray, said: str) -> _ComparedPlan:
        targets = np.tile(np.concatenate([se3.matrix_to_pose(start), [0.0]]), (8, 1)).astype(np.float32)
        targets[:, 0] += 0.01 * np.arange(1, 9)  # onwards, a centimetre a step
        gap = 0.01 if robot.steps < 5 else 0.08
        figures = wire.Consistency(np.full(8, gap, np.float32), np.zeros(8, np.float32), gap, gap, 0.0, 0.0)
        return _ComparedPlan(np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), targets, figures)

    limits = MonitorLimits(slow_above=0.03, hold_above=0.05, window=2, slow_factor=0.5)
    summary = run_simulated(robot, policy, instruction, monitor=limits)
    assert summary.hold_reasons["monitor"] == 1 and summary.commands >= 5
    off = run_simulated(robot, policy, robot.reset(task="push", seed=3))  # without limits: never held for it
    assert "monitor" not in off.hold_reasons
