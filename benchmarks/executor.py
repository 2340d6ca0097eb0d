"""Executor loop benchmark: a real-time 20 Hz ChunkExecutor + MockRobot loop fed by a chunk thread.

Prints the loop's tick jitter (wake-up lateness against each deadline) p50/p99/max next to a bare
``time.sleep``-paced loop measured in the same run (the ratio is the figure to compare across machines), the
per-tick work (executor, rendering), chunk-arrival-to-first-command time, and how closely the commands follow
the reference path the synthetic chunks were cut from (an indexing check: an off-by-one step shows up as
about one step of motion; in ``sync`` mode chunks run late by design, so the figure grows there).

    python benchmarks/executor.py [--seconds 10] [--mode stream] [--latency-ms 30]
"""

from __future__ import annotations

import argparse
import math
import queue
import threading
import time
from pathlib import Path

import numpy as np

from oasis_client import se3, wire
from oasis_client.executor import MODES, ChunkArrival, ChunkExecutor, Command
from oasis_client.robots.base import RobotConfig, RobotObservation
from oasis_client.safety import Safety
from oasis_client.sim.robot import MockRobot

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "robot" / "mock.yaml"
CHUNK_SIZE = 8
CIRCLE_CENTER = np.array([0.45, 0.0, 0.25])
CIRCLE_RADIUS = 0.05
CIRCLE_HZ = 0.25  # 7.9 cm/s along the circle: 4 mm per 20 Hz tick


def reference(t: float) -> np.ndarray:
    """The path the synthetic policy follows: a horizontal circle, as a function of seconds since the start."""
    angle = 2 * math.pi * CIRCLE_HZ * t
    return CIRCLE_CENTER + CIRCLE_RADIUS * np.array([math.cos(angle) - 1.0, math.sin(angle), 0.0])


class Pacer:
    """Fixed-rate ticks on a grid; a tick overdue by half a period or more is skipped and counted.

    Skipping (rather than a burst of catch-up ticks) is what a control loop must do: an arm must not get several
    steps back to back.
    """

    def __init__(self, period: float, spin_s: float) -> None:
        self.period = period
        self.spin_s = spin_s
        self.deadline = time.monotonic() + period
        self.skipped = 0

    def wait(self) -> float:
        """Sleep until ``spin_s`` before the next deadline, then spin (the OS wakes late, a spin does not).

        Returns the wake-up's lateness.
        """
        overdue = time.monotonic() - self.deadline
        if overdue >= self.period / 2:
            missed = math.ceil(overdue / self.period)
            self.skipped += missed
            self.deadline += missed * self.period
        remaining = self.deadline - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < self.deadline:
            pass
        lateness = time.monotonic() - self.deadline
        self.deadline += self.period
        return lateness


def percentiles_ms(values: list[float]) -> str:
    a = np.asarray(values) * 1000
    if a.size == 0:
        return "n/a"
    return f"p50 {np.percentile(a, 50):6.3f}  p99 {np.percentile(a, 99):6.3f}  max {a.max():6.3f} ms"


def bare_sleep_loop(hz: float, seconds: float) -> list[float]:
    """Lateness of a loop paced by ``time.sleep`` alone (no work): the baseline."""
    period = 1.0 / hz
    deadline = time.monotonic() + period
    lateness = []
    for _ in range(int(seconds * hz)):
        time.sleep(max(0.0, deadline - time.monotonic()))
        lateness.append(time.monotonic() - deadline)
        deadline += period
    return lateness


class ChunkFeeder:
    """A stand-in server in a thread: infers on the latest frame at most ``rate_hz``, ``latency_s`` later."""

    def __init__(self, hz: float, latency_s: float, t0: float, rate_hz: float = 20.0) -> None:
        self.hz = hz
        self.t0 = t0
        self.latency_s = latency_s
        self.rate_hz = rate_hz
        self.chunks: queue.Queue[tuple[ChunkArrival, float]] = queue.Queue()  # (chunk, arrival time)
        self._latest: RobotObservation | None = None
        self._seq = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()

    def offer(self, obs: RobotObservation) -> int:
        """Send a frame (the newest replaces an unserved one); returns its seq."""
        with self._cond:
            self._latest = obs
            self._seq += 1
            self._cond.notify()
            return self._seq

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify()

    def run(self) -> None:
        served = 0
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._stop.is_set() or self._seq > served, timeout=1.0)  # noqa: B023 (called here)
                obs, seq = self._latest, self._seq
            if self._stop.is_set() or obs is None or seq == served:
                continue
            served = seq
            started = time.monotonic()
            chunk = self._infer(seq, obs)
            time.sleep(max(0.0, started + self.latency_s - time.monotonic()))  # the model's time
            self.chunks.put((chunk, time.monotonic()))
            time.sleep(max(0.0, started + 1.0 / self.rate_hz - time.monotonic()))

    def _infer(self, seq: int, obs: RobotObservation) -> ChunkArrival:
        targets = np.zeros((CHUNK_SIZE, 7), np.float32)
        rotvec = se3.so3_log(obs.pose[:3, :3])
        for k in range(CHUNK_SIZE):
            targets[k, :3] = reference(obs.timestamp - self.t0 + (k + 1) / self.hz)
            targets[k, 3:6] = rotvec
        actions = np.zeros((CHUNK_SIZE, 7), np.float32)
        trajectory = np.zeros((CHUNK_SIZE, 6), np.float32)
        timing = wire.Timing(queue_ms=0.0, preprocess_ms=0.0, model_ms=0.0, postprocess_ms=0.0, server_ms=0.0)
        message = wire.Chunk(seq, obs.timestamp, 0, actions, trajectory, targets, timing, 0)
        return ChunkArrival(message, received_at=0.0, episode=0)


