"""ChunkExecutor: which absolute target the arm gets at each control tick.

A chunk answers a frame captured at client time ``t``; its target ``k`` is the pose after action ``k`` and serves
the ``k+1``-th control tick after ``t`` (tick time ``t + (k+1)/control_hz`` when the loop keeps time). Steps are
indexed by *measured* consumption: on arrival the executor counts the ticks that already ran since the capture
and skips that many steps, then every tick consumes exactly one, so loop jitter never skips or repeats a step.

Modes: ``stream`` (newest chunk wins, cross-faded in; the gripper is the vote of every live chunk), ``sync``
(execute a whole chunk, then ask: the paper's evaluation mode), ``ensemble`` (ACT temporal ensembling). All
blending is on absolute SE(3) targets, each taken from its own chunk's anchor (lerp + slerp), never on relative
actions. Every command passes :meth:`Safety.clamp`; anything doubtful becomes a :class:`Hold` that says why.
Camera frames older than ``safety.max_frame_age_s`` hold the arm too (:meth:`ChunkExecutor.stale_frames`): such a
frame is not sent, and no chunk answering a frame from before that hold is taken. With a consistency monitor
(:mod:`oasis_client.monitor`), chunks whose two heads disagree slow the arm, then hold it (``monitor: ...``).

Runner loop (one tick; ``runner.EpisodeRunner`` is the real one)::

    obs = robot.get_observation(); now = time.monotonic()
    chunk = client.get_chunk(0); chunk is None or executor.add_chunk(chunk, now)  # a ChunkArrival
    out = executor.tick(now, obs.pose, obs.gripper, obs.frames_captured_at)
    robot.send_target(out.pose, out.gripper) if isinstance(out, Command) else robot.hold(out.reason)
    if executor.wants_observation(now) and executor.stale_frames(obs.frames_captured_at, now) is None:
        executor.observation_sent(client.send(obs.images, obs.state, t=obs.timestamp), now)
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from oasis_client import se3, wire
from oasis_client.monitor import Monitor, MonitorLimits
from oasis_client.safety import Safety, SafetyConfig, SafetyEvent, Watchdog

Mode = Literal["stream", "sync", "ensemble"]
MODES: tuple[str, ...] = ("stream", "sync", "ensemble")


@dataclass(frozen=True)
class ChunkArrival:
    """A chunk as the server sent it, the client time it arrived, and the episode it answers: ``episode`` counts
    ``StreamClient.reset`` calls, since the server's own epochs restart with every connection."""

    chunk: wire.Chunk
    received_at: float  # client monotonic time of arrival
    episode: int

    @property
    def seq(self) -> int:
        return self.chunk.seq  # the observation's seq

    @property
    def t(self) -> float:
        return self.chunk.t  # client monotonic capture time of the source frame (echoed by the server)

    @property
    def targets(self) -> np.ndarray:
        return self.chunk.targets  # (H, 7) absolute base-frame poses [position, axis-angle, gripper]

    @property
    def actions(self) -> np.ndarray:
        return self.chunk.actions  # (H, 7) relative actions + gripper (logged; the executor runs targets)

    @property
    def trajectory(self) -> np.ndarray:
        return self.chunk.trajectory  # (H, 6) camera-frame trajectory (for visualisation)


@dataclass(frozen=True)
class Contribution:
    """One chunk step that went into a command, and its share of the blend (shares sum to 1)."""

    seq: int
    step: int
    weight: float


@dataclass(frozen=True)
class Command:
    """Send this absolute base-frame pose and gripper command (already clamped)."""

    pose: np.ndarray  # (4, 4) base_from_ee target
    gripper: float  # 0 open, 1 closed
    mode: str
    contributions: tuple[Contribution, ...]  # oldest first
    events: tuple[SafetyEvent, ...] = ()  # clamps that changed this command
    note: str = ""  # "crossfade 1/2", "settling" ...
    speed: float = 1.0  # the share of the clamp's step it took (below 1: slowed by the consistency monitor)

    @property
    def seq(self) -> int:
        """The newest chunk behind this command."""
        return self.contributions[-1].seq


@dataclass(frozen=True)
class Hold:
    """Keep the current pose; ``reason`` says why (for the log)."""

    reason: str


