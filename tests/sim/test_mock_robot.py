"""MockRobot: protocol, kinematics, rendering geometry, contact rules, tasks and the scripted expert."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from camera_faults import FaultyCamera

from oasis_client import se3
from oasis_client.robots.base import RobotConfig
from oasis_client.safety import Safety
from oasis_client.sim.expert import ee_rotation
from oasis_client.sim.render import BOWL_BOTTOM, LIGHT, TABLE_COLORS
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scene import (
    BLOCK_COLORS,
    BLOCK_SIZE,
    BOWL,
    FAMILIES,
    PUSHER_RADIUS,
    TABLE,
    MockTask,
    MockTaskSuite,
    sample_task,
)

CONFIG_PATH = Path(__file__).resolve().parents[2] / "configs" / "robot" / "mock.yaml"


@pytest.fixture(scope="module")
def config() -> RobotConfig:
    return RobotConfig.from_yaml(CONFIG_PATH)


def target(position, yaw: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = ee_rotation(yaw)
    pose[:3, 3] = position
    return pose


def drive(robot: MockRobot, position, gripper: float, ticks: int = 40) -> None:
    """Command one target for a number of control periods."""
    for _ in range(ticks):
        robot.send_target(target(position), gripper)


def pixel(K: np.ndarray, base_from_camera: np.ndarray, point: np.ndarray) -> tuple[int, int]:
    in_camera = se3.inverse(base_from_camera) @ np.append(point, 1.0)
    u, v, w = K @ in_camera[:3]
    return int(v / w), int(u / w)


# --- config and protocol ---------------------------------------------------------------------------------------


def test_config_loads_with_cameras_safety_and_adapter(config):
    assert config.robot == "mock" and config.control_hz == 10.0
    assert [c.name for c in config.cameras] == ["cam_high", "cam_wrist"]
    extrinsic = np.array(config.cameras[0].extrinsic)
    np.testing.assert_allclose(extrinsic[:3, :3] @ extrinsic[:3, :3].T, np.eye(3), atol=1e-5)
    assert config.safety.max_step_translation_m == 0.04 and config.adapter["episode_steps"] == 150


def test_observation_matches_the_protocol(config):
    robot = MockRobot(config, seed=0)
    robot.connect()
    obs = robot.get_observation()
    assert set(obs.images) == {"cam_high", "cam_wrist"}
    for image in obs.images.values():
        assert image.shape == (112, 112, 3) and image.dtype == np.uint8
    assert np.all(np.abs(obs.pose[:3, 3] - [0.45, 0.0, 0.30]) <= config.adapter["start_jitter_m"])
    np.testing.assert_allclose(obs.pose[:3, :3], ee_rotation(0.0), atol=1e-6)
    assert obs.state.dtype == np.float32 and obs.state.shape == (7,) and obs.gripper == 0.0
    robot.disconnect()
    assert not robot.connected


def test_rendered_frames_are_captured_with_the_state_and_a_source_keeps_its_own_capture_time(config):
    clock = [7.0]
    rendered = MockRobot(config, seed=0, clock=lambda: clock[0])
    for render in (True, False):  # the runner reads the state unrendered: the capture times are there all the same
        assert rendered.get_observation(render=render).frames_captured_at == {"cam_high": 7.0, "cam_wrist": 7.0}
    late = FaultyCamera(112, 112)
    late.set_fault(lag_s=0.5)
    robot = MockRobot(config, seed=0, cameras={"cam_high": late})
    with late:
        late.wait_for_frame(5.0)
        obs = robot.get_observation()
    assert obs.frames_captured_at["cam_high"] <= obs.timestamp - 0.5
    assert obs.frames_captured_at["cam_wrist"] == obs.timestamp
    assert obs.images["cam_high"] is late.image and obs.images["cam_wrist"].shape == (112, 112, 3)
    with pytest.raises(ValueError, match=r"camera sources \['cam_side'\] are not all configured cameras"):
        MockRobot(config, cameras={"cam_side": late})


def test_bad_camera_settings_in_a_robot_config_name_file_and_key(tmp_path):
    text = CONFIG_PATH.read_text()
    path = tmp_path / "mock.yaml"
    for value, message in (
        ("0", "robot config: safety.max_frame_age_s must be a positive number of seconds, got 0"),
        ("soon", "safety.max_frame_age_s: expected a number, got 'soon'"),
    ):
        path.write_text(text.replace("  max_frame_age_s: 0.1", f"  max_frame_age_s: {value}"))
        with pytest.raises(ValueError, match=f"mock.yaml: {message}"):
            RobotConfig.from_yaml(path)
    path.write_text(text.replace("    width: 112\n", "    width: 112\n    reconnect: maybe\n", 1))
    with pytest.raises(ValueError, match=r"mock.yaml: cameras\[0\].reconnect: expected true or false, got 'maybe'"):
        RobotConfig.from_yaml(path)
    # A key no camera has is refused by its path (it used to reach CameraConfig(**...) as a TypeError).
    path.write_text(text.replace("    width: 112\n", "    widht: 112\n", 1))
    with pytest.raises(ValueError, match=r"mock.yaml: cameras\[0\]: unknown keys \['widht'\] \(known: \['device', "):
        RobotConfig.from_yaml(path)


def test_bad_configs_are_refused(config):
    no_intrinsics = dataclasses.replace(config, cameras=[dataclasses.replace(config.cameras[0], intrinsics=None)])
    with pytest.raises(ValueError, match="needs intrinsics"):
        MockRobot(no_intrinsics)
    with pytest.raises(ValueError, match=r"adapter: unknown keys \['speed'\] \(known: \['advance_on_command', "):
        MockRobot(dataclasses.replace(config, adapter={**config.adapter, "speed": 1.0}))
    floating = dataclasses.replace(config, adapter={**config.adapter, "wrist_camera": None})
    with pytest.raises(ValueError, match="no extrinsic"):
        MockRobot(floating)
    for counts in ([0, 1], [3, 2], [2, 6], [3]):
        with pytest.raises(ValueError, match=r"adapter.blocks_per_scene must be \[min, max\]"):
            MockRobot(dataclasses.replace(config, adapter={**config.adapter, "blocks_per_scene": counts}))
    with pytest.raises(ValueError, match="stack, which needs two blocks"):
        MockRobot(dataclasses.replace(config, adapter={**config.adapter, "blocks_per_scene": [1, 2]}))
    for families in ([], ["put_in_bowl", "put_in_bowl"], ["lift"]):
        with pytest.raises(ValueError, match="adapter.families must be distinct names"):
            MockRobot(dataclasses.replace(config, adapter={**config.adapter, "families": families}))


def test_families_set_what_a_one_block_mock_poses(config):
    adapter = {**config.adapter, "blocks_per_scene": [1, 1], "families": ["put_in_bowl", "push"]}
    robot = MockRobot(dataclasses.replace(config, adapter=adapter))
    posed = set()
    for seed in range(12):
        robot.reset(seed=seed)
        posed.add(robot.task.family)
        assert len(robot.scene.blocks) == 1
    assert posed == {"put_in_bowl", "push"}
    with pytest.raises(ValueError, match=r"poses \['put_in_bowl', 'push'\], not stack"):
        robot.reset(task="stack", seed=0)


@pytest.mark.parametrize("counts", [[1, 2], [2, 2], [2, 3], [4, 5]])
def test_blocks_per_scene_sets_how_many_blocks_a_scene_holds(config, counts):
    families = ["put_in_bowl", "push"] if counts[0] == 1 else ["put_in_bowl", "push", "stack"]
    adapter = {**config.adapter, "blocks_per_scene": counts, "families": families}
    robot = MockRobot(dataclasses.replace(config, adapter=adapter))
    sizes = set()
    for seed in range(12):
        robot.reset(seed=seed)
        sizes.add(len(robot.scene.blocks))
        assert len({b.color for b in robot.scene.blocks}) == len(robot.scene.blocks)
    assert sizes == set(range(counts[0], counts[1] + 1))


# --- determinism and kinematics --------------------------------------------------------------------------------


def test_same_seed_same_episode_different_seed_different_scene(config):
    a, b, c = MockRobot(config, seed=7), MockRobot(config, seed=7), MockRobot(config, seed=8)
    assert a.instruction == b.instruction
    for robot in (a, b):
        drive(robot, [0.5, 0.1, 0.2], 1.0, ticks=5)
    obs_a, obs_b = a.get_observation(), b.get_observation()
    for name in obs_a.images:
        np.testing.assert_array_equal(obs_a.images[name], obs_b.images[name])
    np.testing.assert_array_equal(obs_a.pose, obs_b.pose)
    positions = lambda robot: np.array([blk.position for blk in robot.scene.blocks[:3]])  # noqa: E731
    assert not np.allclose(positions(a), positions(c))


def test_each_episode_starts_near_home_and_the_seed_fixes_scene_and_start(config):
    still = dataclasses.replace(config, adapter={**config.adapter, "start_jitter_m": [0.0, 0.0, 0.0]})
    jittered, fixed = MockRobot(config), MockRobot(still)
    home = np.asarray(config.adapter["home"][:3])
    jitter = np.asarray(config.adapter["start_jitter_m"])
    starts = []
    for seed in range(12):
        for robot in (jittered, fixed):
            robot.reset(task="stack", seed=seed)
        assert jittered.instruction == fixed.instruction  # the start is drawn after the scene and the task
        for a, b in zip(jittered.scene.blocks, fixed.scene.blocks):
            np.testing.assert_array_equal(a.position, b.position)
        start = jittered.get_observation(render=False).pose[:3, 3]
        assert np.all(np.abs(start - home) <= jitter)
        np.testing.assert_array_equal(fixed.get_observation(render=False).pose[:3, 3], home)
        starts.append(start)
    assert np.ptp(np.array(starts), axis=0).min() > 0.5 * jitter.min()  # spread over the box, on every axis
    jittered.reset(task="stack", seed=3)
    again = jittered.get_observation(render=False).pose[:3, 3]
    np.testing.assert_array_equal(again, starts[3])


def test_tracking_is_first_order_under_a_speed_cap(config):
    robot = MockRobot(config, seed=0)
    goal = np.array([0.45, 0.2, 0.30])
    previous = robot.get_observation(render=False).pose[:3, 3]
    cap = robot.settings.max_speed_m_s / config.control_hz
    for _ in range(60):
        robot.send_target(target(goal), 0.0)
        now = robot.get_observation(render=False).pose[:3, 3]
        assert np.linalg.norm(now - previous) <= cap + 1e-12
        previous = now
    np.testing.assert_allclose(previous, goal, atol=1e-4)
    assert robot.time == pytest.approx(60 / config.control_hz) and robot.steps == 60


def test_rotation_tracks_the_target(config):
    robot = MockRobot(config, seed=0)
    for _ in range(40):
        robot.send_target(target([0.45, 0.0, 0.3], yaw=0.6), 0.0)
    np.testing.assert_allclose(robot.get_observation(render=False).pose[:3, :3], ee_rotation(0.6), atol=1e-4)


def test_hold_keeps_the_pose_and_time_only_moves_by_step(config):
    manual = dataclasses.replace(config, adapter={**config.adapter, "advance_on_command": False})
    robot = MockRobot(manual, seed=0)
    start = robot.get_observation(render=False).pose
    robot.send_target(target([0.55, 0.0, 0.3]), 0.0)
    np.testing.assert_array_equal(robot.get_observation(render=False).pose, start)  # no step yet
    robot.step(0.05)
    moved = robot.get_observation(render=False).pose
    assert moved[0, 3] > start[0, 3]
    robot.hold("watchdog")
    robot.step(0.05)
    np.testing.assert_allclose(robot.get_observation(render=False).pose, moved)
    assert robot.last_hold_reason == "watchdog"


def test_non_finite_target_is_refused(config):
    robot = MockRobot(config, seed=0)
    bad = target([0.5, 0.0, 0.3])
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        robot.send_target(bad, 0.0)


# --- rendering geometry ----------------------------------------------------------------------------------------


def test_third_person_pixels_match_the_config_projection(config):
    robot = MockRobot(config, seed=3)
    cam = config.cameras[0]
    K, extrinsic = np.array(cam.intrinsics), np.array(cam.extrinsic)
    image = robot.get_observation().images["cam_high"]
    shade = 0.55 + 0.45 * LIGHT[2]  # top faces face straight up
    nearest = min(robot.scene.blocks, key=lambda blk: blk.position[0])  # lowest in the image: clear of the gripper
    row, col = pixel(K, extrinsic, nearest.position + [0, 0, BLOCK_SIZE / 2])
    np.testing.assert_allclose(image[row, col], np.array(BLOCK_COLORS[nearest.color]) * shade, atol=2)
    bowl = np.array([*robot.scene.bowl_center, 0.008])
    row, col = pixel(K, extrinsic, bowl)
    np.testing.assert_array_equal(image[row, col], BOWL_BOTTOM)
    row, col = pixel(K, extrinsic, np.array([0.8, -0.45, 0.0]))  # table, away from every object
    assert any(np.array_equal(image[row, col], c) for c in TABLE_COLORS)


def test_wrist_camera_follows_the_end_effector(config):
    robot = MockRobot(config, seed=3)
    block = robot.scene.blocks[0]
    drive(robot, block.position + [0, 0, 0.12], 0.0)
    image = robot.get_observation().images["cam_wrist"]
    K = np.array(config.cameras[1].intrinsics)
    row, col = pixel(K, robot.camera_pose("cam_wrist"), block.position + [0, 0, BLOCK_SIZE / 2])
    np.testing.assert_allclose(image[row, col], np.array(BLOCK_COLORS[block.color]) * (0.55 + 0.45 * LIGHT[2]), atol=2)
    expected = robot.get_observation(render=False).pose @ np.array(config.adapter["ee_from_wrist_camera"])
    np.testing.assert_allclose(robot.camera_pose("cam_wrist"), expected)


# --- contact rules ---------------------------------------------------------------------------------------------


def test_grasp_carry_release_into_the_bowl(config):
    robot = MockRobot(config, seed=4)
    robot.reset(MockTask("put_in_bowl", robot.scene.blocks[0].color), seed=4)
    block = robot.scene.blocks[0]
    start = block.position.copy()
    drive(robot, start + [0, 0, 0.1], 0.0)
    drive(robot, start, 0.0)
    drive(robot, start, 1.0, ticks=10)
    assert robot.scene.held == 0
    drive(robot, start + [0, 0, 0.12], 1.0)
    assert block.position[2] == pytest.approx(start[2] + 0.12, abs=1e-3)  # carried
    assert not robot.success()
    bowl = np.array([*robot.scene.bowl_center, 0.12])
    drive(robot, bowl, 1.0)
    drive(robot, bowl, 0.0, ticks=10)
    assert robot.scene.held is None and robot.scene.blocks[0].support == BOWL
    assert robot.scene.in_bowl(0) and robot.success()


def test_release_over_a_block_stacks_and_over_the_table_drops(config):
    robot = MockRobot(config, seed=5)
    first, second = robot.scene.blocks[0], robot.scene.blocks[1]
    drive(robot, first.position, 0.0)
    drive(robot, first.position, 1.0, ticks=10)
    drive(robot, second.position + [0, 0, 0.06], 1.0)
    drive(robot, second.position + [0, 0, 0.06], 0.0, ticks=10)
    assert first.support == 1 and first.position[2] == pytest.approx(second.position[2] + BLOCK_SIZE)
    assert robot.success(MockTask("stack", first.color, target_color=second.color))
    # The bottom block cannot be picked from under the top one; the top one can, and drops on the table.
    drive(robot, second.position, 0.0)
    drive(robot, second.position, 1.0, ticks=10)
    assert robot.scene.held is None
    drive(robot, second.position + [0, 0, 0.3], 0.0)
    drive(robot, first.position, 0.0)
    drive(robot, first.position, 1.0, ticks=10)
    assert robot.scene.held == 0
    drive(robot, [0.75, -0.35, 0.1], 1.0)
    drive(robot, [0.75, -0.35, 0.1], 0.0, ticks=10)
    assert first.support == TABLE and first.position[2] == pytest.approx(BLOCK_SIZE / 2)


@pytest.mark.parametrize("off_centre", [0.0, 0.015])
def test_closed_gripper_pushes_and_open_gripper_does_not(config, off_centre):
    robot = MockRobot(config, seed=6)
    block = robot.scene.blocks[0]
    start = block.position.copy()
    drive(robot, start, 0.0)  # open fingers straddle the block
    np.testing.assert_allclose(block.position, start)
    drive(robot, start + [0, 0, 0.1], 0.0)
    behind = start + [off_centre, -0.07, 0]
    drive(robot, behind + [0, 0, 0.1], 1.0)
    drive(robot, behind, 1.0)
    drive(robot, behind + [0, 0.16, 0], 1.0)
    # pushed on a face, the block goes where it is pushed, off centre too (a disc would slide off the fingers)
    assert block.position[1] - start[1] > 0.08 and abs(block.position[0] - start[0]) < 0.002


def test_a_pusher_coming_down_on_a_block_shoves_it_aside(config):
    robot = MockRobot(config, seed=6)
    block = robot.scene.blocks[0]
    start = block.position.copy()
    drive(robot, start + [0.0, 0.025, 0.1], 1.0)
    drive(robot, start + [0.0, 0.025, 0.0], 1.0)  # straight down, 2.5 cm beside its centre
    assert block.position[1] == pytest.approx(start[1] - (PUSHER_RADIUS + BLOCK_SIZE / 2 - 0.025), abs=2e-3)


def test_pushing_the_top_block_off_a_stack_drops_it_to_the_table(config):
    robot = MockRobot(config, seed=5)
    top, bottom = robot.scene.blocks[0], robot.scene.blocks[1]
    drive(robot, top.position, 0.0)
    drive(robot, top.position, 1.0, ticks=10)
    drive(robot, bottom.position + [0, 0, 0.06], 1.0)
    drive(robot, bottom.position + [0, 0, 0.06], 0.0, ticks=10)
    assert top.support == 1
    bottom_before = bottom.position.copy()
    behind = top.position - [0, 0.07, 0]
    drive(robot, behind + [0, 0, 0.1], 1.0)  # closed and empty: a pusher
    drive(robot, behind, 1.0)  # at the top block's height, above the bottom one
    drive(robot, top.position + [0, 0.06, 0], 1.0)
    assert top.support == TABLE and top.position[2] == pytest.approx(BLOCK_SIZE / 2)
    np.testing.assert_allclose(bottom.position, bottom_before)


# --- tasks and the expert --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "instruction",
    ["put the red block in the bowl", "push the blue block to the left", "stack the green block on the yellow block"],
)
def test_instructions_round_trip(instruction):
    task = MockTask.from_instruction("  " + instruction.capitalize() + ". ")
    assert task.instruction == instruction


def test_unknown_instruction_is_refused():
    with pytest.raises(ValueError, match="not a mock task"):
        MockTask.from_instruction("make me a sandwich")


def test_reset_poses_the_requested_task(config):
    robot = MockRobot(config, seed=0)
    assert robot.reset("stack the red block on the blue block") == "stack the red block on the blue block"
    colors = {blk.color for blk in robot.scene.blocks}
    assert {"red", "blue"} <= colors
    assert robot.reset("push", seed=2).startswith("push the ")
    rng = np.random.default_rng(0)
    families = {sample_task(rng)[1].family for _ in range(30)}
    assert families == set(FAMILIES)


def test_retask_starts_the_same_scene_over_with_another_task(config):
    robot = MockRobot(config, seed=0)
    robot.reset("put_in_bowl", seed=11)
    first = robot.get_observation()
    colors = [blk.color for blk in robot.scene.blocks]
    other = next(c for c in colors if c != robot.task.color)
    run_expert(robot)  # the first task done: a block moved into the bowl
    assert robot.success()
    assert robot.retask(f"put the {other} block in the bowl") == f"put the {other} block in the bowl"
    again = robot.get_observation()
    np.testing.assert_array_equal(again.pose, first.pose)
    for name in first.images:  # scene and start pose as the episode began: the very same first frame
        np.testing.assert_array_equal(again.images[name], first.images[name])
    assert robot.steps == 0 and not robot.success()
    run_expert(robot)
    assert robot.success() and robot.scene.in_bowl(robot.scene.index(other))
    with pytest.raises(ValueError, match="no orange block"):
        robot.retask("put the orange block in the bowl")


def test_move_block_moves_it_in_the_scene_as_it_began_and_starts_over(config):
    robot = MockRobot(config, seed=0)
    robot.reset("put_in_bowl", seed=11)
    color = robot.task.color
    before = robot.scene.blocks[robot.scene.index(color)].position.copy()
    first = robot.get_observation()
    run_expert(robot)
    robot.move_block(color, (0.0, 0.02))
    assert robot.steps == 0 and not robot.success()
    np.testing.assert_allclose(robot.scene.blocks[robot.scene.index(color)].position, before + [0.0, 0.02, 0.0])
    moved = robot.get_observation()
    np.testing.assert_array_equal(moved.pose, first.pose)
    assert not np.array_equal(moved.images["cam_high"], first.images["cam_high"])  # the camera sees it moved
    robot.move_block(color, (0.0, -0.02))
    np.testing.assert_array_equal(robot.get_observation().images["cam_high"], first.images["cam_high"])
    run_expert(robot)  # the expert plans from the scene as it now is
    assert robot.success()
    with pytest.raises(ValueError, match="leaves the placement area"):
        robot.move_block(color, (1.0, 0.0))
    other = next(b for b in robot.scene.blocks if b.color != color)
    with pytest.raises(ValueError, match="touch another object"):
        robot.move_block(color, other.position[:2] - before[:2])


@pytest.mark.parametrize("family", FAMILIES)
def test_family_tasks_lists_every_task_of_a_family_the_scene_admits(config, family):
    robot = MockRobot(config, seed=0)
    robot.reset(family, seed=4)
    tasks = MockTaskSuite().family_tasks(robot.scene, family)
    n = len(robot.scene.blocks)
    assert robot.task in tasks and len(set(tasks)) == len(tasks)
    assert all(t.family == family for t in tasks)
    expected = {"put_in_bowl": n, "stack": n * (n - 1)}
    if family in expected:
        assert len(tasks) == expected[family]
    else:  # pushes only where the corridor is clear, never more than two directions per block
        assert 1 <= len(tasks) <= 2 * n
    for task in tasks:
        task.check(robot.scene)


def run_expert(robot: MockRobot, safety: Safety | None = None) -> list[str]:
    """Run the expert to the end of its plan; returns the rules of any safety events it caused."""
    rules: list[str] = []
    while not robot.episode_over and not robot.expert_done:
        obs = robot.get_observation(render=False)
        pose, gripper = robot.expert_target(obs)
        if safety is not None:
            pose, gripper, events = safety.clamp(pose, gripper, obs.pose, obs.gripper)
            rules += [e.rule for e in events]
        robot.send_target(pose, gripper)
    return rules


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_solves_each_family(config, family):
    robot = MockRobot(config, seed=0)
    successes = 0
    for seed in range(20):
        robot.reset(family, seed=seed)
        run_expert(robot)
        successes += robot.success()
    assert successes >= 19


def test_language_decides_success_in_the_same_scene(config):
    robot = MockRobot(config, seed=0)
    robot.reset("put_in_bowl", seed=11)
    other = next(blk.color for blk in robot.scene.blocks if blk.color != robot.task.color)
    run_expert(robot)
    assert robot.success()
    assert not robot.success(MockTask("put_in_bowl", other))
    assert not robot.success(MockTask("stack", robot.task.color, target_color=other))


def test_expert_stays_within_the_safety_limits(config):
    robot = MockRobot(config, seed=0)
    for family in FAMILIES:
        robot.reset(family, seed=1)
        safety = Safety(config.safety)
        rules = run_expert(robot, safety)
        assert robot.success()
        assert set(rules) <= {"gripper_debounce"}  # only the debounce delays it; no clamp ever fires


def test_expert_hands_over_at_a_waypoint_without_a_still_frame(config):
    """The close is commanded on the first tick the arm is measured at the grasp point, and no tick repeats the
    previous command while the gripper is at rest (a repeat would give a learner two labels for one picture)."""
    robot = MockRobot(config, seed=0)
    for seed in range(5):
        robot.reset("put_in_bowl", seed=seed)
        block = robot.scene.blocks[robot.scene.index(robot.task.color)].position.copy()
        previous, still, close_tick, arrived_tick = None, 0, None, None
        while not robot.episode_over and not robot.expert_done:
            obs = robot.get_observation(render=False)
            pose, gripper = robot.expert_target(obs)
            command = np.append(pose[:3, 3], gripper)
            at_rest = obs.gripper in (0.0, 1.0)
            if previous is not None and np.array_equal(command, previous) and at_rest:
                still += 1
            if arrived_tick is None and np.linalg.norm(obs.pose[:3, 3] - block) < 0.004:
                arrived_tick = robot.steps
            if close_tick is None and gripper == 1.0:
                close_tick = robot.steps
            previous = command
            robot.send_target(pose, gripper)
        assert robot.success()
        assert arrived_tick is not None and close_tick == arrived_tick
        assert still <= 2, f"seed {seed}: {still} still frames"
