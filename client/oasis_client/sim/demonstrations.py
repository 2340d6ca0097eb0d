"""Record scripted-expert demonstrations on the mock robot as a LeRobot v3 dataset (``oasis-robot record``).

Episode ``i`` is task family ``F[i % len(F)]`` of the robot's families F (``adapter.families``, all of
``scene.FAMILIES`` by default; so the families stay balanced) on the scene drawn from seed ``seed + i``.
``family_weights`` repeats a family in F (``{"stack": 2}``: put, push, stack, stack, put, ...), for a task that
needs more demonstrations than the others. With
``tasks_per_scene`` K > 1, each scene is recorded K times with K different tasks of its family (other blocks
first), from the same start pose: scene ``j`` (seed ``seed + j``) is family ``F[j % len(F)]`` and
episodes ``jK .. jK + K - 1``. Then the first frames of those episodes are identical and only the instruction tells
them apart, so a policy cannot learn its demonstrations from the image alone.

The expert's commands pass through the same :class:`Safety` layer (step limits, gripper debounce) as a policy's do
in ``oasis-robot run``, so the recorded timing is the timing the policy will live with. Each tick stores the
cameras, the measured state and the expert's command *before* the safety layer (what the expert meant). Episodes
the expert does not finish successfully are left out and counted.

``noise_m`` > 0 records DART-style corrections: now and then the arm is pushed off the expert's path for a few
ticks (the executed target is the expert's plus a smooth offset of up to ``noise_m``) while the recorded action
stays the expert's own command, so the dataset shows states off the demonstrated path and the way back. Train on
such data with ``pose_source: action`` (motion from the measured pose to the expert's targets): measured motion
would teach the perturbation itself.

``camera_jitter_m`` / ``camera_jitter_deg`` > 0 render scenes (a ``camera_jitter_share`` of them; all by default)
from fixed cameras moved off their calibration, up to that far and that many degrees in the camera's own frame,
drawn from the scene's seed, as cameras bumped and never recalibrated are. Each episode stores where its fixed
cameras really were (``cameras/<name>/extrinsic`` in meta/episodes, a 4x4 base_from_camera) and training takes its
trajectory labels in that frame. The robot's calibration (info.json's ``camera.extrinsic``) stays the nominal pose,
so the trajectory head can only be right by reading the camera's pose off the image, and then a camera moved after
calibration shows in the consistency monitor.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from oasis_client import se3
from oasis_client.lerobot_writer import DatasetWriter
from oasis_client.robots.base import RobotConfig
from oasis_client.sim.episodes import ExpertPolicy, run_expert
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scene import MockTask, MockTaskSuite

# Ticks the task is seen done before the recording stops, so the final frames show it done and the arm at rest.
SETTLE_TICKS = 4
# Stored with every dataset and compared by oasis-train's recipe check: raised whenever the same record settings
# come to give other demonstrations (2: hover offsets kept to the bottom of each descent).
RECORDER_VERSION = 2


@dataclass
class RecordSummary:
    """What :func:`record_episodes` wrote and what it skipped."""

    out_dir: Path
    episodes: int  # saved
    frames: int
    scenes: int  # scenes with at least one saved episode
    failed: int  # expert episodes that did not succeed (not saved)
    per_family: dict[str, int] = field(default_factory=dict)  # saved episodes per task family
    seeds: tuple[int, int] = (0, 0)  # [first, last] scene seed tried
    wall_s: float = 0.0


class Perturbation:
    """Bursts of position offset: each quiet tick starts one with probability ``rate``; a burst eases towards a
    random offset (horizontal up to ``max_m``, vertical a third of that) for 3-8 ticks, then eases back to zero.
    Bursts start only while the expert travels (the caller says when): it waits at each waypoint until the arm is
    back on it, so grasps and releases happen where it meant them."""

    def __init__(self, max_m: float, rng: np.random.Generator, rate: float = 0.05, ease: float = 0.5) -> None:
        self.max_m = max_m
        self.rng = rng
        self.rate = rate
        self.ease = ease
        self.offset = np.zeros(3)
        self._goal = np.zeros(3)
        self._ticks_left = 0

    def step(self, travelling: bool) -> np.ndarray:
        """The offset (3,) to add to this tick's target position."""
        if self._ticks_left == 0 and travelling and self.rng.random() < self.rate:
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            radius = self.rng.uniform(0.25, 1.0) * self.max_m
            vertical = self.rng.uniform(-1.0, 1.0) * self.max_m / 3.0
            self._goal = np.array([radius * np.cos(angle), radius * np.sin(angle), vertical])
            self._ticks_left = int(self.rng.integers(3, 9))
        if self._ticks_left > 0:
            self._ticks_left -= 1
            self.offset = self.offset + self.ease * (self._goal - self.offset)
        else:
            self.offset = (1.0 - self.ease) * self.offset
        return self.offset


