"""The mock tabletop: blocks and a bowl on a table, kinematic contact rules, and language-conditioned tasks.

Frames: the robot base frame, table top at z = 0, x forward, y to the robot's left. Blocks are 4 cm cubes that
rest on the table, in the bowl or on another block. Contact is rule-based and instantaneous (no dynamics):

- grasp: when the gripper closes (crosses half-closed) with the tool point inside a free block, it attaches;
- release: when the gripper opens, the held block drops onto the highest block below it, into the bowl, or onto
  the table;
- push: a closed, empty gripper below a block's top pushes it along its motion (or out of the way when it comes
  down on it).

Task families (all admitted by every scene, so the instruction decides what counts as success)::

    put the {color} block in the bowl
    push the {color} block to the {left|right}        (the robot's left is +y)
    stack the {color} block on the {color} block
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

import numpy as np

BLOCK_SIZE = 0.04
BLOCK_COLORS: dict[str, tuple[int, int, int]] = {
    "red": (205, 45, 40),
    "green": (45, 165, 70),
    "blue": (45, 85, 215),
    "yellow": (235, 200, 40),
    "purple": (135, 60, 175),
}
BOWL_RADIUS_TOP = 0.075
BOWL_RADIUS_BOTTOM = 0.05
BOWL_HEIGHT = 0.045
BOWL_FLOOR = 0.008
TABLE_MIN = (0.05, -0.55)  # table top extent (x, y), metres
TABLE_MAX = (0.95, 0.55)
PLACEMENT_MIN = (0.33, -0.22)  # where objects are scattered
PLACEMENT_MAX = (0.67, 0.22)
MIN_BLOCK_SPACING = 0.10
MIN_BOWL_SPACING = 0.15
GRASP_TOLERANCE = 0.02  # tool point within this of a block centre (each axis of the horizontal plane, and z)
PUSHER_RADIUS = 0.012  # closed fingers, seen from above
PUSH_DISTANCE = 0.08  # a push task succeeds after this much sideways travel
SUPPORT_OVERLAP = 0.03  # a dropped block lands on another if their centres are this close horizontally

FAMILIES: tuple[str, ...] = ("put_in_bowl", "push", "stack")
DIRECTIONS = {"left": 1.0, "right": -1.0}

TABLE = -1  # support: the table
BOWL = -2  # support: the bowl


@dataclass
class Block:
    color: str
    position: np.ndarray  # (3,) centre, base frame
    yaw: float
    support: int = TABLE  # TABLE, BOWL or the index of the block below


@dataclass
class Scene:
    """Object state. ``held`` is the index of the block in the gripper, ``held_from_ee`` its pose in the EE frame."""

    blocks: list[Block]
    bowl_center: np.ndarray  # (2,) on the table
    held: int | None = None
    held_from_ee: np.ndarray | None = None

    def copy(self) -> Scene:
        blocks = [replace(b, position=b.position.copy()) for b in self.blocks]
        held_from_ee = None if self.held_from_ee is None else self.held_from_ee.copy()
        return Scene(blocks, self.bowl_center.copy(), self.held, held_from_ee)

    def index(self, color: str) -> int:
        for i, block in enumerate(self.blocks):
            if block.color == color:
                return i
        raise ValueError(f"no {color} block in this scene (colors: {[b.color for b in self.blocks]})")

    def has_block_on_top(self, i: int) -> bool:
        return any(b.support == i for j, b in enumerate(self.blocks) if j != self.held)

    def in_bowl(self, i: int) -> bool:
        """Resting in the bowl, directly or on a block that is."""
        seen = 0
        support = self.blocks[i].support
        while support >= 0 and seen < len(self.blocks):
            support = self.blocks[support].support
            seen += 1
        return support == BOWL and i != self.held

    # --- contact rules ------------------------------------------------------------------------------------

    def try_grasp(self, ee_pose: np.ndarray) -> int | None:
        """The gripper just closed at ``ee_pose``: attach the free block around the tool point, if any."""
        tool = ee_pose[:3, 3]
        best, best_distance = None, math.inf
        for i, block in enumerate(self.blocks):
            offset = np.abs(block.position - tool)
            if offset.max() > GRASP_TOLERANCE or self.has_block_on_top(i):
                continue
            distance = float(np.linalg.norm(offset))
            if distance < best_distance:
                best, best_distance = i, distance
        if best is not None:
            self.held = best
            self.held_from_ee = np.linalg.inv(ee_pose) @ block_pose(self.blocks[best])
            self.blocks[best].support = TABLE  # undefined while held; set on release
        return best

    def carry(self, ee_pose: np.ndarray) -> None:
        """Move the held block with the gripper."""
        if self.held is None or self.held_from_ee is None:
            return
        pose = ee_pose @ self.held_from_ee
        block = self.blocks[self.held]
        block.position = pose[:3, 3].copy()
        block.yaw = math.atan2(pose[1, 0], pose[0, 0])

    def release(self) -> None:
        """The gripper opened: the held block drops straight down onto whatever is below it."""
        if self.held is None:
            return
        i, self.held, self.held_from_ee = self.held, None, None
        self._settle(i)

    def _settle(self, i: int) -> None:
        """Drop block ``i`` onto the highest block below it, into the bowl, or onto the table."""
        block = self.blocks[i]
        below = [
            j
            for j, other in enumerate(self.blocks)
            if j != i
            and np.linalg.norm(other.position[:2] - block.position[:2]) < SUPPORT_OVERLAP
            and other.position[2] < block.position[2]
        ]
        if below:
            block.support = max(below, key=lambda k: self.blocks[k].position[2])
            rest_z = self.blocks[block.support].position[2] + BLOCK_SIZE
        elif np.linalg.norm(block.position[:2] - self.bowl_center) < BOWL_RADIUS_TOP - BLOCK_SIZE / 2:
            block.support = BOWL
            rest_z = BOWL_FLOOR + BLOCK_SIZE / 2
        else:
            block.support = TABLE
            rest_z = BLOCK_SIZE / 2
        self._move_stack(i, np.array([0.0, 0.0, rest_z - block.position[2]]))

    def push(self, tool: np.ndarray, motion: np.ndarray) -> None:
        """A closed, empty gripper at ``tool`` that just moved by ``motion`` (3,) shoves blocks it overlaps.

        A block ahead of a sideways-moving pusher is carried along the motion, keeping its offset across it, as a
        cube pushed on a face goes where it is pushed (a disc against a disc would slide off the fingers at any
        few millimetres off centre); a block the pusher came down on or backed into is shoved straight out.
        """
        reach = PUSHER_RADIUS + BLOCK_SIZE / 2
        horizontal = float(np.linalg.norm(motion[:2]))
        along = motion[:2] / horizontal if horizontal > 1e-9 else None
        for i, block in enumerate(self.blocks):
            if i == self.held or self.in_bowl(i):
                continue
            if not block.position[2] - BLOCK_SIZE / 2 <= tool[2] <= block.position[2] + BLOCK_SIZE / 2:
                continue
            offset = block.position[:2] - tool[:2]
            distance = float(np.linalg.norm(offset))
            if distance >= reach:
                continue
            ahead = float(offset @ along) if along is not None else 0.0
            if ahead > 0:
                # the least travel along the motion that puts the block back at arm's length
                travel = -ahead + math.sqrt(ahead**2 - distance**2 + reach**2)
                shove = along * travel
            else:
                direction = offset / distance if distance > 1e-9 else np.array([1.0, 0.0])
                shove = tool[:2] + direction * reach - block.position[:2]
            self._move_stack(i, np.append(shove, 0.0))
            under = block.support
            if under >= 0 and np.linalg.norm(self.blocks[under].position[:2] - block.position[:2]) > SUPPORT_OVERLAP:
                self._settle(i)  # shoved off the block it stood on

    def _move_stack(self, i: int, delta: np.ndarray) -> None:
        """Move block ``i`` by ``delta`` (3,) and everything standing on it along."""
        self.blocks[i].position += delta
        for j, other in enumerate(self.blocks):
            if other.support == i and j != self.held:
                self._move_stack(j, delta)


def block_pose(block: Block) -> np.ndarray:
    """4x4 base_from_block (yaw about z only)."""
    c, s = math.cos(block.yaw), math.sin(block.yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = block.position
    return pose


def sample_scene(rng: np.random.Generator, blocks: tuple[int, int] = (3, 4), max_tries: int = 2000) -> Scene:
    """A bowl and ``blocks[0]``..``blocks[1]`` differently coloured blocks, spaced so each can be grasped and
    pushed."""
    low_count, high_count = blocks
    if not 1 <= low_count <= high_count <= len(BLOCK_COLORS):
        raise ValueError(f"blocks per scene must be 1 <= min <= max <= {len(BLOCK_COLORS)}, got {list(blocks)}")
    n_blocks = int(rng.integers(low_count, high_count + 1))
    colors = [str(c) for c in rng.choice(list(BLOCK_COLORS), size=n_blocks, replace=False)]
    low, high = np.array(PLACEMENT_MIN), np.array(PLACEMENT_MAX)
    bowl = rng.uniform(low, high)
    spots: list[np.ndarray] = []
    for _ in range(max_tries):
        if len(spots) == n_blocks:
            break
        xy = rng.uniform(low, high)
        if np.linalg.norm(xy - bowl) < MIN_BOWL_SPACING:
            continue
        if any(np.linalg.norm(xy - s) < MIN_BLOCK_SPACING for s in spots):
            continue
        spots.append(xy)
    else:
        raise RuntimeError(f"could not place {n_blocks} blocks in {max_tries} tries")
    blocks = [
        Block(color, np.array([xy[0], xy[1], BLOCK_SIZE / 2]), float(rng.uniform(-math.pi / 4, math.pi / 4)))
        for color, xy in zip(colors, spots)
    ]
    return Scene(blocks, bowl)


# --- tasks ---------------------------------------------------------------------------------------------------

_PATTERNS = {
    "put_in_bowl": re.compile(r"put the (\w+) block in the bowl"),
    "push": re.compile(r"push the (\w+) block to the (left|right)"),
    "stack": re.compile(r"stack the (\w+) block on the (\w+) block"),
}


@dataclass(frozen=True)
class MockTask:
    """One instruction and its success check."""

    family: str  # one of FAMILIES
    color: str  # the block to act on
    target_color: str | None = None  # stack: the block to stack on
    direction: str | None = None  # push: "left" | "right"

    @property
    def instruction(self) -> str:
        if self.family == "put_in_bowl":
            return f"put the {self.color} block in the bowl"
        if self.family == "push":
            return f"push the {self.color} block to the {self.direction}"
        return f"stack the {self.color} block on the {self.target_color} block"

    @classmethod
    def from_instruction(cls, text: str) -> MockTask:
        """Parse one of the families' instructions (case and surrounding whitespace ignored)."""
        cleaned = text.strip().lower().rstrip(".")
        for family, pattern in _PATTERNS.items():
            match = pattern.fullmatch(cleaned)
            if match is None:
                continue
            if family == "put_in_bowl":
                return cls(family, match[1])
            if family == "push":
                return cls(family, match[1], direction=match[2])
            return cls(family, match[1], target_color=match[2])
        raise ValueError(f"not a mock task instruction: {text!r} (families: {list(_PATTERNS)})")

    def check(self, scene: Scene) -> None:
        """Raise ValueError if this task cannot be posed in ``scene``."""
        scene.index(self.color)
        if self.family == "stack":
            if self.target_color is None or self.target_color == self.color:
                raise ValueError(f"stack needs two different blocks, got {self.color!r} on {self.target_color!r}")
            scene.index(self.target_color)
        if self.family == "push" and self.direction not in DIRECTIONS:
            raise ValueError(f"push direction must be left or right, got {self.direction!r}")

    def success(self, scene: Scene, initial: Scene) -> bool:
        i = scene.index(self.color)
        if scene.held == i:
            return False
        if self.family == "put_in_bowl":
            return scene.in_bowl(i)
        if self.family == "stack":
            return scene.blocks[i].support == scene.index(self.target_color or "")
        sideways = (scene.blocks[i].position[1] - initial.blocks[i].position[1]) * DIRECTIONS[self.direction or "left"]
        return bool(sideways >= PUSH_DISTANCE)


