"""Franka Research 3 through franky (libfranka with a C++ Ruckig loop); franky-sim speaks the same protocol.

Every target is an absolute base-frame pose sent as a non-finishing ``CartesianMotion``: a new target takes over
the running one seamlessly, and between targets the arm holds the last one (never coasts). franky is optional:
it is imported on ``connect()`` with an install hint.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any

import numpy as np

from oasis_client.config_types import load_strict
from oasis_client.robots.base import (
    FrameSource,
    RobotConfig,
    RobotError,
    RobotObservation,
    SafetyConfig,
    check_camera_names,
    read_frames,
)
from oasis_client.safety import checked_target

log = logging.getLogger(__name__)

FRANKY_INSTALL_HINT = (
    "the franka adapter needs franky: pip install 'oasis-client[franka]' (franky-control 2.0.0 matches robot "
    "server version 10; older FR3 firmware and the Panda need a matching franky-control wheel)"
)

# Between connection attempts while the robot (or franky-sim) is still starting.
_CONNECT_RETRY_S = 0.2


class FrankaError(RobotError):
    """The arm reported an error; the message says what happened and what state the arm is left in."""

    def __init__(self, message: str, recovered: bool = False) -> None:
        super().__init__(message)
        self.recovered = recovered  # True: errors were cleared and the arm holds its measured pose


@dataclass(frozen=True)
class DynamicsFactor:
    """Fractions of franky's velocity, acceleration and jerk limits (its ``RelativeDynamicsFactor``)."""

    velocity: float
    acceleration: float
    jerk: float

    @classmethod
    def parse(cls, value: object) -> DynamicsFactor:
        """A number (all three alike) or a mapping with keys velocity, acceleration and jerk, each in (0, 1]."""
        if isinstance(value, DynamicsFactor):
            return value
        names = ("velocity", "acceleration", "jerk")
        if isinstance(value, Mapping):
            if set(value) != set(names):
                raise ValueError(
                    f"franka adapter: dynamics_factor needs exactly the keys {sorted(names)}, got {sorted(value)}"
                )
            parts = [value[name] for name in names]
        else:
            parts = [value] * len(names)
        for name, part in zip(names, parts):
            if isinstance(part, bool) or not isinstance(part, (int, float)) or not 0.0 < part <= 1.0:
                raise ValueError(f"franka adapter: dynamics_factor {name} must be a number in (0, 1], got {part!r}")
        return cls(*(float(part) for part in parts))


# What the committed config uses (see "Tuning the tracking" in docs/robot-client.md): the velocity cap leaves the safety
# clamp's speed headroom to catch up, and the acceleration lets the arm follow that speed within one tick.
DEFAULT_DYNAMICS = DynamicsFactor(velocity=0.5, acceleration=0.7, jerk=0.7)


@dataclass(frozen=True)
class FrankaSettings:
    """``adapter:`` keys of a franka robot config."""

    host: str
    sim: bool = False  # true for franky-sim: no real-time kernel needed (RealtimeConfig.Ignore)
    # In the config a number (all three alike) or {velocity, acceleration, jerk}; a DynamicsFactor once parsed.
    dynamics_factor: DynamicsFactor | float = DEFAULT_DYNAMICS
    gripper: bool = True
    gripper_speed_m_s: float = 0.05
    gripper_force_n: float = 20.0
    gripper_open_width_m: float = 0.08
    connect_timeout_s: float = 5.0  # keep retrying a refused connection this long (robot or sim starting)

    @classmethod
    def from_adapter(cls, adapter: Mapping[str, Any]) -> FrankaSettings:
        settings = load_strict(cls, adapter, "adapter")
        return replace(settings, dynamics_factor=DynamicsFactor.parse(settings.dynamics_factor))