class HoverOffset:
    """Misses on the way down: when the expert leaves a hover point to descend (onto a block to grasp or push, into
    the bowl, onto the block to stack on), with probability ``probability`` the arm is sent a horizontal offset of
    ``min_share``..1 x ``max_m`` beside the expert's command. The offset is kept while the expert goes on down and
    eases back (by ``ease`` a tick) once the command stops descending, so the expert, which waits at the bottom for
    the arm, grasps, releases or pushes only once it is there. The frames show the gripper beside its target on the
    way down and at the bottom, seen from the wrist at close range, and the way onto it: the final alignment that
    demonstrations from a perfect expert never show. The caller says which axes of the offset to keep on each tick
    (a push keeps only the one across its direction: along it, closed fingers would come down on the block).

    Not above the point: an offset there, with the expert waiting until the arm was back before it went down, taught
    the policy to wait above its target for an alignment finer than it can see (it hovered there, never descending).
    And not only on the way down: offsets eased back before the bottom never showed the arm beside its block at grasp
    height, and a policy that arrived there 2-4 cm off stayed, its chunks saying "close next tick" at every re-plan.
    """

    def __init__(
        self,
        max_m: float,
        rng: np.random.Generator,
        probability: float = 0.75,
        min_share: float = 0.3,
        ease: float = 0.6,
    ) -> None:
        self.max_m = max_m
        self.rng = rng
        self.probability = probability
        self.min_share = min_share
        self.ease = ease
        self.offset = np.zeros(3)
        self._was_hovering = False

    def step(self, hovering: bool, keep: np.ndarray | None = None) -> np.ndarray:
        """The offset (3,) to add to this tick's target position; ``hovering``: the expert commands a hover point;
        ``keep``: (3,) bools, the axes of the offset kept this tick (the rest ease back; default: all ease)."""
        leaving = self._was_hovering and not hovering
        self._was_hovering = hovering
        if leaving and self.rng.random() < self.probability:
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            radius = self.rng.uniform(self.min_share, 1.0) * self.max_m
            self.offset = np.array([radius * np.cos(angle), radius * np.sin(angle), 0.0])
        else:
            kept = np.zeros(3, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
            self.offset = np.where(kept, self.offset, (1.0 - self.ease) * self.offset)
        return self.offset


def other_tasks(scene_tasks: list[MockTask], first: MockTask, count: int, rng: np.random.Generator) -> list[MockTask]:
    """Up to ``count`` of ``scene_tasks`` besides ``first``, in random order, tasks on blocks not yet used first."""
    rest = [scene_tasks[i] for i in rng.permutation(len(scene_tasks)) if scene_tasks[i] != first]
    chosen: list[MockTask] = []
    used = {first.color}
    for prefer_new_block in (True, False):
        for task in rest:
            if len(chosen) < count and task not in chosen and (task.color not in used or not prefer_new_block):
                chosen.append(task)
                used.add(task.color)
    return chosen


@dataclass(frozen=True)
class SceneJob:
    """What one scene's recording depends on (picklable: workers record scenes in other processes)."""

    seed: int
    family: str
    tasks_per_scene: int
    noise_m: float
    hover_noise_m: float
    camera_jitter_m: float = 0.0
    camera_jitter_deg: float = 0.0
    camera_jitter_share: float = 1.0


# (instruction, task number in the scene, ticks or None where the expert failed) per task of a scene
SceneEpisodes = list[tuple[str, int, list | None]]  # type: ignore[type-arg]


def camera_jitter(rng: np.random.Generator, max_m: float, max_deg: float) -> np.ndarray:
    """A 4x4 camera_from_moved: a shift uniform in the ball of radius ``max_m`` and a turn about a uniform axis by
    up to ``max_deg`` degrees (uniform)."""
    direction = rng.normal(size=3)
    shift = direction / np.linalg.norm(direction) * max_m * rng.uniform() ** (1.0 / 3.0)
    axis = rng.normal(size=3)
    turn = axis / np.linalg.norm(axis) * np.deg2rad(max_deg) * rng.uniform()
    return se3.pose_to_matrix(np.concatenate([shift, turn]))


def scene_camera_moves(robot: MockRobot, job: SceneJob) -> dict[str, np.ndarray]:
    """camera_from_moved for each of the robot's fixed cameras in the scene of ``job`` (none without jitter)."""
    if job.camera_jitter_m <= 0 and job.camera_jitter_deg <= 0:
        return {}
    rng = np.random.default_rng([job.seed, 4])
    if rng.uniform() >= job.camera_jitter_share:
        return {}  # this scene's cameras stay where they were calibrated
    fixed = [camera.name for camera in robot.config.cameras if camera.extrinsic is not None]
    return {name: camera_jitter(rng, job.camera_jitter_m, job.camera_jitter_deg) for name in fixed}


_worker_robot: MockRobot | None = None


def _start_worker(config: RobotConfig) -> None:
    global _worker_robot
    _worker_robot = MockRobot(config)
    _worker_robot.connect()


def _record_scene_in_worker(job: SceneJob) -> SceneEpisodes:
    assert _worker_robot is not None, "worker not started"
    return record_scene(_worker_robot, job)


def record_scene(robot: MockRobot, job: SceneJob) -> SceneEpisodes:
    """The expert's episodes on the scene of ``job.seed``: (instruction, task number in the scene, ticks or None where
    the expert failed) for each of the scene's tasks. Depends on nothing but ``job`` (and the robot's config)."""
    robot.reset(task=job.family, seed=job.seed)
    tasks = [robot.task]
    if job.tasks_per_scene > 1:
        scene_tasks = MockTaskSuite(tuple(robot.settings.families)).family_tasks(robot.scene, job.family)
        order = np.random.default_rng([job.seed, 2])
        tasks += other_tasks(scene_tasks, robot.task, job.tasks_per_scene - 1, order)
    cameras = [camera.name for camera in robot.config.cameras]
    moves = scene_camera_moves(robot, job)
    episodes = []
    for k, task in enumerate(tasks):
        if k:
            robot.retask(task)
        for name, move in moves.items():  # a new task puts the cameras back: move them again
            robot.knock_camera(name, move)
        noise_seed = [job.seed, 1] if k == 0 else [job.seed, 1, k]
        perturbation = Perturbation(job.noise_m, np.random.default_rng(noise_seed)) if job.noise_m > 0 else None
        hover_seed = [job.seed, 3] if k == 0 else [job.seed, 3, k]
        hover = HoverOffset(job.hover_noise_m, np.random.default_rng(hover_seed)) if job.hover_noise_m > 0 else None
        expert = ExpertPolicy(robot, perturbation, hover, recording=True)
        summary = run_expert(robot, task.instruction, expert, cameras, success_ticks=SETTLE_TICKS)
        episodes.append((task.instruction, k, expert.ticks if summary.success else None))
    return episodes


def _scene_results(
    robot: MockRobot, jobs: Iterator[SceneJob], workers: int
) -> Iterator[tuple[SceneJob, SceneEpisodes]]:
    """Each job with its ``record_scene``, in order; with ``workers`` > 1 in that many processes, a few scenes ahead."""
    if workers == 1:
        for job in jobs:
            yield job, record_scene(robot, job)
        return
    import multiprocessing

    # spawn, not fork: the caller may hold threads (torch's) that a forked child would inherit stuck.
    pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_start_worker, initargs=(robot.config,))
    pending: deque = deque()  # type: ignore[type-arg]
    orderly = False
    try:
        for job in jobs:
            pending.append((job, pool.apply_async(_record_scene_in_worker, (job,))))
            if len(pending) >= 2 * workers:
                done, task = pending.popleft()
                yield done, task.get()
        while pending:
            done, task = pending.popleft()
            yield done, task.get()
        orderly = True
    except GeneratorExit:
        # The caller has what it needs. Terminating busy workers can hang the pool (one killed while it holds the
        # result queue's lock), so the scenes under way finish first.
        for _, task in pending:
            task.wait()
        orderly = True
        raise
    finally:
        if orderly:
            pool.close()
        else:
            pool.terminate()  # an error or Ctrl-C: stop at once
        pool.join()


