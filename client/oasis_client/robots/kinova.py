"""Kinova Gen3 through the Kortex API: closed-loop base-frame twists towards each absolute target.

Kortex has no streaming pose command, so every ``send_target`` reads the measured tool pose and sends the twist
``v = gain * (p_target - p_measured) / dt`` (angular part from the rotation-vector error, in deg/s as Kortex
wants), clamped to the configured speeds. A twist persists on the robot until the next command, so a watchdog
stops the arm when targets stop coming. ``kortex_api`` is Kinova's wheel (not on PyPI), imported on demand.
"""

from __future__ import annotations

import collections
import collections.abc
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from oasis_client.config_types import load_strict
from oasis_client.robots.base import (
    FrameSource,
    RobotConfig,
    RobotError,
    RobotObservation,
    check_camera_names,
    read_frames,
)
from oasis_client.safety import checked_target
from oasis_client.se3 import so3_log

log = logging.getLogger(__name__)

KORTEX_INSTALL_HINT = (
    "the kinova adapter needs Kinova's kortex_api wheel, which is not on PyPI: download "
    "kortex_api-2.6.0.post3-py3-none-any.whl (linked from the README of Kinova's Kinova-kortex2_Gen3_G3L "
    "repository), then `pip install protobuf==3.20.3 deprecated==1.2.7` and "
    "`pip install --no-deps kortex_api-2.6.0.post3-py3-none-any.whl` (a newer protobuf fails with "
    "'Expected a message Descriptor' or 'Descriptors cannot be created directly')"
)

_FINGER_ID = 1
_GRIPPER_CLOSED_AT = 0.5  # commands at or above this close the hand


class KinovaError(RobotError):
    """The arm refused a request or reports faults; the message names the call and Kortex's error codes."""


@dataclass(frozen=True)
class KinovaSettings:
    """``adapter:`` keys of a kinova robot config."""

    host: str = ""  # the arm's address; not needed when clients are injected
    port: int = 10000  # Kortex TCP (10001 is the 1 kHz UDP channel, not used at 20 Hz)
    username: str = "admin"
    password: str = "admin"
    session_inactivity_timeout_ms: int = 60000
    connection_inactivity_timeout_ms: int = 2000
    gain: float = 0.8  # fraction of the pose error closed per control tick
    max_speed_m_s: float = 0.1
    max_rotation_speed_deg_s: float = 30.0
    watchdog_s: float = 0.1  # a twist older than this without a new target is stopped
    gripper: bool = True
    clear_faults: bool = False  # clear faults found at connect instead of refusing to start

    @classmethod
    def from_adapter(cls, adapter: Mapping[str, Any]) -> KinovaSettings:
        settings = load_strict(cls, adapter, "adapter")
        if not 0.0 < settings.gain <= 1.0:
            raise ValueError(f"kinova adapter: gain must be in (0, 1], got {settings.gain}")
        if settings.watchdog_s <= 0.0 or settings.max_speed_m_s <= 0.0 or settings.max_rotation_speed_deg_s <= 0.0:
            raise ValueError("kinova adapter: watchdog_s, max_speed_m_s and max_rotation_speed_deg_s must be > 0")
        return settings


