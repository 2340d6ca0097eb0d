"""A scripted expert for the mock tabletop: waypoints from the true scene, followed at a safe speed.

The plan is fixed at the first call (the objects only move when the expert moves them). Each call moves the
commanded pose one bounded step towards the current waypoint; a waypoint is done when the command is on it and
the *measured* pose and gripper have caught up, so the expert also works behind the safety layer's debounce.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oasis_client.robots.base import RobotObservation
from oasis_client.sim.scene import BLOCK_SIZE, DIRECTIONS, MockTask, Scene

APPROACH_HEIGHT = 0.12
CARRY_HEIGHT = 0.15
BOWL_DROP_HEIGHT = 0.10
STACK_CLEARANCE = 0.008
PUSH_BACKOFF = 0.065  # start this far behind the block
PUSH_THROUGH = 0.09  # end the tool this far past the block's start
POSITION_TOLERANCE = 0.004
GRIPPER_TOLERANCE = 0.1
# R_down: the EE z axis points at the table, x forward (the Franka home orientation).
R_DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Waypoint:
    position: np.ndarray  # (3,) tool point
    yaw: float  # about the base z axis
    gripper: float  # 0 open, 1 closed


def ee_rotation(yaw: float) -> np.ndarray:
    """The downward-pointing EE orientation turned by ``yaw`` about the base z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_DOWN


def grasp_yaw(block_yaw: float) -> float:
    """The EE yaw closest to zero that puts the fingers on two opposite faces of the block."""
    quarter = math.pi / 2
    return (block_yaw + quarter / 2) % quarter - quarter / 2


def plan(task: MockTask, scene: Scene, start_yaw: float) -> list[Waypoint]:
    """The waypoints that solve ``task`` from ``scene``."""
    block = scene.blocks[scene.index(task.color)]
    xy, z = block.position[:2], float(block.position[2])

    def at(point_xy: np.ndarray, height: float, yaw: float, gripper: float) -> Waypoint:
        return Waypoint(np.array([point_xy[0], point_xy[1], height]), yaw, gripper)

    if task.family == "push":
        direction = np.array([0.0, DIRECTIONS[task.direction or "left"]])
        behind, through = xy - PUSH_BACKOFF * direction, xy + PUSH_THROUGH * direction
        return [
            at(behind, APPROACH_HEIGHT, start_yaw, 0.0),
            at(behind, APPROACH_HEIGHT, start_yaw, 1.0),  # close first: closed fingers make the pusher
            at(behind, z, start_yaw, 1.0),
            at(through, z, start_yaw, 1.0),
            at(through, APPROACH_HEIGHT, start_yaw, 1.0),
        ]

    yaw = grasp_yaw(block.yaw)
    pick = [
        at(xy, APPROACH_HEIGHT, yaw, 0.0),
        at(xy, z, yaw, 0.0),
        at(xy, z, yaw, 1.0),
        at(xy, CARRY_HEIGHT, yaw, 1.0),
    ]
    if task.family == "put_in_bowl":
        place_xy, place_z = scene.bowl_center, BOWL_DROP_HEIGHT
    else:
        below = scene.blocks[scene.index(task.target_color or "")]
        place_xy = below.position[:2]
        place_z = float(below.position[2]) + BLOCK_SIZE + STACK_CLEARANCE
    return pick + [
        at(place_xy, CARRY_HEIGHT, yaw, 1.0),
        at(place_xy, place_z, yaw, 1.0),
        at(place_xy, place_z, yaw, 0.0),
        at(place_xy, CARRY_HEIGHT, yaw, 0.0),
    ]


class ScriptedExpert:
    """Follows :func:`plan` with at most ``step_m`` / ``step_rad`` per call (one control tick)."""

    def __init__(self, task: MockTask, scene: Scene, step_m: float, step_rad: float) -> None:
        self.task = task
        self._scene = scene
        self.step_m = step_m
        self.step_rad = step_rad
        self._plan: list[Waypoint] | None = None
        self._index = 0
        self._position = np.zeros(3)
        self._yaw = 0.0

    @property
    def done(self) -> bool:
        """Every waypoint reached."""
        return self._plan is not None and self._index == len(self._plan)

    @property
    def hovering(self) -> bool:
        """The command is on a waypoint the next one goes straight down from: over a block to grasp or push, over
        the bowl or the block to place on."""
        if self._plan is None or self._index + 1 >= len(self._plan):
            return False
        here, below = self._plan[self._index].position, self._plan[self._index + 1].position
        return np.array_equal(self._position, here) and np.allclose(here[:2], below[:2]) and below[2] < here[2]

    def act(self, obs: RobotObservation) -> tuple[np.ndarray, float]:
        """The next absolute target (4x4) and gripper command.

        A waypoint the arm has reached hands over to the next one within the same call, so no tick repeats the
        previous command: the demonstrations hold no still frame at a corner, and a gripper change is commanded on
        the tick the arm is there. A still frame between "arrived" and "close" would show a learner two labels for
        one picture, and a policy that re-plans every tick would then keep hovering, half-decided, where it should
        close.
        """
        if self._plan is None:
            self._position = obs.pose[:3, 3].copy()
            self._yaw = math.atan2(obs.pose[1, 0], obs.pose[0, 0])
            self._plan = plan(self.task, self._scene, self._yaw)
        while not self.done and self._reached(self._plan[self._index], obs):
            self._index += 1
        if self.done:
            return self._pose(), self._plan[-1].gripper
        goal = self._plan[self._index]
        offset = goal.position - self._position
        distance = float(np.linalg.norm(offset))
        if distance <= self.step_m:
            self._position = goal.position.copy()
        else:
            self._position = self._position + offset * (self.step_m / distance)
        turn = goal.yaw - self._yaw
        self._yaw = goal.yaw if abs(turn) <= self.step_rad else self._yaw + math.copysign(self.step_rad, turn)
        return self._pose(), goal.gripper

    def _reached(self, goal: Waypoint, obs: RobotObservation) -> bool:
        """The command is on ``goal`` and the measured pose and gripper have caught up with it."""
        return (
            np.array_equal(self._position, goal.position)
            and self._yaw == goal.yaw
            and np.linalg.norm(obs.pose[:3, 3] - goal.position) < POSITION_TOLERANCE
            and abs(obs.gripper - goal.gripper) < GRIPPER_TOLERANCE
        )

    def _pose(self) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = ee_rotation(self._yaw)
        pose[:3, 3] = self._position
        return pose