def family_cycle(families: Sequence[str], weights: Mapping[str, int]) -> tuple[str, ...]:
    """The families of consecutive scenes, one turn: each of ``families`` in order, ``weights[f]`` times (default 1)."""
    unknown = sorted(set(weights) - set(families))
    if unknown:
        raise ValueError(f"family weights name {unknown}, which this robot does not pose (it poses {list(families)})")
    bad = {f: w for f, w in weights.items() if not isinstance(w, int) or isinstance(w, bool) or w < 1}
    if bad:
        raise ValueError(f"family weights must be whole numbers of at least 1, got {bad}")
    return tuple(f for f in families for _ in range(weights.get(f, 1)))


def _report(summary: RecordSummary, episodes: int, started: float, stream: TextIO) -> None:
    """The progress line: redrawn in place on a terminal; in a log (not a terminal), a line at each tenth."""
    terminal = stream.isatty()
    done = summary.episodes
    if not terminal and done < episodes and done * 10 // episodes == (done - 1) * 10 // episodes:
        return
    rate = done / (time.perf_counter() - started)
    line = (
        f"record {done}/{episodes} episodes, {summary.frames} frames, {summary.failed} failed, "
        f"{rate:.2f} ep/s, ETA {(episodes - done) / rate:.0f}s"
    )
    if terminal:
        print(f"\r{line}", end="" if done < episodes else "\n", file=stream, flush=True)
    else:
        print(line, file=stream, flush=True)