@dataclass
class _LiveChunk:
    chunk: ChunkArrival
    poses: np.ndarray  # (H, 4, 4)
    grippers: np.ndarray  # (H,)
    next_step: int  # the step the next tick serves

    def target(self) -> tuple[np.ndarray, float, tuple[Contribution, ...]]:
        """The next tick's target (the executor drops a chunk past its horizon before asking)."""
        step = self.next_step
        return self.poses[step], float(self.grippers[step]), (Contribution(self.chunk.seq, step, 1.0),)

    def final_target(self) -> tuple[np.ndarray, float, tuple[Contribution, ...]]:
        """The last step's target: sync keeps it while the next chunk is inferred (the arm was sent there already,
        so it goes nowhere new; the watchdog bounds the wait)."""
        step = len(self.poses) - 1
        return self.poses[step], float(self.grippers[step]), (Contribution(self.chunk.seq, step, 1.0),)


@dataclass
class _Fade:
    """Cross-fade from ``source`` (itself possibly a fade) to ``chunk`` over ``steps`` ticks."""

    source: _LiveChunk | _Fade
    chunk: _LiveChunk
    steps: int
    ticks: int = 0

    def target(self) -> tuple[np.ndarray, float, tuple[Contribution, ...]]:
        alpha = (self.ticks + 1) / (self.steps + 1)
        src_pose, _, src_parts = self.source.target()
        dst_pose, dst_gripper, dst_parts = self.chunk.target()
        pose = se3.interpolate(src_pose, dst_pose, alpha)
        parts = tuple(Contribution(p.seq, p.step, p.weight * (1 - alpha)) for p in src_parts)
        parts += tuple(Contribution(p.seq, p.step, p.weight * alpha) for p in dst_parts)
        # The gripper is not blended here: stream takes it from every live chunk's vote (ChunkExecutor._gripper_vote).
        return pose, dst_gripper, parts


_Plan = _LiveChunk | _Fade


def _unexpired(plan: _Plan, expired: Callable[[_LiveChunk], bool]) -> _Plan | None:
    """The plan without its chunks past their horizon: a fade whose source ran out goes straight to its chunk
    (blending in a chunk's last target once its time is up would steer the arm by a plan that has ended)."""
    if isinstance(plan, _LiveChunk):
        return None if expired(plan) else plan
    source = _unexpired(plan.source, expired)
    if expired(plan.chunk):
        return source  # None in practice: a fade's source is older than its chunk, so it ran out first
    if source is None:
        return plan.chunk
    plan.source = source
    return plan


def _advance(plan: _Plan) -> _Plan:
    """One tick passed: every chunk consumed a step; finished fades collapse onto their chunk."""
    if isinstance(plan, _LiveChunk):
        plan.next_step += 1
        return plan
    plan.source = _advance(plan.source)
    _advance(plan.chunk)
    plan.ticks += 1
    return plan.chunk if plan.ticks >= plan.steps else plan


@dataclass
class _SyncState:
    running: _LiveChunk | None = None
    settle: _LiveChunk | None = None  # the finished chunk whose final target is held while waiting
    pending_seq: int | None = None  # the observation we asked with
    pending_since: float = -math.inf