def push_is_clear(scene: Scene, i: int, direction: str) -> bool:
    """Nothing stands in the push corridor, and the block stays on the table."""
    sign = DIRECTIONS[direction]
    start = scene.blocks[i].position[:2]
    end_y = start[1] + sign * (PUSH_DISTANCE + 0.09)
    if not TABLE_MIN[1] + 0.1 < end_y < TABLE_MAX[1] - 0.1:
        return False
    low_y, high_y = sorted((start[1] - sign * 0.08, end_y))
    for j, other in enumerate(scene.blocks):
        if j != i and abs(other.position[0] - start[0]) < 0.07 and low_y - 0.03 < other.position[1] < high_y + 0.03:
            return False
    bowl = scene.bowl_center
    nearest_y = min(max(bowl[1], low_y), high_y)
    return math.hypot(bowl[0] - start[0], bowl[1] - nearest_y) > BOWL_RADIUS_TOP + 0.04


@dataclass
class MockTaskSuite:
    """Samples tasks a scene admits; ``families`` restricts which."""

    families: tuple[str, ...] = FAMILIES

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"unknown task families {unknown}; known: {list(FAMILIES)}")

    def sample_task(self, rng: np.random.Generator, scene: Scene, family: str | None = None) -> MockTask | None:
        """A random task of ``family`` (random if None) posed in ``scene``; None if the scene admits none."""
        family = family if family is not None else str(rng.choice(self.families))
        colors = [b.color for b in scene.blocks]
        if family == "put_in_bowl":
            return MockTask(family, str(rng.choice(colors)))
        if family == "stack":
            top, bottom = rng.choice(colors, size=2, replace=False)
            return MockTask(family, str(top), target_color=str(bottom))
        if family == "push":
            options = [(c, d) for c in colors for d in DIRECTIONS if push_is_clear(scene, scene.index(c), d)]
            if not options:
                return None
            color, direction = options[int(rng.integers(len(options)))]
            return MockTask(family, color, direction=direction)
        raise ValueError(f"unknown task family {family!r}; known: {list(FAMILIES)}")

    def family_tasks(self, scene: Scene, family: str) -> list[MockTask]:
        """Every task of ``family`` that ``scene`` admits (pushes only where the corridor is clear)."""
        colors = [b.color for b in scene.blocks]
        if family == "put_in_bowl":
            return [MockTask(family, c) for c in colors]
        if family == "stack":
            return [MockTask(family, top, target_color=bottom) for top in colors for bottom in colors if top != bottom]
        if family == "push":
            return [
                MockTask(family, c, direction=d)
                for c in colors
                for d in DIRECTIONS
                if push_is_clear(scene, scene.index(c), d)
            ]
        raise ValueError(f"unknown task family {family!r}; known: {list(FAMILIES)}")


def sample_task(rng: np.random.Generator, family: str | None = None, max_scenes: int = 100) -> tuple[Scene, MockTask]:
    """A fresh scene and a task it admits (scenes are redrawn until one does)."""
    suite = MockTaskSuite()
    for _ in range(max_scenes):
        scene = sample_scene(rng)
        task = suite.sample_task(rng, scene, family)
        if task is not None:
            return scene, task
    raise RuntimeError(f"no scene admitting a {family!r} task in {max_scenes} draws")
