"""The consistency monitor on the mock: does its signal predict failure, catch faults, and cost successes?

The policy (``--ckpt``, default the bundled checkpoint) runs in-process in simulated time, stream mode, as the
closed-loop evaluation does, each chunk carrying the server's consistency figures (oasis_server.consistency). The
signal is the client monitor's: the mean ``position_mean_m`` over the last ``--window`` chunks; the monitor also
holds on a chunk whose ``previous_m`` (its jump from the previous chunk) passes ``jump_above``. Thresholds:
``--slow-above`` / ``--hold-above`` / ``--jump-above``, else the checkpoint's calibration
(``oasis-ckpt calibrate-monitor``).

1. The unchanged suite (``--episodes``, from ``--seed``), monitor off: success; how well an episode's signal
   predicts its failure (AUROC, with the counts: chance is 0.5) by its highest value, its mean, and its highest
   over the first ``--early`` ticks (a failed episode runs to the step limit, so its highest value has more ticks
   to peak in); the share of ticks the monitor would hold on (heads signal above hold, or a jump above jump_above),
   over all episodes and over the successful ones.
2. Faults (oasis_client.sim.faults), ``--fault-episodes`` each, struck at tick ``--fault-tick``: how many the
   monitor would hold on within 1 s (by the heads signal, by the jump, either), and how soon.
3. The first ``--compare`` episodes of the suite again with the monitor on: success against off.

    python benchmarks/monitor.py [--ckpt CKPT] [--episodes 150] [--fault-episodes 12] [--compare 50]

Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oasis_client.monitor import MonitorLimits
from oasis_client.sim.episodes import run_simulated
from oasis_client.sim.faults import FAULTS, with_fault
from oasis_client.sim.robot import MockRobot, RobotConfig
from oasis_client.sim.scoring import episode_plan
from oasis_server import checkpoint_to_load
from oasis_server.policy import Policy
from oasis_server.train.evaluate import MonitoredAnswers

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Episode:
    seed: int
    family: str
    success: bool
    gaps: list[float]  # position_mean_m of each chunk, in order
    jumps: list[float]  # previous_m of each chunk (0 for the first: nothing to compare)
    holds: dict[str, int]


def windowed(gaps: list[float], window: int) -> np.ndarray:
    """The monitor's signal after each chunk: the mean of the last ``window`` chunks' gaps."""
    values = np.asarray(gaps, np.float64)
    return np.array([values[max(0, i - window + 1) : i + 1].mean() for i in range(len(values))])


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for ``positive`` (Mann-Whitney, ties counted half)."""
    pos, neg = scores[positive], scores[~positive]
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def run_episode(
    robot: MockRobot,
    policy: Policy,
    seed: int,
    family: str,
    limits: MonitorLimits | None = None,
    fault: str | None = None,
    fault_tick: int = 0,
) -> Episode:
    instruction = robot.reset(task=family, seed=seed)
    metadata = policy.metadata
    answer = MonitoredAnswers(policy, robot)
    cameras = list(metadata.cameras)
    policy_fn = answer if fault is None else with_fault(answer, robot, fault, fault_tick, cameras, cameras[0])
    summary = run_simulated(
        robot, policy_fn, instruction, chunk_size=metadata.chunk_size, cameras=cameras, monitor=limits
    )
    gaps = [figures.position_mean_m for figures in answer.figures]
    jumps = [figures.previous_m or 0.0 for figures in answer.figures]
    return Episode(seed, family, bool(summary.success), gaps, jumps, dict(summary.hold_reasons))


