"""FrankaRobot against a real franky-sim server (MuJoCo, libfranka protocol) started as a subprocess.

One sim for the whole module (a sim serves one client); every test starts from the home pose. The sim tests skip
only when franky is not installed: pip install franky-control==2.0.0 franky-sim==1.0.4
"""

from __future__ import annotations

import ctypes
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from camera_faults import FAULTS, FaultyCamera
from conftest import StandInPolicy
from test_runner import ScriptedStream, check_camera_fault, drift_x, run_camera_fault

from oasis_client import cameras
from oasis_client.executor import ChunkExecutor, Command, Hold
from oasis_client.operator import Command as OperatorCommand
from oasis_client.robots.base import RobotConfig, RobotObservation
from oasis_client.robots.franka import DynamicsFactor, FrankaError, FrankaRobot, FrankaSettings, MotionLimits
from oasis_client.runner import HOME_SPEED, EpisodeRunner, TickRecord
from oasis_client.safety import Safety
from oasis_client.se3 import pose_to_matrix, rotation_angle
from oasis_client.sim.episodes import InProcessStream, zero_action
from oasis_client.streaming import StreamClient

CONFIG_PATH = Path(__file__).resolve().parents[2] / "configs" / "robot" / "franka-fr3.yaml"
SIM_PORTS = (1337, 1338)  # robot, gripper
CONTROL_DT = 0.05
OPEN_WIDTH = 0.08
SKIP_REASON = "franky is not installed: pip install franky-control==2.0.0 franky-sim==1.0.4"


class SyntheticCamera:
    """A camera source that always has a fresh frame."""

    def __init__(self, height: int = 224, width: int = 224) -> None:
        self.frame = np.full((height, width, 3), 127, dtype=np.uint8)

    def latest(self) -> tuple[np.ndarray, float]:
        return self.frame, time.monotonic()


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


def sample_poses(robot: FrankaRobot, duration_s: float, poll_s: float = 0.01) -> list[tuple[float, np.ndarray]]:
    """(seconds since start, measured pose) every ``poll_s`` for ``duration_s``."""
    t0 = time.monotonic()
    samples = []
    while (elapsed := time.monotonic() - t0) < duration_s:
        samples.append((elapsed, robot.get_observation().pose))
        time.sleep(poll_s)
    return samples


def pace(next_tick: float) -> float:
    """Sleep until ``next_tick`` (rate pacing of a control loop, not synchronisation); return the following tick."""
    time.sleep(max(0.0, next_tick - time.monotonic()))
    return next_tick + CONTROL_DT


