"""A fake Kinova Kortex API, shaped like the real ``kortex_api`` package, over a kinematic arm in fake time.

No public simulator speaks Kortex (protobuf over TCP/UDP, no published .proto), so the tests install these
modules under the real import paths (``kortex_api.autogen.messages.Base_pb2``, ...). Enum values are the real
ones; messages behave like protobuf (unknown fields and composite assignment raise, floats are type-checked);
a twist persists until the next command or ``Stop()``, and the arm integrates it whenever time is read.
"""

from __future__ import annotations

import numbers
import sys
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

# --- protobuf-shaped messages ------------------------------------------------------------------------------

_FLOAT, _INT, _STR = 0.0, 0, ""


class Repeated(list):
    """A repeated message field: ``add()`` appends a new element."""

    def __init__(self, element: type[Message]) -> None:
        super().__init__()
        self._element = element

    def add(self) -> Message:
        self.append(self._element())
        return self[-1]


class Message:
    """Fields are declared in ``FIELDS``: a scalar default, a Message class, or a one-element list (repeated)."""

    FIELDS: dict[str, Any] = {}

    def __init__(self, **values: Any) -> None:
        for name, kind in self.FIELDS.items():
            if isinstance(kind, list):
                object.__setattr__(self, name, Repeated(kind[0]))
            elif isinstance(kind, type):
                object.__setattr__(self, name, kind())
            else:
                object.__setattr__(self, name, kind)
        for name, value in values.items():
            setattr(self, name, value)

    def __setattr__(self, name: str, value: Any) -> None:
        if name not in self.FIELDS:
            raise AttributeError(f'Protocol message {type(self).__name__} has no "{name}" field.')
        kind = self.FIELDS[name]
        if isinstance(kind, (list, type)):
            raise AttributeError(f'Assignment not allowed to composite field "{name}" in protocol message object.')
        if isinstance(kind, float):
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int, float")
            value = float(value)
        elif isinstance(kind, int) and (isinstance(value, bool) or not isinstance(value, int)):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: int")
        elif isinstance(kind, str) and not isinstance(value, str):
            raise TypeError(f"{value!r} has type {type(value).__name__}, but expected one of: str")
        object.__setattr__(self, name, value)


class Sub(str):
    """A nested message field, by class name."""


class Rep(str):
    """A repeated message field, by element class name."""


def _resolve(fields: dict[str, Any], module: types.ModuleType) -> dict[str, Any]:
    """Field kinds given by class name become the module's classes."""
    resolved: dict[str, Any] = {}
    for name, kind in fields.items():
        if isinstance(kind, Rep):
            resolved[name] = [getattr(module, kind)]
        elif isinstance(kind, Sub):
            resolved[name] = getattr(module, kind)
        else:
            resolved[name] = kind
    return resolved


def _build_module(name: str, specs: dict[str, dict[str, Any]], enums: dict[str, int]) -> types.ModuleType:
    module = types.ModuleType(name)
    for cls_name in specs:  # declare first: fields may refer to classes defined later
        setattr(module, cls_name, type(cls_name, (Message,), {"FIELDS": {}}))
    for cls_name, fields in specs.items():
        getattr(module, cls_name).FIELDS = _resolve(fields, module)
    for enum_name, value in enums.items():
        setattr(module, enum_name, value)
    return module