class ChunkExecutor:
    """Turns chunks into one clamped command (or a hold) per control tick. Pure logic: time is injected."""

    def __init__(
        self,
        control_hz: float,
        mode: Mode = "stream",
        crossfade_steps: int = 2,
        ensemble_m: float = 0.01,
        safety: Safety | None = None,
        chunk_size: int = 8,
        monitor: MonitorLimits | None = None,
    ) -> None:
        if control_hz <= 0:
            raise ValueError(f"executor: control_hz must be positive, got {control_hz}")
        if mode not in MODES:
            raise ValueError(f"executor: mode must be one of {MODES}, got {mode!r}")
        if crossfade_steps < 0:
            raise ValueError(f"executor: crossfade_steps must be >= 0, got {crossfade_steps}")
        self.control_hz = float(control_hz)
        self.mode = mode
        self.crossfade_steps = crossfade_steps
        self.ensemble_m = ensemble_m
        self.chunk_size = chunk_size
        self.safety = safety if safety is not None else Safety(SafetyConfig(), chunk_size=chunk_size)
        self.watchdog = Watchdog(self.safety.config.watchdog_s)
        self.max_frame_age_s = self.safety.config.max_frame_age_s
        if not self.max_frame_age_s > 0:
            raise ValueError(f"executor: safety.max_frame_age_s must be positive, got {self.max_frame_age_s}")
        self.monitor = Monitor(monitor) if monitor is not None else None  # None: off
        self.epoch = 0
        # Enough tick times to count up to a whole chunk's worth of elapsed steps.
        self._tick_times: deque[float] = deque(maxlen=chunk_size + 1)
        self._newest_t = -math.inf
        self._plan: _Plan | None = None  # stream
        self._newest: _LiveChunk | None = None  # stream: the chunk that wins
        self._ensemble: list[_LiveChunk] = []  # every live chunk (stream: for the gripper vote)
        self._sync = _SyncState()
        self._rejected: str | None = None  # a bad chunk arrived: hold until a good one does
        self._stopped: str | None = None  # why the last hold dropped the plans (repeated until a fresh chunk)
        self._frames_stale_at = -math.inf  # the last tick whose camera frames were too old

    # --- episode and link -------------------------------------------------------------------------------------

    def start_episode(self, epoch: int) -> None:
        """A reset was acknowledged with ``epoch``: drop every plan; chunks of older epochs are refused."""
        self.epoch = epoch
        self._clear_plans()
        self._newest_t = -math.inf
        self._rejected = None
        self._stopped = None
        self._frames_stale_at = -math.inf
        self._sync = _SyncState()
        self.safety.reset()
        self.watchdog.reset()
        if self.monitor is not None:
            self.monitor.reset()

    def resume(self, now: float) -> None:
        """The arm held outside the executor (the operator paused it): drop every plan, and take only chunks that
        answer frames captured from ``now`` on, as after a camera hold."""
        self._clear_plans()
        self._sync = _SyncState()
        self._frames_stale_at = math.nextafter(now, -math.inf)  # a frame captured at ``now`` is fresh
        self.watchdog.refresh(now)

    def link_lost(self, detail: str = "connection closed") -> None:
        self.watchdog.link_lost(detail)

    def link_restored(self) -> None:
        self.watchdog.link_restored()

    # --- chunks ---------------------------------------------------------------------------------------------

    def add_chunk(self, chunk: ChunkArrival, now: float) -> str | None:
        """Offer a chunk that arrived at ``now``. Returns None if accepted, else why it was dropped.

        A chunk that fails :meth:`Safety.check_chunk` also drops every plan: the arm holds until a good chunk.
        """
        if chunk.episode < self.epoch:
            return f"chunk seq {chunk.seq} is from epoch {chunk.episode}, the episode is at epoch {self.epoch}"
        if chunk.t <= self._frames_stale_at:
            # Its frame went out before the cameras stalled (or the operator paused): the arm resumes only on a frame
            # seen after the hold.
            return f"chunk seq {chunk.seq} answers a frame from before the camera hold (capture t {chunk.t:.3f})"
        problem = self.safety.check_chunk(chunk)
        if problem is not None:
            self._clear_plans()
            self._sync.pending_seq = None
            self._rejected = f"rejected chunk seq {chunk.seq}: {problem}"
            return self._rejected
        if chunk.episode > self.epoch:
            # The server reset without us asking (another reset raced ours): older plans are for the old episode.
            self.epoch = chunk.episode
            self._clear_plans()
            self._newest_t = -math.inf
            if self.monitor is not None:
                self.monitor.reset()
        if chunk.t <= self._newest_t:
            return f"chunk seq {chunk.seq} is older than the newest chunk (capture t {chunk.t:.3f})"
        if self.mode == "sync":
            return self._add_sync(chunk, now)

        elapsed = self._ticks_since(chunk.t)
        if elapsed >= self.chunk_size:
            return f"chunk seq {chunk.seq} arrived past its horizon ({elapsed} ticks since capture)"
        live = self._live(chunk, elapsed)
        self._accept(chunk, now, horizon_end=self._horizon_end(chunk))
        if self.mode == "stream":
            if self._plan is not None and self.crossfade_steps > 0:
                self._plan = _Fade(self._plan, live, self.crossfade_steps)
            else:
                self._plan = live
            self._newest = live
            self._ensemble.append(self._live(chunk, elapsed))  # the vote's own copy: the plan's steps with the plan
        else:
            self._ensemble.append(live)
        return None

    def _add_sync(self, chunk: ChunkArrival, now: float) -> str | None:
        sync = self._sync
        if sync.running is not None:
            return f"chunk seq {chunk.seq} arrived while seq {sync.running.chunk.seq} is still running (sync)"
        if sync.pending_seq is not None and chunk.seq < sync.pending_seq:
            return f"chunk seq {chunk.seq} answers an older frame than the pending seq {sync.pending_seq} (sync)"
        # The arm held still while the server inferred, so the whole chunk is still valid: no steps skipped.
        sync.running = self._live(chunk, 0)
        sync.settle = None
        sync.pending_seq = None
        self._accept(chunk, now, horizon_end=None)
        return None

    def _accept(self, chunk: ChunkArrival, now: float, horizon_end: float | None) -> None:
        self._newest_t = chunk.t
        self._rejected = None
        self._stopped = None
        self.watchdog.refresh(now, horizon_end)
        if self.monitor is not None:
            self.monitor.add(chunk.chunk.consistency)  # a chunk without one does not count

    def _live(self, chunk: ChunkArrival, next_step: int) -> _LiveChunk:
        targets = np.asarray(chunk.targets, dtype=np.float64)
        return _LiveChunk(chunk, se3.pose_to_matrix(targets[:, :6]), targets[:, 6].copy(), next_step)

    def _horizon_end(self, chunk: ChunkArrival) -> float:
        """When a chunk's plan ends: a tick after its last step's (slack for a late tick)."""
        return chunk.t + (self.chunk_size + 1) / self.control_hz

    def _expired(self, live: _LiveChunk) -> bool:
        """Past its horizon at the tick being served (tick() records its time first): no step left, or its time
        is up (a loop that stalled consumed fewer steps than time passed)."""
        return live.next_step >= self.chunk_size or self._tick_times[-1] > self._horizon_end(live.chunk)

    def _ticks_since(self, t: float) -> int:
        # Half a period of slack: a frame captured in the same loop iteration as a tick (either order) must not
        # count that tick as already spent on it.
        cutoff = t + 0.5 / self.control_hz
        return sum(1 for tick_time in self._tick_times if tick_time > cutoff)

    def _clear_plans(self) -> None:
        self._plan = None
        self._newest = None
        self._ensemble = []
        self._sync.running = None
        self._sync.settle = None

    # --- ticks ----------------------------------------------------------------------------------------------

    def wants_observation(self, now: float) -> bool:
        """Should the runner send this tick's frame? Always in stream/ensemble; in sync only when idle.

        In sync, a frame that got no chunk within the watchdog window is asked for again.
        """
        if self.mode != "sync":
            return True
        sync = self._sync
        if sync.running is not None:
            return False
        return sync.pending_seq is None or now - sync.pending_since > self.watchdog.timeout_s

    def observation_sent(self, seq: int, now: float) -> None:
        """The runner sent frame ``seq`` (sync waits for its answer before asking again)."""
        self._sync.pending_seq = seq
        self._sync.pending_since = now

    def stale_frames(self, frames_captured_at: Mapping[str, float], now: float) -> str | None:
        """Why these camera frames must not be used (the oldest is past ``max_frame_age_s``), or None."""
        if not frames_captured_at:
            return None
        camera = min(frames_captured_at, key=lambda name: frames_captured_at[name])
        age = now - frames_captured_at[camera]
        if age <= self.max_frame_age_s:  # NaN compares False: an unreadable capture time holds too
            return None
        return f"camera {camera}: no frame for {age:.2f} s (limit {self.max_frame_age_s:.2f} s)"

    def tick(
        self,
        now: float,
        current_pose: np.ndarray,
        current_gripper: float | None = None,
        frames_captured_at: Mapping[str, float] | None = None,
    ) -> Command | Hold:
        """The command for the control tick at ``now`` given the measured pose (4x4) and gripper, and the capture
        times of the camera frames read with them (None: no cameras to check)."""
        self._tick_times.append(now)
        stale = self.stale_frames(frames_captured_at or {}, now)
        if stale is not None:
            self._frames_stale_at = now
            self._sync.pending_seq = None  # its answer will be refused: ask again once the frames are fresh
            return self._hold(stale)
        if self._rejected is not None:
            return self._hold(self._rejected)
        if self.mode == "sync":
            return self._tick_sync(now, current_pose, current_gripper)
        reason = self.watchdog.reason(now) or self._monitor_reason()
        if reason is not None:
            return self._hold(reason)
        if self.mode == "stream":
            return self._tick_stream(current_pose, current_gripper)
        return self._tick_ensemble(current_pose, current_gripper)

    def _tick_stream(self, current_pose: np.ndarray, current_gripper: float | None) -> Command | Hold:
        if self._plan is None or self._newest is None:
            return self._still_holding()
        plan = _unexpired(self._plan, self._expired)
        if plan is None:  # the newest chunk ran out (its time is the watchdog's): so did every older one
            return self._hold(f"chunk past horizon: seq {self._newest.chunk.seq} has no step left")
        pose, _, parts = plan.target()
        note = f"crossfade {plan.ticks + 1}/{plan.steps}" if isinstance(plan, _Fade) else ""
        self._plan = _advance(plan)
        return self._command(pose, self._gripper_vote(), parts, current_pose, current_gripper, note)

    def _gripper_vote(self) -> float:
        """This tick's gripper in stream: the mean of what every live chunk planned for it (Safety binarises it).

        Not the newest chunk's alone: a policy that re-plans every tick can stand at its grasp point predicting
        "close next tick" at every re-plan, and the newest chunk's first step then never closes (seen in closed loop
        on the mock: the arm stood beside its block until the episode ran out; at the release point the same with
        "open next tick"). The chunks before it planned the change for this tick, and their vote makes it. An equal
        vote: with each older chunk counting half the next one, the stand-still came back.
        """
        self._ensemble = [live for live in self._ensemble if not self._expired(live)]
        gripper = float(np.mean([live.grippers[live.next_step] for live in self._ensemble]))
        for live in self._ensemble:
            live.next_step += 1
        return gripper

    def _tick_ensemble(self, current_pose: np.ndarray, current_gripper: float | None) -> Command | Hold:
        self._ensemble = [live for live in self._ensemble if not self._expired(live)]
        if not self._ensemble:
            return self._still_holding()
        # ACT: w_i = exp(-m i), i = 0 the oldest prediction; the running pairwise interpolation with share
        # w_i / (w_0 + ... + w_i) is the exact weighted mean of positions and a close geodesic mean of rotations.
        weights = np.exp(-self.ensemble_m * np.arange(len(self._ensemble)))
        weights /= weights.sum()
        pose = self._ensemble[0].poses[self._ensemble[0].next_step]
        gripper = 0.0
        total = 0.0
        parts = []
        for live, weight in zip(self._ensemble, weights):
            step = live.next_step
            total += weight
            pose = se3.interpolate(pose, live.poses[step], weight / total)
            gripper += weight * float(live.grippers[step])
            parts.append(Contribution(live.chunk.seq, step, float(weight)))
            live.next_step += 1
        return self._command(pose, gripper, tuple(parts), current_pose, current_gripper, "")

    def _tick_sync(self, now: float, current_pose: np.ndarray, current_gripper: float | None) -> Command | Hold:
        sync = self._sync
        stop = self.watchdog.link_reason() or self._monitor_reason()
        if stop is not None:
            return self._hold(stop)
        running = sync.running
        if running is not None and running.next_step < self.chunk_size:
            pose, gripper, parts = running.target()
            running.next_step += 1
            return self._command(pose, gripper, parts, current_pose, current_gripper, "")
        if running is not None:
            # The chunk is done; the arm had one tick to reach its final target. Now the frame may be sent.
            sync.settle, sync.running = running, None
            self.watchdog.refresh(now)
        reason = self.watchdog.reason(now)
        if reason is not None:
            return self._hold(reason)
        if sync.settle is None:
            return self._still_holding()
        pose, gripper, parts = sync.settle.final_target()
        return self._command(pose, gripper, parts, current_pose, current_gripper, "settling")

    def _command(
        self,
        pose: np.ndarray,
        gripper: float,
        parts: tuple[Contribution, ...],
        current_pose: np.ndarray,
        current_gripper: float | None,
        note: str,
    ) -> Command:
        speed = self.monitor.speed if self.monitor is not None else 1.0
        safe_pose, safe_gripper, events = self.safety.clamp(pose, gripper, current_pose, current_gripper, speed)
        return Command(safe_pose, safe_gripper, self.mode, parts, tuple(events), note, speed)

    def _monitor_reason(self) -> str | None:
        """Why the consistency monitor holds the arm, or None (off, or the heads agree well enough)."""
        return self.monitor.hold_reason() if self.monitor is not None else None

    def _hold(self, reason: str) -> Hold:
        # Hold, never coast: once the arm stops, a plan made before the stop is not resumed, and the next command
        # is limited relative to where the arm actually is.
        self._clear_plans()
        self._stopped = reason
        self.safety.forget_reference()
        return Hold(reason)

    def _still_holding(self) -> Hold:
        """No plan since the last hold (or ever): say what stopped the arm."""
        if self._stopped is None:
            return Hold("waiting for a chunk")
        return Hold(f"{self._stopped} (no fresh chunk since)")
