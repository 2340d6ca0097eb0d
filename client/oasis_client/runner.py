"""EpisodeRunner: the robot-side control loop that runs one episode against a policy stream at ``control_hz``.

One tick, in this order: (simulated robots only) advance the sim by the real elapsed time; read the state; hand
fresh chunks to the executor; ``executor.tick``; send the command or hold; then, when the executor wants one,
capture the images and send the frame. Commanding before rendering keeps the image cost off the command path.

The same loop runs in a simulation's own time (:class:`SimulatedClock`: the closed-loop evaluation, the mock's
baselines and its demonstration recorder, each with an in-process policy behind the stream interface, see
:mod:`oasis_client.sim.episodes`). There the robot advances one period on each command or hold, inference takes no
time, so the tick's frame is sent and answered before its command, and every held tick is sent to the robot.

Holds are edge-triggered: the robot's ``hold`` is called when the arm stops (not on every held tick), and the
reason is logged then. The executor holds on camera frames older than ``safety.max_frame_age_s`` as well, and such
a frame is never sent. With the consistency monitor on, its signal and state (ok / slow / hold) go to Rerun when
they change, and the commands it slowed are counted (``slow_ticks``). The loop is paced against absolute deadlines
(sleep until about a millisecond before, then spin), so the average rate is exact however the per-tick work jitters.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np

from oasis_client import se3, wire
from oasis_client.clock import Clock, Pacer, SimulatedClock
from oasis_client.executor import ChunkArrival, ChunkExecutor, Command, Hold
from oasis_client.operator import KEY_HINT, Operator
from oasis_client.report import EpisodeSummary, StatusLine, hold_kind
from oasis_client.robots.base import Robot, RobotObservation
from oasis_client.viz import ExecutionViz

log = logging.getLogger("oasis_client.runner")


class ServerUnavailable(TimeoutError):
    """The episode could not start: the server did not acknowledge its reset within ``server_wait_s``."""


class PolicyStream(Protocol):
    """What the runner needs of a connection (:class:`~oasis_client.streaming.StreamClient` is one)."""

    @property
    def connected(self) -> bool: ...

    def reset(self, instruction: str, episode: str | None = None, timeout_s: float = 5.0) -> int: ...

    def send(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> int | None: ...

    def get_chunk(self, timeout_s: float | None = None) -> ChunkArrival | None: ...


class SimulatedRobot(Robot, Protocol):
    """A robot whose world the runner advances in real time (the mock)."""

    def step(self, dt: float) -> None: ...

    def success(self) -> bool: ...

    @property
    def episode_over(self) -> bool: ...

    def get_observation(self, render: bool = True) -> RobotObservation: ...

    @property
    def advances_on_command(self) -> bool:
        """Each command or hold advances the world one period (simulated time); else the runner steps it."""
        ...


@dataclass(frozen=True)
class TickRecord:
    """What happened at one control tick (for tests and tools watching the loop)."""

    index: int
    time: float  # client monotonic time of the tick
    outcome: Command | Hold
    accepted: tuple[ChunkArrival, ...]  # chunks the executor took this tick
    sent_seq: int | None  # the frame sent this tick
    connected: bool
    observation: RobotObservation  # what the robot reported at the tick (with images when the runner renders them)
    instruction: str  # the instruction in force


HOME_SPEED = 0.25  # the operator's move home takes this share of the safety clamp's per-tick step
HOME_TOLERANCE_M, HOME_TOLERANCE_RAD = 0.002, 0.02  # home is reached within these


class EpisodeRunner:
    """Runs one episode: resets the server's episode, then ticks at the executor's ``control_hz`` until done.

    ``cameras`` maps the server's camera names to the robot's (default: the robot's names as they are).
    ``jpeg_quality`` sends JPEG images instead of raw ones. ``simulated``: the runner advances the robot's world
    by the real elapsed time each tick and reports ``robot.success()`` (the mock; its ``advance_on_command``
    must be off). ``max_steps`` bounds the ticks (a simulated robot also ends at its own episode length or on
    success). ``server_wait_s`` bounds the wait for a server that is down as the episode starts (the arm holds;
    the client reconnects meanwhile). :meth:`stop` ends the episode from another thread; Ctrl-C holds the arm and
    ends it as ``"interrupted"``. Every time is ``time.monotonic()``: the robot's observation timestamps must be
    too, since chunks are anchored to them. A :class:`SimulatedClock` instead runs the episode in the simulated
    robot's own time (its ``advances_on_command`` must be on, its observations stamped with ``clock.now``), and
    ``success_ticks`` keeps a simulated episode running until the task has been seen done on that many ticks.
    ``render_every_tick``: a simulated robot renders its cameras on every tick, not only for the frames sent (the
    ticks' observations are recorded). ``operator`` (:mod:`oasis_client.operator`): its commands act at each tick: a
    pause holds the arm, a label ends the episode as ``"operator success"`` / ``"operator failure"`` (the label is its
    success), ``"retry"`` and ``"quit"`` end it for the caller to act on, a new instruction resets the server's episode
    and goes on.
    """

    def __init__(
        self,
        robot: Robot,
        client: PolicyStream,
        executor: ChunkExecutor,
        instruction: str,
        viz: ExecutionViz | None = None,
        status: StatusLine | None = None,
        *,
        cameras: Mapping[str, str] | None = None,
        jpeg_quality: int | None = None,
        simulated: bool = False,
        max_steps: int | None = None,
        episode: int = 1,
        episodes: int | None = None,
        first_tick: int = 0,
        on_tick: Callable[[TickRecord], None] | None = None,
        server_wait_s: float = 10.0,
        clock: Clock | None = None,
        success_ticks: int = 1,
        operator: Operator | None = None,
        render_every_tick: bool = False,
    ) -> None:
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"runner: max_steps must be at least 1, got {max_steps}")
        if success_ticks < 1:
            raise ValueError(f"runner: success_ticks must be at least 1, got {success_ticks}")
        self.clock: Clock = clock if clock is not None else Pacer(executor.control_hz)
        if self.clock.simulated and not (simulated and cast(SimulatedRobot, robot).advances_on_command):
            raise ValueError("runner: a simulated clock needs a simulated robot that advances on each command")
        if simulated and not self.clock.simulated and cast(SimulatedRobot, robot).advances_on_command:
            raise ValueError("runner: in real time the runner steps the simulation: its advance_on_command must be off")
        if not simulated and max_steps is None:
            log.info("runner: no step limit: the episode runs until stopped (Ctrl-C)")
        self.robot = robot
        self.client = client
        self.executor = executor
        self.instruction = instruction
        self.viz = viz
        self.status = status
        self.cameras = dict(cameras) if cameras is not None else {c.name: c.name for c in robot.config.cameras}
        self.jpeg_quality = jpeg_quality
        self._sim = cast(SimulatedRobot, robot) if simulated else None
        self.max_steps = max_steps
        self.episode = episode
        self.episodes = episodes
        self.first_tick = first_tick
        self.on_tick = on_tick
        self.server_wait_s = server_wait_s
        self.success_ticks = success_ticks
        self.operator = operator
        self.render_every_tick = render_every_tick
        self._paused: str | None = None  # why the operator holds the arm, None while the policy drives
        self._homing = False  # the operator sent the arm home: it moves there, then pauses
        self._labelled = False  # the operator judged the episode
        self._stop = threading.Event()
        self.summary = EpisodeSummary(episode, instruction)
        # the loop's own state
        self._holding: str | None = None  # the reason of the current hold, None while commanding
        self._moved = False  # a command was sent this episode
        self._last_chunk: ChunkArrival | None = None
        self._frames_captured_at: dict[str, float] = {}  # the sent cameras of the last observation
        self._sent_target: np.ndarray | None = None  # the pose commanded last tick, for the tracking error
        self._connected = True
        self._started = 0.0  # clock at the reset's ack
        self._done_ticks = 0  # simulated: ticks after which the task was seen done
        # The monitor's signal, jump and state, last seen.
        self._monitor_logged: tuple[float | None, float | None, str] | None = None
        self._no_consistency_seen = False  # a chunk without consistency was met (warned once) while monitoring

    def stop(self) -> None:
        """End the episode at the next tick (thread-safe)."""
        self._stop.set()

    def run(self) -> EpisodeSummary:
        """Run the episode to its end; the arm is left holding."""
        summary = self.summary
        # StreamClient's episode numbers keep counting across reconnects (the server's epochs restart per
        # connection), so they are the epochs the executor compares chunks against.
        self.executor.start_episode(self._reset_server())
        pacer = self.clock
        # On the clock the ticks run on: a simulated episode's first command is that many simulated seconds in.
        self._started = pacer.now() if isinstance(pacer, SimulatedClock) else time.monotonic()
        first_tick_at = previous = None
        try:
            while True:
                now = pacer.wait()
                if self._stop.is_set():
                    summary.stopped = "stopped"
                    break
                ended = self._operate(now)
                if ended is not None:
                    summary.stopped = ended
                    break
                if first_tick_at is None:
                    first_tick_at = now
                elif self._sim is not None and not pacer.simulated:
                    self._sim.step(now - previous)
                previous = now
                self._tick(now)
                summary.wall_s = now - first_tick_at
                stopped = self._episode_end()
                if stopped is not None:
                    summary.stopped = stopped
                    break
        except KeyboardInterrupt:
            summary.stopped = "interrupted"
            self._end(summary, "operator interrupt (Ctrl-C)")
        else:
            self._end(summary, f"episode ended ({summary.stopped})")
        finally:
            summary.late_ticks = pacer.late
            if self.status is not None:
                self.status.finish()
        return summary

    def _end(self, summary: EpisodeSummary, reason: str) -> None:
        # Judged before the final hold: in simulated time that hold advances the world once more.
        if self._sim is not None and not self._labelled:
            summary.success = bool(self._sim.success())
        self._hold_robot(reason)

    def _reset_server(self) -> int:
        """The server's reset for this episode; a server that is down is waited for, up to ``server_wait_s``.

        Nothing is commanded meanwhile (the arm holds from the last episode's end, or has not moved yet) while the
        client reconnects with its capped backoff; the reset goes out on the link that comes back.
        """
        down = not self.client.connected
        if down:
            log.warning(
                "episode %d: the server is down: the arm holds while the client reconnects (waiting up to %.0f s)",
                self.episode,
                self.server_wait_s,
            )
        started = time.monotonic()
        try:
            number = self.client.reset(self.instruction, f"episode-{self.episode}", timeout_s=self.server_wait_s)
        except TimeoutError as e:
            raise ServerUnavailable(f"episode {self.episode}: {e}") from None
        if down:
            log.info("episode %d: the server is back after %.1f s", self.episode, time.monotonic() - started)
        # The ack came over a live link: a link loss the last episode saw is over.
        self.executor.link_restored()
        return number

    # --- the operator -----------------------------------------------------------------------------------------

    def _operate(self, now: float) -> str | None:
        """Act on the operator's commands since the last tick; how the episode ends, when one ends it."""
        if self.operator is None:
            return None
        for command in self.operator.poll():
            action = command.action
            if action == "toggle":
                action = "resume" if self._paused else "pause"
            if action == "pause" and not self._paused:
                self._paused = "operator: paused"
                log.warning("operator: paused: the arm holds (space or 'resume' goes on)")
            elif action == "resume" and self._paused:
                self._paused = None
                self.executor.resume(now)  # plans from before the pause are stale: wait for a fresh chunk
                log.info("operator: resumed: waiting for a fresh chunk")
            elif action in ("success", "failure"):
                self.summary.success, self._labelled = action == "success", True
                return f"operator {action}"
            elif action in ("retry", "quit"):
                return action
            elif action == "instruction":
                self._change_instruction(command.text)
            elif action == "home":
                if self.robot.config.home is None:
                    log.warning("operator: no home pose in the robot config (home: [x, y, z, rx, ry, rz]): ignored")
                else:
                    self._homing, self._paused = True, None
                    log.info("operator: going home at %gx the safety limits", HOME_SPEED)
        return None

    def _home_tick(self, obs: RobotObservation, now: float, index: int) -> None:
        """One step of the move home: the safety clamp at ``HOME_SPEED``; paused there once within tolerance."""
        home = se3.pose_to_matrix(np.asarray(self.robot.config.home, dtype=np.float64))
        apart = np.linalg.inv(obs.pose) @ home
        if np.linalg.norm(apart[:3, 3]) <= HOME_TOLERANCE_M and se3.rotation_angle(apart[:3, :3]) <= HOME_TOLERANCE_RAD:
            self._homing, self._paused = False, "operator: paused at home"
            log.info("operator: at home: the arm holds (space or 'resume' goes on)")
            self._operator_hold(obs, now, index)
            return
        gripper = obs.gripper if obs.gripper is not None else 0.0  # the hand stays as it is
        pose, gripper, events = self.executor.safety.clamp(home, gripper, obs.pose, obs.gripper, HOME_SPEED)
        command = Command(pose, gripper, "home", (), tuple(events), "home")
        self._track(obs)
        self._holding = None
        self.robot.send_target(command.pose, command.gripper)
        self._sent_target = np.asarray(command.pose)
        self.summary.commands += 1
        self.summary.steps += 1
        if self.viz is not None:
            self.viz.log_executed(self.first_tick + index, now, obs.pose, obs.gripper, commanded=command.pose)
        if self.on_tick is not None:
            self.on_tick(TickRecord(index, now, command, (), None, self._connected, obs, self.instruction))
        if self.status is not None:
            self.status.update(now, self._status_text(now))

    def _change_instruction(self, instruction: str) -> None:
        """Go on with ``instruction``: a new server episode (plans for the old words are dropped), the arm held
        until its first chunk."""
        log.info("operator: new instruction %r", instruction)
        self.instruction = self.summary.instruction = instruction
        self.summary.instructions.append(instruction)
        self._hold_robot("operator: new instruction")
        self.executor.start_episode(self._reset_server())

    # --- one tick ---------------------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        summary = self.summary
        index = summary.steps
        if self._sim is not None:
            obs = self._sim.get_observation(render=self.render_every_tick)
        else:
            obs = self.robot.get_observation()
        if self._homing:
            self._home_tick(obs, now, index)
            return
        if self._paused or (self.operator is not None and self.operator.typing):
            self._operator_hold(obs, now, index)
            return
        sent = None
        if self.clock.simulated:
            sent = self._observe(obs, now)  # inference takes no simulated time: answered before this tick's command
        self._follow_link(now)
        accepted = self._take_chunks(now)
        self._frames_captured_at = self._captured_at(obs)
        outcome = self.executor.tick(now, obs.pose, obs.gripper, self._frames_captured_at)
        tick = self.first_tick + index
        if isinstance(outcome, Command):
            self._command(outcome, now, tick, obs)
        else:
            self._hold(outcome, now, tick, obs)
        self._log_monitor(tick, now)
        if not self.clock.simulated:
            sent = self._observe(obs, now)
        summary.steps += 1
        if self.on_tick is not None:
            self.on_tick(TickRecord(index, now, outcome, accepted, sent, self._connected, obs, self.instruction))
        if self.status is not None:
            self.status.update(now, self._status_text(now))

    def _operator_hold(self, obs: RobotObservation, now: float, index: int) -> None:
        """A tick the operator holds the arm through: no frame goes out, no chunk is taken."""
        reason = self._paused or "operator: typing an instruction"
        outcome = Hold(reason)
        self._hold(outcome, now, self.first_tick + index, obs)
        self.summary.steps += 1
        if self.on_tick is not None:
            self.on_tick(TickRecord(index, now, outcome, (), None, self._connected, obs, self.instruction))
        if self.status is not None:
            self.status.update(now, self._status_text(now))

    def _observe(self, obs: RobotObservation, now: float) -> int | None:
        """Send this tick's frame if the executor wants one; its seq."""
        if not self.executor.wants_observation(now):
            return None
        sent = self._send_frame(obs, now)
        if sent is not None:
            self.executor.observation_sent(sent, now)
            self.summary.frames_sent += 1
        return sent

    def _follow_link(self, now: float) -> None:
        connected = self.client.connected
        if connected == self._connected:
            return
        self._connected = connected
        if connected:
            log.info("link restored: waiting for a fresh chunk")
            self.executor.link_restored()
        else:
            self.executor.link_lost("connection to the server closed")

    def _take_chunks(self, now: float) -> tuple[ChunkArrival, ...]:
        chunk = self.client.get_chunk(0)
        if chunk is None:
            return ()
        refused = self.executor.add_chunk(chunk, now)
        if refused is not None:
            self.summary.chunks_refused += 1
            log.debug("chunk refused: %s", refused)
            return ()
        self.summary.chunks += 1
        self.summary.latencies_ms.append((chunk.received_at - chunk.t) * 1e3)
        self._last_chunk = chunk
        if self.executor.monitor is not None and chunk.chunk.consistency is None and not self._no_consistency_seen:
            self._no_consistency_seen = True
            log.warning(
                "monitor: chunk seq %d carries no consistency (the server cannot compare the heads, e.g. without the "
                "trajectory camera's extrinsic): such chunks do not count, and the monitor has no signal without them",
                chunk.seq,
            )
        return (chunk,)

    def _command(self, command: Command, now: float, tick: int, obs: RobotObservation) -> None:
        summary = self.summary
        self._track(obs)
        if not self._moved:
            summary.first_command_s = now - self._started
            log.info("episode %d: first command %.2f s after the reset", self.episode, summary.first_command_s)
        elif self._holding is not None:
            log.info("resumed: commanding again (chunk seq %d)", command.seq)
        self._holding = None
        self._moved = True
        self.robot.send_target(command.pose, command.gripper)
        self._sent_target = np.asarray(command.pose)
        summary.commands += 1
        if command.speed < 1:
            summary.slow_ticks += 1
        summary.safety_events += len(command.events)
        for event in command.events:
            log.debug("safety %s: %s", event.rule, event.reason)
        if self.viz is not None:
            self.viz.log_executed(tick, now, obs.pose, obs.gripper, commanded=command.pose)
            for event in command.events:
                self.viz.log_safety(tick, now, event.reason)

    def _hold(self, hold: Hold, now: float, tick: int, obs: RobotObservation) -> None:
        summary = self.summary
        self._track(obs)
        self._sent_target = None
        summary.hold_ticks += 1
        if self._holding is None:
            # The arm stops now: tell the robot once, and say why.
            if self._moved:
                summary.holds += 1
                summary.hold_reasons[hold_kind(hold.reason)] += 1
                log.warning("hold (episode %d, step %d): %s", self.episode, summary.steps, hold.reason)
            else:
                log.info("holding at the start of episode %d: %s", self.episode, hold.reason)
            self.robot.hold(hold.reason)
            if self.viz is not None:
                self.viz.log_hold(tick, now, hold.reason)
        elif self.clock.simulated:
            self.robot.hold(hold.reason)  # the simulated world advances on each command or hold
        self._holding = hold.reason
        if self.viz is not None:
            self.viz.log_executed(tick, now, obs.pose, obs.gripper)

    def _log_monitor(self, tick: int, now: float) -> None:
        """The monitor's signal and state, when they changed (the signal moves only with a chunk): to Rerun, and a
        log line when it starts or stops slowing the arm (its holds are logged as holds)."""
        monitor = self.executor.monitor
        if monitor is None:
            return
        current = (monitor.signal, monitor.jump, monitor.state)
        if current == self._monitor_logged:
            return
        before = self._monitor_logged[-1] if self._monitor_logged is not None else "ok"
        self._monitor_logged = current
        if current[-1] == "slow" and before != "slow":
            log.warning("monitor: slowing the arm to %gx: %s", monitor.limits.slow_factor, monitor.describe())
        elif current[-1] == "ok" and before != "ok":
            log.info("monitor: full speed again: %s", monitor.describe())
        if self.viz is not None:
            limits = monitor.limits
            self.viz.log_monitor(
                tick,
                now,
                monitor.signal,
                monitor.state,
                limits.slow_above,
                limits.hold_above,
                monitor.jump,
                limits.jump_above,
            )

    def _track(self, obs: RobotObservation) -> None:
        """How far the arm is from the target it was sent a tick ago (the lag the policy's next state shows)."""
        if self._sent_target is not None:
            self.summary.tracking_mm.append(float(np.linalg.norm(obs.pose[:3, 3] - self._sent_target[:3, 3])) * 1e3)

    def _send_frame(self, obs: RobotObservation, now: float) -> int | None:
        # A simulated robot renders only when a frame goes out; its state has not changed since the read above.
        rendered = self._sim is None or self.render_every_tick
        captured = obs if rendered else self._sim.get_observation(render=bool(self.cameras))
        if self.executor.stale_frames(self._captured_at(captured), now) is not None:
            return None  # a stale image never reaches the policy (the executor holds the arm for it)
        images = captured.images
        frame: dict[str, wire.Image] = {}
        for server_name, robot_name in self.cameras.items():
            image = images[robot_name]
            if self.jpeg_quality is not None:
                from oasis_client.cameras import encode_jpeg  # needs OpenCV: only imported with --jpeg

                frame[server_name] = wire.Jpeg(encode_jpeg(image, self.jpeg_quality))
            else:
                frame[server_name] = image
        return self.client.send(frame, obs.state, t=obs.timestamp)

    def _captured_at(self, obs: RobotObservation) -> dict[str, float]:
        """Capture times of the cameras the policy is sent: a camera it does not use holds nothing, and one without
        a capture time counts as never delivered."""
        return {name: obs.frames_captured_at.get(name, -math.inf) for name in self.cameras.values()}

    def _episode_end(self) -> str | None:
        if self.max_steps is not None and self.summary.steps >= self.max_steps:
            return "step limit"
        if self._sim is not None:
            if self._sim.success():
                self._done_ticks += 1
                if self._done_ticks >= self.success_ticks:
                    return "success"
            if self._sim.episode_over:
                return "episode over"
        return None

    def _hold_robot(self, reason: str) -> None:
        self._holding = reason
        self.robot.hold(reason)

    def _status_text(self, now: float) -> str:
        summary = self.summary
        of = f"/{self.episodes}" if self.episodes else ""
        limit = f"/{self.max_steps}" if self.max_steps else ""
        latency = f"{summary.latencies_ms[-1]:.0f} ms" if summary.latencies_ms else "-"
        age = f"{(now - self._last_chunk.t) * 1e3:.0f} ms" if self._last_chunk is not None else "-"
        captured = self._frames_captured_at
        frame_age = f"{(now - min(captured.values())) * 1e3:.0f} ms" if captured else "-"
        state = "run" if self._holding is None else f"HOLD ({hold_kind(self._holding)})"
        if self._homing:
            state = "HOME (moving)"
        monitor = self.executor.monitor
        if self._holding is None and monitor is not None and monitor.state == "slow":
            state = "run (slow: monitor)"
        link = "" if self._connected else " | link DOWN"
        keys = (
            f" | {KEY_HINT}"
            if self.operator is not None and self.status is not None and self.status.interactive
            else ""
        )
        return (
            f"ep {self.episode}{of} step {summary.steps}{limit} | {state} | latency {latency} | chunk age {age} "
            f"| frame age {frame_age} | holds {summary.holds}{link}{keys}"
        )
