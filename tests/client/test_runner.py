"""EpisodeRunner: pacing, chunk feeding, edge-triggered holds, link loss, and a real server killed mid-episode."""

from __future__ import annotations

import contextlib
import io
import logging
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from camera_faults import FAULTS, NO_FAULT, FaultyCamera
from conftest import free_port

from oasis_client import cameras, wire
from oasis_client.cameras import decode_jpeg
from oasis_client.clock import Pacer
from oasis_client.executor import ChunkArrival, ChunkExecutor, Command, Hold
from oasis_client.report import EpisodeSummary, StatusLine, hold_kind
from oasis_client.robots.base import FrameSource, RobotConfig, RobotObservation
from oasis_client.runner import EpisodeRunner, ServerUnavailable, TickRecord
from oasis_client.safety import Safety
from oasis_client.se3 import matrix_to_pose
from oasis_client.sim.robot import MockRobot
from oasis_client.streaming import StreamClient
from oasis_client.viz import ExecutionViz, RerunSink

REPO = Path(__file__).resolve().parents[2]
MOCK_CONFIG = REPO / "configs" / "robot" / "mock.yaml"
SERVER_CAMERAS = {"third_person": "cam_high", "wrist": "cam_wrist"}  # the tiny checkpoint's names <- the mock's
DEADLINE_S = 30.0


def mock_config(**adapter: Any) -> RobotConfig:
    config = RobotConfig.from_yaml(MOCK_CONFIG)
    config.adapter.update(advance_on_command=False, **adapter)  # the runner steps the sim in real time
    return config


class RecordingMock(MockRobot):
    """The mock robot, noting every command and hold it receives (client monotonic time)."""

    def __init__(self, config: RobotConfig, seed: int = 0, cameras: Mapping[str, FrameSource] | None = None) -> None:
        self.calls: list[tuple[float, str, str]] = []  # (time, "target" | "hold", reason)
        super().__init__(config, seed, cameras=cameras)

    def send_target(self, pose: np.ndarray, gripper: float) -> None:
        self.calls.append((time.monotonic(), "target", ""))
        super().send_target(pose, gripper)

    def hold(self, reason: str) -> None:
        self.calls.append((time.monotonic(), "hold", reason))
        super().hold(reason)


class TickLog:
    """Collects the runner's tick records; tests wait on it with a bounded deadline."""

    def __init__(self) -> None:
        self.records: list[TickRecord] = []
        self.cond = threading.Condition()

    def __call__(self, record: TickRecord) -> None:
        with self.cond:
            self.records.append(record)
            self.cond.notify_all()

    def wait_for(
        self, predicate: Callable[[list[TickRecord]], bool], what: str, timeout_s: float = DEADLINE_S
    ) -> list[TickRecord]:
        with self.cond:
            assert self.cond.wait_for(lambda: predicate(self.records), timeout_s), f"never saw {what}"
            return list(self.records)

    def snapshot(self) -> list[TickRecord]:
        with self.cond:
            return list(self.records)


def commands(records: list[TickRecord]) -> list[TickRecord]:
    return [r for r in records if isinstance(r.outcome, Command)]


