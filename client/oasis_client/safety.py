"""The last checks before a command reaches the arm: chunk validation, per-tick clamps and the watchdog.

Every decision that changes or refuses a command yields a :class:`SafetyEvent` naming the rule and the reason,
so the log (and Rerun) can say why the arm did not do what the policy asked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from oasis_client import se3

# Gripper commands are binarised here: 0 = open, 1 = closed; anything at or above this counts as "close".
GRIPPER_CLOSE_THRESHOLD = 0.5
TRAJECTORY_DIM = 6


@dataclass
class SafetyConfig:
    """Limits applied to every command before it reaches the arm."""

    max_step_translation_m: float = 0.02  # per control tick
    max_step_rotation_rad: float = 0.15  # per control tick
    workspace_min: list[float] = field(default_factory=lambda: [-1.0, -1.0, 0.0])  # base frame, metres
    workspace_max: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    gripper_debounce_ticks: int = 3  # a gripper change must persist this many ticks
    watchdog_s: float = 0.5  # no fresh chunk within this window -> hold
    # A camera frame older than this holds the arm and is not sent: two periods of a 30 fps camera, plus read jitter.
    max_frame_age_s: float = 0.1


@dataclass(frozen=True)
class SafetyEvent:
    """One decision that changed or refused a command."""

    rule: str  # "non_finite_target" | "workspace" | "step_translation" | "step_rotation" | "gripper_debounce"
    reason: str


class ChunkArrays(Protocol):
    """What :meth:`Safety.check_chunk` reads from a chunk (the executor's ``Chunk`` satisfies it)."""

    targets: np.ndarray
    actions: np.ndarray
    trajectory: np.ndarray


def _binarise(gripper: float) -> float:
    return 1.0 if gripper >= GRIPPER_CLOSE_THRESHOLD else 0.0


def _gripper_word(gripper: float) -> str:
    return "close" if gripper >= GRIPPER_CLOSE_THRESHOLD else "open"


def _check_pose_matrix(pose: np.ndarray, name: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 pose, got shape {pose.shape}")
    return pose


class Safety:
    """Chunk validation and per-tick clamping against :class:`SafetyConfig`.

    The step limits apply relative to the last *commanded* pose, so a lagging arm never lets targets run ahead;
    after :meth:`forget_reference` (a hold, a new episode) the next command is limited relative to the measured
    pose instead.
    """

    def __init__(self, config: SafetyConfig, chunk_size: int = 8, action_dim: int = 7) -> None:
        self.config = config
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self._workspace_min = np.asarray(config.workspace_min, dtype=np.float64)
        self._workspace_max = np.asarray(config.workspace_max, dtype=np.float64)
        if self._workspace_min.shape != (3,) or self._workspace_max.shape != (3,):
            raise ValueError("safety: workspace_min and workspace_max must have 3 entries each")
        if np.any(self._workspace_min > self._workspace_max):
            raise ValueError(
                f"safety: workspace_min {config.workspace_min} exceeds workspace_max {config.workspace_max}"
            )
        if config.max_step_translation_m <= 0 or config.max_step_rotation_rad <= 0:
            raise ValueError("safety: per-step translation and rotation limits must be positive")
        self._last_pose: np.ndarray | None = None
        self._gripper_out: float | None = None
        self._gripper_pending = 0

    @property
    def last_commanded_pose(self) -> np.ndarray | None:
        """The pose the previous :meth:`clamp` returned (None after :meth:`forget_reference`)."""
        return None if self._last_pose is None else self._last_pose.copy()

    def forget_reference(self) -> None:
        """Limit the next command relative to the measured pose (call after a hold: the arm stopped elsewhere)."""
        self._last_pose = None

    def reset(self) -> None:
        """Forget the pose reference and the gripper state (new episode)."""
        self._last_pose = None
        self._gripper_out = None
        self._gripper_pending = 0

    def check_chunk(self, chunk: ChunkArrays) -> str | None:
        """Why this chunk must not be executed (wrong shape, non-numeric, NaN/inf anywhere), or None if it may."""
        expected = {
            "targets": (self.chunk_size, self.action_dim),
            "actions": (self.chunk_size, self.action_dim),
            "trajectory": (self.chunk_size, TRAJECTORY_DIM),
        }
        for name, shape in expected.items():
            try:
                values = np.asarray(getattr(chunk, name), dtype=np.float64)
            except (TypeError, ValueError):
                return f"{name} is not a numeric array"
            if values.shape != shape:
                return f"{name} has shape {values.shape}, expected {shape}"
            bad = ~np.isfinite(values)
            if bad.any():
                step = int(np.argwhere(bad)[0, 0])
                return f"{name} contains NaN/inf (first at step {step})"
        return None

    def clamp(
        self,
        target_pose: np.ndarray,
        gripper: float,
        current_pose: np.ndarray,
        current_gripper: float | None = None,
        speed: float = 1.0,
    ) -> tuple[np.ndarray, float, list[SafetyEvent]]:
        """Apply the workspace box, the per-step limits and the gripper debounce to one command.

        ``target_pose`` and ``current_pose`` are 4x4 base-frame poses (current = measured). Returns the pose to
        send, the binarised gripper command (0 or 1) and the events for every rule that changed the command.
        ``current_gripper`` (measured) seeds the debounce on the first command so it cannot snap the gripper.
        ``speed`` in (0, 1] shortens the clamped step to that share of itself (translation and rotation; the
        consistency monitor's slow-down), so the arm moves at most ``speed`` of the per-tick limits.
        """
        if not 0 < speed <= 1:
            raise ValueError(f"clamp: speed must be in (0, 1], got {speed!r}")
        current_pose = _check_pose_matrix(current_pose, "clamp current_pose")
        if not np.all(np.isfinite(current_pose)):
            raise ValueError("clamp: the measured current_pose contains NaN/inf; the robot state is invalid")
        reference = current_pose if self._last_pose is None else self._last_pose
        events: list[SafetyEvent] = []

        target = np.asarray(target_pose, dtype=np.float64)
        if target.shape != (4, 4) or not np.all(np.isfinite(target)):
            reason = f"target pose is not a finite 4x4 (shape {target.shape}); holding the reference pose"
            events.append(SafetyEvent("non_finite_target", reason))
            pose = reference.copy()
        else:
            pose = self._limit_pose(target, reference, events)
            if speed < 1:
                # On the way from the reference to the clamped pose: within the step limits, and inside the box
                # whenever the reference is (the box is convex).
                pose = se3.interpolate(reference, pose, speed)

        gripper_out = self._debounce(gripper, current_gripper, events)
        self._last_pose = pose
        return pose, gripper_out, events

    def _limit_pose(self, target: np.ndarray, reference: np.ndarray, events: list[SafetyEvent]) -> np.ndarray:
        # The box first, then the step limit towards the boxed target: the box is convex, so from a reference
        # inside it the result stays inside, and from one outside it moves back by at most one step.
        position = target[:3, 3]
        boxed = np.clip(position, self._workspace_min, self._workspace_max)
        if np.any(boxed != position):
            events.append(
                SafetyEvent(
                    "workspace",
                    f"target position {np.round(position, 3).tolist()} outside workspace "
                    f"{self.config.workspace_min}..{self.config.workspace_max}; "
                    f"clipped to {np.round(boxed, 3).tolist()}",
                )
            )
        step = boxed - reference[:3, 3]
        distance = float(np.linalg.norm(step))
        max_translation = self.config.max_step_translation_m
        if distance > max_translation:
            events.append(
                SafetyEvent(
                    "step_translation",
                    f"step of {distance * 1000:.1f} mm exceeds {max_translation * 1000:.1f} mm per tick; shortened",
                )
            )
            step *= max_translation / distance
        rotation_step = se3.so3_log(reference[:3, :3].T @ target[:3, :3])
        angle = float(np.linalg.norm(rotation_step))
        max_rotation = self.config.max_step_rotation_rad
        rotation = target[:3, :3]
        if angle > max_rotation:
            events.append(
                SafetyEvent(
                    "step_rotation",
                    f"rotation step of {math.degrees(angle):.1f} deg exceeds "
                    f"{math.degrees(max_rotation):.1f} deg per tick; shortened",
                )
            )
            rotation = reference[:3, :3] @ se3.so3_exp(rotation_step * (max_rotation / angle))
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = reference[:3, 3] + step
        return pose

    def _debounce(self, gripper: float, current_gripper: float | None, events: list[SafetyEvent]) -> float:
        if self._gripper_out is None:
            seed = gripper if current_gripper is None else current_gripper
            self._gripper_out = _binarise(seed) if math.isfinite(seed) else 0.0
        if not math.isfinite(gripper):
            reason = f"gripper command {gripper}; keeping {_gripper_word(self._gripper_out)}"
            events.append(SafetyEvent("non_finite_target", reason))
            self._gripper_pending = 0
            return self._gripper_out
        wanted = _binarise(gripper)
        if wanted == self._gripper_out:
            self._gripper_pending = 0
            return self._gripper_out
        self._gripper_pending += 1
        needed = self.config.gripper_debounce_ticks
        if self._gripper_pending >= needed:
            self._gripper_out = wanted
            self._gripper_pending = 0
            return wanted
        events.append(
            SafetyEvent(
                "gripper_debounce",
                f"gripper {_gripper_word(wanted)} held back ({self._gripper_pending}/{needed} ticks)",
            )
        )
        return self._gripper_out


class Watchdog:
    """Says why the arm must hold: no fresh chunk within ``timeout_s``, the plan past its horizon, or no link.

    Time is injected (``now`` in seconds, any monotonic clock), so tests drive it with a fake clock.
    """

    def __init__(self, timeout_s: float) -> None:
        if timeout_s <= 0:
            raise ValueError(f"watchdog: timeout_s must be positive, got {timeout_s}")
        self.timeout_s = timeout_s
        self._fresh_at: float | None = None
        self._horizon_end: float | None = None
        self._link_lost: str | None = None

    def refresh(self, now: float, horizon_end: float | None = None) -> None:
        """A fresh plan started at ``now``; it is valid until ``horizon_end`` (None: no time horizon)."""
        self._fresh_at = now
        self._horizon_end = horizon_end

    def link_lost(self, detail: str = "connection closed") -> None:
        """The connection to the server dropped: hold until :meth:`link_restored`."""
        self._link_lost = detail

    def link_restored(self) -> None:
        self._link_lost = None

    def reset(self) -> None:
        """Forget the last plan (new episode); the link state is kept."""
        self._fresh_at = None
        self._horizon_end = None

    def link_reason(self) -> str | None:
        """Why the link is down, or None while it is up."""
        return None if self._link_lost is None else f"link lost: {self._link_lost}"

    def reason(self, now: float) -> str | None:
        """Why the arm must hold at ``now``, or None if the current plan may run."""
        link = self.link_reason()
        if link is not None:
            return link
        if self._fresh_at is None:
            return "waiting for the first chunk"
        age = now - self._fresh_at
        if age > self.timeout_s:
            return f"watchdog: no fresh chunk for {age * 1000:.0f} ms (limit {self.timeout_s * 1000:.0f} ms)"
        if self._horizon_end is not None and now > self._horizon_end:
            return f"chunk past horizon: the plan ended {(now - self._horizon_end) * 1000:.0f} ms ago"
        return None


# A rotation block further than this from orthonormal is a corrupted command, not rounding.
_ORTHONORMAL_TOL = 1e-3


def checked_target(pose: np.ndarray, gripper: float, safety: SafetyConfig) -> tuple[np.ndarray, float, bool]:
    """Validate a command and clamp its position into the workspace: (pose 4x4 float64, gripper 0..1, clamped).

    Raises ValueError for a non-finite or malformed command: such a command must never reach the arm.
    """
    T = np.array(pose, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"target pose must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)) or not np.isfinite(gripper):
        raise ValueError("target refused: pose or gripper command is not finite (NaN/inf)")
    rot = T[:3, :3]
    if np.max(np.abs(rot.T @ rot - np.eye(3))) > _ORTHONORMAL_TOL or np.linalg.det(rot) < 0.0:
        raise ValueError("target refused: the pose's rotation block is not a rotation matrix")
    if np.any(T[3] != (0.0, 0.0, 0.0, 1.0)):
        raise ValueError("target refused: the pose's last row must be [0, 0, 0, 1]")
    position = T[:3, 3]
    clamped_position = np.clip(position, safety.workspace_min, safety.workspace_max)
    clamped = bool(np.any(clamped_position != position))
    T[:3, 3] = clamped_position
    return T, float(np.clip(gripper, 0.0, 1.0)), clamped
