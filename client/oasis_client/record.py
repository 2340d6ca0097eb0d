"""Record scripted-expert demonstrations on the mock robot as a LeRobot v3 dataset (``oasis-robot record``).

Episode ``i`` is task family ``FAMILIES[i % 3]`` (so the families stay balanced) on the scene drawn from seed
``seed + i``. The expert's commands pass through the same :class:`Safety` layer (step limits, gripper debounce)
as a policy's do in ``oasis-robot run``, so the recorded timing is the timing the policy will live with. Each
tick stores the cameras, the measured state and the expert's command *before* the safety layer (what the expert
meant). Episodes the expert does not finish successfully are left out and counted.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from oasis_client import se3
from oasis_client.recording import DatasetWriter
from oasis_client.robots.mock import MockRobot
from oasis_client.robots.mock_scene import FAMILIES
from oasis_client.safety import Safety

# Ticks the scene keeps running after success, so the final frames show the task done and the arm at rest.
SETTLE_TICKS = 4


@dataclass
class RecordSummary:
    """What :func:`record_episodes` wrote and what it skipped."""

    out_dir: Path
    episodes: int  # saved
    frames: int
    failed: int  # expert episodes that did not succeed (not saved)
    per_family: dict[str, int] = field(default_factory=dict)  # saved episodes per task family
    seeds: tuple[int, int] = (0, 0)  # [first, last] scene seed tried
    wall_s: float = 0.0


def run_expert_episode(robot: MockRobot, safety: Safety) -> list[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]]:
    """Drive the expert until success (plus a short settle) or the step limit; returns (images, state, action) ticks."""
    ticks = []
    settle = 0
    while not robot.episode_over and settle < SETTLE_TICKS:
        obs = robot.get_observation()
        target, gripper = robot.expert_target(obs)
        action = np.concatenate([se3.matrix_to_pose(target), [gripper]]).astype(np.float32)
        ticks.append((obs.images, obs.state, action))
        pose, safe_gripper, _ = safety.clamp(target, gripper, obs.pose, obs.gripper)
        robot.send_target(pose, safe_gripper)
        if robot.success():
            settle += 1
    return ticks


def record_episodes(
    robot: MockRobot,
    episodes: int,
    out_dir: str | Path,
    seed: int,
    fps: int | None = None,
    progress: bool = True,
    *,
    max_attempts_factor: int = 3,
    stream: TextIO = sys.stderr,
) -> RecordSummary:
    """Record ``episodes`` successful expert episodes from ``robot`` into a new dataset at ``out_dir``.

    ``fps`` defaults to the robot's control rate. Gives up (RuntimeError) after ``max_attempts_factor * episodes``
    tries, which only happens if the expert itself is broken.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    fps = int(round(fps if fps is not None else robot.config.control_hz))
    started = time.perf_counter()
    safety = Safety(robot.config.safety)
    summary = RecordSummary(Path(out_dir), 0, 0, 0, {family: 0 for family in FAMILIES})
    robot.connect()
    attempt = 0
    with DatasetWriter(out_dir, fps, robot.config.cameras, robot_type=robot.config.robot) as writer:
        while summary.episodes < episodes:
            if attempt >= max_attempts_factor * episodes:
                raise RuntimeError(
                    f"the scripted expert failed {summary.failed} of {attempt} episodes: "
                    f"stopping before {episodes} successes"
                )
            family = FAMILIES[summary.episodes % len(FAMILIES)]
            episode_seed = seed + attempt
            attempt += 1
            instruction = robot.reset(task=family, seed=episode_seed)
            safety.reset()
            ticks = run_expert_episode(robot, safety)
            if not robot.success():
                summary.failed += 1
                continue
            for images, state, action in ticks:
                writer.add_frame(images, state, action)
            writer.save_episode(instruction, {"success": True, "seed": episode_seed, "family": family})
            summary.episodes += 1
            summary.frames += len(ticks)
            summary.per_family[family] += 1
            if progress:
                rate = summary.episodes / (time.perf_counter() - started)
                eta = (episodes - summary.episodes) / rate
                print(
                    f"\rrecord {summary.episodes}/{episodes} episodes, {summary.frames} frames, "
                    f"{summary.failed} failed, {rate:.2f} ep/s, ETA {eta:.0f}s",
                    end="" if summary.episodes < episodes else "\n",
                    file=stream,
                    flush=True,
                )
    summary.seeds = (seed, seed + attempt - 1)
    summary.wall_s = time.perf_counter() - started
    return summary