def free_loopback_address() -> str:
    """A 127.x.y.z address whose robot and gripper ports nobody holds (sims pick their address by ports)."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(50):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(0, 255)}.{rng.randint(2, 254)}"
        try:
            for port in SIM_PORTS:
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                    s.bind((host, port))
        except OSError:
            continue
        return host
    raise RuntimeError("no free 127.x address for franky-sim")


def _die_with_parent() -> None:
    # A sim outliving a killed pytest would burn a core; the kernel signals it when we go.
    if sys.platform == "linux":
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def position_error(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(T_a[:3, :3].T @ T_b[:3, :3])))


def sim_config(host: str) -> RobotConfig:
    """The committed FR3 config, pointed at the sim."""
    config = RobotConfig.from_yaml(CONFIG_PATH)
    adapter = dict(config.adapter, host=host, sim=True, gripper_speed_m_s=0.1, connect_timeout_s=15.0)
    return replace(config, adapter=adapter)


class Sim(NamedTuple):
    host: str
    log_path: Path


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sim]:
    pytest.importorskip("franky", reason=SKIP_REASON)
    executable = shutil.which(
        "franky-sim", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])
    )
    assert executable, "franky is installed but the franky-sim command is not: pip install franky-sim==1.0.4"
    host = free_loopback_address()
    log_path = tmp_path_factory.mktemp("franky-sim") / "sim.log"
    with open(log_path, "wb") as log:
        # --simulator mujoco is required: "auto" tries Genesis first and crashes.
        process = subprocess.Popen(
            [executable, "--simulator", "mujoco", "--hostname", host],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
    try:
        yield Sim(host, log_path)
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)


@pytest.fixture(scope="module")
def franka(sim: Sim) -> Iterator[FrankaRobot]:
    cameras = {"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()}
    robot = FrankaRobot(sim_config(sim.host), cameras=cameras)
    try:
        robot.connect()
    except FrankaError as e:
        pytest.fail(f"{e}\nfranky-sim output:\n{sim.log_path.read_text(errors='replace')[-2000:]}")
    try:
        yield robot
    finally:
        robot.disconnect()


@pytest.fixture(scope="module")
def home_pose(franka: FrankaRobot) -> np.ndarray:
    """The pose the sim starts in."""
    return franka.get_observation().pose


@pytest.fixture
def at_home(franka: FrankaRobot, home_pose: np.ndarray) -> FrankaRobot:
    """The arm at rest on its start pose, hand state untouched."""
    franka.send_target(home_pose, franka.get_observation().gripper)
    settled = wait_until(lambda: position_error(franka.get_observation().pose, home_pose) < 2e-4, timeout_s=5.0)
    assert settled, "the arm did not return to its start pose"
    return franka


def test_observation_reports_pose_gripper_and_frames(at_home: FrankaRobot) -> None:
    obs = at_home.get_observation()
    assert obs.pose.shape == (4, 4)
    np.testing.assert_allclose(obs.pose[:3, :3].T @ obs.pose[:3, :3], np.eye(3), atol=1e-6)
    # franky-sim's home: hand 0.554 m ahead of the base, 0.521 m up, pointing down.
    np.testing.assert_allclose(obs.pose[:3, 3], [0.554, 0.0, 0.521], atol=0.01)
    assert obs.pose[2, 2] < -0.99
    assert 0.0 <= obs.gripper <= 1.0
    assert set(obs.images) == {"cam_high", "cam_wrist"} and obs.images["cam_high"].shape == (224, 224, 3)
    assert set(obs.frames_captured_at) == {"cam_high", "cam_wrist"}  # the sources' own stamps, for the age check
    assert obs.state.shape == (7,) and obs.state.dtype == np.float32


def test_absolute_chunk_ends_on_its_final_target(at_home: FrankaRobot) -> None:
    start = at_home.get_observation().pose
    step = pose_to_matrix(np.array([0.003, -0.003, 0.0025, 0.0, 0.0, np.radians(1.0)]))  # ~5 mm, 1 deg
    targets = [start]
    for _ in range(8):
        targets.append(targets[-1] @ step)
    tick = time.monotonic() + CONTROL_DT
    for target in targets[1:]:
        at_home.send_target(target, at_home.get_observation().gripper)
        tick = pace(tick)
    final = targets[-1]
    assert position_error(final, start) > 0.03  # the chunk really went somewhere
    assert wait_until(lambda: position_error(at_home.get_observation().pose, final) < 1e-3, timeout_s=3.0)
    reached = at_home.get_observation().pose
    assert position_error(reached, final) < 1e-3
    assert rotation_error_deg(reached, final) < 0.2


def test_20hz_stream_holds_for_10_s(at_home: FrankaRobot) -> None:
    start = at_home.get_observation().pose
    radius, period_s, ticks = 0.02, 5.0, 200
    periods, lags = [], []
    target = start
    previous_send = None
    tick = time.monotonic() + CONTROL_DT
    for k in range(1, ticks + 1):
        phase = 2 * np.pi * k * CONTROL_DT / period_s
        # A circle through the start pose, in the horizontal plane, with a slow wrist twist.
        offset = radius * np.array([np.sin(phase), 1.0 - np.cos(phase), 0.0])
        twist = pose_to_matrix(np.array([0, 0, 0, 0, 0, np.radians(5.0) * np.sin(phase)]))
        lags.append(position_error(at_home.get_observation().pose, target))
        target = start @ twist
        target[:3, 3] = start[:3, 3] + offset
        at_home.send_target(target, at_home.get_observation().gripper)
        now = time.monotonic()
        if previous_send is not None:
            periods.append(now - previous_send)
        previous_send = now
        tick = pace(tick)
    assert not at_home.arm.has_errors
    p99_ms = 1e3 * float(np.percentile(periods, 99))
    print(
        f"\n20 Hz stream: period mean {1e3 * np.mean(periods):.2f} ms, p99 {p99_ms:.2f} ms, "
        f"lag mean {1e3 * np.mean(lags):.2f} mm, max {1e3 * np.max(lags):.2f} mm"
    )
    assert abs(np.mean(periods) - CONTROL_DT) < 0.005
    assert p99_ms < 100.0  # loose: two shared cores
    assert np.mean(lags) < 0.005  # 2.5 cm/s: the arm follows the stream within a few mm
    assert wait_until(lambda: position_error(at_home.get_observation().pose, target) < 1e-3, timeout_s=3.0)


def settle_at(robot: FrankaRobot, target: np.ndarray) -> None:
    robot.send_target(target, robot.get_observation().gripper)

    def there() -> bool:
        pose = robot.get_observation().pose
        return position_error(pose, target) < 2e-4 and rotation_error_deg(pose, target) < 0.05

    assert wait_until(there, timeout_s=5.0), "the arm did not settle on its start pose"


def left_of(pose: np.ndarray, metres: float) -> np.ndarray:
    moved = pose.copy()
    moved[1, 3] -= metres
    return moved


def arm_clock(robot: FrankaRobot) -> float:
    """The arm's own time in seconds (franky-sim's simulated time: it runs slower than real time on a busy machine)."""
    return robot.arm.state.time.to_sec()


def follow_on_arm_clock(robot: FrankaRobot, targets: list[np.ndarray]) -> tuple[list[np.ndarray], list[float]]:
    """Send one target per tick; (the measured pose one tick of the arm's own clock after each, send gaps in s).

    Paced from each send on the arm's clock, so a sim slowed (or a test process descheduled) by a busy machine
    still gives every target a full tick: wall-clock pacing of a sim at 0.5x real time would command twice the speed.
    """
    gripper = robot.get_observation().gripper
    measured, sent_at = [], []
    for target in [*targets, None]:
        if sent_at:
            wall_deadline = time.monotonic() + 2.0
            while (state := robot.arm.state).time.to_sec() < sent_at[-1] + CONTROL_DT:
                assert time.monotonic() < wall_deadline, "the sim's clock stopped"
                time.sleep(0.0005)  # rate pacing on the arm's clock, not synchronisation
            measured.append(np.array(state.O_T_EE.matrix))  # the pose at the instant of that clock reading
        if target is None:
            break
        robot.send_target(target, gripper)
        sent_at.append(arm_clock(robot))
    return measured, np.diff(sent_at).tolist()


START_TICKS = 5  # a ramp's start from rest: the arm falls about a tick behind, then catches up


class Lags(NamedTuple):
    """Errors one tick after each target of a ramp from rest, in the ramp's unit (m or rad)."""

    errors: list[float]
    gaps_s: list[float]  # arm time between sends
    rtf: float  # the sim's real-time factor meanwhile

    @property
    def past_start(self) -> float:
        return max(self.errors[START_TICKS:])

    def check(self, step: float, scale: float, unit: str) -> None:
        """Past the start within half a step, the start within two and a half; every tick a full tick of arm time.

        Half a step is the stopping distance at the clamp's speed that the connect check's acceleration
        guarantees. The start is bounded loosely: on a busy machine the sim steps on while franky's loop is
        descheduled, and the start from rest lagged by up to 36 mm (1.8 steps) at a real-time factor of 0.2.
        """
        e = np.asarray(self.errors) * scale
        print(
            f"one tick after each target: mean {e.mean():.1f} {unit}, p95 {np.percentile(e, 95):.1f} {unit}, max "
            f"{e.max():.1f} {unit}, past the start max {self.past_start * scale:.1f} {unit} (one step: "
            f"{step * scale:.0f} {unit}; ticks {1e3 * np.mean(self.gaps_s):.1f} ms of arm time; sim at {self.rtf:.2f}x)"
        )
        # The ramp really ran at the clamp's speed on the arm's clock (late ticks would make it slower, and easier).
        assert np.mean(self.gaps_s) < 1.1 * CONTROL_DT, f"ticks {np.round(1e3 * np.asarray(self.gaps_s), 1)} ms"
        lags = f"lags {np.round(e, 1).tolist()} {unit} (sim at {self.rtf:.2f}x)"
        assert self.past_start < step / 2, lags
        assert max(self.errors) < 2.5 * step, lags


def ramp_lags(robot: FrankaRobot, start: np.ndarray, targets: list[np.ndarray], error: Callable) -> Lags:
    settle_at(robot, start)
    since = arm_clock(robot), time.monotonic()
    measured, gaps = follow_on_arm_clock(robot, targets)
    rtf = (arm_clock(robot) - since[0]) / (time.monotonic() - since[1])
    return Lags([error(pose, target) for pose, target in zip(measured, targets)], gaps, rtf)


def test_ramp_at_the_clamp_speed_is_followed_within_a_tick(at_home: FrankaRobot) -> None:
    # The fastest a policy can command: the safety clamp's step every tick (0.4 m/s at 20 Hz), from rest, as a
    # fast chunk starts (the arm plans to stop at each target, so it falls about a tick behind, then catches up).
    # Past the start it trails by 4-5 mm; dynamics_factor 0.3 trailed by 30-44 mm (benchmarks/franka_tracking.py).
    step = at_home.config.safety.max_step_translation_m
    start = left_of(at_home.get_observation().pose, 0.2)
    lags = ramp_lags(at_home, start, [left_of(start, -k * step) for k in range(1, 21)], position_error)
    print(f"\ntranslation ramp at {step / CONTROL_DT:.2f} m/s:", end=" ")
    lags.check(step, 1e3, "mm")
    assert not at_home.arm.has_errors


def test_rotation_at_the_clamp_speed_is_followed_within_a_tick(at_home: FrankaRobot) -> None:
    # The same about the hand's axis at the clamp's rotation step (0.04 rad, 0.8 rad/s). With the step at 0.06
    # rad the arm's rotation acceleration (17.5 rad/s^2) is short of the 24 rad/s^2 that speed needs: it lagged
    # 0.8 to 1.5 ticks (up to 0.09 rad) all through the ramp.
    step = at_home.config.safety.max_step_rotation_rad
    start = at_home.get_observation().pose @ pose_to_matrix(np.array([0, 0, 0, 0, 0, -15 * step]))
    targets = [start @ pose_to_matrix(np.array([0, 0, 0, 0, 0, k * step])) for k in range(1, 31)]
    lags = ramp_lags(at_home, start, targets, lambda a, b: np.radians(rotation_error_deg(a, b)))
    print(f"\nrotation ramp at {step / CONTROL_DT:.2f} rad/s:", end=" ")
    lags.check(step, 1e3, "mrad")
    assert not at_home.arm.has_errors


class RampPolicy(StandInPolicy):
    """Plans the safety clamp's step along +y every step from the frame's state: the fastest a policy may go."""

    def __init__(self, step_m: float) -> None:
        super().__init__(cameras=("front", "wrist"))
        self.step_m = step_m

    def infer(self, batch: list) -> list:
        from oasis_server.policy import PolicyOutput

        outputs = []
        for obs in batch:
            targets = np.tile(obs.state.astype(np.float32), (8, 1))
            targets[:, 1] += self.step_m * np.arange(1, 9, dtype=np.float32)
            outputs.append(PolicyOutput(np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), targets))
        return outputs