class ScriptedStream:
    """A stand-in connection: answers each frame at once with ``policy(state)`` targets; the link can be cut."""

    def __init__(self, policy: Callable[[np.ndarray], np.ndarray]) -> None:
        self.policy = policy
        self.connected = True
        self.episode = 0
        self.instructions: list[str] = []
        self.frames: list[tuple[int, float, Mapping[str, wire.Image], np.ndarray]] = []
        self._pending: ChunkArrival | None = None
        self._lock = threading.Lock()

    def reset(self, instruction: str, episode: str | None = None, timeout_s: float = 5.0) -> int:
        self.episode += 1
        self.instructions.append(instruction)
        return self.episode

    def send(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> int | None:
        if not self.connected:
            return None
        assert t is not None
        with self._lock:
            seq = len(self.frames) + 1
            self.frames.append((seq, t, images, np.asarray(state)))
            zeros = np.zeros((8, 7), np.float32)
            timing = wire.Timing(0.0, 0.0, 0.0, 0.0, 0.0)
            msg = wire.Chunk(seq, t, 1, zeros, np.zeros((8, 6), np.float32), self.policy(np.asarray(state)), timing, 0)
            self._pending = ChunkArrival(msg, time.monotonic(), self.episode)
        return seq

    def get_chunk(self, timeout_s: float | None = None) -> ChunkArrival | None:
        with self._lock:
            if not self.connected:
                return None
            arrival, self._pending = self._pending, None
            return arrival


def drift_x(step_m: float = 0.004) -> Callable[[np.ndarray], np.ndarray]:
    """A policy moving the end-effector along +x by ``step_m`` per chunk step, from the frame's state."""

    def policy(state: np.ndarray) -> np.ndarray:
        targets = np.tile(state.astype(np.float32), (8, 1))
        targets[:, 0] += step_m * np.arange(1, 9, dtype=np.float32)
        return targets

    return policy


@contextlib.contextmanager
def running(runner: EpisodeRunner) -> Iterator[dict[str, Any]]:
    """Run the episode on a thread; stop and join it on exit. Yields {"summary": ...} once it has ended."""
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["summary"] = runner.run()
        except BaseException as e:  # surfaced to the test below
            result["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    try:
        yield result
    finally:
        runner.stop()
        thread.join(DEADLINE_S)
        assert not thread.is_alive(), "the runner did not stop"
        if "error" in result:
            raise result["error"]


def make_runner(robot: MockRobot, client: Any, mode: str = "stream", **kwargs: Any) -> EpisodeRunner:
    executor = ChunkExecutor(robot.config.control_hz, mode, safety=Safety(robot.config.safety))
    kwargs.setdefault("cameras", SERVER_CAMERAS)
    return EpisodeRunner(robot, client, executor, robot.instruction, simulated=True, **kwargs)


# --- pure pieces --------------------------------------------------------------------------------------------


def busy_wait(seconds: float) -> None:
    """Stands for tick work that overruns (compute, not synchronisation)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


def test_pacer_keeps_the_average_rate_through_a_hiccup_and_reanchors_after_a_stall() -> None:
    hz = 20.0
    pacer = Pacer(hz)
    times = []
    for i in range(20):
        times.append(pacer.wait())
        if i == 5:
            busy_wait(1.5 / hz)  # a hiccup of one and a half periods: the next tick fires at once, then on time
    assert times[-1] - times[0] == pytest.approx(19 / hz, rel=0.05)
    assert pacer.late == 0

    busy_wait(4.0 / hz)  # a stall of four periods: those slots are skipped, not fired back to back
    after = [pacer.wait() for _ in range(20)]
    assert pacer.late == 1
    # A fresh schedule from the first tick after the stall (catching up would have squeezed 4 slots into it).
    assert after[-1] - after[0] == pytest.approx(19 / hz, rel=0.05)


def test_hold_kind_strips_numbers_and_details() -> None:
    assert hold_kind("watchdog: no fresh chunk for 512 ms (limit 500 ms)") == "watchdog"
    assert hold_kind("link lost: connection closed (no fresh chunk since)") == "link lost"
    assert hold_kind("rejected chunk seq 12: targets contains NaN/inf") == "rejected chunk seq N"
    assert hold_kind("waiting for the first chunk") == "waiting for the first chunk"
    assert hold_kind("camera cam_high: no frame for 0.25 s (limit 0.10 s)") == "camera cam_high"


class FakeTerminal:
    def __init__(self) -> None:
        self.text = ""

    def write(self, text: str) -> int:
        self.text += text
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return True


def test_status_line_rewrites_in_place_on_a_terminal_and_prints_lines_otherwise() -> None:
    terminal = FakeTerminal()
    live = StatusLine(terminal, interval_s=1.0)  # a terminal: interactive from isatty()
    live.update(0.0, "a long first status")
    live.update(0.5, "skipped: too soon")
    live.update(1.0, "short")
    live.finish()
    assert terminal.text == "\ra long first status\rshort              \n"

    plain = FakeTerminal()
    lines = StatusLine(plain, interactive=False, interval_s=1.0)
    for now in (0.0, 0.2, 1.1, 2.0, 2.2):
        lines.update(now, f"t={now}")
    assert plain.text.splitlines() == ["t=0.0", "t=1.1", "t=2.2"]


# --- the loop with a stand-in connection ---------------------------------------------------------------------


def test_runner_feeds_chunks_commands_every_tick_and_sends_mapped_frames() -> None:
    robot = RecordingMock(mock_config(), seed=1)
    stream = ScriptedStream(drift_x())
    start_x = robot.get_observation(render=False).pose[0, 3]
    summary = make_runner(robot, stream, max_steps=30).run()

    assert summary.stopped == "step limit" and summary.steps == 30
    assert summary.commands == 29 and summary.hold_ticks == 1  # the first tick has no chunk yet
    assert summary.holds == 0 and summary.chunks == 29
    assert summary.rate_hz == pytest.approx(robot.config.control_hz, rel=0.05)
    assert stream.instructions == [robot.instruction]
    seq, t, images, state = stream.frames[-1]
    assert set(images) == {"third_person", "wrist"}
    assert (
        images["third_person"].shape == (112, 112, 3) and images["third_person"].dtype == np.uint8
    )  # the mock renders 112 px
    assert state.dtype == np.float32 and state.shape == (7,)
    # The arm really moved along +x (the sim ran in real time under the commands), and ended holding.
    assert robot.get_observation(render=False).pose[0, 3] > start_x + 0.05
    assert robot.calls[-1][1] == "hold" and "episode ended" in robot.calls[-1][2]
    assert "success=" in summary.line() and "steps=30" in summary.line()


def test_summary_reports_how_far_the_arm_is_from_each_target_a_tick_later() -> None:
    robot = RecordingMock(mock_config(), seed=1)
    records: list[TickRecord] = []
    # 4 mm a step at 10 Hz: the mock (0.5 m/s cap) reaches each target within its tick.
    summary = make_runner(robot, ScriptedStream(drift_x()), max_steps=30, on_tick=records.append).run()
    followed = sum(isinstance(r.outcome, Command) for r in records[:-1])
    assert followed == 28 and len(summary.tracking_mm) == followed  # the first tick holds, the last is not followed
    mean, p95, peak = summary.tracking_stats_mm()
    assert 0.0 <= mean <= p95 <= peak < 1.0
    assert f"tracking_mean_mm={mean:.1f} tracking_p95_mm={p95:.1f} tracking_max_mm={peak:.1f}" in summary.line()


def test_jpeg_frames_decode_to_the_camera_images() -> None:
    robot = RecordingMock(mock_config(), seed=2)
    stream = ScriptedStream(drift_x())
    make_runner(robot, stream, max_steps=3, jpeg_quality=90).run()
    _, _, images, _ = stream.frames[-1]
    assert all(isinstance(image, wire.Jpeg) for image in images.values())
    decoded = decode_jpeg(images["wrist"].data)
    rendered = robot.render("cam_wrist")
    assert decoded.shape == rendered.shape
    assert np.abs(decoded.astype(int) - rendered.astype(int)).mean() < 8  # lossy, but the same picture


def test_sync_mode_asks_once_per_chunk() -> None:
    robot = RecordingMock(mock_config(), seed=3)
    stream = ScriptedStream(drift_x())
    summary = make_runner(robot, stream, mode="sync", max_steps=40).run()
    # Each chunk runs its 8 steps (plus one settling tick) before the next frame goes out.
    assert 3 <= summary.frames_sent <= 6
    assert summary.chunks == summary.frames_sent or summary.chunks == summary.frames_sent - 1
    assert summary.commands >= 30


def test_link_loss_holds_once_sends_no_command_and_resumes_on_restore() -> None:
    robot = RecordingMock(mock_config(episode_steps=10_000), seed=4)
    stream = ScriptedStream(drift_x(0.001))
    ticks = TickLog()
    runner = make_runner(robot, stream, max_steps=2000, on_tick=ticks)
    with running(runner):
        ticks.wait_for(lambda rs: len(commands(rs)) >= 10, "10 commands")
        stream.connected = False
        cut = ticks.wait_for(lambda rs: any(not r.connected for r in rs), "the cut link")
        first_down = next(r for r in cut if not r.connected)
        ticks.wait_for(lambda rs: sum(not r.connected for r in rs) >= 6, "6 ticks without a link")
        calls_before_restore = list(robot.calls)
        stream.connected = True
        restored = ticks.wait_for(
            lambda rs: any(r.connected and isinstance(r.outcome, Command) and r.index > first_down.index for r in rs),
            "a command after the link came back",
        )
    down = [r for r in restored if not r.connected]
    assert isinstance(first_down.outcome, Hold) and first_down.outcome.reason.startswith("link lost")
    assert all(isinstance(r.outcome, Hold) for r in down)
    # Edge-triggered: one hold call when the arm stopped, and no target while the link was down.
    during = [c for c in calls_before_restore if c[0] >= first_down.time - 1e-3]
    assert [kind for _, kind, _ in during] == ["hold"]
    assert during[0][2].startswith("link lost")
    assert runner.summary.holds == 1 and runner.summary.hold_reasons == {"link lost": 1}


def test_a_link_lost_in_one_episode_does_not_hold_the_next_once_its_reset_is_acked() -> None:
    robot = RecordingMock(mock_config(), seed=4)
    stream = ScriptedStream(drift_x(0.001))
    cut = make_runner(robot, stream, max_steps=20, on_tick=lambda r: setattr(stream, "connected", r.index < 10))
    first = cut.run()
    assert first.holds == 1 and first.hold_reasons == {"link lost": 1}  # the episode ended with the link down
    stream.connected = True  # back before the next episode's reset (the CLI shares one executor across episodes)
    after = EpisodeRunner(
        robot, stream, cut.executor, robot.instruction, simulated=True, cameras=SERVER_CAMERAS, max_steps=20, episode=2
    ).run()
    assert after.commands == 19 and after.holds == 0  # only the first tick waits for its chunk


def test_a_server_that_stays_down_as_the_episode_starts_ends_it_saying_so() -> None:
    port = free_port()  # nothing listens there
    robot = RecordingMock(mock_config(), seed=5)
    stream = StreamClient(f"ws://127.0.0.1:{port}", backoff_initial_s=0.05, backoff_max_s=0.25).start()
    ticks = TickLog()
    try:
        with pytest.raises(ServerUnavailable) as raised:
            make_runner(robot, stream, max_steps=20, on_tick=ticks, server_wait_s=1.0).run()
    finally:
        stream.close()
    assert re.fullmatch(
        rf"episode 1: reset not acknowledged within 1\.0 s: not connected to ws://127\.0\.0\.1:{port}/v1/stream "
        r"\(last attempt: ConnectionRefusedError: .*\)",
        str(raised.value),
    ), raised.value
    assert robot.calls == [] and ticks.snapshot() == []  # the arm was never commanded, the loop never ticked


def test_a_nan_chunk_holds_the_arm_and_says_why() -> None:
    robot = RecordingMock(mock_config(), seed=7)
    good = drift_x(0.001)
    frames = 0

    def turns_bad(state: np.ndarray) -> np.ndarray:
        nonlocal frames
        frames += 1
        targets = good(state)
        if frames > 10:
            targets[3, 1] = np.nan  # the policy blew up
        return targets

    ticks = TickLog()
    summary = make_runner(robot, ScriptedStream(turns_bad), max_steps=25, on_tick=ticks).run()
    records = ticks.snapshot()
    bad_from = next(i for i, r in enumerate(records) if isinstance(r.outcome, Hold) and r.index > 5)
    assert all(isinstance(r.outcome, Hold) for r in records[bad_from:])
    reason = records[bad_from].outcome.reason
    assert reason.startswith("rejected chunk seq 11: targets contains NaN/inf"), reason
    assert summary.holds == 1 and summary.hold_reasons == {"rejected chunk seq N": 1}
    stopped_at = records[bad_from].time
    assert [kind for t, kind, _ in robot.calls if t >= stopped_at - 1e-3] == ["hold", "hold"]  # then the episode end


def test_ctrl_c_holds_the_robot_and_ends_the_episode_as_interrupted() -> None:
    robot = RecordingMock(mock_config(), seed=5)

    def interrupt(record: TickRecord) -> None:
        if record.index == 8:
            raise KeyboardInterrupt

    summary = make_runner(robot, ScriptedStream(drift_x()), max_steps=100, on_tick=interrupt).run()
    assert summary.stopped == "interrupted" and summary.steps == 9  # interrupted during tick index 8
    assert robot.calls[-1][1:] == ("hold", "operator interrupt (Ctrl-C)")


def test_mock_success_ends_the_episode_and_is_reported() -> None:
    robot = RecordingMock(mock_config(), seed=0)
    robot.reset(task="push", seed=0)  # the scripted expert finishes this one in 40 ticks

    def expert(state: np.ndarray) -> np.ndarray:
        # The stand-in "policy" is the mock's scripted expert, one step per frame.
        obs = RobotObservation({}, robot.get_observation(render=False).pose, float(state[6]), 0.0)
        target, gripper = robot.expert_target(obs)
        row = np.concatenate([matrix_to_pose(target), [gripper]]).astype(np.float32)
        return np.tile(row, (8, 1))

    summary = make_runner(robot, ScriptedStream(expert), max_steps=200).run()
    assert summary.success is True and summary.stopped == "success"
    assert summary.steps < 200
    assert "success=yes" in summary.line(episodes=1)


# --- a real server, down as an episode starts, then up on its port -------------------------------------------


class LogWatch(logging.Handler):
    """The messages of a logger, for waiting on with a bounded deadline."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.messages: list[str] = []
        self.cond = threading.Condition()

    def emit(self, record: logging.LogRecord) -> None:
        with self.cond:
            self.messages.append(record.getMessage())
            self.cond.notify_all()

    def wait_for(self, pattern: str, timeout_s: float = DEADLINE_S) -> str:
        with self.cond:
            assert self.cond.wait_for(lambda: any(re.search(pattern, m) for m in self.messages), timeout_s), (
                f"never logged {pattern!r}: {self.messages}"
            )
            return next(m for m in self.messages if re.search(pattern, m))


@contextlib.contextmanager
def watching(logger_name: str) -> Iterator[LogWatch]:
    logger, watch = logging.getLogger(logger_name), LogWatch()
    level = logger.level
    logger.setLevel(logging.INFO)
    logger.addHandler(watch)
    try:
        yield watch
    finally:
        logger.removeHandler(watch)
        logger.setLevel(level)


def test_a_server_down_as_the_episode_starts_is_waited_for_with_the_arm_still(
    served: Any, tiny_checkpoint: Path
) -> None:
    port = free_port()  # the server is not up yet: the client keeps trying its port
    robot = RecordingMock(mock_config(), seed=6)
    ticks = TickLog()
    stream = StreamClient(f"ws://127.0.0.1:{port}", backoff_initial_s=0.05, backoff_max_s=0.25).start()
    try:
        # Starting oasis-serve takes long on a busy machine (up to the fixture's 120 s): the wait outlasts it.
        runner = make_runner(robot, stream, max_steps=30, on_tick=ticks, server_wait_s=300.0)
        with watching("oasis_client.runner") as log, running(runner) as result:
            log.wait_for(r"^episode 1: the server is down: the arm holds while the client reconnects")
            assert robot.calls == [] and ticks.snapshot() == []
            started_at = time.monotonic()
            with served(tiny_checkpoint, "--port", str(port)):
                ticks.wait_for(lambda rs: len(rs) >= 30, "the whole episode")
                log.wait_for(r"^episode 1: the server is back after [\d.]+ s")
                summary = runner.summary
    finally:
        stream.close()
    assert "error" not in result
    # Nothing reached the arm while the server was down; the episode ran once it was up.
    assert all(t > started_at for t, _, _ in robot.calls)
    assert summary.commands >= 20 and summary.chunks >= 5
    assert stream.stats().connects == 1


# --- a real server, killed mid-episode and brought back on the same port ---------------------------------------


def test_server_killed_mid_episode_holds_within_the_watchdog_and_resumes_when_it_returns(
    served: Any, tiny_checkpoint: Path
) -> None:
    config = mock_config(episode_steps=100_000)
    robot = RecordingMock(config, seed=6)
    hz, watchdog_s = config.control_hz, config.safety.watchdog_s
    ticks = TickLog()
    with served(tiny_checkpoint) as first:
        port = first.port
        stream = StreamClient(f"ws://127.0.0.1:{port}", backoff_initial_s=0.05, backoff_max_s=0.25).start()
        try:
            stream.wait_connected(DEADLINE_S)
            runner = make_runner(robot, stream, max_steps=100_000, on_tick=ticks)
            with running(runner):
                ticks.wait_for(lambda rs: len(commands(rs)) >= 10, "10 commands from the first server")
                seen = len(ticks.snapshot())
                ticks.wait_for(lambda rs: any(r.accepted for r in rs[seen:]), "a fresh chunk")
                killed_at = time.monotonic()
                first.stop(signal.SIGKILL)
                ticks.wait_for(lambda rs: any(isinstance(r.outcome, Hold) and r.time > killed_at for r in rs), "a hold")
                with served(tiny_checkpoint, "--port", str(port)) as second:
                    assert second.port == port
                    back_at = time.monotonic()
                    records = ticks.wait_for(
                        lambda rs: any(r.accepted and r.time > back_at for r in rs), "a chunk from the second server"
                    )
                    resumed = ticks.wait_for(
                        lambda rs: any(isinstance(r.outcome, Command) and r.time > back_at for r in rs),
                        "a command after the restart",
                    )
            stats = stream.stats()
        finally:
            stream.close()

    last_chunk = max((r for r in records if r.accepted and r.time < back_at), key=lambda r: r.time)
    hold = next(r for r in records if r.time > last_chunk.time and isinstance(r.outcome, Hold))
    assert isinstance(hold.outcome, Hold)
    assert re.match(r"(link lost|chunk past horizon|watchdog)", hold.outcome.reason), hold.outcome.reason
    held_after_s = hold.time - last_chunk.time
    assert held_after_s <= watchdog_s + 1.0 / hz, f"held {held_after_s * 1000:.0f} ms after the last chunk"

    # Nothing was commanded from the hold until a chunk of the second server arrived.
    first_new = min((r for r in records if r.accepted and r.time > back_at), key=lambda r: r.time)
    between = [r for r in records if hold.time <= r.time < first_new.time]
    assert between and all(isinstance(r.outcome, Hold) for r in between)
    targets = [t for t, kind, _ in robot.calls if kind == "target" and hold.time <= t < first_new.time]
    assert targets == []
    assert any(isinstance(r.outcome, Command) and r.time >= first_new.time for r in resumed)
    assert stats.connects >= 2  # reconnected to the second server
    print(
        f"\nkill test: hold {held_after_s * 1000:.0f} ms after the last chunk ({hold.outcome.reason!r}); "
        f"held {len(between)} ticks; resumed {first_new.time - back_at:.2f} s after the server was ready"
    )


# --- a camera that stops delivering (the Franka run of issue 22: 149 commands from frames up to 7.9 s old) -------


@dataclass
class CameraFaultRun:
    """An episode whose camera failed once the arm moved, and came back."""

    records: list[TickRecord]
    poses: list[np.ndarray]  # the measured pose after each record's tick
    hold: int  # records[hold]: the first camera hold
    cleared: int  # records[cleared:] ticked after the fault was cleared
    fresh_at: float  # capture time of the camera's last frame before the fault
    summary: EpisodeSummary
    status: str  # every status line of the run


def is_camera_hold(record: TickRecord, camera: str = "cam_high") -> bool:
    return isinstance(record.outcome, Hold) and record.outcome.reason.startswith(f"camera {camera}: no frame for")


def run_camera_fault(
    make: Callable[[Callable[[TickRecord], None], StatusLine], EpisodeRunner],
    camera: FaultyCamera,
    fault: str,
    measure: Callable[[], np.ndarray],
    held_ticks: int = 10,
) -> CameraFaultRun:
    """Run ``make(on_tick, status)``'s episode: 10 commands, then ``fault`` on ``camera`` until the arm has held
    ``held_ticks`` ticks, then the camera delivers again until 3 more commands went out."""
    ticks = TickLog()
    poses: list[np.ndarray] = []
    lines = io.StringIO()

    def on_tick(record: TickRecord) -> None:
        poses.append(measure())  # on the runner's thread, between ticks
        ticks(record)

    runner = make(on_tick, StatusLine(lines, interactive=False, interval_s=0.0))
    with running(runner):
        ticks.wait_for(lambda rs: len(commands(rs)) >= 10, "10 commands")
        camera.set_fault(**FAULTS[fault])
        seen = ticks.wait_for(lambda rs: any(map(is_camera_hold, rs)), "a camera hold")
        hold = next(i for i, r in enumerate(seen) if is_camera_hold(r))
        ticks.wait_for(lambda rs: len(rs) > hold + held_ticks, f"{held_ticks} ticks after the hold")
        fresh_at = camera.fresh_at
        camera.set_fault(**NO_FAULT)
        cleared = len(ticks.snapshot())
        ticks.wait_for(lambda rs: len(commands(rs[cleared:])) >= 3, "3 commands after the camera came back")
    assert fresh_at is not None
    return CameraFaultRun(ticks.snapshot(), list(poses), hold, cleared, fresh_at, runner.summary, lines.getvalue())


def check_camera_fault(run: CameraFaultRun, max_frame_age_s: float, hz: float) -> float:
    """The arm held within the limit plus a tick of the last fresh frame, sent no command and no frame while the
    camera was out, and resumed only on a chunk of a frame seen after it came back. Returns the largest distance
    the measured pose went from where it was at the hold, while held (m)."""
    hold = run.records[run.hold]
    assert isinstance(hold.outcome, Hold)
    held_after_s = hold.time - run.fresh_at
    assert held_after_s <= max_frame_age_s + 1.0 / hz, f"held {held_after_s * 1e3:.0f} ms after the last fresh frame"
    before = run.records[: run.hold]
    assert len(commands(before)) >= 10 and isinstance(before[-1].outcome, Command)  # it was moving until then
    held = run.records[run.hold : run.cleared]
    assert len(held) > 10 and all(map(is_camera_hold, held)), [r.outcome for r in held if not is_camera_hold(r)]
    assert all(r.sent_seq is None for r in held), "a frame past the age limit was sent to the policy"
    last_stale = max(r.time for r in run.records if is_camera_hold(r))
    # (A chunk taken in the hold's own tick was dropped by that hold.)
    after = [chunk for r in run.records[run.hold + 1 :] for chunk in r.accepted]
    assert after and all(chunk.t > last_stale for chunk in after), "a chunk of a frame from before the hold ran"
    assert run.summary.holds == 1 and run.summary.hold_reasons == {"camera cam_high": 1}
    assert "HOLD (camera cam_high)" in run.status and "frame age" in run.status
    return max(float(np.linalg.norm(p[:3, 3] - run.poses[run.hold][:3, 3])) for p in run.poses[run.hold : run.cleared])


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_camera_that_stops_delivering_holds_the_mock_still_until_it_is_back(
    fault: str, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from test_viz import rows

    monkeypatch.setattr(cameras, "REOPEN_BACKOFF_S", 0.05)  # the dead camera comes back within the test
    config = mock_config(episode_steps=100_000)
    camera = FaultyCamera(112, 112, reconnect=True)
    robot = RecordingMock(config, seed=8, cameras={"cam_high": camera})
    recording = tmp_path / "robot.rrd"
    with camera, ExecutionViz(RerunSink(mode="save", target=str(recording)), "camera-fault") as viz:
        camera.wait_for_frame(DEADLINE_S)
        run = run_camera_fault(
            lambda on_tick, status: make_runner(
                robot, ScriptedStream(drift_x(0.002)), max_steps=100_000, on_tick=on_tick, status=status, viz=viz
            ),
            camera,
            fault,
            measure=lambda: robot.get_observation(render=False).pose,
        )
    hold_events = rows(recording, "/events/hold", "TextLog:text", index="tick")
    assert hold_events[run.hold][0].startswith("hold: camera cam_high: no frame for"), hold_events
    moved = check_camera_fault(run, config.safety.max_frame_age_s, config.control_hz)
    assert moved == 0.0  # the mock holds exactly
    held_from = run.records[run.hold].time
    held_to = run.records[run.cleared - 1].time
    assert [kind for t, kind, _ in robot.calls if held_from - 1e-3 <= t <= held_to] == ["hold"]  # once, no target
    holds_logged = [r for r in caplog.records if r.name == "oasis_client.runner" and "camera cam_high" in r.message]
    assert len(holds_logged) == 1, [r.message for r in holds_logged]
    lost = [r for r in caplog.records if r.name == "oasis_client.cameras" and r.levelno >= logging.ERROR]
    if fault == "die":  # reported once, reopened while the arm held
        assert len(lost) == 1 and "stopped delivering frames" in lost[0].message and "reopening" in lost[0].message
        assert camera.opens >= 2
    else:
        assert lost == []  # a hung or late driver reports nothing itself: the frame age is what tells


def test_a_camera_the_policy_is_not_sent_holds_nothing() -> None:
    camera = FaultyCamera(112, 112)
    robot = RecordingMock(mock_config(), seed=9, cameras={"cam_high": camera})
    with camera:
        camera.wait_for_frame(DEADLINE_S)
        camera.set_fault(dead=True)  # gone for the whole episode, but the model only takes the wrist camera
        summary = make_runner(robot, ScriptedStream(drift_x()), max_steps=20, cameras={"wrist": "cam_wrist"}).run()
    assert summary.commands == 19 and summary.holds == 0
