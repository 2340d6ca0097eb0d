"""Scoring on the mock suite: which episodes a run poses, the two baselines, and the per-task table.

Episode ``i`` of a run with seed ``S`` is task family ``FAMILIES[i % 3]`` on the scene of seed ``S + i``; the
recorder, ``oasis-robot run --robot mock`` and the in-process evaluator all follow this rule, so disjoint seed
ranges mean unseen scenes and every runner on the same ``(episodes, seed)`` faces the same tasks.
The baselines run in simulated time through the loop of ``oasis-robot run`` (:mod:`~oasis_client.sim.episodes`):
the scripted expert (the ceiling) and a zero-action policy that only holds (the floor any real policy must beat).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from oasis_client.sim.episodes import run_expert, run_simulated, zero_action
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scene import FAMILIES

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


Runner = Callable[[MockRobot, int, str], EpisodeResult]  # (robot, scene seed, task) -> one episode


def episode_plan(episodes: int, seed: int, families: Sequence[str] = FAMILIES) -> list[tuple[int, str]]:
    """(scene seed, task family) of each episode of a run."""
    return [(seed + i, families[i % len(families)]) for i in range(episodes)]


def run_expert_episode(robot: MockRobot, seed: int, task: str) -> EpisodeResult:
    """The scripted expert on ``task`` (a family or an instruction) in the scene of ``seed``."""
    instruction = robot.reset(task=task, seed=seed)
    summary = run_expert(robot, instruction)
    return EpisodeResult(seed, robot.task.family, instruction, bool(summary.success), summary.steps)


def run_zero_action_episode(robot: MockRobot, seed: int, task: str) -> EpisodeResult:
    """A policy that never moves: the arm holds at home, gripper open, for the whole episode."""
    instruction = robot.reset(task=task, seed=seed)
    summary = run_simulated(robot, zero_action, instruction)
    return EpisodeResult(seed, robot.task.family, instruction, bool(summary.success), summary.steps)


def run_baselines(robot: MockRobot, episodes: Sequence[tuple[int, str]]) -> dict[str, list[EpisodeResult]]:
    """Expert and zero-action on the given (seed, task) episodes; ``robot`` must advance on each command."""
    if not robot.settings.advance_on_command:
        raise ValueError("baselines run in simulated time: the mock needs advance_on_command: true")
    runners: dict[str, Runner] = {EXPERT: run_expert_episode, ZERO: run_zero_action_episode}
    return {name: [runner(robot, seed, task) for seed, task in episodes] for name, runner in runners.items()}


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