def euler_xyz_deg_to_matrix(theta_deg: np.ndarray) -> np.ndarray:
    """Kortex's (theta_x, theta_y, theta_z): extrinsic X-Y-Z Euler angles in degrees -> 3x3 R = Rz Ry Rx."""
    ax, ay, az = np.radians(np.asarray(theta_deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    return np.array(
        [
            [cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
            [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
            [-sy, sx * cy, cx * cy],
        ]
    )


def matrix_to_euler_xyz_deg(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> Kortex's extrinsic X-Y-Z Euler angles in degrees (theta_x = 0 at gimbal lock)."""
    R = np.asarray(R, dtype=np.float64)
    cos_y = np.hypot(R[0, 0], R[1, 0])
    ay = np.arctan2(-R[2, 0], cos_y)
    if cos_y > 1e-9:
        ax, az = np.arctan2(R[2, 1], R[2, 2]), np.arctan2(R[1, 0], R[0, 0])
    else:  # theta_y = +-90 deg: only theta_z -+ theta_x is defined
        ax, az = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    return np.degrees([ax, ay, az])


def servo_twist(
    target: np.ndarray, measured: np.ndarray, dt: float, gain: float, max_speed: float, max_rotation_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame twist closing ``gain`` of the error in ``dt``: (linear m/s, angular deg/s), norms clamped."""
    linear = gain * (target[:3, 3] - measured[:3, 3]) / dt
    angular = np.degrees(gain * so3_log(target[:3, :3] @ measured[:3, :3].T) / dt)
    return _clamp_norm(linear, max_speed), _clamp_norm(angular, max_rotation_deg)


def _clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    # Scaling the whole vector keeps the direction of motion; clipping axes would bend the path.
    norm = float(np.linalg.norm(v))
    return v * (limit / norm) if norm > limit else v


def _import_kortex() -> SimpleNamespace:
    """Kortex's modules, with the shim its own examples use on Python >= 3.10."""
    for name in ("MutableMapping", "MutableSequence"):
        if not hasattr(collections, name):
            # kortex_api's bundled protobuf code still looks these up in `collections`.
            setattr(collections, name, getattr(collections.abc, name))
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.Exceptions.KServerException import KServerException
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
    except (ImportError, AttributeError, TypeError) as e:  # the last two: a protobuf version mismatch
        raise ImportError(f"{KORTEX_INSTALL_HINT}; import failed with {type(e).__name__}: {e}") from e
    return SimpleNamespace(
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        Base_pb2=Base_pb2,
        Session_pb2=Session_pb2,
        KServerException=KServerException,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        TCPTransport=TCPTransport,
    )


def _describe(error: BaseException) -> str:
    codes = ""
    if hasattr(error, "get_error_code"):
        codes = f"error code {error.get_error_code()}, sub-code {error.get_error_sub_code()}"
    try:
        text = str(error)
    except Exception:  # Kortex's own examples guard this: some KServerExceptions fail to format
        text = ""
    return ": ".join(part for part in (codes, text) if part) or type(error).__name__


class KinovaRobot:
    """A Kinova Gen3 driven by base-frame twists (implements the ``Robot`` protocol).

    ``base``/``base_cyclic``: already-connected ``BaseClient``/``BaseCyclicClient`` (then no session is opened
    here). ``clock``: the time source of the watchdog and observations.
    """

    def __init__(
        self,
        config: RobotConfig,
        base: Any = None,
        base_cyclic: Any = None,
        *,
        cameras: Mapping[str, FrameSource] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if (base is None) != (base_cyclic is None):
            raise ValueError("kinova: inject both base and base_cyclic, or neither")
        self.config = config
        self.settings = KinovaSettings.from_adapter(config.adapter)
        self._cameras = dict(cameras or {})
        check_camera_names(config, self._cameras)
        self._clock = clock
        self._base, self._base_cyclic = base, base_cyclic
        self._injected = base is not None
        self._k: SimpleNamespace | None = None
        self._transport: Any = None
        self._router: Any = None
        self._session: Any = None
        self._lock = threading.Lock()  # one RPC sequence at a time: control loop and watchdog share the arm
        self._moving = False  # a twist may be persisting on the arm
        self._last_target_at = 0.0
        self._gripper_closed: bool | None = None
        self._clamping = False  # log entering the workspace boundary once, not at every tick
        self._watchdog: threading.Thread | None = None
        self._stop_watchdog = threading.Event()

    def connect(self) -> None:
        """Open the session (unless clients were injected), check faults, enter single-level servoing."""
        k = self._k = _import_kortex()
        if not self._injected:
            self._open_session(k)
        self._require_no_faults(self._feedback(), at_connect=True)
        mode = k.Base_pb2.ServoingModeInformation()
        mode.servoing_mode = k.Base_pb2.SINGLE_LEVEL_SERVOING
        self._call("SetServoingMode", self._base.SetServoingMode, mode)
        self._stop_watchdog.clear()
        self._watchdog = threading.Thread(target=self._watch, name="kinova-watchdog", daemon=True)
        self._watchdog.start()
        log.info("kinova: connected (%s)", "injected clients" if self._injected else self.settings.host)

    def get_observation(self) -> RobotObservation:
        """Measured tool pose, hand closure (0 open .. 1 closed) and the newest camera frames."""
        timestamp = self._clock()
        with self._lock:
            feedback = self._feedback()
        images, captured_at = read_frames(self._cameras)
        return RobotObservation(
            images=images,
            pose=self._pose_from(feedback),
            gripper=self._gripper_from(feedback),
            timestamp=timestamp,
            frames_captured_at=captured_at,
        )

    def send_target(self, pose: np.ndarray, gripper: float) -> None:
        """One closed-loop step towards the absolute base-frame pose (clamped into the workspace)."""
        target, gripper, clamped = checked_target(pose, gripper, self.config.safety)
        if clamped and not self._clamping:
            log.warning("kinova: target position %s clamped into the workspace", np.round(np.asarray(pose)[:3, 3], 4))
        self._clamping = clamped
        s = self.settings
        with self._lock:
            try:
                feedback = self._feedback()
                self._require_no_faults(feedback)
                linear, angular = servo_twist(
                    target,
                    self._pose_from(feedback),
                    1.0 / self.config.control_hz,
                    s.gain,
                    s.max_speed_m_s,
                    s.max_rotation_speed_deg_s,
                )
                self._call("SendTwistCommand", self._base.SendTwistCommand, self._twist_command(linear, angular))
                self._moving = True
                self._last_target_at = self._clock()
                if s.gripper:
                    self._command_gripper(gripper >= _GRIPPER_CLOSED_AT)
            except KinovaError:
                self._stop_quietly()
                raise

    def hold(self, reason: str) -> None:
        """Stop the twist: the arm holds where it is."""
        log.warning("kinova: holding (%s)", reason)
        self._require_connected()
        with self._lock:
            self._call("Stop", self._base.Stop)
            self._moving = False

    def check_watchdog(self) -> bool:
        """Stop a persisting twist whose target is older than ``watchdog_s``; True if it stopped the arm."""
        with self._lock:
            age = self._clock() - self._last_target_at
            if not self._moving or age <= self.settings.watchdog_s:
                return False
            try:
                self._call("Stop", self._base.Stop)
            except KinovaError as e:
                log.error("kinova: watchdog could not stop the arm (will retry): %s", e)
                return False
            self._moving = False
        log.warning("kinova: no target for %.3f s (watchdog %.3f s): stopped", age, self.settings.watchdog_s)
        return True

    def disconnect(self) -> None:
        """Stop the arm, end the watchdog, close the session we opened."""
        self._stop_watchdog.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
            self._watchdog = None
        if self._k is None:
            return
        with self._lock:
            self._stop_quietly()
        if self._session is not None:
            options = self._k.RouterClientSendOptions()
            options.timeout_ms = 1000
            try:
                self._session.CloseSession(options)
            except self._k.KServerException as e:
                log.warning("kinova: closing the session failed: %s", _describe(e))
            self._router.SetActivationStatus(False)
            self._transport.disconnect()
            self._session = self._router = self._transport = None
            self._base = self._base_cyclic = None
        self._k = None
        self._gripper_closed = None

    def _open_session(self, k: SimpleNamespace) -> None:
        s = self.settings
        if not s.host:
            raise ValueError("kinova adapter: missing key 'host' (the arm's IP address)")
        transport = k.TCPTransport()
        try:
            transport.connect(s.host, s.port)
        except Exception as e:  # Kortex raises its own transport errors, not a common base
            raise KinovaError(f"kinova: cannot reach {s.host}:{s.port}: {e}") from e
        router = k.RouterClient(transport, k.RouterClient.basicErrorCallback)
        info = k.Session_pb2.CreateSessionInfo()
        info.username, info.password = s.username, s.password
        info.session_inactivity_timeout = s.session_inactivity_timeout_ms
        info.connection_inactivity_timeout = s.connection_inactivity_timeout_ms
        session = k.SessionManager(router)
        try:
            self._call("CreateSession", session.CreateSession, info)
        except KinovaError:
            transport.disconnect()
            raise
        self._transport, self._router, self._session = transport, router, session
        self._base, self._base_cyclic = k.BaseClient(router), k.BaseCyclicClient(router)

    def _call(self, what: str, method: Callable[..., Any], *args: Any) -> Any:
        try:
            return method(*args)
        except self._k.KServerException as e:
            raise KinovaError(f"kinova: {what} failed: {_describe(e)}") from e

    def _feedback(self) -> Any:
        self._require_connected()
        return self._call("RefreshFeedback", self._base_cyclic.RefreshFeedback)

    def _require_connected(self) -> None:
        if self._k is None or self._base is None:
            raise RuntimeError("kinova: not connected (call connect() first)")

    def _require_no_faults(self, feedback: Any, at_connect: bool = False) -> None:
        banks = (feedback.base.fault_bank_a, feedback.base.fault_bank_b)
        if not any(banks):
            return
        if at_connect and self.settings.clear_faults:
            log.warning("kinova: clearing faults (bank_a=0x%x, bank_b=0x%x)", *banks)
            self._call("ClearFaults", self._base.ClearFaults)
            self._require_no_faults(self._feedback())
            return
        raise KinovaError(
            f"kinova: the arm reports faults (bank_a=0x{banks[0]:x}, bank_b=0x{banks[1]:x}); clear them on the "
            "Web App or pendant (or set adapter.clear_faults: true to clear them at connect)"
        )

    @staticmethod
    def _pose_from(feedback: Any) -> np.ndarray:
        b = feedback.base
        T = np.eye(4)
        T[:3, :3] = euler_xyz_deg_to_matrix([b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z])
        T[:3, 3] = (b.tool_pose_x, b.tool_pose_y, b.tool_pose_z)
        return T

    def _gripper_from(self, feedback: Any) -> float:
        motors = feedback.interconnect.gripper_feedback.motor
        if not self.settings.gripper or len(motors) == 0:
            return 0.0
        return float(np.clip(motors[0].position / 100.0, 0.0, 1.0))  # Kortex reports percent closed

    def _twist_command(self, linear: np.ndarray, angular_deg: np.ndarray) -> Any:
        command = self._k.Base_pb2.TwistCommand()
        command.reference_frame = self._k.Base_pb2.CARTESIAN_REFERENCE_FRAME_BASE
        twist = command.twist
        twist.linear_x, twist.linear_y, twist.linear_z = (float(v) for v in linear)
        twist.angular_x, twist.angular_y, twist.angular_z = (float(w) for w in angular_deg)
        return command

    def _command_gripper(self, closed: bool) -> None:
        if closed == self._gripper_closed:
            return
        command = self._k.Base_pb2.GripperCommand()
        command.mode = self._k.Base_pb2.GRIPPER_POSITION
        finger = command.gripper.finger.add()
        finger.finger_identifier = _FINGER_ID
        finger.value = 1.0 if closed else 0.0
        self._call("SendGripperCommand", self._base.SendGripperCommand, command)
        self._gripper_closed = closed

    def _stop_quietly(self) -> None:
        """Best-effort Stop on the way out of an error: the original error is the one to report."""
        try:
            self._base.Stop()
            self._moving = False
        except Exception as e:  # any failure here must not mask the error being raised
            log.error("kinova: Stop failed: %s", _describe(e))

    def _watch(self) -> None:
        period = self.settings.watchdog_s / 4.0
        while not self._stop_watchdog.wait(period):
            self.check_watchdog()