class MeasuredPoses:
    """The real adapter, keeping every pose the runner measured."""

    def __init__(self, robot: FrankaRobot) -> None:
        self._robot = robot
        self.poses: list[np.ndarray] = []

    def get_observation(self) -> RobotObservation:
        obs = self._robot.get_observation()
        self.poses.append(obs.pose)
        return obs

    def __getattr__(self, name: str) -> object:
        return getattr(self._robot, name)


def test_episode_summary_reports_the_tracking_error_at_the_clamp_speed(at_home: FrankaRobot, standin_server) -> None:
    config = at_home.config
    step = config.safety.max_step_translation_m
    settle_at(at_home, left_of(at_home.get_observation().pose, 0.2))
    robot = MeasuredPoses(at_home)
    records: list[TickRecord] = []
    with standin_server(RampPolicy(step)) as server:
        stream = StreamClient(f"ws://127.0.0.1:{server.port}").start()
        try:
            stream.wait_connected(10.0)
            # sync: each chunk runs whole, 8 targets a step apart from the frame's state, as a fast chunk starts.
            executor = ChunkExecutor(config.control_hz, "sync", safety=Safety(config.safety))
            runner = EpisodeRunner(
                robot,
                stream,
                executor,
                "ramp",
                cameras={"front": "cam_high", "wrist": "cam_wrist"},
                max_steps=20,
                on_tick=records.append,
            )
            summary = runner.run()
        finally:
            stream.close()
    commanded = [r.outcome.pose[1, 3] for r in records if isinstance(r.outcome, Command)]
    assert len(commanded) >= 15, f"only {len(commanded)} commands"
    # The policy really ran at the clamp's speed: most ticks command a whole step.
    assert np.median(np.diff(commanded)) > 0.9 * step
    # One error for every command a tick followed: |measured at that tick - commanded|, in mm.
    expected = [
        1e3 * position_error(robot.poses[r.index + 1], r.outcome.pose)
        for r in records[:-1]
        if isinstance(r.outcome, Command)
    ]
    np.testing.assert_allclose(summary.tracking_mm, expected)
    mean, p95, peak = summary.tracking_stats_mm()
    assert (mean, p95, peak) == pytest.approx((np.mean(expected), np.percentile(expected, 95), max(expected)))
    line = summary.line()
    assert f"tracking_mean_mm={mean:.1f} tracking_p95_mm={p95:.1f} tracking_max_mm={peak:.1f}" in line, line
    # No bound here: the runner paces on the wall clock, and a sim slowed by a busy machine lags more (the test
    # above holds the bound on the arm's clock).
    print(f"\nrunner at the clamp speed: {line}")


