"""Closed-loop evaluation on the mock robot, in one process: policy, executor and simulation in lock-step.

Episodes follow :func:`oasis_client.sim.scoring.episode_plan` (the rule the recorder and ``oasis-robot run``
use, so disjoint seed ranges mean unseen scenes), beside the same baselines. The policy runs behind the stream
interface of ``oasis-robot run``'s loop (:mod:`oasis_client.sim.episodes`), in simulated time: each control tick
advances the scene by one period and inference takes no simulated time, so a run is deterministic per seed and
as fast as the CPU allows. By default the executor runs each chunk to its end before asking again (``sync``, the
paper's evaluation mode); ``stream`` infers at every tick, as `oasis-robot run` does against a server that keeps
up. Either way commands pass the same :class:`Safety` layer as on a real arm. An episode succeeds as soon as the scene
satisfies its instruction, and fails when the mock's ``episode_steps`` run out.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, TextIO

import numpy as np
import yaml

from oasis_client import wire
from oasis_client.sim.episodes import MODES, Mode, run_simulated
from oasis_client.sim.robot import MockRobot, RobotConfig
from oasis_client.sim.scoring import (
    EXPERT,
    ZERO,
    EpisodeResult,
    Runner,
    episode_plan,
    format_table,
    run_expert_episode,
    run_zero_action_episode,
)
from oasis_server import checkpoint_to_load
from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.config_models import yaml_error_line
from oasis_server.consistency import consistency
from oasis_server.policy import Observation, Policy, PolicyLike, PolicyOutput

REPO = Path(__file__).resolve().parents[2]


@dataclass
class MonitoredPlan:
    """A policy output with its consistency figures, as a served chunk carries them."""

    actions: np.ndarray
    trajectory: np.ndarray
    targets: np.ndarray
    consistency: wire.Consistency


class MonitoredAnswers:
    """An in-process policy for one episode on ``robot`` whose plans carry what the server sends with each chunk
    (:func:`oasis_server.consistency.consistency`: the heads' gap, and the jump from this episode's previous plan
    over the control steps since it), so a run's consistency monitor sees what it sees against ``oasis-serve``.
    ``figures``: each plan's, in order."""

    def __init__(self, policy: Policy, robot: MockRobot) -> None:
        metadata = policy.metadata
        self.policy = policy
        self.robot = robot
        self.extrinsic = np.asarray(metadata.extrinsics[metadata.trajectory_frame])
        self.figures: list[wire.Consistency] = []
        self._previous: tuple[np.ndarray, int] | None = None  # the last plan's targets and the tick it answered

    def __call__(self, images: Mapping[str, Any], state: np.ndarray, instruction: str) -> MonitoredPlan:
        out = self.policy.infer([Observation(dict(images), state, instruction)])[0]
        tick = self.robot.steps
        since = None if self._previous is None else (self._previous[0], tick - self._previous[1])
        figures = consistency(out.trajectory, out.targets, self.extrinsic, since)
        self._previous = (out.targets, tick)
        self.figures.append(figures)
        return MonitoredPlan(out.actions, out.trajectory, out.targets, figures)


def run_policy_episode(
    robot: MockRobot, policy: PolicyLike, seed: int, family: str, mode: Mode = "sync"
) -> EpisodeResult:
    """One episode of ``policy`` driving ``robot`` through a ChunkExecutor in ``mode`` (stream: a new chunk every
    tick, as `oasis-robot run` gets from a server that keeps up)."""
    instruction = robot.reset(task=family, seed=seed)

    def answer(images: Mapping[str, Any], state: np.ndarray, instruction: str) -> PolicyOutput:
        return policy.infer([Observation(dict(images), state, instruction)])[0]

    metadata = policy.metadata
    summary = run_simulated(
        robot, answer, instruction, mode=mode, chunk_size=metadata.chunk_size, cameras=metadata.cameras
    )
    return EpisodeResult(seed, family, instruction, bool(summary.success), summary.steps)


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
    plan = episode_plan(episodes, seed, robot.settings.families)
    results: dict[str, list[EpisodeResult]] = {name: [] for name in runners}
    for name, runner in runners.items():
        started = time.perf_counter()
        for i, (episode_seed, family) in enumerate(plan):
            results[name].append(runner(robot, episode_seed, family))
            if progress:
                rate = (i + 1) / (time.perf_counter() - started)
                wins = sum(r.success for r in results[name])
                print(
                    f"\reval {name}: {i + 1}/{episodes} episodes, {wins} successes, {rate:.2f} ep/s",
                    end="\n" if i + 1 == episodes else "",
                    file=stream,
                    flush=True,
                )
    return results


def policy_runner(policy: PolicyLike, mode: Mode = "sync") -> Runner:
    return lambda robot, seed, family: run_policy_episode(robot, policy, seed, family, mode)


def evaluate_with_baselines(
    robot: MockRobot,
    policies: Mapping[str, PolicyLike],
    episodes: int,
    seed: int,
    *,
    mode: Mode = "sync",
    progress: bool = True,
) -> dict[str, list[EpisodeResult]]:
    """The given policies, then the scripted expert and the zero-action policy, on the same episodes."""
    runners: dict[str, Runner] = {name: policy_runner(policy, mode) for name, policy in policies.items()}
    runners[EXPERT] = run_expert_episode
    runners[ZERO] = run_zero_action_episode
    return evaluate(robot, runners, episodes, seed, progress=progress)


def mock_policy_parser(description: str) -> argparse.ArgumentParser:
    """The arguments every in-process mock tool takes: a checkpoint and the mock robot's config."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--ckpt", help="checkpoint (default: the bundled one, where the install has one)")
    parser.add_argument("--robot", default=str(REPO / "configs" / "robot" / "mock.yaml"), help="mock robot config")
    return parser


def load_policy_and_robot(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[Policy, RobotConfig]:
    """The policy of ``--ckpt`` on the CPU and the ``--robot`` config; a bad path or file is one line, exit 2."""

    def refuse(message: str) -> NoReturn:
        parser.exit(2, f"{parser.prog}: error: {message}\n")  # no usage block: the arguments parsed

    try:
        ckpt = checkpoint_to_load(args.ckpt)
    except ValueError as exc:
        refuse(str(exc))
    try:
        policy = Policy.from_checkpoint(ckpt, device="cpu", dtype="float32")
    except (CheckpointError, ValueError) as e:
        refuse(str(e) if str(ckpt) in str(e) else f"--ckpt {ckpt}: {e}")
    try:
        config = RobotConfig.from_yaml(args.robot)
    except FileNotFoundError:
        refuse(f"--robot {args.robot}: no such file")
    except (OSError, ValueError) as e:  # from_yaml's messages name the file
        refuse(str(e) if str(args.robot) in str(e) else f"--robot {args.robot}: {e}")
    except yaml.YAMLError as e:
        refuse(yaml_error_line(e))
    return policy, config


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m oasis_server.train.evaluate [--ckpt FILE] [--episodes 50] [--seed S]``: the table, in-process."""
    parser = mock_policy_parser("Closed-loop success on the mock suite, beside the baselines.")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the first episode")
    parser.add_argument("--mode", choices=MODES, default="sync", help="chunk execution (default sync)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    policy, config = load_policy_and_robot(parser, args)
    robot = MockRobot(config, seed=args.seed)
    results = evaluate_with_baselines(robot, {policy.metadata.name: policy}, args.episodes, args.seed, mode=args.mode)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
