"""The monitor's fault scenarios on the mock (oasis_client.sim.faults): each strikes at its tick and changes what
the policy is sent, or where the camera looks, and never what the robot reports about itself."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from oasis_client.executor import Hold
from oasis_client.monitor import MonitorLimits
from oasis_client.report import hold_kind
from oasis_client.robots.base import RobotConfig
from oasis_client.runner import TickRecord
from oasis_client.sim.episodes import run_simulated
from oasis_client.sim.faults import FAULTS, KNOCK, with_fault
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scene import BLOCK_COLORS
from oasis_client.sim.scoring import episode_plan
from oasis_server import BUNDLED_CHECKPOINT
from oasis_server.policy import Policy
from oasis_server.train.evaluate import MonitoredAnswers

REPO = Path(__file__).resolve().parents[2]
CAMERAS = ("cam_high", "cam_wrist")
START = 4


@pytest.fixture()
def robot() -> MockRobot:
    return MockRobot(RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml"), seed=0)


class Recorder:
    """A policy that never answers (the arm holds), keeping what each tick sent it."""

    def __init__(self, robot: MockRobot) -> None:
        self.robot = robot
        self.seen: list[tuple[int, dict[str, np.ndarray], str]] = []

    def __call__(self, images: Any, state: np.ndarray, instruction: str) -> None:
        self.seen.append((self.robot.steps, {k: np.array(v) for k, v in images.items()}, instruction))


def run_with(robot: MockRobot, fault: str, steps: int = 8) -> tuple[Recorder, str]:
    instruction = robot.reset(task="stack", seed=3)
    recorder = Recorder(robot)
    robot.settings.episode_steps = steps
    run_simulated(robot, with_fault(recorder, robot, fault, START, CAMERAS, CAMERAS[0]), instruction, cameras=CAMERAS)
    return recorder, instruction


def test_a_knocked_camera_renders_from_its_new_pose_while_its_calibration_stays(robot: MockRobot) -> None:
    calibrated = np.asarray(robot.config.cameras[0].extrinsic)
    before = robot.render("cam_high")
    robot.knock_camera("cam_high", KNOCK)
    np.testing.assert_allclose(robot.camera_pose("cam_high"), calibrated @ KNOCK)
    assert not np.array_equal(robot.render("cam_high"), before)
    np.testing.assert_array_equal(robot.config.cameras[0].extrinsic, calibrated)  # what the robot reports
    robot.reset(seed=1)
    np.testing.assert_allclose(robot.camera_pose("cam_high"), calibrated)  # a new episode: put back
    with pytest.raises(ValueError, match="moves with the hand"):
        robot.knock_camera("cam_wrist", KNOCK)


@pytest.mark.parametrize("fault", FAULTS)
def test_each_fault_changes_what_the_policy_is_sent_from_its_tick_on(robot: MockRobot, fault: str) -> None:
    clean, instruction = run_with(robot, fault="camera_occluded", steps=START)  # ticks before START: untouched
    faulty, _ = run_with(robot, fault)
    assert [tick for tick, _, _ in faulty.seen] == list(range(8))
    for (_, images, said), (_, clean_images, clean_said) in zip(faulty.seen[:START], clean.seen):
        assert said == clean_said == instruction
        assert all(np.array_equal(images[c], clean_images[c]) for c in CAMERAS)
    after = faulty.seen[START + 1 :]  # a knocked camera renders moved from the frame after it was knocked
    # The arm holds (the recorder never answers), so every clean frame is the last one the clean run saw.
    last = clean.seen[-1][1]
    if fault == "cameras_swapped":
        for _, images, _ in faulty.seen[START:]:
            assert np.array_equal(images["cam_high"], last["cam_wrist"])
            assert np.array_equal(images["cam_wrist"], last["cam_high"])
    if fault == "camera_occluded":
        assert all(not images["cam_high"].any() and images["cam_wrist"].any() for _, images, _ in faulty.seen[START:])
    if fault == "absent_colour":
        present = {block.color for block in robot.scene.blocks}
        for _, _, said in faulty.seen[START:]:
            named = [w for w in said.split() if w in BLOCK_COLORS]
            assert said != instruction and named[0] not in present
    if fault == "camera_moved":
        assert not np.array_equal(after[0][1]["cam_high"], last["cam_high"])
        assert np.array_equal(after[0][1]["cam_wrist"], last["cam_wrist"])
        np.testing.assert_allclose(robot.camera_pose("cam_high"), np.asarray(robot.config.cameras[0].extrinsic) @ KNOCK)


# --- what the calibrated monitor catches -------------------------------------------------------------------------

FAULT_TICK = 10  # 1 s into the episode at the mock's 10 Hz


@pytest.fixture(scope="module")
def calibrated() -> Policy:
    """The bundled checkpoint with the calibration it ships (docs/training.md: 100 held-out expert episodes)."""
    policy = Policy.from_checkpoint(BUNDLED_CHECKPOINT, device="cpu")
    assert {"slow_above", "hold_above", "jump_above"} <= set(policy.metadata.monitor)
    return policy


def first_monitor_hold(policy: Policy, robot: MockRobot, seed: int, family: str, fault: str | None) -> int | None:
    """The tick of the episode's first monitor hold at or after FAULT_TICK, with ``fault`` struck then (None: none
    struck), the monitor on with the checkpoint's calibrated limits."""
    calibration = policy.metadata.monitor
    limits = MonitorLimits(
        calibration["slow_above"], calibration["hold_above"], 5, 0.5, "test", calibration["jump_above"]
    )
    instruction = robot.reset(task=family, seed=seed)
    cameras = list(policy.metadata.cameras)
    answer = MonitoredAnswers(policy, robot)
    run = answer if fault is None else with_fault(answer, robot, fault, FAULT_TICK, cameras, cameras[0])
    records: list[TickRecord] = []
    run_simulated(robot, run, instruction, cameras=cameras, monitor=limits, on_tick=records.append)
    held = [
        r.index
        for r in records
        if r.index >= FAULT_TICK and isinstance(r.outcome, Hold) and hold_kind(r.outcome.reason) == "monitor"
    ]
    return held[0] if held else None


@pytest.mark.parametrize("fault", FAULTS)
def test_the_calibrated_monitor_holds_the_arm_within_a_second_of_the_fault(calibrated: Policy, fault: str) -> None:
    robot = MockRobot(RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml"), seed=0)
    second = FAULT_TICK + int(robot.config.control_hz)
    robot.settings.episode_steps = second  # what happens after that second is not the question
    caught, unprompted = 0, 0
    plan = episode_plan(6, 0, robot.settings.families)
    for seed, family in plan:
        faulty = first_monitor_hold(calibrated, robot, seed, family, fault)
        caught += faulty is not None
        unprompted += first_monitor_hold(calibrated, robot, seed, family, None) is not None
    # Measured (benchmarks/monitor.py, 12 episodes a fault): 12 of 12 each, within 0.1-0.5 s (medians).
    assert caught >= 5, f"{fault}: the monitor held within 1 s in {caught} of {len(plan)} episodes"
    assert unprompted <= 1, f"the same episodes without {fault}: the monitor held in {unprompted} of {len(plan)}"
