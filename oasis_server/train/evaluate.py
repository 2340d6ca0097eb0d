"""Closed-loop evaluation on the mock robot, in one process: policy, executor (sync mode) and simulation in lock-step.

Episode ``i`` of a run with seed ``S`` is task family ``FAMILIES[i % 3]`` on the scene of seed ``S + i`` (the
recorder uses the same rule, so disjoint seed ranges mean unseen scenes). Time is simulated: each control tick
advances the scene by one period and inference takes no simulated time, so a run is deterministic per seed and
as fast as the CPU allows. The executor runs each chunk to its end before asking again (the paper's evaluation
mode), through the same :class:`Safety` layer as on a real arm. An episode succeeds as soon as the scene
satisfies its instruction, and fails when the mock's ``episode_steps`` run out.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TextIO

import numpy as np
from oasis_client.executor import Chunk, ChunkExecutor, Command
from oasis_client.robots.mock import MockRobot
from oasis_client.robots.mock_scene import FAMILIES
from oasis_client.safety import Safety

from oasis_server.policy import Observation, PolicyLike, PolicyMetadata, PolicyOutput

EXPERT = "scripted expert"
ZERO = "zero-action"


@dataclass(frozen=True)
class EpisodeResult:
    """One closed-loop episode."""

    seed: int
    family: str
    instruction: str
    success: bool
    steps: int  # control ticks until success or the step limit


Runner = Callable[[MockRobot, int, str], EpisodeResult]  # (robot, scene seed, task family) -> one episode


def episode_plan(episodes: int, seed: int, families: Sequence[str] = FAMILIES) -> list[tuple[int, str]]:
    """(scene seed, task family) of each episode of a run."""
    return [(seed + i, families[i % len(families)]) for i in range(episodes)]


class ZeroActionPolicy:
    """A policy that never moves: zero relative motion, gripper open (the floor any real policy must beat)."""

    def __init__(self, cameras: Sequence[str], chunk_size: int = 8) -> None:
        self.chunk_size = chunk_size
        self.metadata = PolicyMetadata(
            name=ZERO, sha256="", params=0, cameras=list(cameras), image_size=(0, 0), chunk_size=chunk_size,
            state_dim=7, action_dim=7, action_space={"frame": "ee", "rotation": "axis_angle",
                                                     "gripper": {"open": 0.0, "close": 1.0}},
            trajectory_frame=cameras[0],
        )  # fmt: skip

    def infer(self, batch: list[Observation]) -> list[PolicyOutput]:
        outputs = []
        for obs in batch:
            hold = np.concatenate([np.asarray(obs.state[:6], np.float32), [0.0]]).astype(np.float32)
            outputs.append(
                PolicyOutput(
                    actions=np.zeros((self.chunk_size, 7), np.float32),
                    trajectory=np.zeros((self.chunk_size, 6), np.float32),
                    targets=np.tile(hold, (self.chunk_size, 1)),
                )
            )
        return outputs


def run_policy_episode(robot: MockRobot, policy: PolicyLike, seed: int, family: str) -> EpisodeResult:
    """One episode of ``policy`` driving ``robot`` through a sync-mode ChunkExecutor."""
    instruction = robot.reset(task=family, seed=seed)
    hz = robot.config.control_hz
    chunk_size = policy.metadata.chunk_size
    executor = ChunkExecutor(hz, mode="sync", safety=Safety(robot.config.safety, chunk_size=chunk_size),
                             chunk_size=chunk_size)  # fmt: skip
    executor.start_episode(0)
    cameras = policy.metadata.cameras
    seq = 0
    while not robot.episode_over:
        if robot.success():
            return EpisodeResult(seed, family, instruction, True, robot.steps)
        now = robot.steps / hz
        wants = executor.wants_observation(now)
        obs = robot.get_observation(render=wants)
        if wants:
            images = {name: obs.images[name] for name in cameras}
            out = policy.infer([Observation(images, obs.state, instruction)])[0]
            executor.observation_sent(seq, now)
            executor.add_chunk(Chunk(seq, 0, now, out.targets, out.actions, out.trajectory, now), now)
            seq += 1
        command = executor.tick(now, obs.pose, obs.gripper)
        if isinstance(command, Command):
            robot.send_target(command.pose, command.gripper)
        else:
            robot.hold(command.reason)
    return EpisodeResult(seed, family, instruction, robot.success(), robot.steps)


def run_expert_episode(robot: MockRobot, seed: int, family: str) -> EpisodeResult:
    """One episode of the scripted expert through the same safety layer."""
    instruction = robot.reset(task=family, seed=seed)
    safety = Safety(robot.config.safety)
    while not robot.episode_over:
        if robot.success():
            return EpisodeResult(seed, family, instruction, True, robot.steps)
        obs = robot.get_observation(render=False)
        target, gripper = robot.expert_target(obs)
        pose, safe_gripper, _ = safety.clamp(target, gripper, obs.pose, obs.gripper)
        robot.send_target(pose, safe_gripper)
    return EpisodeResult(seed, family, instruction, robot.success(), robot.steps)


def evaluate(
    robot: MockRobot,
    runners: Mapping[str, Runner],
    episodes: int,
    seed: int,
    *,
    progress: bool = True,
    stream: TextIO = sys.stderr,
) -> dict[str, list[EpisodeResult]]:
    """Run every runner on the same episodes (same seeds, same families); results per runner name."""
    plan = episode_plan(episodes, seed)
    results: dict[str, list[EpisodeResult]] = {name: [] for name in runners}
    for name, runner in runners.items():
        started = time.perf_counter()
        for i, (episode_seed, family) in enumerate(plan):
            results[name].append(runner(robot, episode_seed, family))
            if progress:
                rate = (i + 1) / (time.perf_counter() - started)
                wins = sum(r.success for r in results[name])
                print(f"\reval {name}: {i + 1}/{episodes} episodes, {wins} successes, {rate:.2f} ep/s",
                      end="\n" if i + 1 == episodes else "", file=stream, flush=True)  # fmt: skip
    return results


def policy_runner(policy: PolicyLike) -> Runner:
    return lambda robot, seed, family: run_policy_episode(robot, policy, seed, family)


def evaluate_with_baselines(
    robot: MockRobot, policies: Mapping[str, PolicyLike], episodes: int, seed: int, *, progress: bool = True
) -> dict[str, list[EpisodeResult]]:
    """The given policies, then the scripted expert and the zero-action policy, on the same episodes."""
    cameras = next(iter(policies.values())).metadata.cameras if policies else [c.name for c in robot.config.cameras]
    runners: dict[str, Runner] = {name: policy_runner(policy) for name, policy in policies.items()}
    runners[EXPERT] = run_expert_episode
    runners[ZERO] = policy_runner(ZeroActionPolicy(cameras))
    return evaluate(robot, runners, episodes, seed, progress=progress)


def success_rates(results: Sequence[EpisodeResult]) -> dict[str, tuple[int, int]]:
    """{family: (successes, episodes)} plus "overall"."""
    rates: dict[str, tuple[int, int]] = {}
    for family in FAMILIES:
        mine = [r for r in results if r.family == family]
        if mine:
            rates[family] = (sum(r.success for r in mine), len(mine))
    rates["overall"] = (sum(r.success for r in results), len(results))
    return rates


def format_table(results: Mapping[str, Sequence[EpisodeResult]]) -> str:
    """Success per task family (rows) for each runner (columns), as ``wins/episodes pct``."""
    rates = {name: success_rates(r) for name, r in results.items()}
    rows = [f for f in (*FAMILIES, "overall") if any(f in r for r in rates.values())]
    width = max(14, *(len(n) + 2 for n in results))
    lines = ["task".ljust(13) + "".join(name.rjust(width) for name in results)]
    for row in rows:
        cells = []
        for name in results:
            wins, total = rates[name].get(row, (0, 0))
            cells.append((f"{wins}/{total} {100 * wins / total:.0f}%" if total else "-").rjust(width))
        lines.append(row.ljust(13) + "".join(cells))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m oasis_server.train.evaluate [--ckpt FILE] [--episodes 50] [--seed S]``: the table, in-process."""
    import argparse
    from pathlib import Path

    from oasis_client.robots.base import RobotConfig

    from oasis_server.policy import Policy

    repo = Path(__file__).resolve().parents[2]
    parser = argparse.ArgumentParser(description="Closed-loop success on the mock suite, beside the baselines.")
    bundled = Path(__file__).resolve().parents[1] / "assets" / "oasis-tiny-mock.safetensors"
    parser.add_argument("--ckpt", default=str(bundled), help="checkpoint (default: the bundled one)")
    parser.add_argument("--robot", default=str(repo / "configs" / "robot" / "mock.yaml"))
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the first episode")
    args = parser.parse_args(argv)
    policy = Policy.from_checkpoint(args.ckpt, device="cpu", dtype="float32")
    robot = MockRobot(RobotConfig.from_yaml(args.robot), seed=args.seed)
    results = evaluate_with_baselines(robot, {policy.metadata.name: policy}, args.episodes, args.seed)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
