"""The consistency monitor: the robot config's ``monitor:`` block, thresholds from the server hello, and the real
ChunkExecutor and EpisodeRunner (mock robot) slowing, holding and resuming on chunks that carry ``consistency`` as
the server sends it (encoded and decoded through the wire protocol)."""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_viz import rows

from oasis_client import se3, wire
from oasis_client.clock import SimulatedClock
from oasis_client.executor import ChunkArrival, ChunkExecutor, Command, Hold
from oasis_client.monitor import MonitorConfig, MonitorLimits, resolve_monitor
from oasis_client.preflight import CliError, load_config
from oasis_client.report import hold_kind
from oasis_client.robots.base import RobotConfig
from oasis_client.runner import EpisodeRunner, TickRecord
from oasis_client.safety import Safety, SafetyConfig
from oasis_client.sim.robot import MockRobot
from oasis_client.viz import ExecutionViz, RerunSink

REPO = Path(__file__).resolve().parents[2]
ROBOT_CONFIGS = sorted((REPO / "configs" / "robot").glob("*.yaml"))
MOCK_CONFIG = REPO / "configs" / "robot" / "mock.yaml"

HZ = 20.0
DT = 1.0 / HZ
DOWN = np.array([math.pi, 0.0, 0.0])
START = np.array([0.5, 0.0, 0.3])
HOME = se3.pose_to_matrix(np.concatenate([START, DOWN]))
SAFETY = SafetyConfig(
    max_step_translation_m=0.02,
    max_step_rotation_rad=0.15,
    workspace_min=[0.0, -0.5, 0.0],
    workspace_max=[1.0, 0.5, 1.0],
    gripper_debounce_ticks=1,
    watchdog_s=0.5,
)
LIMITS = MonitorLimits(slow_above=0.02, hold_above=0.035, window=3, slow_factor=0.5)


def consistency(position_mean_m: float, previous_m: float | None = 0.002) -> wire.Consistency:
    """A chunk's consistency as the server computes it: every step the same distance apart (and ``previous_m``
    from the previous chunk over the 7 steps both cover; None: the first chunk, with nothing to compare)."""
    steps = np.full(8, position_mean_m, np.float32)
    shared = 0 if previous_m is None else 7
    return wire.Consistency(
        steps, np.zeros(8, np.float32), position_mean_m, position_mean_m, 0.0, 0.0, previous_m, shared
    )


def as_sent(chunk: wire.Chunk) -> wire.Chunk:
    """The chunk after the server's encoding and the client's decoding."""
    decoded = wire.decode_server_message(wire.encode(chunk))
    assert isinstance(decoded, wire.Chunk)
    return decoded


def chunk(
    seq: int,
    t: float,
    disagreement: float | None,
    *,
    origin: np.ndarray = HOME,
    velocity: tuple[float, float, float] = (0.01, 0.0, 0.0),
    yaw_per_step: float = 0.0,
    episode: int = 0,
    jump: float | None = 0.002,
) -> ChunkArrival:
    """Targets from pose ``origin``: step k at (k + 1) x ``velocity`` and yawed (k + 1) x ``yaw_per_step`` from it,
    with ``disagreement`` as its consistency's position_mean_m (None: the server sent no consistency)."""
    targets = np.zeros((8, 7), np.float32)
    for k in range(8):
        targets[k, :3] = origin[:3, 3] + (k + 1) * np.asarray(velocity)
        yaw = se3.so3_exp(np.array([0.0, 0.0, (k + 1) * yaw_per_step]))
        targets[k, 3:6] = se3.so3_log(origin[:3, :3] @ yaw)
    timing = wire.Timing(0.0, 0.0, 0.0, 0.0, 0.0)
    zeros = np.zeros((8, 7), np.float32)
    extra = None if disagreement is None else consistency(disagreement, jump)
    message = wire.Chunk(seq, t, episode, zeros, np.zeros((8, 6), np.float32), targets, timing, 0, extra)
    return ChunkArrival(as_sent(message), t, episode)


def executor(mode: str = "stream", monitor: MonitorLimits | None = LIMITS) -> ChunkExecutor:
    return ChunkExecutor(HZ, mode=mode, safety=Safety(SAFETY), monitor=monitor)  # type: ignore[arg-type]