@dataclass(frozen=True)
class MotionLimits:
    """The arm's Cartesian limits after the dynamics factor, next to what the safety clamp lets a policy command."""

    arm_speed_m_s: float  # factor x franky's translation velocity limit
    arm_rotation_rad_s: float  # factor x franky's rotation velocity limit
    arm_acceleration_m_s2: float  # factor x franky's translation acceleration limit
    arm_rotation_acceleration_rad_s2: float  # factor x franky's rotation acceleration limit
    clamp_speed_m_s: float  # max_step_translation_m x control_hz
    clamp_rotation_rad_s: float  # max_step_rotation_rad x control_hz
    control_hz: float

    @classmethod
    def of(cls, arm: Any, factor: DynamicsFactor, safety: SafetyConfig, control_hz: float) -> MotionLimits:
        """A franky ``Robot``'s own limits scaled by ``factor``, beside the clamp's speeds at ``control_hz``."""
        return cls(
            arm_speed_m_s=factor.velocity * arm.translation_velocity_limit.get(),
            arm_rotation_rad_s=factor.velocity * arm.rotation_velocity_limit.get(),
            arm_acceleration_m_s2=factor.acceleration * arm.translation_acceleration_limit.get(),
            arm_rotation_acceleration_rad_s2=factor.acceleration * arm.rotation_acceleration_limit.get(),
            clamp_speed_m_s=safety.max_step_translation_m * control_hz,
            clamp_rotation_rad_s=safety.max_step_rotation_rad * control_hz,
            control_hz=control_hz,
        )

    def problems(self) -> tuple[list[str], list[str]]:
        """(refusals, warnings): a velocity cap below the clamp's speed is refused, too little acceleration warned.

        The acceleration needed is the clamp's speed x control_hz: the arm plans to stop at every target, and with
        it the arm reaches the clamp's speed within one tick and stops within half a tick's motion of any target.
        """
        refusals, warnings = [], []
        translation = (self.arm_speed_m_s, self.clamp_speed_m_s, self.arm_acceleration_m_s2)
        rotation = (self.arm_rotation_rad_s, self.clamp_rotation_rad_s, self.arm_rotation_acceleration_rad_s2)
        for what, unit, (arm_speed, clamp_speed, acceleration), key in (
            ("translation", "m", translation, "max_step_translation_m"),
            ("rotation", "rad", rotation, "max_step_rotation_rad"),
        ):
            if arm_speed < clamp_speed:
                refusals.append(
                    f"the arm's {what} speed limit {arm_speed:.3f} {unit}/s (dynamics_factor velocity) is below the "
                    f"safety clamp's {clamp_speed:.3f} {unit}/s ({key} x control_hz): raise the factor or lower "
                    f"{key} to {arm_speed / self.control_hz:.4f} or less"
                )
            needed = clamp_speed * self.control_hz
            if acceleration < needed:
                warnings.append(
                    f"the arm's {what} acceleration limit {acceleration:.2f} {unit}/s^2 (dynamics_factor "
                    f"acceleration) is below the {needed:.2f} {unit}/s^2 needed at the safety clamp's "
                    f"{clamp_speed:.3f} {unit}/s: it needs {clamp_speed**2 / (2 * acceleration):.4f} {unit} to stop, "
                    f"over half a tick's step, so fast targets trail further (raise the factor or lower {key} to "
                    f"{acceleration / self.control_hz**2:.4f} or less)"
                )
        return refusals, warnings


def _import_franky() -> SimpleNamespace:
    """The franky names the adapter uses (imported explicitly: ``from franky import *`` shadows ``Exception``)."""
    try:
        from franky import (
            Affine,
            CartesianMotion,
            Gripper,
            GripperException,
            IncompatibleVersionException,
            InvalidMotionTypeException,
            NetworkException,
            RealtimeConfig,
            RealtimeException,
            ReferenceType,
            RelativeDynamicsFactor,
        )
        from franky import Exception as FrankyException
        from franky import Robot as FrankyRobot
    except ImportError as e:
        raise ImportError(FRANKY_INSTALL_HINT) from e
    return SimpleNamespace(
        Affine=Affine,
        CartesianMotion=CartesianMotion,
        Gripper=Gripper,
        NetworkException=NetworkException,
        Robot=FrankyRobot,
        RealtimeConfig=RealtimeConfig,
        ReferenceType=ReferenceType,
        RelativeDynamicsFactor=RelativeDynamicsFactor,
        # Ruckig planner failures arrive as plain RuntimeError; motion-type switches are outside franky.Exception.
        motion_errors=(FrankyException, InvalidMotionTypeException, RuntimeError),
        fatal_errors=(NetworkException, IncompatibleVersionException, RealtimeException),
        gripper_errors=(FrankyException, GripperException, RuntimeError),
    )


