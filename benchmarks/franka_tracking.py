"""Franka tracking at the policy's speed: how far the arm is from each target one control tick after it was sent.

A franky-sim subprocess (MuJoCo, the libfranka protocol) is driven through ``FrankaRobot`` at ``control_hz`` with
targets spaced at a constant speed: a straight 0.4 m ramp from rest (how every fast chunk starts) and two laps
of a 10 cm circle (steady following). For each tick k it records |measured position at tick k+1 - target of tick
k|, the figure the runner reports per episode (``tracking_*_mm``), in mm and in ticks of motion (error / step),
and its largest value after the first five ticks (the start from rest).
The baseline ``dynamics_factor`` (default 0.3, the setting before the tuning) runs in the same process next to
the config's, and the ratio is the figure to compare across machines.

Ticks are paced on the sim's own clock by default (``--clock sim``, a tick from each send): the sim runs slower
than real time when the machine is busy (its real-time factor is printed), and a real arm does not. ``--clock
wall`` paces at a fixed wall-clock rate like the runner does.

    python benchmarks/franka_tracking.py [--config configs/robot/franka-fr3.yaml] [--baseline 0.3]
                                         [--speeds 0.1,0.2] [--clock sim|wall]

Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from oasis_client.robots.base import RobotConfig
from oasis_client.robots.franka import DynamicsFactor, FrankaRobot

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "robot" / "franka-fr3.yaml"
SIM_HOST = "127.0.0.77"
RAMP_M = 0.4
CIRCLE_RADIUS_M = 0.1
SETTLE_M = 2e-4
START_TICKS = 5  # the start from rest: the arm falls about a tick behind, then catches up


class NoCamera:
    def latest(self) -> tuple[np.ndarray, float]:
        return np.zeros((8, 8, 3), np.uint8), time.monotonic()


def settle(robot: FrankaRobot, target: np.ndarray, timeout_s: float = 5.0) -> None:
    robot.send_target(target, 0.0)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if np.linalg.norm(robot.get_observation().pose[:3, 3] - target[:3, 3]) < SETTLE_M:
            return
        time.sleep(0.01)  # polling the arm's state, not synchronisation


def follow(robot: FrankaRobot, path: Callable[[int], np.ndarray], ticks: int, hz: float, clock: str) -> tuple:
    """Send path(1..ticks), the next one a tick after each send; (errors in mm a tick after each, the sim's RTF).

    On the sim's clock the tick is counted from each send, so a descheduled benchmark still gives every target a
    full tick of arm time; on the wall clock it runs at a fixed rate, as the runner does.
    """
    sim_start, wall_start = robot.arm.state.time.to_sec(), time.monotonic()
    errors, target, deadline = [], None, time.monotonic()
    for k in range(1, ticks + 2):
        if target is not None:
            while True:
                state = robot.arm.state  # time and pose of one instant
                if (state.time.to_sec() if clock == "sim" else time.monotonic()) >= deadline:
                    break
                time.sleep(0.0005)  # rate pacing against the chosen clock
            errors.append(1e3 * float(np.linalg.norm(np.asarray(state.O_T_EE.matrix)[:3, 3] - target[:3, 3])))
        if k > ticks:
            break
        target = path(k)
        robot.send_target(target, 0.0)
        deadline = (robot.arm.state.time.to_sec() if clock == "sim" else deadline) + 1.0 / hz
    rtf = (robot.arm.state.time.to_sec() - sim_start) / (time.monotonic() - wall_start)
    return np.asarray(errors), rtf


def measure(robot: FrankaRobot, home: np.ndarray, speed: float, hz: float, clock: str) -> dict[str, tuple]:
    step = speed / hz
    start = home.copy()
    start[1, 3] -= RAMP_M / 2
    ramp_ticks = round(RAMP_M / step)

    def ramp(k: int) -> np.ndarray:
        target = start.copy()
        target[1, 3] += step * k
        return target

    center = home[:3, 3] - np.array([0.0, 0.0, CIRCLE_RADIUS_M])

    def circle(k: int) -> np.ndarray:
        angle = k * step / CIRCLE_RADIUS_M
        target = home.copy()
        target[:3, 3] = center + CIRCLE_RADIUS_M * np.array([0.0, np.sin(angle), np.cos(angle)])
        return target

    settle(robot, start)
    results = {"ramp": follow(robot, ramp, ramp_ticks, hz, clock)}
    settle(robot, circle(0))
    results["circle"] = follow(robot, circle, round(2 * 2 * np.pi * CIRCLE_RADIUS_M / step), hz, clock)
    settle(robot, home)
    return results


def _die_with_parent() -> None:
    # A sim outliving a killed benchmark would burn a core; the kernel signals it when we go.
    if sys.platform == "linux":
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_sim(log_dir: str) -> subprocess.Popen:
    search = os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])
    executable = shutil.which("franky-sim", path=search)
    if executable is None:
        sys.exit("franky-sim is not installed: pip install franky-control==2.0.0 franky-sim==1.0.4")
    with open(Path(log_dir) / "sim.log", "wb") as log:
        return subprocess.Popen(
            [executable, "--simulator", "mujoco", "--hostname", SIM_HOST],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--baseline", type=float, default=0.3, help="dynamics_factor to compare against")
    parser.add_argument("--speeds", default="0.1,0.2", help="m/s, besides the safety clamp's speed")
    parser.add_argument("--clock", choices=("sim", "wall"), default="sim")
    args = parser.parse_args()

    config = RobotConfig.from_yaml(args.config)
    hz = config.control_hz
    clamp_speed = config.safety.max_step_translation_m * hz
    speeds = sorted({float(s) for s in args.speeds.split(",") if s} | {clamp_speed})
    tuned = DynamicsFactor.parse(config.adapter["dynamics_factor"])
    # A slower baseline arm would fail the connect check against the config's rotation clamp: scale that clamp by
    # the velocity factors (these paths do not rotate, so it changes nothing measured).
    rotation = config.safety.max_step_rotation_rad * min(1.0, args.baseline / tuned.velocity)
    baseline = replace(
        config,
        safety=replace(config.safety, max_step_rotation_rad=rotation),
        adapter=dict(config.adapter, dynamics_factor=args.baseline),
    )
    settings = {f"baseline {args.baseline}": baseline, "config": config}
    print(f"{args.config.name}: control_hz {hz:g}, safety clamp {clamp_speed:.2f} m/s, dynamics_factor {tuned}")
    print(f"clock: {args.clock}; error = |measured at tick k+1 - target of tick k|, mm (ticks of motion)")
    table: dict[tuple[str, float, str], np.ndarray] = {}
    with tempfile.TemporaryDirectory() as log_dir:
        sim = start_sim(log_dir)
        try:
            home = None
            for name, robot_config in settings.items():
                adapter = dict(robot_config.adapter, host=SIM_HOST, sim=True, gripper=False, connect_timeout_s=20.0)
                cameras = {c.name: NoCamera() for c in config.cameras}
                robot = FrankaRobot(replace(robot_config, adapter=adapter), cameras)
                robot.connect()
                home = robot.get_observation().pose if home is None else home
                settle(robot, home)
                for speed in speeds:
                    for path, (errors, rtf) in measure(robot, home, speed, hz, args.clock).items():
                        table[name, speed, path] = errors
                        step_mm = 1e3 * speed / hz
                        mean, p95, peak = errors.mean(), np.percentile(errors, 95), errors.max()
                        moving = errors[START_TICKS:].max()
                        print(
                            f"{name:>14} {speed:.2f} m/s {path:>6}: mean {mean:5.1f} ({mean / step_mm:.2f}) "
                            f"p95 {p95:5.1f} ({p95 / step_mm:.2f}) max {peak:5.1f} ({peak / step_mm:.2f}) "
                            f"after the start {moving:5.1f} ({moving / step_mm:.2f})  "
                            f"[{len(errors)} ticks, sim real-time factor {rtf:.2f}]",
                            flush=True,
                        )
                robot.disconnect()
                del robot  # franky-sim serves one client: free it before the next connects
        finally:
            os.killpg(sim.pid, signal.SIGTERM)
            sim.wait(timeout=10)
    for speed in speeds:
        for path in ("ramp", "circle"):
            errors, before = table["config", speed, path], table[f"baseline {args.baseline}", speed, path]
            ratio = np.percentile(errors, 95) / np.percentile(before, 95)
            moving = errors[START_TICKS:].max() / before[START_TICKS:].max()
            print(f"ratio config/baseline at {speed:.2f} m/s, {path}: p95 {ratio:.2f}, after the start {moving:.2f}")


if __name__ == "__main__":
    main()