def record_episodes(
    robot: MockRobot,
    episodes: int,
    out_dir: str | Path,
    seed: int,
    fps: int | None = None,
    progress: bool = True,
    *,
    max_attempts_factor: int = 3,
    noise_m: float = 0.0,
    hover_noise_m: float = 0.0,
    camera_jitter_m: float = 0.0,
    camera_jitter_deg: float = 0.0,
    camera_jitter_share: float = 1.0,
    tasks_per_scene: int = 1,
    family_weights: Mapping[str, int] | None = None,
    workers: int = 1,
    video: bool = False,
    stream: TextIO = sys.stderr,
) -> RecordSummary:
    """Record ``episodes`` successful expert episodes from ``robot`` into a new dataset at ``out_dir``.

    ``fps`` defaults to the robot's control rate; ``noise_m`` > 0 perturbs the arm (:class:`Perturbation`, drawn
    from the episode's seed); ``camera_jitter_m`` / ``camera_jitter_deg`` > 0 move the fixed cameras off their
    calibration in ``camera_jitter_share`` of the scenes (see the module's docstring); ``tasks_per_scene`` records
    each scene with that many different tasks (fewer where the scene admits fewer); ``family_weights`` records that
    many scenes of a family per turn of the others' one. ``workers`` > 1 records scenes in that many processes; the
    dataset is the same. ``video`` stores the cameras as MP4 video features (LeRobot's usual layout) instead of PNG
    images in the parquet files.
    Gives up (RuntimeError) after ``max_attempts_factor * episodes`` tries, which only happens if the expert itself
    is broken.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if noise_m < 0:
        raise ValueError(f"noise_m must be zero or positive, got {noise_m}")
    if hover_noise_m < 0:
        raise ValueError(f"hover_noise_m must be zero or positive, got {hover_noise_m}")
    if camera_jitter_m < 0 or camera_jitter_deg < 0:
        raise ValueError(
            "camera_jitter_m and camera_jitter_deg must be zero or positive, got "
            f"{camera_jitter_m}, {camera_jitter_deg}"
        )
    if not 0.0 <= camera_jitter_share <= 1.0:
        raise ValueError(f"camera_jitter_share must be within [0, 1], got {camera_jitter_share}")
    if tasks_per_scene < 1:
        raise ValueError(f"tasks_per_scene must be at least 1, got {tasks_per_scene}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    fps = int(round(fps if fps is not None else robot.config.control_hz))
    started = time.perf_counter()
    families = family_cycle(robot.settings.families, family_weights or {})
    summary = RecordSummary(
        Path(out_dir),
        episodes=0,
        frames=0,
        scenes=0,
        failed=0,
        per_family={family: 0 for family in robot.settings.families},
    )
    robot.connect()
    attempt = scenes_tried = 0
    recording = {
        "noise_m": noise_m,
        "hover_noise_m": hover_noise_m,
        "camera_jitter_m": camera_jitter_m,
        "camera_jitter_deg": camera_jitter_deg,
        "camera_jitter_share": camera_jitter_share,
        "tasks_per_scene": tasks_per_scene,
        "family_weights": dict(family_weights or {}),
        "recorder": RECORDER_VERSION,
    }
    jobs = (
        SceneJob(
            seed + j,
            families[j % len(families)],
            tasks_per_scene,
            noise_m,
            hover_noise_m,
            camera_jitter_m,
            camera_jitter_deg,
            camera_jitter_share,
        )
        for j in itertools.count()
    )
    with DatasetWriter(
        out_dir,
        fps,
        robot.config.cameras,
        robot_type=robot.config.robot,
        video=video,
        robot_settings=robot.config.adapter,
        recording=recording,
    ) as writer:
        results = _scene_results(robot, jobs, workers)
        calibrated = {camera.name: camera.extrinsic for camera in robot.config.cameras}
        while summary.episodes < episodes:
            if attempt >= max_attempts_factor * episodes:
                raise RuntimeError(
                    f"the scripted expert failed {summary.failed} of {attempt} episodes: "
                    f"stopping before {episodes} successes"
                )
            job, scene = next(results)
            scenes_tried += 1
            saved = 0
            where = {
                f"cameras/{name}/extrinsic": (np.asarray(calibrated[name]) @ move).tolist()
                for name, move in scene_camera_moves(robot, job).items()
            }
            for instruction, k, ticks in scene:
                if summary.episodes == episodes:
                    break
                attempt += 1
                if ticks is None:
                    summary.failed += 1
                    continue
                for images, state, action in ticks:
                    writer.add_frame(images, state, action)
                meta = {"success": True, "seed": job.seed, "family": job.family, "scene_task": k, **where}
                writer.save_episode(instruction, meta)
                saved += 1
                summary.episodes += 1
                summary.frames += len(ticks)
                summary.per_family[job.family] += 1
                if progress:
                    _report(summary, episodes, started, stream)
            summary.scenes += saved > 0
        results.close()  # ends the workers' pool
    summary.seeds = (seed, seed + scenes_tried - 1)
    summary.wall_s = time.perf_counter() - started
    return summary