BASE_ENUMS = {
    "CARTESIAN_REFERENCE_FRAME_UNSPECIFIED": 0,
    "CARTESIAN_REFERENCE_FRAME_MIXED": 1,
    "CARTESIAN_REFERENCE_FRAME_TOOL": 2,
    "CARTESIAN_REFERENCE_FRAME_BASE": 3,
    "SINGLE_LEVEL_SERVOING": 2,
    "LOW_LEVEL_SERVOING": 3,
    "GRIPPER_FORCE": 1,
    "GRIPPER_SPEED": 2,
    "GRIPPER_POSITION": 3,
    "ACTION_END": 1,
    "ACTION_ABORT": 2,
    "ACTION_START": 4,
    "ARMSTATE_IN_FAULT": 4,
    "ARMSTATE_SERVOING_READY": 7,
}
BASE_MESSAGES = {
    "Twist": {f: _FLOAT for f in ("linear_x", "linear_y", "linear_z", "angular_x", "angular_y", "angular_z")},
    "TwistCommand": {"reference_frame": _INT, "twist": Sub("Twist"), "duration": _INT},
    "ServoingModeInformation": {"servoing_mode": _INT},
    "Finger": {"finger_identifier": _INT, "value": _FLOAT},
    "Gripper": {"finger": Rep("Finger")},
    "GripperCommand": {"mode": _INT, "gripper": Sub("Gripper"), "duration": _INT},
    "GripperRequest": {"mode": _INT},
    "Pose": {f: _FLOAT for f in ("x", "y", "z", "theta_x", "theta_y", "theta_z")},
    "ConstrainedPose": {"target_pose": Sub("Pose")},
    "Action": {"name": _STR, "application_data": _STR, "reach_pose": Sub("ConstrainedPose")},
    "ActionNotification": {"action_event": _INT},
    "NotificationOptions": {},
    "NotificationHandle": {"identifier": _INT},
}
CYCLIC_MESSAGES = {
    "BaseFeedback": {
        **{f"tool_pose_{a}": _FLOAT for a in ("x", "y", "z", "theta_x", "theta_y", "theta_z")},
        "fault_bank_a": _INT,
        "fault_bank_b": _INT,
    },
    "MotorFeedback": {"position": _FLOAT},
    "GripperFeedback": {"motor": Rep("MotorFeedback")},
    "InterconnectFeedback": {"gripper_feedback": Sub("GripperFeedback")},
    "ActuatorFeedback": {"position": _FLOAT},
    "Feedback": {
        "base": Sub("BaseFeedback"),
        "actuators": Rep("ActuatorFeedback"),
        "interconnect": Sub("InterconnectFeedback"),
    },
}
SESSION_MESSAGES = {
    "CreateSessionInfo": {
        "username": _STR,
        "password": _STR,
        "session_inactivity_timeout": _INT,
        "connection_inactivity_timeout": _INT,
    }
}

Base_pb2 = _build_module("kortex_api.autogen.messages.Base_pb2", BASE_MESSAGES, BASE_ENUMS)
BaseCyclic_pb2 = _build_module("kortex_api.autogen.messages.BaseCyclic_pb2", CYCLIC_MESSAGES, {})
Session_pb2 = _build_module("kortex_api.autogen.messages.Session_pb2", SESSION_MESSAGES, {})


class KServerException(Exception):
    """Kortex's server-side error: an error code and sub-code from the robot."""

    def __init__(self, error_code: int, sub_code: int, description: str) -> None:
        super().__init__(description)
        self._code, self._sub_code = error_code, sub_code

    def get_error_code(self) -> int:
        return self._code

    def get_error_sub_code(self) -> int:
        return self._sub_code


# --- the arm -----------------------------------------------------------------------------------------------