class FrankaRobot:
    """A Franka arm and hand driven with absolute Cartesian targets (implements the ``Robot`` protocol)."""

    def __init__(self, config: RobotConfig, cameras: Mapping[str, FrameSource] | None = None) -> None:
        self.config = config
        self.settings = FrankaSettings.from_adapter(config.adapter)
        self._cameras = dict(cameras or {})
        check_camera_names(config, self._cameras)
        self._fr: SimpleNamespace | None = None
        self._arm: Any = None
        self._gripper: Any = None
        self._gripper_future: Any = None
        self._gripper_closed: bool | None = None  # last command sent; None until the first one
        self._gripper_wanted: bool | None = None  # last command asked for (sent once the hand is free)
        self._clamping = False  # log entering the workspace boundary once, not at every tick

    @property
    def arm(self) -> Any:
        """The connected ``franky.Robot`` (for diagnostics such as ``has_errors``)."""
        if self._arm is None:
            raise RuntimeError("franka: not connected (call connect() first)")
        return self._arm

    def connect(self) -> None:
        """Connect arm and hand, and start holding the measured pose so state reads stay fast."""
        fr = _import_franky()
        realtime = fr.RealtimeConfig.Ignore if self.settings.sim else fr.RealtimeConfig.Enforce
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while True:
            try:
                arm = fr.Robot(self.settings.host, realtime_config=realtime)
                break
            except fr.NetworkException as e:  # refused while the robot (or sim) is starting: retry
                if time.monotonic() >= deadline:
                    raise FrankaError(
                        f"franka: cannot connect to {self.settings.host} within "
                        f"{self.settings.connect_timeout_s:.1f} s: {e}"
                    ) from e
                time.sleep(_CONNECT_RETRY_S)  # back-off between attempts; nothing to wait on
        factor = self.settings.dynamics_factor
        arm.relative_dynamics_factor = fr.RelativeDynamicsFactor(factor.velocity, factor.acceleration, factor.jerk)
        refusal = self._check_motion_limits(MotionLimits.of(arm, factor, self.config.safety, self.config.control_hz))
        if refusal:
            del arm  # franky serves one client: free it, so a corrected config can connect from this process
            raise FrankaError(f"franka: inconsistent motion settings: {refusal}")
        if arm.has_errors:
            log.warning("franka: the robot reports errors at connect; running automatic recovery")
            if not arm.recover_from_errors():
                raise FrankaError("franka: the robot is in an error state and automatic recovery failed")
        self._fr, self._arm = fr, arm
        if self.settings.gripper:
            try:
                self._gripper = fr.Gripper(self.settings.host)
            except fr.gripper_errors as e:
                self.disconnect()
                raise FrankaError(f"franka: cannot connect to the hand at {self.settings.host}: {e}") from e
        self._move_absolute(self._measured_pose())
        log.info("franka: connected to %s", self.settings.host)

    @property
    def motion_limits(self) -> MotionLimits:
        """The connected arm's limits under the dynamics factor, beside the safety clamp's speeds."""
        return MotionLimits.of(self.arm, self.settings.dynamics_factor, self.config.safety, self.config.control_hz)

    @staticmethod
    def _check_motion_limits(limits: MotionLimits) -> str | None:
        """Log which limit binds and any warning; the refusals, joined, or None."""
        refusals, warnings = limits.problems()
        if refusals:
            return "; ".join(refusals)
        for warning in warnings:
            log.warning("franka: %s", warning)
        log.info(
            "franka: %s binds: clamp %.3f m/s, %.3f rad/s; arm %.3f m/s, %.3f rad/s, %.2f m/s^2, %.2f rad/s^2",
            "the arm's acceleration" if warnings else "the safety clamp",
            limits.clamp_speed_m_s,
            limits.clamp_rotation_rad_s,
            limits.arm_speed_m_s,
            limits.arm_rotation_rad_s,
            limits.arm_acceleration_m_s2,
            limits.arm_rotation_acceleration_rad_s2,
        )
        return None

    def get_observation(self) -> RobotObservation:
        """Measured end-effector pose (O_T_EE), hand closure (0 open .. 1 closed) and the newest camera frames."""
        self._flush_gripper()
        timestamp = time.monotonic()
        pose = self._measured_pose()
        images, captured_at = read_frames(self._cameras)
        return RobotObservation(images, pose, self._gripper_closure(), timestamp, frames_captured_at=captured_at)

    def send_target(self, pose: np.ndarray, gripper: float) -> None:
        """Move towards an absolute base-frame pose (clamped to the workspace); the hand moves on edges only."""
        target, gripper, clamped = checked_target(pose, gripper, self.config.safety)
        if clamped and not self._clamping:
            log.warning("franka: target position %s clamped into the workspace", np.round(np.asarray(pose)[:3, 3], 4))
        self._clamping = clamped
        self._raise_motion_errors()
        self._move_absolute(target)
        if self._gripper is not None:
            self._gripper_wanted = gripper >= 0.5
            self._flush_gripper()

    def hold(self, reason: str) -> None:
        """Re-command the measured pose so the arm stops where it is."""
        log.warning("franka: holding (%s)", reason)
        try:
            self._raise_motion_errors()
            self._move_absolute(self._measured_pose())
        except FrankaError as e:
            if not e.recovered:
                raise
            log.error("%s", e)  # recovering already left the arm holding: that is what was asked

    def disconnect(self) -> None:
        """Release arm and hand; libfranka's own controller keeps the arm still afterwards."""
        if self._gripper_future is not None:
            self._gripper_future.wait(2.0 * self.settings.gripper_open_width_m / self.settings.gripper_speed_m_s)
        # franky allows one client per robot and frees it when the objects are destroyed.
        self._arm = self._gripper = self._gripper_future = None
        self._gripper_closed = self._gripper_wanted = None

    def _measured_pose(self) -> np.ndarray:
        return np.array(self.arm.state.O_T_EE.matrix, dtype=np.float64)

    def _move_absolute(self, T: np.ndarray) -> None:
        try:
            self._send_motion(T)
        except self._fr.motion_errors as e:
            self._recover(e)

    def _send_motion(self, T: np.ndarray) -> None:
        # return_when_finished=False: the motion keeps holding its target until the next one takes over.
        fr = self._fr
        motion = fr.CartesianMotion(fr.Affine(T), fr.ReferenceType.Absolute, return_when_finished=False)
        self.arm.move(motion, asynchronous=True)

    def _raise_motion_errors(self) -> None:
        """Errors of the running asynchronous motion surface on the next poll."""
        try:
            self.arm.poll_motion()
        except self._fr.motion_errors as e:
            self._recover(e)

    def _recover(self, error: BaseException) -> None:
        """Recover from a motion error where that is safe, hold, and always raise a FrankaError naming it."""
        what = f"{type(error).__name__}: {error}"
        if isinstance(error, self._fr.fatal_errors):
            raise FrankaError(f"franka: connection error, not recoverable here ({what})") from error
        try:
            recovered = self.arm.recover_from_errors()
            if recovered:
                self._send_motion(self._measured_pose())
        except self._fr.motion_errors as e:
            raise FrankaError(f"franka: motion failed ({what}); recovering failed too ({e})") from error
        if not recovered:
            raise FrankaError(f"franka: motion failed ({what}) and automatic recovery failed: check the robot")
        raise FrankaError(
            f"franka: motion failed ({what}); recovered and holding the measured pose", recovered=True
        ) from error

    def _flush_gripper(self) -> None:
        """Send the wanted hand command once the previous one is done: overlapping hand commands block."""
        if self._gripper is None or self._gripper_wanted is None or self._gripper_wanted == self._gripper_closed:
            return
        if self._gripper_future is not None:
            if not self._gripper_future.wait(0.0):
                return
            self._report_gripper_result(self._gripper_future)
        s = self.settings
        if self._gripper_wanted:
            # Wide tolerances: an empty grasp (or any object size) counts as success, so the hand never fights.
            self._gripper_future = self._gripper.grasp_async(
                0.0, s.gripper_speed_m_s, s.gripper_force_n, epsilon_inner=0.08, epsilon_outer=0.08
            )
        else:
            self._gripper_future = self._gripper.move_async(s.gripper_open_width_m, s.gripper_speed_m_s)
        self._gripper_closed = self._gripper_wanted

    def _report_gripper_result(self, future: Any) -> None:
        try:
            ok = future.get()
        except self._fr.gripper_errors as e:
            log.error("franka: hand command failed: %s: %s", type(e).__name__, e)
            return
        if not ok:
            log.warning("franka: hand command did not reach its goal")

    def _gripper_closure(self) -> float:
        if self._gripper is None:
            return 0.0
        width = float(self._gripper.width)
        return float(np.clip(1.0 - width / self.settings.gripper_open_width_m, 0.0, 1.0))
