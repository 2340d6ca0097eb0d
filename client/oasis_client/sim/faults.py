"""Faults on the mock for the consistency monitor's scenarios, each switched on at a tick of an episode.

``with_fault`` wraps an in-process policy: from the episode's tick ``start`` on, the policy is sent what the
fault makes of the robot's frames, or the camera is bumped. What the robot reports about itself (its state, its
calibration) never changes, as on a real arm where nobody noticed.

- ``camera_moved``: the trajectory camera is knocked 3 cm sideways and turned 5 degrees after calibration.
- ``cameras_swapped``: the two cameras' images arrive under each other's names (a swapped cable or config).
- ``camera_occluded``: the trajectory camera sees black (covered lens, a person in front of it).
- ``absent_colour``: the instruction names a block colour that is not in the scene.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from oasis_client import se3
from oasis_client.sim.episodes import InProcessPolicy, Plan
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scene import BLOCK_COLORS

FAULTS = ("camera_moved", "cameras_swapped", "camera_occluded", "absent_colour")
KNOCK = se3.pose_to_matrix(np.array([0.03, 0.0, 0.0, 0.0, np.deg2rad(5.0), 0.0]))  # camera frame: 3 cm, 5 degrees


def absent_colour_instruction(robot: MockRobot) -> str:
    """The episode's instruction with its first block colour replaced by one the scene does not have."""
    present = {block.color for block in robot.scene.blocks}
    absent = [color for color in BLOCK_COLORS if color not in present]
    words = robot.instruction.split()
    named = [i for i, word in enumerate(words) if word in BLOCK_COLORS]
    if not absent or not named:
        raise ValueError(f"no colour to swap in {robot.instruction!r} (scene has {sorted(present)})")
    words[named[0]] = absent[0]
    return " ".join(words)


def with_fault(
    policy: InProcessPolicy, robot: MockRobot, fault: str, start: int, cameras: Sequence[str], trajectory_camera: str
) -> InProcessPolicy:
    """``policy`` as it runs once ``fault`` (one of ``FAULTS``) strikes at ``robot``'s tick ``start`` of the
    episode it is reset to now. ``cameras``: the policy's camera names (two, for ``cameras_swapped``)."""
    if fault not in FAULTS:
        raise ValueError(f"unknown fault {fault!r}; use one of {', '.join(FAULTS)}")
    wrong = absent_colour_instruction(robot) if fault == "absent_colour" else ""
    knocked = False

    def faulty(images: Mapping[str, Any], state: np.ndarray, instruction: str) -> Plan | None:
        nonlocal knocked
        if robot.steps < start:
            return policy(images, state, instruction)
        images = dict(images)
        if fault == "camera_moved" and not knocked:
            robot.knock_camera(trajectory_camera, KNOCK)  # renders moved from the next frame on
            knocked = True
        elif fault == "cameras_swapped":
            first, second = cameras
            images[first], images[second] = images[second], images[first]
        elif fault == "camera_occluded":
            images[trajectory_camera] = np.zeros_like(images[trajectory_camera])
        elif fault == "absent_colour":
            instruction = wrong
        return policy(images, state, instruction)

    return faulty