class FakeClock:
    """Time that moves only when told to."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def advance(self, dt: float) -> None:
        self.now += dt


def _rot(axis: int, angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = (-s, s) if axis != 1 else (s, -s)
    return R


def euler_to_rotation(theta_deg: np.ndarray) -> np.ndarray:
    """Extrinsic X-Y-Z (Kortex's theta_x/y/z, degrees): R = Rz Ry Rx."""
    ax, ay, az = np.radians(theta_deg)
    return _rot(2, az) @ _rot(1, ay) @ _rot(0, ax)


def rotation_to_euler(R: np.ndarray) -> np.ndarray:
    ay = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    ax, az = np.arctan2(R[2, 1], R[2, 2]), np.arctan2(R[1, 0], R[0, 0])
    return np.degrees([ax, ay, az])


def _exp(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


HOME_POSITION = (0.457, 0.001, 0.434)  # Gen3 Home without gripper, metres
HOME_THETA_DEG = (90.0, 0.0, 90.0)


class FakeArm:
    """A Cartesian-kinematic Gen3: integrates the commanded twist in (fake) time; gripper ramps to its command."""

    GRIPPER_SPEED = 2.0  # full travel per second

    def __init__(self, clock: FakeClock, username: str = "admin", password: str = "admin") -> None:
        self.clock = clock
        self.credentials = (username, password)
        self.position = np.array(HOME_POSITION)
        self.rotation = euler_to_rotation(np.array(HOME_THETA_DEG))
        self.gripper = 0.0
        self.gripper_target = 0.0
        self.faults = (0, 0)  # fault_bank_a, fault_bank_b
        self.servoing_mode = 0
        self.twist: Any = None  # the persisting TwistCommand, None when stopped
        self.calls: list[tuple[str, Any]] = []
        self.fail_next: dict[str, Exception] = {}  # method name -> exception its next call raises
        self.sessions_open = 0
        self.transport_connected = False
        self._time = clock()

    def call(self, name: str, message: Any = None) -> None:
        """Every RPC: integrate up to now, log it, and raise an injected failure."""
        self.advance()
        self.calls.append((name, message))
        if name in self.fail_next:
            raise self.fail_next.pop(name)

    def calls_of(self, name: str) -> list[Any]:
        return [m for n, m in self.calls if n == name]

    def advance(self) -> None:
        dt = self.clock() - self._time
        self._time = self.clock()
        if dt <= 0.0:
            return
        self.gripper += np.clip(self.gripper_target - self.gripper, -self.GRIPPER_SPEED * dt, self.GRIPPER_SPEED * dt)
        if self.twist is None or any(self.faults):
            return
        t = self.twist.twist
        v = np.array([t.linear_x, t.linear_y, t.linear_z])
        w = np.radians([t.angular_x, t.angular_y, t.angular_z])  # Kortex angular speeds are deg/s
        frame = self.twist.reference_frame
        if frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_BASE:
            self.position = self.position + v * dt
            self.rotation = _exp(w * dt) @ self.rotation
        elif frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_TOOL:
            self.position = self.position + self.rotation @ v * dt
            self.rotation = self.rotation @ _exp(w * dt)
        elif frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_MIXED:  # translation in base, rotation in tool
            self.position = self.position + v * dt
            self.rotation = self.rotation @ _exp(w * dt)
        else:
            raise KServerException(2, 0, f"TwistCommand: invalid reference frame {frame}")

    def pose_deg(self) -> tuple[np.ndarray, np.ndarray]:
        return self.position.copy(), rotation_to_euler(self.rotation)


# --- the client classes, under the real module names ------------------------------------------------------


class TCPTransport:
    arms: dict[str, FakeArm] = {}  # ip -> arm, filled by FakeKortex.install

    def __init__(self) -> None:
        self.arm: FakeArm | None = None

    def connect(self, ip: str, port: int) -> None:
        if ip not in self.arms or port != 10000:
            raise RuntimeError(f"TCPTransport: no robot answers at {ip}:{port}")
        self.arm = self.arms[ip]
        self.arm.transport_connected = True

    def disconnect(self) -> None:
        if self.arm is not None:
            self.arm.transport_connected = False


class RouterClientSendOptions:
    def __init__(self) -> None:
        self.timeout_ms = 0


class RouterClient:
    def __init__(self, transport: TCPTransport, error_callback: Callable[[Exception], None]) -> None:
        self.transport, self.error_callback, self.active = transport, error_callback, True

    @staticmethod
    def basicErrorCallback(exception: Exception) -> None:  # noqa: N802 (Kortex's name)
        print(f"kortex router error: {exception}")

    def SetActivationStatus(self, active: bool) -> None:  # noqa: N802
        self.active = active

    @property
    def arm(self) -> FakeArm:
        assert self.transport.arm is not None, "router used before its transport connected"
        return self.transport.arm


class SessionManager:
    def __init__(self, router: RouterClient) -> None:
        self.arm = router.arm

    def CreateSession(self, info: Any) -> None:  # noqa: N802
        self.arm.call("CreateSession", info)
        if (info.username, info.password) != self.arm.credentials:
            raise KServerException(1, 1, "session creation failed: wrong username or password")
        self.arm.sessions_open += 1

    def CloseSession(self, options: RouterClientSendOptions | None = None) -> None:  # noqa: N802
        self.arm.call("CloseSession")
        self.arm.sessions_open -= 1


class BaseClient:
    def __init__(self, router: RouterClient) -> None:
        self.arm = router.arm
        self._subscribers: dict[int, Callable[[Any], None]] = {}

    def SetServoingMode(self, info: Any, deviceId: int = 0) -> None:  # noqa: N802, N803
        self.arm.call("SetServoingMode", info)
        self.arm.servoing_mode = info.servoing_mode

    def SendTwistCommand(self, command: Any, deviceId: int = 0) -> None:  # noqa: N802, N803
        self.arm.call("SendTwistCommand", command)
        if self.arm.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
            raise KServerException(3, 0, "SendTwistCommand: the arm is not in single-level servoing")
        self.arm.twist = command

    def Stop(self, deviceId: int = 0) -> None:  # noqa: N802, N803
        self.arm.call("Stop")
        self.arm.twist = None

    def SendGripperCommand(self, command: Any, deviceId: int = 0) -> None:  # noqa: N802, N803
        self.arm.call("SendGripperCommand", command)
        if command.mode != Base_pb2.GRIPPER_POSITION or len(command.gripper.finger) != 1:
            raise KServerException(2, 0, "SendGripperCommand: the fake supports one finger in position mode")
        self.arm.gripper_target = float(np.clip(command.gripper.finger[0].value, 0.0, 1.0))

    def GetMeasuredGripperMovement(self, request: Any, deviceId: int = 0) -> Any:  # noqa: N802, N803
        self.arm.call("GetMeasuredGripperMovement", request)
        gripper = Base_pb2.Gripper()
        gripper.finger.add().value = self.arm.gripper
        return gripper

    def OnNotificationActionTopic(self, callback: Callable[[Any], None], options: Any) -> Any:  # noqa: N802
        handle = Base_pb2.NotificationHandle(identifier=len(self._subscribers) + 1)
        self._subscribers[handle.identifier] = callback
        return handle

    def Unsubscribe(self, handle: Any) -> None:  # noqa: N802
        self._subscribers.pop(handle.identifier, None)

    def ExecuteAction(self, action: Any, deviceId: int = 0) -> None:  # noqa: N802, N803
        """A reach_pose action: lands on its target at once (homing is not what the fake models), then END."""
        self.arm.call("ExecuteAction", action)
        events = [Base_pb2.ACTION_START]
        if any(self.arm.faults):
            events.append(Base_pb2.ACTION_ABORT)
        else:
            p = action.reach_pose.target_pose
            self.arm.twist = None  # a new action preempts the twist
            self.arm.position = np.array([p.x, p.y, p.z])
            self.arm.rotation = euler_to_rotation(np.array([p.theta_x, p.theta_y, p.theta_z]))
            events.append(Base_pb2.ACTION_END)
        for event in events:
            for callback in list(self._subscribers.values()):
                callback(Base_pb2.ActionNotification(action_event=event))

    def GetMeasuredCartesianPose(self, deviceId: int = 0) -> Any:  # noqa: N802, N803
        self.arm.call("GetMeasuredCartesianPose")
        (x, y, z), (tx, ty, tz) = self.arm.pose_deg()
        return Base_pb2.Pose(x=x, y=y, z=z, theta_x=tx, theta_y=ty, theta_z=tz)

    def ClearFaults(self, deviceId: int = 0) -> None:  # noqa: N802, N803
        self.arm.call("ClearFaults")
        self.arm.faults = (0, 0)


class BaseCyclicClient:
    def __init__(self, router: RouterClient) -> None:
        self.arm = router.arm

    def RefreshFeedback(self, deviceId: int = 0) -> Any:  # noqa: N802, N803
        self.arm.call("RefreshFeedback")
        feedback = BaseCyclic_pb2.Feedback()
        (x, y, z), (tx, ty, tz) = self.arm.pose_deg()
        base = feedback.base
        base.tool_pose_x, base.tool_pose_y, base.tool_pose_z = x, y, z
        base.tool_pose_theta_x, base.tool_pose_theta_y, base.tool_pose_theta_z = tx, ty, tz
        base.fault_bank_a, base.fault_bank_b = self.arm.faults
        feedback.interconnect.gripper_feedback.motor.add().position = 100.0 * self.arm.gripper  # percent
        for _ in range(7):
            feedback.actuators.add()
        return feedback


# --- installing it ----------------------------------------------------------------------------------------


def _module(name: str, **attrs: Any) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    return module


class FakeKortex:
    """One fake robot at ``ip``; ``install`` makes ``import kortex_api...`` reach it."""

    def __init__(self, clock: FakeClock, ip: str = "127.0.0.1") -> None:
        self.clock = clock
        self.ip = ip
        self.arm = FakeArm(clock)

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setattr(TCPTransport, "arms", {self.ip: self.arm})
        messages = _module(
            "kortex_api.autogen.messages", Base_pb2=Base_pb2, BaseCyclic_pb2=BaseCyclic_pb2, Session_pb2=Session_pb2
        )
        modules = {
            "kortex_api": _module("kortex_api"),
            "kortex_api.TCPTransport": _module("kortex_api.TCPTransport", TCPTransport=TCPTransport),
            "kortex_api.RouterClient": _module(
                "kortex_api.RouterClient", RouterClient=RouterClient, RouterClientSendOptions=RouterClientSendOptions
            ),
            "kortex_api.SessionManager": _module("kortex_api.SessionManager", SessionManager=SessionManager),
            "kortex_api.Exceptions": _module("kortex_api.Exceptions"),
            "kortex_api.Exceptions.KServerException": _module(
                "kortex_api.Exceptions.KServerException", KServerException=KServerException
            ),
            "kortex_api.autogen": _module("kortex_api.autogen"),
            "kortex_api.autogen.client_stubs": _module("kortex_api.autogen.client_stubs"),
            "kortex_api.autogen.client_stubs.BaseClientRpc": _module(
                "kortex_api.autogen.client_stubs.BaseClientRpc", BaseClient=BaseClient
            ),
            "kortex_api.autogen.client_stubs.BaseCyclicClientRpc": _module(
                "kortex_api.autogen.client_stubs.BaseCyclicClientRpc", BaseCyclicClient=BaseCyclicClient
            ),
            "kortex_api.autogen.messages": messages,
            "kortex_api.autogen.messages.Base_pb2": Base_pb2,
            "kortex_api.autogen.messages.BaseCyclic_pb2": BaseCyclic_pb2,
            "kortex_api.autogen.messages.Session_pb2": Session_pb2,
        }
        for name, module in modules.items():
            monkeypatch.setitem(sys.modules, name, module)
        # `from a.b import c` also looks c up as an attribute of a.b.
        for name, module in modules.items():
            parent, _, child = name.rpartition(".")
            if parent:
                monkeypatch.setattr(modules[parent], child, module, raising=False)

    def clients(self) -> tuple[BaseClient, BaseCyclicClient]:
        """BaseClient and BaseCyclicClient already connected, for injecting into the adapter."""
        transport = TCPTransport()
        transport.connect(self.ip, 10000)
        router = RouterClient(transport, RouterClient.basicErrorCallback)
        return BaseClient(router), BaseCyclicClient(router)