def step_of(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (rad) from pose ``before`` to ``after``."""
    rotation = se3.so3_log(before[:3, :3].T @ after[:3, :3])
    return float(np.linalg.norm(after[:3, 3] - before[:3, 3])), float(np.linalg.norm(rotation))


def drive(ex: ChunkExecutor, disagreements: list[float | None], **kwargs: Any) -> list[Command | Hold]:
    """One chunk per tick (answering that tick's frame), the arm where it was last commanded."""
    pose, outputs = HOME, []
    for tick, value in enumerate(disagreements):
        now = tick * DT
        assert ex.add_chunk(chunk(tick, now, value, origin=pose, **kwargs), now) is None
        out = ex.tick(now + 1e-4, pose)
        if isinstance(out, Command):
            pose = out.pose
        outputs.append(out)
    return outputs


# --- the config block -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ROBOT_CONFIGS, ids=[p.stem for p in ROBOT_CONFIGS])
def test_the_default_configs_take_the_checkpoints_calibrated_thresholds(path: Path) -> None:
    config = RobotConfig.from_yaml(path)
    assert config.monitor == MonitorConfig(
        slow_above="calibrated", hold_above="calibrated", window=5, slow_factor=0.5, jump_above="calibrated"
    )


def test_no_block_or_null_is_off_and_the_executor_behaves_as_without_a_monitor() -> None:
    assert RobotConfig.from_dict({"robot": "mock"}).monitor is None
    assert RobotConfig.from_dict({"robot": "mock", "monitor": None}).monitor is None
    calibrated = {"monitor": {"signal": "position_mean_m", "slow_above": 0.01, "hold_above": 0.02}}
    assert resolve_monitor(None, calibrated) == (None, None)  # a calibrated checkpoint does not turn it on
    # Heads far apart, and no monitor: the very commands of chunks that carry no consistency at all.
    disagreeing = drive(executor(monitor=None), [0.2] * 6)
    silent = drive(executor(monitor=None), [None] * 6)
    assert all(isinstance(out, Command) and out.speed == 1.0 for out in disagreeing)
    for a, b in zip(disagreeing, silent):
        assert isinstance(a, Command) and isinstance(b, Command)
        np.testing.assert_array_equal(a.pose, b.pose)
    # The same chunks with the monitor on hold the arm from the first one.
    assert all(isinstance(out, Hold) for out in drive(executor(), [0.2] * 6))


def write_config(tmp_path: Path, monitor: str) -> Path:
    path = tmp_path / "robot.yaml"
    text = MOCK_CONFIG.read_text()
    start = text.index("monitor:\n")
    end = text.index("adapter:\n")
    path.write_text(text[:start] + monitor + "\n" + text[end:])
    return path


@pytest.mark.parametrize(
    ("block", "message"),
    [
        (
            "monitor: {slow_above: 0.02, hold_above: 0.03, windw: 5}",
            r"monitor: unknown keys \['windw'\] \(known: \['hold_above', 'jump_above', 'slow_above', 'slow_factor', "
            r"'window'\]\)",
        ),
        ("monitor: {slow_above: 0.02}", r"monitor: missing key 'hold_above'"),
        ("monitor: 0.03", r"monitor: expected a mapping, got 0.03"),
        (
            "monitor: {slow_above: calibrate, hold_above: calibrated}",
            r"monitor.slow_above: expected a number or one of \['calibrated'\], got 'calibrate'",
        ),
        (
            "monitor: {slow_above: 0.02, hold_above: -0.01}",
            r"monitor.hold_above: expected a positive number of metres or 'calibrated', got -0.01",
        ),
        (
            "monitor: {slow_above: 0.05, hold_above: 0.03}",
            r"monitor.slow_above \(0.05\) must not exceed monitor.hold_above \(0.03\)",
        ),
        (
            "monitor: {slow_above: 0.02, hold_above: 0.03, window: 0}",
            r"monitor.window: expected at least 1 chunk, got 0",
        ),
        ("monitor: {slow_above: 0.02, hold_above: 0.03, window: 2.5}", r"monitor.window: expected an integer, got 2.5"),
        (
            "monitor: {slow_above: 0.02, hold_above: 0.03, slow_factor: 0}",
            r"monitor.slow_factor: expected a number in \(0, 1\], got 0",
        ),
    ],
)
def test_a_bad_monitor_block_is_refused_naming_the_key(tmp_path: Path, block: str, message: str) -> None:
    path = write_config(tmp_path, block)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}$"):
        RobotConfig.from_yaml(path)
    with pytest.raises(CliError, match=rf"^bad robot config: {re.escape(str(path))}: {message}$"):
        load_config("mock", str(path))


def test_limits_that_cannot_work_are_refused_by_the_executors_monitor_too() -> None:
    for slow, hold, window, factor in [
        (0.05, 0.03, 5, 0.5),
        (0.0, 0.03, 5, 0.5),
        (0.01, 0.03, 0, 0.5),
        (0.01, 0.03, 5, 0),
    ]:
        with pytest.raises(ValueError, match="^monitor: need "):
            MonitorLimits(slow, hold, window, factor)


def test_numbers_in_the_block_need_no_calibration(tmp_path: Path) -> None:
    config = RobotConfig.from_yaml(write_config(tmp_path, "monitor: {slow_above: 0.01, hold_above: 0.03, window: 2}"))
    assert config.monitor == MonitorConfig(slow_above=0.01, hold_above=0.03, window=2, slow_factor=0.5)
    assert resolve_monitor(config.monitor, {"name": "uncalibrated"}) == (
        MonitorLimits(0.01, 0.03, 2, 0.5, "the robot config"),
        None,
    )


# --- calibrated thresholds from the server hello ---------------------------------------------------------------


def hello(model: Mapping[str, Any]) -> wire.ServerHello:
    """A server hello as the client decodes it, its ``model`` carrying what the checkpoint has."""
    sent = wire.ServerHello(
        server="oasis-serve test",
        model=dict(model),
        chunk_size=8,
        state_dim=7,
        action_dim=7,
        cameras=["third_person", "wrist"],
        image_size=[224, 224],
        rate_hz=10.0,
        action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
        trajectory_frame="third_person",
        max_frame_bytes=1 << 24,
    )
    decoded = wire.decode_server_message(wire.encode(sent))
    assert isinstance(decoded, wire.ServerHello)
    return decoded


CALIBRATION = {"signal": "position_mean_m", "slow_above": 0.018, "hold_above": 0.042}


def test_calibrated_thresholds_are_resolved_from_the_hello() -> None:
    model = hello({"name": "oasis-tiny", "sha256": "0" * 64, "params": 1, "monitor": CALIBRATION}).model
    config = dataclasses.replace(RobotConfig.from_yaml(MOCK_CONFIG).monitor, jump_above=None)  # the heads alone
    limits, problem = resolve_monitor(config, model)
    assert problem is None
    assert limits == MonitorLimits(0.018, 0.042, 5, 0.5, "the checkpoint's calibration")
    # One threshold of the robot's own, the other the checkpoint's.
    mixed, problem = resolve_monitor(MonitorConfig(slow_above=0.01, hold_above="calibrated"), model)
    assert problem is None and mixed is not None and (mixed.slow_above, mixed.hold_above) == (0.01, 0.042)
    # ... which must still be in order.
    clash, problem = resolve_monitor(MonitorConfig(slow_above=0.05, hold_above="calibrated"), model)
    assert clash is None and problem is not None and "slow_above 5.0 cm exceeds hold_above 4.2 cm" in problem


@pytest.mark.parametrize(
    ("calibration", "problem"),
    [
        (None, "the server's checkpoint is not calibrated (its hello has no model.monitor)"),
        (
            {**CALIBRATION, "signal": "rotation_mean_rad"},
            "calibrates signal 'rotation_mean_rad', not 'position_mean_m'",
        ),
        ({**CALIBRATION, "hold_above": "high"}, "model.monitor.hold_above is 'high', not a positive number"),
        ({**CALIBRATION, "slow_above": 0.05}, "has slow_above 0.05 above hold_above 0.042"),
        ([0.01, 0.02], "model.monitor is not a mapping"),
    ],
)
def test_without_a_usable_calibration_the_monitor_is_off_with_one_warning(calibration: Any, problem: str) -> None:
    model: dict[str, Any] = {"name": "oasis-tiny"}
    if calibration is not None:
        model["monitor"] = calibration
    limits, warning = resolve_monitor(RobotConfig.from_yaml(MOCK_CONFIG).monitor, hello(model).model)
    assert limits is None and warning is not None
    assert warning.startswith("monitor: off: the robot config takes its thresholds from the checkpoint")
    assert problem in warning and "\n" not in warning


# --- the executor -----------------------------------------------------------------------------------------------


def test_past_slow_above_each_step_is_the_slow_factor_of_what_the_clamp_allows() -> None:
    # 5 cm and 0.3 rad a step: the clamp binds (2 cm, 0.15 rad), so at full speed every step is the clamp's.
    fast = {"velocity": (0.05, 0.0, 0.0), "yaw_per_step": 0.3}
    for disagreement, speed in [(0.01, 1.0), (0.025, 0.5)]:
        ex = executor()
        outputs = drive(ex, [disagreement] * 6, **fast)
        assert ex.monitor is not None and ex.monitor.state == ("ok" if speed == 1 else "slow")
        previous = HOME
        for out in outputs:
            assert isinstance(out, Command) and out.speed == speed
            translation, rotation = step_of(previous, out.pose)
            assert translation == pytest.approx(speed * 0.02, abs=1e-9)
            assert rotation == pytest.approx(speed * 0.15, abs=1e-9)
            assert {e.rule for e in out.events} == {"step_translation", "step_rotation"}  # the clamp was applied
            previous = out.pose
    # A slow plan (1 cm a step, inside the clamp) is slowed too: the first step is half the way to its target.
    slowed = drive(executor(), [0.025], velocity=(0.01, 0.0, 0.0))[0]
    assert isinstance(slowed, Command)
    assert step_of(HOME, slowed.pose)[0] == pytest.approx(0.005, abs=1e-7)


def test_past_hold_above_the_arm_holds_naming_the_monitor_and_resumes_when_the_signal_drops() -> None:
    ex = executor()
    # window 3: the signal is the mean over the last 3 chunks (fewer at the start).
    values = [0.01, 0.05, 0.065, 0.01, 0.01, 0.0]
    signals = [0.01, 0.03, 0.125 / 3, 0.125 / 3, 0.085 / 3, 0.02 / 3]
    outputs = []
    for tick, value in enumerate(values):
        outputs.extend(drive_one(ex, tick, value))
        assert ex.monitor is not None and ex.monitor.signal == pytest.approx(signals[tick], abs=1e-6)
    kinds = [("hold" if isinstance(o, Hold) else "slow" if o.speed < 1 else "ok") for o in outputs]
    assert kinds == ["ok", "slow", "hold", "hold", "slow", "ok"]
    hold = outputs[2]
    assert isinstance(hold, Hold)
    assert hold.reason == "monitor: heads disagree by 4.2 cm over the last 3 chunks (hold above 3.5 cm)"
    assert hold_kind(hold.reason) == "monitor"


def drive_one(ex: ChunkExecutor, tick: int, value: float | None) -> list[Command | Hold]:
    now = tick * DT
    assert ex.add_chunk(chunk(tick, now, value), now) is None
    return [ex.tick(now + 1e-4, HOME)]


def test_chunks_without_consistency_do_not_count_and_each_episode_starts_afresh() -> None:
    ex = executor()
    outputs = [out for tick, value in enumerate([0.05, None, None, None]) for out in drive_one(ex, tick, value)]
    assert ex.monitor is not None and ex.monitor.chunks == 1 and ex.monitor.signal == pytest.approx(0.05)
    reason = "monitor: heads disagree by 5.0 cm over the last 1 chunk (hold above 3.5 cm)"
    assert [out.reason for out in outputs if isinstance(out, Hold)] == [reason] * 4
    ex.start_episode(1)
    assert ex.monitor.signal is None and ex.monitor.state == "ok"
    fresh = chunk(10, 1.0, None, episode=1)
    assert ex.add_chunk(fresh, 1.0) is None
    assert isinstance(ex.tick(1.0 + 1e-4, HOME), Command)
    # A server that reset without being asked (a chunk of a later epoch) starts a new episode too.
    assert ex.add_chunk(chunk(11, 1.1, 0.05, episode=1), 1.1) is None
    assert isinstance(ex.tick(1.1 + 1e-4, HOME), Hold)
    assert ex.add_chunk(chunk(12, 1.2, None, episode=2), 1.2) is None
    assert ex.monitor.signal is None and isinstance(ex.tick(1.2 + 1e-4, HOME), Command)


@pytest.mark.parametrize("mode", ["stream", "ensemble", "sync"])
def test_every_mode_holds_on_the_monitor_and_resumes(mode: str) -> None:
    ex = executor(mode, MonitorLimits(slow_above=0.02, hold_above=0.035, window=1, slow_factor=0.5))
    first = drive_one(ex, 0, 0.05)[0]
    assert isinstance(first, Hold) and hold_kind(first.reason) == "monitor"
    assert ex.wants_observation(DT)  # sync asks again at once: the held chunk will not run
    resumed = drive_one(ex, 1, 0.03)[0]
    assert isinstance(resumed, Command) and resumed.speed == 0.5


def test_a_disagreement_that_is_not_a_finite_distance_holds() -> None:
    ex = executor()
    for value in (math.nan, -0.01):
        ex.start_episode(ex.epoch + 1)
        broken = dataclasses.replace(chunk(0, 0.0, None, episode=ex.epoch).chunk, consistency=consistency(value))
        assert ex.add_chunk(ChunkArrival(broken, 0.0, ex.epoch), 0.0) is None
        out = ex.tick(1e-4, HOME)
        assert isinstance(out, Hold)
        assert out.reason == (
            "monitor: a chunk's heads disagree by no finite distance, over the last 1 chunk (hold above 3.5 cm)"
        )


# --- the runner with the mock robot ------------------------------------------------------------------------------


class ConsistencyStream:
    """The server's side in simulated time: each frame answered at once with targets ``speed_m`` a step along x
    (turning round every 5 frames, so the arm stays on the table) and the consistency ``disagreement(seq)``."""

    connected = True

    def __init__(self, disagreement: Callable[[int], float | None], speed_m: float = 0.06) -> None:
        self.disagreement = disagreement
        self.speed_m = speed_m
        self.episode = 0
        self.seq = 0
        self._answer: ChunkArrival | None = None

    def reset(self, instruction: str, episode: str | None = None, timeout_s: float = 5.0) -> int:
        self.episode += 1
        self._answer = None
        return self.episode

    def send(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> int:
        assert t is not None
        seq, self.seq = self.seq, self.seq + 1
        direction = 1.0 if (seq // 5) % 2 == 0 else -1.0
        targets = np.tile(np.asarray(state, np.float32), (8, 1))
        targets[:, 0] += direction * self.speed_m * np.arange(1, 9, dtype=np.float32)
        value = self.disagreement(seq)
        message = wire.Chunk(
            seq,
            t,
            self.episode,
            np.zeros((8, 7), np.float32),
            np.zeros((8, 6), np.float32),
            targets,
            wire.Timing(0.0, 0.0, 0.0, 0.0, 0.0),
            0,
            None if value is None else consistency(value),
        )
        self._answer = ChunkArrival(as_sent(message), t, self.episode)
        return seq

    def get_chunk(self, timeout_s: float | None = None) -> ChunkArrival | None:
        answer, self._answer = self._answer, None
        return answer


def test_the_runner_slows_holds_counts_and_logs_the_monitor_on_the_mock(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = RobotConfig.from_yaml(MOCK_CONFIG)
    assert config.adapter["advance_on_command"] is True
    robot = MockRobot(config, seed=4)
    clock = SimulatedClock(config.control_hz)
    robot.clock = clock.now
    # Every chunk lies 2 mm from its predecessor: the jump check (5 cm) never holds, and is drawn.
    limits = MonitorLimits(slow_above=0.02, hold_above=0.035, window=5, slow_factor=0.5, jump_above=0.05)
    executor = ChunkExecutor(config.control_hz, safety=Safety(config.safety), monitor=limits)

    # Frames 0-9 agree, 10-14 drift apart, 15-19 disagree badly, then the heads agree again.
    def disagreement(seq: int) -> float:
        return 0.004 if seq < 10 else 0.03 if seq < 15 else 0.08 if seq < 20 else 0.0

    rrd = tmp_path / "robot.rrd"
    records: list[TickRecord] = []
    # Simulated time runs faster than the logger drains: a queue for the whole episode.
    with ExecutionViz(RerunSink(mode="save", target=str(rrd)), "monitor-test", queue_size=1024) as viz:
        runner = EpisodeRunner(
            robot,
            ConsistencyStream(disagreement),
            executor,
            robot.instruction,
            viz,
            simulated=True,
            clock=clock,
            max_steps=40,
            on_tick=records.append,
            cameras={},
        )
        summary = runner.run()
    assert (viz.dropped, viz.errors) == (0, 0)

    kinds = ["hold" if isinstance(r.outcome, Hold) else "slow" if r.outcome.speed < 1 else "ok" for r in records]
    # Each tick's frame is answered before its command, so tick k sees frames k-4..k. The mean passes 2 cm at tick 13
    # ((0.4 + 4 x 3) / 5 = 2.48 cm; tick 12: 1.96 cm), 3.5 cm at tick 15 ((4 x 3 + 8) / 5 = 4.0 cm), is back below
    # it at tick 22 ((2 x 8 + 3 x 0) / 5 = 3.2 cm) and below 2 cm at tick 23 (1.6 cm).
    assert kinds == ["ok"] * 13 + ["slow"] * 2 + ["hold"] * 7 + ["slow"] + ["ok"] * 17
    holds = [r.outcome for r in records if isinstance(r.outcome, Hold)]
    assert holds[0].reason == "monitor: heads disagree by 4.0 cm over the last 5 chunks (hold above 3.5 cm)"
    assert holds[-1].reason == "monitor: heads disagree by 4.8 cm over the last 5 chunks (hold above 3.5 cm)"
    assert summary.holds == 1 and summary.hold_reasons == {"monitor": 1}
    assert summary.slow_ticks == 3 and summary.hold_ticks == 7
    assert "slow_ticks=3" in summary.line() and "hold_reasons=[monitor x1]" in summary.line()

    # Speed: a command the clamp shortened moves its 4 cm at full speed, 2 cm slowed; none moves further.
    previous, clamped = None, {1.0: 0, 0.5: 0}
    for record in records:
        out = record.outcome
        if isinstance(out, Command) and previous is not None:
            step = step_of(previous, out.pose)[0]
            assert step <= 0.04 * out.speed + 1e-9
            if any(event.rule == "step_translation" for event in out.events):
                assert step == pytest.approx(0.04 * out.speed, abs=1e-9)
                clamped[out.speed] += 1
        previous = out.pose if isinstance(out, Command) else None
    assert clamped[1.0] >= 20 and clamped[0.5] == 2  # the slowed command after the hold starts from the arm's pose

    # Rerun: the signal beside its thresholds, and the state as a level, when they change.
    signal = rows(rrd, "/monitor/position_mean_m", "Scalars:scalars", index="tick")
    assert signal[12] == [pytest.approx(0.0196)] and signal[15] == [pytest.approx(0.04)]
    assert rows(rrd, "/monitor/hold_above_m", "Scalars:scalars", index="tick")[15] == [pytest.approx(0.035)]
    assert rows(rrd, "/monitor/previous_m", "Scalars:scalars", index="tick")[15] == [pytest.approx(0.002)]
    assert rows(rrd, "/monitor/jump_above_m", "Scalars:scalars", index="tick")[15] == [pytest.approx(0.05)]
    state = rows(rrd, "/monitor/state", "Scalars:scalars", index="tick")
    assert [state[tick] for tick in (0, 13, 15, 22, 23)] == [[0.0], [1.0], [2.0], [1.0], [0.0]]
    events = rows(rrd, "/events/monitor", "TextLog:text", index="tick")
    assert events == {13: ["monitor: slow"], 15: ["monitor: hold"], 22: ["monitor: slow"], 23: ["monitor: ok"]}

    # An episode that ends with the heads apart, then one whose chunks carry no consistency: it starts with no signal
    # (not the last episode's), so the arm runs at full speed throughout; the runner says once that none came.
    for seed, value, steps in [(5, 0.08, 3), (6, None, 10)]:
        robot.reset(seed=seed)  # on the same clock: the executor's tick times run on from the last episode's
        stream = ConsistencyStream(lambda seq, value=value: value)
        with caplog.at_level(logging.WARNING, logger="oasis_client.runner"):
            caplog.clear()
            summary = EpisodeRunner(
                robot, stream, executor, robot.instruction, simulated=True, clock=clock, max_steps=steps, cameras={}
            ).run()
        assert executor.monitor is not None and executor.monitor.state == ("hold" if value else "ok")
    assert summary.holds == 0 and summary.slow_ticks == 0 and summary.commands == 10
    assert executor.monitor is not None and executor.monitor.signal is None
    warnings = [r.getMessage() for r in caplog.records if r.getMessage().startswith("monitor:")]
    assert len(warnings) == 1 and "carries no consistency" in warnings[0]


# --- the jump check -----------------------------------------------------------------------------------------------


def test_a_chunk_that_jumps_from_its_predecessor_holds_until_one_stays_near_it() -> None:
    ex = executor(monitor=dataclasses.replace(LIMITS, jump_above=0.03))
    # The heads agree throughout (1 cm, below slow_above): only the jumps decide.
    jumps = [None, 0.01, 0.045, 0.02, 0.2]
    outputs: list[Command | Hold] = []
    for tick, jump in enumerate(jumps):
        now = tick * DT
        assert ex.add_chunk(chunk(tick, now, 0.01, jump=jump), now) is None
        outputs.append(ex.tick(now + 1e-4, HOME))
    kinds = ["hold" if isinstance(o, Hold) else "ok" for o in outputs]
    assert kinds == ["ok", "ok", "hold", "ok", "hold"]
    jumped, again = outputs[2], outputs[4]
    assert isinstance(jumped, Hold) and isinstance(again, Hold)
    assert jumped.reason == "monitor: the chunk jumped 4.5 cm from the previous one (hold above 3.0 cm)"
    assert again.reason == "monitor: the chunk jumped 20.0 cm from the previous one (hold above 3.0 cm)"
    assert hold_kind(jumped.reason) == "monitor"
    # Without a jump check the same chunks never hold.
    plain = executor()
    for tick, jump in enumerate(jumps):
        assert plain.add_chunk(chunk(tick, tick * DT, 0.01, jump=jump), tick * DT) is None
        assert isinstance(plain.tick(tick * DT + 1e-4, HOME), Command)


def test_jump_above_is_resolved_from_the_hello_and_its_absence_only_turns_the_jump_check_off() -> None:
    config = RobotConfig.from_yaml(MOCK_CONFIG).monitor
    model = hello({"name": "oasis-tiny", "monitor": {**CALIBRATION, "jump_above": 0.041}}).model
    limits, warning = resolve_monitor(config, model)
    assert warning is None and limits == MonitorLimits(0.018, 0.042, 5, 0.5, "the checkpoint's calibration", 0.041)
    assert "hold on a chunk that jumps 4.1 cm" in limits.describe()
    for block, problem in [
        (CALIBRATION, "its calibration has no jump_above (calibrated before it was measured: calibrate again)"),
        (
            {**CALIBRATION, "jump_above": -1},
            "the server's model.monitor.jump_above is -1, not a positive number of metres",
        ),
    ]:
        limits, warning = resolve_monitor(config, hello({"name": "oasis-tiny", "monitor": block}).model)
        assert limits == MonitorLimits(0.018, 0.042, 5, 0.5, "the checkpoint's calibration")  # the heads still count
        assert (
            warning == f"monitor: jump check off: the robot config takes jump_above from the checkpoint but {problem}"
        )
    own = dataclasses.replace(config, jump_above=0.05)
    assert resolve_monitor(own, model)[0] == MonitorLimits(0.018, 0.042, 5, 0.5, "the checkpoint's calibration", 0.05)
    with pytest.raises(ValueError, match="^monitor: need jump_above > 0"):
        MonitorLimits(0.01, 0.02, 5, 0.5, jump_above=0.0)