def progress(label: str, done: int, total: int, started: float) -> None:
    rate = done / max(time.perf_counter() - started, 1e-9)
    print(f"\r{label}: {done}/{total} episodes, {rate:.2f} ep/s", end="\n" if done == total else "", file=sys.stderr)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", help="checkpoint (default: the bundled one)")
    parser.add_argument("--robot-config", default=str(REPO / "configs/robot/mock.yaml"))
    parser.add_argument("--episodes", type=int, default=150, help="the unchanged suite (default 150)")
    parser.add_argument("--seed", type=int, default=0, help="its first scene seed (default 0)")
    parser.add_argument("--fault-episodes", type=int, default=12, help="episodes per fault (default 12)")
    parser.add_argument("--fault-tick", type=int, default=10, help="the tick a fault strikes at (default 10)")
    parser.add_argument("--compare", type=int, default=50, help="episodes run again with the monitor on (default 50)")
    parser.add_argument("--window", type=int, default=5, help="chunks the signal averages (default 5)")
    parser.add_argument("--early", type=int, default=20, help="ticks every episode has, for a fair AUROC (20)")
    parser.add_argument("--slow-factor", type=float, default=0.5)
    parser.add_argument("--slow-above", type=float, help="metres (default: the checkpoint's calibration)")
    parser.add_argument("--hold-above", type=float, help="metres (default: the checkpoint's calibration)")
    parser.add_argument("--jump-above", type=float, help="metres (default: the checkpoint's calibration, if any)")
    args = parser.parse_args()

    policy = Policy.from_checkpoint(checkpoint_to_load(args.ckpt), device="cpu")
    calibration = policy.metadata.monitor
    slow = args.slow_above if args.slow_above is not None else calibration.get("slow_above")
    hold = args.hold_above if args.hold_above is not None else calibration.get("hold_above")
    jump = args.jump_above if args.jump_above is not None else calibration.get("jump_above")
    if slow is None or hold is None:
        parser.error("no thresholds: the checkpoint is not calibrated (oasis-ckpt calibrate-monitor); or give both")
    limits = MonitorLimits(float(slow), float(hold), args.window, args.slow_factor, "benchmark", jump)
    jump_limit = math.inf if jump is None else float(jump)
    robot = MockRobot(RobotConfig.from_yaml(args.robot_config))
    hz = robot.config.control_hz
    print(
        f"{policy.metadata.name} ({policy.metadata.sha256[:12]}) | stream, {hz:g} Hz | signal: mean position gap "
        f"over {args.window} chunks | slow above {slow * 100:.2f} cm, hold above {hold * 100:.2f} cm, jump above "
        f"{'none' if jump is None else f'{jump * 100:.2f} cm'}"
    )

    started = time.perf_counter()
    suite = []
    plan = episode_plan(args.episodes, args.seed, robot.settings.families)
    for i, (seed, family) in enumerate(plan):
        suite.append(run_episode(robot, policy, seed, family))
        progress("suite", i + 1, len(plan), started)
    failed = np.array([not e.success for e in suite])
    series = [windowed(e.gaps, args.window) for e in suite]
    # A failed episode runs to the step limit, a successful one ends early: the highest signal over the whole
    # episode has more ticks to peak in when it fails. The first --early ticks, which every episode has, are fair.
    scores = {
        "highest signal": np.array([s.max() for s in series]),
        "mean signal": np.array([s.mean() for s in series]),
        f"highest in the first {args.early} ticks": np.array([s[: args.early].max() for s in series]),
    }
    counts = f"{int(failed.sum())} failed, {int((~failed).sum())} succeeded; chance 0.5"
    rocs = ", ".join(f"{name} {auroc(score, failed):.3f}" for name, score in scores.items())
    print(
        f"1. suite, monitor off: {sum(e.success for e in suite)}/{len(suite)} succeed; AUROC for failure: {rocs} "
        f"({counts})"
    )
    for label, chosen in (("all", np.ones_like(failed)), ("successful", ~failed)):
        signals = np.concatenate([s for s, keep in zip(series, chosen) if keep])
        jumped = np.concatenate([np.asarray(e.jumps) > jump_limit for e, keep in zip(suite, chosen) if keep])
        print(
            f"   ticks of {label} episodes: held {np.mean((signals > hold) | jumped) * 100:.2f}% (heads above hold "
            f"{np.mean(signals > hold) * 100:.2f}%, jumps {np.mean(jumped) * 100:.2f}%), above slow "
            f"{np.mean(signals > slow) * 100:.2f}% of {len(signals)}; signal p50 / p95 / p98 "
            f"{np.percentile(signals, 50) * 100:.2f} / {np.percentile(signals, 95) * 100:.2f} / "
            f"{np.percentile(signals, 98) * 100:.2f} cm"
        )

    one_second = int(round(hz))
    fault_plan = episode_plan(args.fault_episodes, args.seed, robot.settings.families)
    for fault in FAULTS if args.fault_episodes > 0 else ():
        started = time.perf_counter()
        delays, peaks, by_heads, by_jump = [], [], 0, 0
        for i, (seed, family) in enumerate(fault_plan):
            episode = run_episode(robot, policy, seed, family, fault=fault, fault_tick=args.fault_tick)
            # Chunk i answers tick i (stream mode asks every tick): the second after the fault is chunks
            # fault_tick .. fault_tick + hz - 1.
            second = slice(args.fault_tick, args.fault_tick + one_second)
            after = windowed(episode.gaps, args.window)[second]
            jumped = np.asarray(episode.jumps)[second] > jump_limit
            peaks.append(after.max())
            by_heads += bool((after > hold).any())
            by_jump += bool(jumped.any())
            held = np.flatnonzero((after > hold) | jumped)
            if len(held):
                delays.append((held[0] + 1) / hz)
            progress(fault, i + 1, len(fault_plan), started)
        when = f", median {np.median(delays):.1f} s after" if delays else ""
        print(
            f"2. {fault:16s} held within 1 s in {len(delays)}/{len(fault_plan)} episodes{when} (heads {by_heads}, "
            f"jump {by_jump}); highest heads signal in that second p50 {np.median(peaks) * 100:.2f} cm "
            f"(min {min(peaks) * 100:.2f})"
        )

    compare = plan[: args.compare]
    if not compare:
        return 0
    started = time.perf_counter()
    on = []
    for i, (seed, family) in enumerate(compare):
        on.append(run_episode(robot, policy, seed, family, limits=limits))
        progress("monitor on", i + 1, len(compare), started)
    off_wins = sum(e.success for e in suite[: len(compare)])
    holds = sum(e.holds.get("monitor", 0) for e in on)
    print(
        f"3. the first {len(compare)} episodes: {off_wins} succeed with the monitor off, "
        f"{sum(e.success for e in on)} with it on ({holds} monitor holds)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