def test_committed_motion_settings_let_the_safety_clamp_bind(franka: FrankaRobot) -> None:
    limits = franka.motion_limits  # the connected arm's own limits under the committed dynamics_factor
    assert limits.problems() == ([], [])
    assert limits.arm_speed_m_s >= 2 * limits.clamp_speed_m_s  # headroom to catch up after a lag
    assert limits.arm_rotation_rad_s >= 1.5 * limits.clamp_rotation_rad_s


def connect_within(robot: FrankaRobot, timeout_s: float) -> None:
    """connect(), failing instead of hanging: a second client of franky-sim blocks forever."""
    failure: list[BaseException] = []

    def target() -> None:
        try:
            robot.connect()
        except BaseException as e:  # handed to the test thread
            failure.append(e)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), f"connect() blocked for {timeout_s} s: the sim still serves another client"
    if failure:
        raise failure[0]


def test_motion_settings_slower_than_the_safety_clamp_are_refused_at_connect(franka: FrankaRobot) -> None:
    slow = replace(franka.config, adapter=dict(franka.config.adapter, dynamics_factor=0.2))
    robot = FrankaRobot(slow, cameras={"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()})
    franka.disconnect()  # the sim serves one client
    try:
        with pytest.raises(FrankaError, match="inconsistent motion settings") as refused:
            connect_within(robot, 15.0)
        # Both speeds, each against the clamp's, in one message.
        message = str(refused.value)
        assert re.search(r"translation speed limit 0\.340 m/s .* below the safety clamp's 0\.400 m/s", message)
        assert re.search(r"rotation speed limit 0\.500 rad/s .* below the safety clamp's 0\.800 rad/s", message)
        with pytest.raises(RuntimeError, match="not connected"):
            _ = robot.arm
    finally:
        # The refused connect let the arm go: the module's robot gets it back at once.
        connect_within(franka, 15.0)
    assert not franka.arm.has_errors


def test_too_little_acceleration_is_warned_naming_both_numbers() -> None:
    # dynamics_factor {velocity: 0.5, acceleration: 0.3} against franky's limits: the speeds fit, the
    # accelerations (3.9 m/s^2, 7.5 rad/s^2) are below the clamp's speed x control_hz (8 m/s^2, 16 rad/s^2).
    limits = MotionLimits(
        arm_speed_m_s=0.85,
        arm_rotation_rad_s=1.25,
        arm_acceleration_m_s2=3.9,
        arm_rotation_acceleration_rad_s2=7.5,
        clamp_speed_m_s=0.4,
        clamp_rotation_rad_s=0.8,
        control_hz=20.0,
    )
    refusals, warnings = limits.problems()
    assert refusals == [] and len(warnings) == 2, warnings
    assert "translation acceleration limit 3.90 m/s^2" in warnings[0] and "8.00 m/s^2 needed" in warnings[0]
    assert "lower max_step_translation_m to 0.0097 or less" in warnings[0]
    assert "rotation acceleration limit 7.50 rad/s^2" in warnings[1] and "16.00 rad/s^2 needed" in warnings[1]


@pytest.mark.parametrize(
    "corrupt",
    [
        pytest.param(lambda T: T.__setitem__((0, 3), np.nan), id="nan-position"),
        pytest.param(lambda T: T.__setitem__((1, 1), np.inf), id="inf-rotation"),
        pytest.param(lambda T: T.__setitem__((slice(0, 3), 0), 2.0 * T[:3, 0]), id="not-a-rotation"),
    ],
)
def test_corrupt_target_is_refused_before_franky(at_home: FrankaRobot, corrupt: Callable) -> None:
    start = at_home.get_observation().pose
    bad = start.copy()
    bad[0, 3] += 0.02
    corrupt(bad)
    with pytest.raises(ValueError, match="refused"):
        at_home.send_target(bad, 0.0)
    # Had it reached franky, the planner would fail (-100), the arm would leave and poll_motion would raise.
    stayed = sample_poses(at_home, 0.3)
    at_home.arm.poll_motion()
    assert not at_home.arm.has_errors
    # Settling drift stays well under 1 mm; the refused target was 2 cm away.
    assert max(position_error(T, start) for _, T in stayed) < 1e-3
    with pytest.raises(ValueError, match="finite"):
        at_home.send_target(start, float("nan"))
    at_home.send_target(start, at_home.get_observation().gripper)  # and the arm still takes commands


def test_out_of_workspace_target_is_clamped(at_home: FrankaRobot) -> None:
    start = at_home.get_observation().pose
    x_max = at_home.config.safety.workspace_max[0]
    beyond = start.copy()
    beyond[0, 3] = x_max + 0.3  # far out of the FR3's reach: unclamped, the IK would wreck the arm
    at_home.send_target(beyond, at_home.get_observation().gripper)
    expected = start.copy()
    expected[0, 3] = x_max
    assert wait_until(lambda: position_error(at_home.get_observation().pose, expected) < 1e-3, timeout_s=4.0)
    # It stays on the boundary, and the arm is unharmed.
    assert max(position_error(T, expected) for _, T in sample_poses(at_home, 0.3)) < 1e-3
    at_home.arm.poll_motion()
    assert not at_home.arm.has_errors


def test_hold_stops_the_arm_where_it_is(at_home: FrankaRobot) -> None:
    start = at_home.get_observation().pose
    far = start.copy()
    far[1, 3] += 0.06
    at_home.send_target(far, at_home.get_observation().gripper)
    assert wait_until(lambda: position_error(at_home.get_observation().pose, start) > 0.01, timeout_s=3.0)
    at_home.hold("test: stop mid-motion")
    held = at_home.get_observation().pose
    # Braking overshoots by a few mm; the arm then rests where it was told to hold, far from the old target.
    samples = sample_poses(at_home, 1.0)
    print(f"\nhold: largest excursion {1e3 * max(position_error(T, held) for _, T in samples):.2f} mm")
    rest = samples[-1][1]
    assert position_error(rest, held) < 1e-3
    assert position_error(rest, far) > 0.03
    assert max(position_error(T, rest) for t, T in samples if t >= 0.5) < 1e-3


def test_gripper_closes_and_opens(at_home: FrankaRobot) -> None:
    pose = at_home.get_observation().pose

    def width() -> float:
        return (1.0 - at_home.get_observation().gripper) * OPEN_WIDTH

    at_home.send_target(pose, 1.0)
    assert wait_until(lambda: width() < 0.005, timeout_s=5.0), f"hand did not close: width {width():.4f} m"
    at_home.send_target(pose, 0.0)
    assert wait_until(lambda: abs(width() - OPEN_WIDTH) < 0.005, timeout_s=5.0), f"width {width():.4f} m"


def test_rapid_gripper_edges_never_block_the_loop(at_home: FrankaRobot) -> None:
    pose = at_home.get_observation().pose
    at_home.send_target(pose, 0.0)
    assert wait_until(lambda: at_home.get_observation().gripper < 0.1, timeout_s=5.0)
    durations = []
    for command in (1.0, 0.0, 1.0, 0.0):  # flips faster than the hand moves
        t0 = time.monotonic()
        at_home.send_target(pose, command)
        durations.append(time.monotonic() - t0)
    assert max(durations) < 0.05, f"send_target blocked on the hand: {durations}"
    # The last command wins once the hand is free.
    assert wait_until(lambda: at_home.get_observation().gripper < 0.1, timeout_s=8.0)


class ArmWithReflex:
    """The real franky arm, except that the running motion reports one reflex (the sim never fires any)."""

    def __init__(self, arm: object, error: BaseException) -> None:
        self._arm, self._error = arm, error

    def poll_motion(self) -> bool:
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        return self._arm.poll_motion()

    def __getattr__(self, name: str) -> object:
        return getattr(self._arm, name)


def test_motion_error_is_recovered_and_reported(at_home: FrankaRobot, monkeypatch: pytest.MonkeyPatch) -> None:
    import franky

    reflex = franky.ControlException("libfranka: Move command aborted: motion aborted by reflex! [cartesian_reflex]")
    monkeypatch.setattr(at_home, "_arm", ArmWithReflex(at_home.arm, reflex))
    start = at_home.get_observation().pose
    target = start.copy()
    target[2, 3] -= 0.02
    with pytest.raises(FrankaError, match="ControlException.*recovered") as info:
        at_home.send_target(target, at_home.get_observation().gripper)
    assert info.value.recovered
    # Recovery holds the measured pose instead of the refused target; the next target is followed again.
    assert position_error(at_home.get_observation().pose, start) < 1e-3  # well short of the 2 cm target
    at_home.send_target(target, at_home.get_observation().gripper)
    assert wait_until(lambda: position_error(at_home.get_observation().pose, target) < 1e-3, timeout_s=3.0)


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_camera_that_stops_delivering_holds_the_arm_through_the_runner(
    at_home: FrankaRobot, fault: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cameras, "REOPEN_BACKOFF_S", 0.05)  # the dead camera comes back within the test
    camera = FaultyCamera(224, 224, reconnect=True)
    monkeypatch.setitem(at_home._cameras, "cam_high", camera)  # the sim serves one client: this one, re-cabled
    config = at_home.config
    executor = ChunkExecutor(config.control_hz, "stream", safety=Safety(config.safety))
    with camera:
        camera.wait_for_frame(10.0)
        run = run_camera_fault(
            lambda on_tick, status: EpisodeRunner(
                at_home,
                ScriptedStream(drift_x(-0.002)),
                executor,
                "camera fault",
                status=status,
                max_steps=100_000,
                on_tick=on_tick,
            ),
            camera,
            fault,
            measure=lambda: at_home.get_observation().pose,
            held_ticks=20,
        )
    excursion = check_camera_fault(run, config.safety.max_frame_age_s, config.control_hz)
    held_at, rest = run.poses[run.hold], run.poses[run.cleared - 1]
    moving = position_error(run.poses[run.hold - 1], run.poses[run.hold - 5])
    print(
        f"\n{fault}: held {1e3 * (run.records[run.hold].time - run.fresh_at):.0f} ms after the last fresh frame; "
        f"braking excursion {1e3 * excursion:.2f} mm; at rest {1e3 * position_error(rest, held_at):.3f} mm from the "
        f"hold pose after {len(run.records[run.hold : run.cleared])} held ticks; {moving / 0.2 * 1e3:.0f} mm/s before"
    )
    assert moving > 0.002  # it was under way: over 1 cm/s in the 0.2 s before the hold (commanded: 4 cm/s)
    # Braking overshoots by a few mm; then the arm rests where it held, and stays there.
    assert position_error(rest, held_at) < 1e-3
    settled = [
        pose
        for record, pose in zip(run.records[run.hold : run.cleared], run.poses[run.hold : run.cleared])
        if record.time >= run.records[run.hold].time + 0.5
    ]
    assert settled and max(position_error(pose, rest) for pose in settled) < 1e-3
    at_home.arm.poll_motion()
    assert not at_home.arm.has_errors


def test_connect_to_a_silent_address_fails_with_its_name() -> None:
    pytest.importorskip("franky", reason=SKIP_REASON)
    host = free_loopback_address()
    config = sim_config(host)
    config = replace(config, adapter=dict(config.adapter, connect_timeout_s=0.3))
    robot = FrankaRobot(config, cameras={"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()})
    t0 = time.monotonic()
    with pytest.raises(FrankaError, match=f"cannot connect to {host}"):
        robot.connect()
    assert time.monotonic() - t0 < 5.0


def test_missing_franky_gives_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "franky", None)  # makes `import franky` fail
    robot = FrankaRobot(
        sim_config("127.0.0.1"), cameras={"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()}
    )
    with pytest.raises(ImportError, match=r"oasis-client\[franka\]"):
        robot.connect()


def test_config_and_cameras_are_validated() -> None:
    config = sim_config("127.0.0.1")
    with pytest.raises(ValueError, match="unknown keys \\['dynamic_factor'\\]"):
        FrankaSettings.from_adapter({"host": "127.0.0.1", "dynamic_factor": 0.3})
    with pytest.raises(ValueError, match="missing key 'host'"):
        FrankaSettings.from_adapter({})
    with pytest.raises(ValueError, match="dynamics_factor"):
        FrankaSettings.from_adapter({"host": "127.0.0.1", "dynamics_factor": 1.5})
    with pytest.raises(ValueError, match=r"dynamics_factor jerk must be a number in \(0, 1\], got 0"):
        FrankaSettings.from_adapter({"host": "h", "dynamics_factor": {"velocity": 0.5, "acceleration": 1, "jerk": 0}})
    with pytest.raises(ValueError, match=r"exactly the keys \['acceleration', 'jerk', 'velocity'\], got \['vel"):
        FrankaSettings.from_adapter({"host": "h", "dynamics_factor": {"velocity": 0.5}})
    one_number = FrankaSettings.from_adapter({"host": "h", "dynamics_factor": 0.4})
    assert one_number.dynamics_factor == DynamicsFactor(0.4, 0.4, 0.4)
    with pytest.raises(ValueError, match="cam_wrist"):
        FrankaRobot(config, cameras={"cam_high": SyntheticCamera()})
    assert FrankaRobot(config, cameras={"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()}).settings.sim


class HomeThenLabel:
    """The operator at the sim: sends the arm home at tick 3, labels the episode once it holds there."""

    typing = False
    exhausted = False

    def __init__(self) -> None:
        self.polls = 0
        self.at_home = False

    def poll(self) -> list[OperatorCommand]:
        self.polls += 1
        if self.polls == 3:
            return [OperatorCommand("home")]
        return [OperatorCommand("failure")] if self.at_home else []

    def close(self) -> None:
        pass


def test_the_operators_home_moves_the_arm_slowly_to_the_configs_home_pose(at_home: FrankaRobot) -> None:
    config = at_home.config
    home = pose_to_matrix(np.asarray(config.home))
    assert position_error(at_home.get_observation().pose, home) < 0.01  # the config's home is the sim's own
    settle_at(at_home, left_of(home, 0.08))
    operator = HomeThenLabel()
    records: list[TickRecord] = []

    def on_tick(record: TickRecord) -> None:
        records.append(record)
        operator.at_home = isinstance(record.outcome, Hold) and record.outcome.reason == "operator: paused at home"

    executor = ChunkExecutor(config.control_hz, "stream", safety=Safety(config.safety))
    runner = EpisodeRunner(
        at_home,
        InProcessStream(zero_action),  # no policy: only the operator moves the arm
        executor,
        "go home",
        cameras={},
        max_steps=600,
        on_tick=on_tick,
        operator=operator,
    )
    summary = runner.run()
    assert summary.stopped == "operator failure", summary.line()
    moves = [r.outcome.pose for r in records if isinstance(r.outcome, Command) and r.outcome.mode == "home"]
    limit = HOME_SPEED * config.safety.max_step_translation_m
    assert len(moves) >= 0.08 / limit * 0.9
    assert all(position_error(a, b) <= limit + 1e-9 for a, b in zip(moves, moves[1:]))
    assert position_error(at_home.get_observation().pose, home) < 0.003
    at_home.arm.poll_motion()
    assert not at_home.arm.has_errors
