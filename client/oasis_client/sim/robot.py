"""MockRobot: a kinematic end-effector over a rendered tabletop, behind the same ``Robot`` protocol as the arms.

The end-effector tracks its commanded target first-order (time constant ``tracking_time_constant_s``) under a
speed cap; the gripper closes and opens at a fixed rate. Time is explicit: :meth:`step` advances the simulation,
and by default every :meth:`send_target` / :meth:`hold` advances it by one control period, so a run is
deterministic per seed whatever the wall clock does. Only the observation timestamp reads the (injectable) clock.

Cameras come from the config: one with an ``extrinsic`` is fixed (base_from_camera), the one named by
``adapter.wrist_camera`` rides on the end-effector (``adapter.ee_from_wrist_camera``). Both need intrinsics. A
rendered frame is of the instant the state is read, so it is captured then; a camera can instead be given a real
source (``cameras``), whose frames keep their own capture times (to run a real or failing camera over the sim).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oasis_client import se3
from oasis_client.config_types import load_strict
from oasis_client.robots.base import CameraConfig, FrameSource, RobotConfig, RobotObservation, read_frames
from oasis_client.sim.expert import ScriptedExpert
from oasis_client.sim.render import Camera, render_view
from oasis_client.sim.scene import (
    BLOCK_COLORS,
    BLOCK_SIZE,
    BOWL_RADIUS_TOP,
    FAMILIES,
    PLACEMENT_MAX,
    PLACEMENT_MIN,
    MockTask,
    MockTaskSuite,
    Scene,
    sample_scene,
)

# RobotConfig too: the config a MockRobot is built from (the server takes the simulator from here, not robots/)
__all__ = ["GRIPPER_HALF_CLOSED", "MockRobot", "MockSettings", "RobotConfig"]

GRIPPER_HALF_CLOSED = 0.5
FULL_FINGER_GAP = 0.08
MAX_SUBSTEP_M = 0.005  # contact is resolved at least this finely along a motion
MAX_SCENE_DRAWS = 200


@dataclass
class MockSettings:
    """``adapter:`` settings of a mock robot config."""

    episode_steps: int = 300
    max_speed_m_s: float = 0.5
    max_rotation_speed_rad_s: float = 3.0
    tracking_time_constant_s: float = 0.03
    gripper_close_time_s: float = 0.2
    # The scripted expert's pace: per second, so its path is the same at any control rate. At 10 Hz one tick
    # moves it 3 cm, and an 8-step chunk spans most of a reach.
    expert_speed_m_s: float = 0.3
    expert_turn_rad_s: float = 1.6
    home: list[float] = field(default_factory=lambda: [0.45, 0.0, 0.30, math.pi, 0.0, 0.0])  # pose6, base frame
    # Each episode starts at home moved by up to this much per axis (metres, drawn from the episode's seed): from
    # one fixed start, a policy can tell where to go from where the arm already is and never look at the blocks.
    start_jitter_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # How many differently coloured blocks a scene holds, [min, max]: the colour in the instruction picks one.
    blocks_per_scene: list[int] = field(default_factory=lambda: [3, 4])
    # The task families this robot poses, recorded and run in turn; stack needs at least two blocks a scene.
    families: list[str] = field(default_factory=lambda: list(FAMILIES))
    wrist_camera: str | None = "cam_wrist"
    ee_from_wrist_camera: list[list[float]] | None = None
    advance_on_command: bool = True

    def __post_init__(self) -> None:
        counts = self.blocks_per_scene
        if len(counts) != 2 or not 1 <= counts[0] <= counts[1] <= len(BLOCK_COLORS):
            raise ValueError(
                f"mock robot: adapter.blocks_per_scene must be [min, max] with 1 <= min <= max <= "
                f"{len(BLOCK_COLORS)} (one block per colour), got {counts}"
            )
        unknown = [f for f in self.families if f not in FAMILIES]
        if not self.families or unknown or len(set(self.families)) != len(self.families):
            raise ValueError(
                f"mock robot: adapter.families must be distinct names from {list(FAMILIES)}, got {self.families}"
            )
        if "stack" in self.families and counts[0] < 2:
            raise ValueError(
                f"mock robot: adapter.families has stack, which needs two blocks in every scene: "
                f"raise blocks_per_scene's min to 2 (got {counts}) or drop stack"
            )

    @classmethod
    def from_adapter(cls, adapter: dict[str, Any]) -> MockSettings:
        return load_strict(cls, adapter, "adapter")


@dataclass
class _MountedCamera:
    camera: Camera
    base_from_camera: np.ndarray | None  # fixed cameras
    ee_from_camera: np.ndarray | None  # wrist cameras


class MockRobot:
    """Simulated arm + tabletop with language-conditioned tasks, success checks and a scripted expert."""

    def __init__(
        self,
        config: RobotConfig,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        cameras: Mapping[str, FrameSource] | None = None,
    ) -> None:
        self.config = config
        self.settings = MockSettings.from_adapter(config.adapter)
        self.clock = clock  # observation timestamps (a simulated-time episode sets its own clock here)
        self._rng = np.random.default_rng(seed)
        self._cameras = {cam.name: self._mount(cam) for cam in config.cameras}
        self._sources = dict(cameras or {})  # cameras read from a source instead of rendered
        if not set(self._sources) <= set(self._cameras):
            raise ValueError(
                f"mock robot: camera sources {sorted(self._sources)} are not all configured cameras "
                f"{sorted(self._cameras)}"
            )
        self._suite = MockTaskSuite(tuple(self.settings.families))
        self._home = se3.pose_to_matrix(np.asarray(self.settings.home, dtype=np.float64))
        self.connected = False
        self.last_hold_reason: str | None = None
        self._knocked: dict[str, np.ndarray] = {}  # camera -> camera_from_knocked, this episode (knock_camera)
        self.reset()

    def _mount(self, cam: CameraConfig) -> _MountedCamera:
        if cam.intrinsics is None:
            raise ValueError(f"mock robot: camera {cam.name!r} needs intrinsics")
        camera = Camera(np.asarray(cam.intrinsics), cam.width, cam.height)
        if cam.extrinsic is not None:
            return _MountedCamera(camera, np.asarray(cam.extrinsic, dtype=np.float64), None)
        if cam.name == self.settings.wrist_camera and self.settings.ee_from_wrist_camera is not None:
            return _MountedCamera(camera, None, np.asarray(self.settings.ee_from_wrist_camera, dtype=np.float64))
        raise ValueError(
            f"mock robot: camera {cam.name!r} has no extrinsic and is not the wrist camera "
            f"(adapter.wrist_camera with adapter.ee_from_wrist_camera)"
        )

    # --- episodes --------------------------------------------------------------------------------------------

    def reset(self, task: MockTask | str | None = None, seed: int | None = None) -> str:
        """New scene and task; returns the instruction.

        ``task``: a :class:`MockTask`, a family name (``put_in_bowl``, ``push``, ``stack``), an instruction
        string, or None for a random family. ``seed`` redraws from that seed; otherwise the robot's own stream.
        """
        rng = self._rng if seed is None else np.random.default_rng(seed)
        wanted = MockTask.from_instruction(task) if isinstance(task, str) and task not in FAMILIES else task
        family = wanted.family if isinstance(wanted, MockTask) else wanted
        if family is not None and family not in self.settings.families:
            raise ValueError(f"mock robot: this config poses {self.settings.families}, not {family}")
        for _ in range(MAX_SCENE_DRAWS):
            low, high = self.settings.blocks_per_scene
            scene = sample_scene(rng, blocks=(low, high))
            chosen = self._pose_task(rng, scene, wanted)
            if chosen is not None:
                break
        else:
            raise RuntimeError(f"mock robot: no scene in {MAX_SCENE_DRAWS} draws admits {wanted!r}")
        self.scene = scene
        self._initial = scene.copy()
        self._start = self._home.copy()
        jitter = np.asarray(self.settings.start_jitter_m, dtype=np.float64)
        if np.any(jitter > 0):  # drawn after the scene, so a seed's scene is the same with or without it
            self._start[:3, 3] += rng.uniform(-jitter, jitter)
        return self._begin(chosen)

    def retask(self, task: MockTask | str) -> str:
        """Start the current episode over with another task: the same scene and start pose as it began, so the
        first frames are identical and only the instruction differs. Returns the instruction."""
        wanted = MockTask.from_instruction(task) if isinstance(task, str) else task
        wanted.check(self._initial)
        self.scene = self._initial.copy()
        return self._begin(wanted)

    def move_block(self, color: str, offset_xy: Sequence[float]) -> None:
        """Move a block of the scene as the episode began by ``offset_xy`` (m, base frame) and start the episode
        over (same task, same start pose; the task is not re-checked): for probing what a policy looks at.
        ValueError where the block would leave the placement area or touch another object."""
        scene = self._initial.copy()
        i = scene.index(color)
        xy = scene.blocks[i].position[:2] + np.asarray(offset_xy, dtype=np.float64)
        if np.any(xy < PLACEMENT_MIN) or np.any(xy > PLACEMENT_MAX):
            raise ValueError(f"moving the {color} block to {np.round(xy, 3).tolist()} leaves the placement area")
        others = [b.position[:2] for j, b in enumerate(scene.blocks) if j != i]
        if any(np.linalg.norm(xy - o) < 1.5 * BLOCK_SIZE for o in others) or (
            np.linalg.norm(xy - scene.bowl_center) < BOWL_RADIUS_TOP + BLOCK_SIZE
        ):
            raise ValueError(f"moving the {color} block to {np.round(xy, 3).tolist()} makes it touch another object")
        scene.blocks[i].position[:2] = xy
        self._initial = scene
        self.scene = scene.copy()
        self._begin(self.task)

    def knock_camera(self, camera: str, camera_from_knocked: np.ndarray) -> None:
        """Move a fixed camera by ``camera_from_knocked`` (4x4, in its own frame) for the rest of the episode, as a
        bump after calibration would: it renders from the new pose while the config's extrinsic, which the robot
        reports and the policy was trained with, stays as it was."""
        if self._cameras[camera].base_from_camera is None:
            raise ValueError(f"mock robot: {camera!r} moves with the hand; only a fixed camera can be knocked")
        self._knocked[camera] = np.asarray(camera_from_knocked, dtype=np.float64)

    def _begin(self, chosen: MockTask) -> str:
        self._knocked.clear()
        self.task = chosen
        self._pose = self._start.copy()
        self._gripper = 0.0
        self._target_pose = self._pose.copy()
        self._target_gripper = 0.0
        self.time = 0.0
        self.steps = 0
        hz = self.config.control_hz
        self._expert = ScriptedExpert(
            chosen, self.scene, self.settings.expert_speed_m_s / hz, self.settings.expert_turn_rad_s / hz
        )
        return chosen.instruction

    def _pose_task(self, rng: np.random.Generator, scene: Scene, wanted: MockTask | str | None) -> MockTask | None:
        if isinstance(wanted, MockTask):
            try:
                wanted.check(scene)
            except ValueError:
                return None
            return wanted
        return self._suite.sample_task(rng, scene, wanted)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def episode_over(self) -> bool:
        """The episode used its ``episode_steps`` control periods."""
        return self.steps >= self.settings.episode_steps

    def success(self, task: MockTask | None = None) -> bool:
        """Does the scene satisfy the current task (or ``task``, posed in the same scene)?"""
        return (task or self.task).success(self.scene, self._initial)

    def expert_target(self, obs: RobotObservation) -> tuple[np.ndarray, float]:
        """The scripted expert's next absolute target (4x4) and gripper command for this episode."""
        return self._expert.act(obs)

    @property
    def expert_done(self) -> bool:
        """The expert has reached its last waypoint (its targets no longer change)."""
        return self._expert.done

    @property
    def expert_hovering(self) -> bool:
        """The expert commands a point it will next descend straight down from (:attr:`ScriptedExpert.hovering`)."""
        return self._expert.hovering

    # --- Robot protocol --------------------------------------------------------------------------------------

    def connect(self) -> None:
        self.connected = True

    def disconnect(self) -> None:
        self.connected = False

    def get_observation(self, render: bool = True) -> RobotObservation:
        """Measured pose and gripper, and (unless ``render`` is False) one image per configured camera; the capture
        time of every camera's frame either way."""
        captured = self.clock()  # the state is read now; rendering only takes the frames of this instant
        frames, captured_at = read_frames(self._sources)
        captured_at.update({name: captured for name in self._cameras if name not in self._sources})
        images = {}
        if render:
            images = {name: frames[name] if name in frames else self.render(name) for name in self._cameras}
        return RobotObservation(images, self._pose.copy(), self._gripper, captured, captured_at)

    @property
    def advances_on_command(self) -> bool:
        """Each :meth:`send_target` / :meth:`hold` advances the simulation one period (``advance_on_command``)."""
        return self.settings.advance_on_command

    def send_target(self, pose: np.ndarray, gripper: float) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)) or not math.isfinite(gripper):
            raise ValueError(f"mock robot: target must be a finite 4x4 pose and gripper, got shape {pose.shape}")
        self._target_pose = pose.copy()
        self._target_gripper = min(max(float(gripper), 0.0), 1.0)
        if self.settings.advance_on_command:
            self.step(1.0 / self.config.control_hz)

    def hold(self, reason: str) -> None:
        self.last_hold_reason = reason
        self._target_pose = self._pose.copy()
        if self.settings.advance_on_command:
            self.step(1.0 / self.config.control_hz)

    # --- simulation ------------------------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds."""
        s = self.settings
        share = 1.0 - math.exp(-dt / s.tracking_time_constant_s)
        move = (self._target_pose[:3, 3] - self._pose[:3, 3]) * share
        distance = float(np.linalg.norm(move))
        if distance > s.max_speed_m_s * dt:
            move *= s.max_speed_m_s * dt / distance
        turn = se3.so3_log(self._pose[:3, :3].T @ self._target_pose[:3, :3]) * share
        angle = float(np.linalg.norm(turn))
        if angle > s.max_rotation_speed_rad_s * dt:
            turn *= s.max_rotation_speed_rad_s * dt / angle

        closing = dt / s.gripper_close_time_s
        was = self._gripper
        now = was + float(np.clip(self._target_gripper - was, -closing, closing))

        start = self._pose.copy()
        # Only fingers that were already closed push: closing around a block is a grasp attempt, not a shove.
        if self.scene.held is None and was >= GRIPPER_HALF_CLOSED:
            substeps = max(1, math.ceil(float(np.linalg.norm(move)) / MAX_SUBSTEP_M))
            for k in range(1, substeps + 1):
                self.scene.push(start[:3, 3] + move * (k / substeps), move / substeps)
        self._pose = np.eye(4)
        self._pose[:3, :3] = start[:3, :3] @ se3.so3_exp(turn)
        self._pose[:3, 3] = start[:3, 3] + move
        self._pose[2, 3] = max(self._pose[2, 3], 0.0)  # the table stops the tool point
        self._gripper = now
        if was < GRIPPER_HALF_CLOSED <= now:
            self.scene.try_grasp(self._pose)
        elif now < GRIPPER_HALF_CLOSED <= was:
            self.scene.release()
        self.scene.carry(self._pose)
        self.time += dt
        self.steps += 1

    # --- rendering -------------------------------------------------------------------------------------------

    def render(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 RGB view from ``camera``."""
        view = self._cameras[camera].camera
        return render_view(view, self.camera_pose(camera), self.scene, self._pose, self.finger_gap)

    def camera_pose(self, camera: str) -> np.ndarray:
        """base_from_camera now (wrist cameras move with the end-effector)."""
        mounted = self._cameras[camera]
        if mounted.base_from_camera is not None:
            knocked = self._knocked.get(camera)
            return mounted.base_from_camera.copy() if knocked is None else mounted.base_from_camera @ knocked
        return self._pose @ mounted.ee_from_camera

    @property
    def finger_gap(self) -> float:
        gap = FULL_FINGER_GAP * (1.0 - self._gripper)
        return max(gap, BLOCK_SIZE) if self.scene.held is not None else gap
