"""KinovaRobot against the fake Kortex API (tests/kortex_fake.py) installed under the real module names."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from camera_faults import FaultyCamera
from kortex_fake import Base_pb2, FakeClock, FakeKortex, KServerException, euler_to_rotation

from oasis_client.executor import ChunkExecutor
from oasis_client.robots.base import RobotConfig
from oasis_client.robots.kinova import (
    KinovaError,
    KinovaRobot,
    KinovaSettings,
    euler_xyz_deg_to_matrix,
    matrix_to_euler_xyz_deg,
    servo_twist,
)
from oasis_client.safety import Safety
from oasis_client.se3 import pose_to_matrix, rotation_angle

CONFIG_PATH = Path(__file__).resolve().parents[2] / "configs" / "robot" / "kinova-gen3.yaml"
DT = 0.05  # the config's 20 Hz


class SyntheticCamera:
    def __init__(self) -> None:
        self.frame = np.zeros((224, 224, 3), dtype=np.uint8)

    def latest(self) -> tuple[np.ndarray, float]:
        return self.frame, time.monotonic()


def cameras() -> dict[str, SyntheticCamera]:
    return {"cam_high": SyntheticCamera(), "cam_wrist": SyntheticCamera()}


def fake_config(**adapter: object) -> RobotConfig:
    """The committed Gen3 config, pointed at the fake arm."""
    config = RobotConfig.from_yaml(CONFIG_PATH)
    return replace(config, adapter={**config.adapter, "host": "127.0.0.1", **adapter})


def wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def position_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(a[:3, :3].T @ b[:3, :3])))


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def fake(clock: FakeClock, monkeypatch: pytest.MonkeyPatch) -> FakeKortex:
    kortex = FakeKortex(clock)
    kortex.install(monkeypatch)
    return kortex


@pytest.fixture
def kinova(fake: FakeKortex, clock: FakeClock) -> Iterator[KinovaRobot]:
    robot = KinovaRobot(fake_config(), cameras=cameras(), clock=clock)
    robot.connect()
    try:
        yield robot
    finally:
        robot.disconnect()


def drive(robot: KinovaRobot, clock: FakeClock, target: np.ndarray, max_ticks: int, gripper: float = 0.0) -> int:
    """Send ``target`` every tick of fake time until the arm is within 1 mm / 0.1 deg; the ticks it took."""
    for tick in range(1, max_ticks + 1):
        robot.send_target(target, gripper)
        clock.advance(DT)
        pose = robot.get_observation().pose
        if position_error(pose, target) < 1e-3 and rotation_error_deg(pose, target) < 0.1:
            return tick
    raise AssertionError(f"not within 1 mm / 0.1 deg of the target after {max_ticks} ticks")


def test_connect_opens_a_session_in_single_level_servoing(fake: FakeKortex, clock: FakeClock) -> None:
    robot = KinovaRobot(fake_config(), cameras=cameras(), clock=clock)
    robot.connect()
    arm = fake.arm
    assert arm.transport_connected and arm.sessions_open == 1
    (info,) = arm.calls_of("CreateSession")
    assert (info.username, info.password) == ("admin", "admin")
    assert info.session_inactivity_timeout == 60000 and info.connection_inactivity_timeout == 2000
    assert arm.servoing_mode == Base_pb2.SINGLE_LEVEL_SERVOING == 2
    robot.disconnect()
    assert arm.sessions_open == 0 and not arm.transport_connected
    assert arm.calls[-2][0] == "Stop"  # the arm is stopped before the session closes


def test_observation_reads_home_from_feedback(kinova: KinovaRobot) -> None:
    obs = kinova.get_observation()
    np.testing.assert_allclose(obs.pose[:3, 3], [0.457, 0.001, 0.434], atol=1e-9)
    # Home's (90, 0, 90) deg: the tool's z axis points along base x, its x axis along base y.
    np.testing.assert_allclose(obs.pose[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    assert obs.gripper == 0.0
    assert set(obs.images) == {"cam_high", "cam_wrist"}
    assert obs.state.shape == (7,)


def test_observation_carries_each_frame_capture_time(fake: FakeKortex, clock: FakeClock) -> None:
    late = FaultyCamera(224, 224)
    late.set_fault(lag_s=0.5)  # its driver delivers every frame half a second after capture
    robot = KinovaRobot(fake_config(), cameras={"cam_high": late, "cam_wrist": SyntheticCamera()}, clock=clock)
    robot.connect()
    try:
        with late:
            late.wait_for_frame(5.0)
            obs = robot.get_observation()
            read_at = time.monotonic()
    finally:
        robot.disconnect()
    assert obs.timestamp == clock()  # the state's read time (the chunk anchor), on the adapter's clock
    assert set(obs.frames_captured_at) == {"cam_high", "cam_wrist"}
    assert obs.frames_captured_at["cam_high"] <= read_at - 0.5 < obs.frames_captured_at["cam_wrist"]
    executor = ChunkExecutor(robot.config.control_hz, safety=Safety(robot.config.safety))
    reason = executor.stale_frames(obs.frames_captured_at, read_at)
    assert reason is not None and reason.startswith("camera cam_high: no frame for 0.5")


def test_repeated_send_target_reaches_the_target(kinova: KinovaRobot, fake: FakeKortex, clock: FakeClock) -> None:
    home = kinova.get_observation().pose
    target = home @ pose_to_matrix(np.array([0.0, 0.0, 0.0, 0.1, -0.15, 0.2]))  # ~15 deg
    target[:3, 3] += [0.05, -0.03, 0.02]
    ticks = drive(kinova, clock, target, max_ticks=60)
    reached = kinova.get_observation().pose
    assert position_error(reached, target) < 1e-3
    # 6.2 cm at 0.1 m/s cannot be done faster than 0.62 s: the speed limit held all the way.
    assert ticks >= 12
    twists = [c.twist for c in fake.arm.calls_of("SendTwistCommand")]
    assert max(np.linalg.norm([t.linear_x, t.linear_y, t.linear_z]) for t in twists) <= 0.1 + 1e-12
    assert max(np.linalg.norm([t.angular_x, t.angular_y, t.angular_z]) for t in twists) <= 30.0 + 1e-9
    assert all(
        c.reference_frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_BASE == 3 for c in fake.arm.calls_of("SendTwistCommand")
    )


def test_twist_units_on_the_wire_are_m_s_and_deg_s(kinova: KinovaRobot, fake: FakeKortex) -> None:
    home = kinova.get_observation().pose
    target = home.copy()
    target[:3, :3] = euler_to_rotation(np.array([0.0, 0.0, 0.5])) @ home[:3, :3]  # 0.5 deg about base z
    target[0, 3] += 0.002
    kinova.send_target(target, 0.0)
    (command,) = fake.arm.calls_of("SendTwistCommand")
    t = command.twist
    # gain 0.8, 20 Hz: 0.8 * 2 mm / 50 ms = 0.032 m/s; 0.8 * 0.5 deg / 50 ms = 8 deg/s (0.14 if it were rad/s).
    assert t.linear_x == pytest.approx(0.032) and t.linear_y == pytest.approx(0.0, abs=1e-12)
    assert t.angular_z == pytest.approx(8.0) and t.angular_x == pytest.approx(0.0, abs=1e-9)


def test_servo_twist_clamps_the_norm_and_keeps_the_direction() -> None:
    measured = np.eye(4)
    target = np.eye(4)
    target[:3, 3] = [0.3, 0.4, 0.0]
    linear, angular = servo_twist(target, measured, dt=0.05, gain=0.8, max_speed=0.1, max_rotation_deg=30.0)
    np.testing.assert_allclose(linear, [0.06, 0.08, 0.0])
    np.testing.assert_allclose(angular, 0.0)
    target[:3, :3] = euler_xyz_deg_to_matrix([0.0, 90.0, 0.0])
    _, angular = servo_twist(target, measured, dt=0.05, gain=0.8, max_speed=0.1, max_rotation_deg=30.0)
    np.testing.assert_allclose(angular, [0.0, 30.0, 0.0])


def test_euler_conversion_known_values_and_round_trip() -> None:
    np.testing.assert_allclose(
        euler_xyz_deg_to_matrix([90.0, 0.0, 90.0]), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12
    )
    np.testing.assert_allclose(matrix_to_euler_xyz_deg([[0, 0, 1], [1, 0, 0], [0, 1, 0]]), [90.0, 0.0, 90.0])
    # Extrinsic X then Y then Z: about the fixed base axes, so the last rotation (z) multiplies from the left.
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    np.testing.assert_allclose(
        euler_xyz_deg_to_matrix([0.0, 0.0, 30.0]), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12
    )
    rng = np.random.default_rng(0)
    for _ in range(200):
        theta = rng.uniform([-180, -89, -180], [180, 89, 180])
        np.testing.assert_allclose(euler_xyz_deg_to_matrix(theta), euler_to_rotation(theta), atol=1e-12)
        np.testing.assert_allclose(matrix_to_euler_xyz_deg(euler_xyz_deg_to_matrix(theta)), theta, atol=1e-9)
    for locked in ([10.0, 90.0, 30.0], [-40.0, -90.0, 75.0]):  # gimbal lock: angles differ, the rotation must not
        R = euler_xyz_deg_to_matrix(locked)
        np.testing.assert_allclose(euler_xyz_deg_to_matrix(matrix_to_euler_xyz_deg(R)), R, atol=1e-9)


def test_reach_pose_action_lands_where_the_observation_says(kinova: KinovaRobot, fake: FakeKortex) -> None:
    base, _ = fake.clients()
    events = []
    handle = base.OnNotificationActionTopic(lambda n: events.append(n.action_event), Base_pb2.NotificationOptions())
    action = Base_pb2.Action()
    p = action.reach_pose.target_pose
    p.x, p.y, p.z, p.theta_x, p.theta_y, p.theta_z = 0.5, 0.1, 0.3, 170.0, -10.0, 45.0
    base.ExecuteAction(action)
    base.Unsubscribe(handle)
    assert events == [Base_pb2.ACTION_START, Base_pb2.ACTION_END]
    pose = kinova.get_observation().pose
    np.testing.assert_allclose(pose[:3, 3], [0.5, 0.1, 0.3], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3], euler_to_rotation(np.array([170.0, -10.0, 45.0])), atol=1e-9)


def test_hold_sends_stop_and_the_arm_stays(kinova: KinovaRobot, fake: FakeKortex, clock: FakeClock) -> None:
    start = kinova.get_observation().pose
    target = start.copy()
    target[1, 3] += 0.05
    kinova.send_target(target, 0.0)
    clock.advance(DT)
    kinova.hold("test")
    assert fake.arm.calls[-1][0] == "Stop" and fake.arm.twist is None
    held = kinova.get_observation().pose
    assert position_error(held, start) > 0.001  # it had moved
    clock.advance(1.0)
    assert position_error(kinova.get_observation().pose, held) == 0.0


def test_watchdog_stops_a_silent_twist(kinova: KinovaRobot, fake: FakeKortex, clock: FakeClock) -> None:
    target = kinova.get_observation().pose
    target[2, 3] -= 0.05
    kinova.send_target(target, 0.0)
    clock.advance(0.05)
    assert not kinova.check_watchdog()  # within watchdog_s = 0.1 s
    assert fake.arm.twist is not None
    clock.advance(0.06)
    # The adapter's own watchdog thread notices; no call from the test.
    assert wait_until(lambda: fake.arm.twist is None, timeout_s=2.0), "watchdog did not stop the arm"
    assert fake.arm.calls_of("Stop")
    stopped = kinova.get_observation().pose
    clock.advance(1.0)
    assert position_error(kinova.get_observation().pose, stopped) == 0.0
    assert not kinova.check_watchdog()  # nothing left to stop
    kinova.send_target(target, 0.0)  # and a fresh target moves it again
    assert fake.arm.twist is not None


def test_gripper_commands_only_on_edges(kinova: KinovaRobot, fake: FakeKortex, clock: FakeClock) -> None:
    pose = kinova.get_observation().pose
    for command in (0.0, 0.0, 1.0, 0.9, 0.7, 0.2, 0.0):
        kinova.send_target(pose, command)
    sent = fake.arm.calls_of("SendGripperCommand")
    assert [c.gripper.finger[0].value for c in sent] == [0.0, 1.0, 0.0]
    assert all(c.mode == Base_pb2.GRIPPER_POSITION == 3 for c in sent)
    assert all(c.gripper.finger[0].finger_identifier == 1 for c in sent)
    kinova.send_target(pose, 1.0)
    clock.advance(1.0)
    assert kinova.get_observation().gripper == pytest.approx(1.0)


def test_kserver_exception_surfaces_as_a_clear_error(kinova: KinovaRobot, fake: FakeKortex) -> None:
    target = kinova.get_observation().pose
    fake.arm.fail_next["SendTwistCommand"] = KServerException(3, 7, "twist command rejected")
    with pytest.raises(KinovaError, match=r"SendTwistCommand failed: error code 3, sub-code 7: twist command rejected"):
        kinova.send_target(target, 0.0)
    assert fake.arm.calls[-1][0] == "Stop"  # no twist is left running behind the error
    kinova.send_target(target, 0.0)  # the next command goes through


def test_wrong_credentials_fail_at_connect(fake: FakeKortex, clock: FakeClock) -> None:
    robot = KinovaRobot(fake_config(password="wrong"), cameras=cameras(), clock=clock)
    with pytest.raises(KinovaError, match="CreateSession failed.*wrong username or password"):
        robot.connect()
    assert not fake.arm.transport_connected


def test_faults_refuse_to_start_unless_cleared(fake: FakeKortex, clock: FakeClock) -> None:
    fake.arm.faults = (0x4, 0)
    with pytest.raises(KinovaError, match="bank_a=0x4"):
        KinovaRobot(fake_config(), cameras=cameras(), clock=clock).connect()
    robot = KinovaRobot(fake_config(clear_faults=True), cameras=cameras(), clock=clock)
    robot.connect()
    assert fake.arm.calls_of("ClearFaults") and fake.arm.faults == (0, 0)
    pose = robot.get_observation().pose
    fake.arm.faults = (0, 0x10)  # a fault while running stops the loop with its name
    with pytest.raises(KinovaError, match="bank_b=0x10"):
        robot.send_target(pose, 0.0)
    assert fake.arm.calls[-1][0] == "Stop"
    robot.disconnect()


def test_corrupt_target_never_reaches_the_arm(kinova: KinovaRobot, fake: FakeKortex) -> None:
    bad = kinova.get_observation().pose
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        kinova.send_target(bad, 0.0)
    assert not fake.arm.calls_of("SendTwistCommand")


def test_out_of_workspace_target_is_clamped(kinova: KinovaRobot, clock: FakeClock) -> None:
    target = kinova.get_observation().pose
    target[2, 3] = 2.0  # far above the arm's reach
    z_max = kinova.config.safety.workspace_max[2]
    for _ in range(200):
        kinova.send_target(target, 0.0)
        clock.advance(DT)
    assert kinova.get_observation().pose[2, 3] == pytest.approx(z_max, abs=1e-3)


def test_injected_clients_skip_the_session(fake: FakeKortex, clock: FakeClock) -> None:
    base, base_cyclic = fake.clients()
    robot = KinovaRobot(fake_config(host=""), base, base_cyclic, cameras=cameras(), clock=clock)
    robot.connect()
    assert fake.arm.sessions_open == 0 and fake.arm.servoing_mode == 2
    target = robot.get_observation().pose
    target[0, 3] += 0.01
    drive(robot, clock, target, max_ticks=30)
    robot.disconnect()


def test_missing_kortex_api_gives_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # makes `import kortex_api...` fail
    robot = KinovaRobot(fake_config(), cameras=cameras())
    with pytest.raises(ImportError, match=r"not on PyPI.*protobuf==3\.20") as info:
        robot.connect()
    assert "--no-deps" in str(info.value)


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match=r"unknown keys \['max_speed'\]"):
        KinovaSettings.from_adapter({"max_speed": 0.1})
    with pytest.raises(ValueError, match="gain"):
        KinovaSettings.from_adapter({"gain": 1.5})
    with pytest.raises(ValueError, match="both base and base_cyclic"):
        KinovaRobot(fake_config(), base=object(), cameras=cameras())
    assert KinovaSettings.from_adapter(fake_config().adapter).watchdog_s == 0.1