def executor_loop(config: RobotConfig, mode: str, seconds: float, latency_s: float, spin_s: float) -> dict:
    hz = config.control_hz
    period = 1.0 / hz
    robot = MockRobot(config, seed=0)
    robot.connect()
    t0 = time.monotonic()
    for _ in range(int(hz)):  # start on the reference path so the first chunk is not a long step
        robot.send_target(se3.pose_to_matrix(np.concatenate([reference(0.0), [math.pi, 0, 0]])), 0.0)
    executor = ChunkExecutor(hz, mode=mode, safety=Safety(config.safety))
    feeder = ChunkFeeder(hz, latency_s, t0)
    thread = threading.Thread(target=feeder.run, name="chunk-feeder", daemon=True)
    thread.start()

    lateness, tick_work, obs_work, first_command, tracking = [], [], [], [], []
    waiting: dict[int, float] = {}  # seq -> arrival time, until its first command
    accepted = dropped = holds = 0
    pacer = Pacer(period, spin_s)
    for _ in range(int(seconds * hz)):
        lateness.append(pacer.wait())
        now = time.monotonic()

        # The command first, from the measured state; the frames are rendered after it, off the command path.
        start = time.perf_counter()
        state = robot.get_observation(render=False)
        while True:
            try:
                chunk, arrived = feeder.chunks.get_nowait()
            except queue.Empty:
                break
            if executor.add_chunk(chunk, now) is None:
                accepted += 1
                waiting[chunk.seq] = arrived
            else:
                dropped += 1
        out = executor.tick(now, state.pose, state.gripper)
        tick_work.append(time.perf_counter() - start)

        if isinstance(out, Command):
            robot.send_target(out.pose, out.gripper)
            sent = time.monotonic()
            for part in out.contributions:
                if part.seq in waiting:
                    first_command.append(sent - waiting.pop(part.seq))
            tracking.append(float(np.linalg.norm(out.pose[:3, 3] - reference(now - t0))))
        else:
            robot.hold(out.reason)
            holds += 1
        if executor.wants_observation(now):
            start = time.perf_counter()
            obs = robot.get_observation()
            obs_work.append(time.perf_counter() - start)
            executor.observation_sent(feeder.offer(obs), now)
    feeder.stop()
    thread.join(timeout=2.0)
    return {
        "lateness": lateness,
        "tick_work": tick_work,
        "obs_work": obs_work,
        "first_command": first_command,
        "tracking": tracking,
        "accepted": accepted,
        "dropped": dropped,
        "holds": holds,
        "ticks": len(lateness),
        "skipped": pacer.skipped,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each of the two loops")
    parser.add_argument("--mode", choices=MODES, default="stream")
    parser.add_argument("--latency-ms", type=float, default=30.0, help="simulated capture-to-chunk latency")
    parser.add_argument("--spin-ms", type=float, default=1.0, help="spin this long before each deadline")
    args = parser.parse_args()
    config = RobotConfig.from_yaml(args.config)
    hz = config.control_hz

    print(
        f"executor benchmark: {hz:g} Hz, {args.seconds:g} s per loop, mode {args.mode}, "
        f"simulated latency {args.latency_ms:g} ms, spin {args.spin_ms:g} ms"
    )
    bare = bare_sleep_loop(hz, args.seconds)
    result = executor_loop(config, args.mode, args.seconds, args.latency_ms / 1000, args.spin_ms / 1000)

    print(f"  bare time.sleep loop, jitter     {percentiles_ms(bare)}")
    print(f"  executor + mock loop, jitter     {percentiles_ms(result['lateness'])}")
    ratio = np.percentile(result["lateness"], 99) / max(np.percentile(bare, 99), 1e-9)
    print(f"  jitter p99 ratio (loop / bare)   {ratio:.2f}")
    print(f"  executor add+tick work           {percentiles_ms(result['tick_work'])}")
    print(f"  mock observation (2 frames)      {percentiles_ms(result['obs_work'])}")
    print(f"  chunk arrival -> first command   {percentiles_ms(result['first_command'])}")
    tracking = np.asarray(result["tracking"]) * 1000
    step_mm = 2 * math.pi * CIRCLE_HZ * CIRCLE_RADIUS / hz * 1000
    if tracking.size:
        print(
            f"  command vs reference path        mean {tracking.mean():.2f} mm, "
            f"p99 {np.percentile(tracking, 99):.2f} mm (one step = {step_mm:.1f} mm)"
        )
    print(
        f"  ticks {result['ticks']} (overruns skipped {result['skipped']}), chunks accepted {result['accepted']}, "
        f"dropped {result['dropped']}, holds {result['holds']}"
    )


if __name__ == "__main__":
    main()
