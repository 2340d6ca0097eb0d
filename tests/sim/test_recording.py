"""LeRobot v3 writer (lerobot_writer) and the mock-expert recorder (sim.demonstrations), read back."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from oasis_client import se3
from oasis_client.lerobot_writer import DatasetWriter, Feature
from oasis_client.robots.base import CameraConfig, RobotConfig
from oasis_client.sim.demonstrations import SceneJob, record_episodes, scene_camera_moves
from oasis_client.sim.robot import MockRobot
from oasis_server.train.dataset import DatasetError, DemonstrationDataset

REPO = Path(__file__).resolve().parents[2]
K = [[40.0, 0.0, 16.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]]


def _extrinsic() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = se3.so3_exp(np.array([2.5, 0.1, -0.2]))
    pose[:3, 3] = [-0.15, 0.02, 0.75]
    return pose


def _cameras() -> list[CameraConfig]:
    return [CameraConfig("front", 32, 24, K, _extrinsic().tolist()), CameraConfig("hand", 16, 16, K)]


def _write(root: Path, lengths: list[int], video: bool = False) -> dict[str, list[np.ndarray]]:
    """Episodes of distinct random frames; returns what was written, per feature, frame by frame."""
    rng = np.random.default_rng(7)
    written: dict[str, list[np.ndarray]] = {"front": [], "hand": [], "state": [], "action": []}
    with DatasetWriter(root, 10, _cameras(), "test", video=video) as writer:
        for e, length in enumerate(lengths):
            for t in range(length):
                if video:  # flat frames survive lossy MP4 to within a few levels
                    front = np.full((24, 32, 3), 20 * t + 5 * e, np.uint8)
                    hand = np.full((16, 16, 3), 200 - 10 * t, np.uint8)
                else:
                    front = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
                    hand = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
                state = np.r_[0.4 + 0.01 * t, 0.02 * e, 0.2 - 0.01 * t, np.pi, 0.0, 0.05 * t, float(t > 2)]
                action = state + 0.001
                writer.add_frame({"front": front, "hand": hand}, state, action)
                for key, value in (("front", front), ("hand", hand), ("state", state), ("action", action)):
                    written[key].append(np.asarray(value))
            writer.save_episode(
                ["put the red block in the bowl", "push the blue block to the left"][e % 2], {"seed": 100 + e}
            )
    return written


def test_written_dataset_has_the_lerobot_v3_layout(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _write(root, [5, 4, 6])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (3, 15, 2, 10)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    front = info["features"]["observation.images.front"]
    assert front["dtype"] == "image" and front["shape"] == [24, 32, 3]
    assert np.allclose(front["info"]["camera.extrinsic"], _extrinsic())
    assert front["info"]["camera.intrinsics"] == K
    assert info["features"]["observation.images.hand"]["info"]["camera.extrinsic"] is None
    columns = {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"}
    assert set(info["features"]) >= columns

    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(15))
    assert data.column("episode_index").to_pylist() == [0] * 5 + [1] * 4 + [2] * 6
    assert data.column("frame_index").to_pylist()[5:9] == [0, 1, 2, 3]
    assert data.column("timestamp").to_pylist()[1] == pytest.approx(0.1)
    assert data.schema.field("observation.images.front").type.names == ["bytes", "path"]

    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert tasks.column("task").to_pylist() == ["put the red block in the bowl", "push the blue block to the left"]

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in episodes] == [5, 4, 6]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 5), (5, 9), (9, 15)]
    assert episodes[1]["tasks"] == ["push the blue block to the left"] and episodes[2]["seed"] == 102
    assert len(episodes[0]["stats/observation.state/mean"]) == 7

    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["observation.state"]["count"] == [15]
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    first_coordinates = [0.401 + 0.01 * t for t in range(6)]
    assert stats["action"]["q99"][0] == pytest.approx(np.quantile(first_coordinates, 0.99), abs=0.011)


def test_declared_features_and_per_frame_tasks_are_written_and_checked(tmp_path: Path) -> None:
    features = {
        "held": Feature("bool", (1,)),
        "why": Feature("string", (1,)),
        "seq": Feature("int64", (1,)),
        "plan": Feature("float32", (3, 2), ["step", "xy"]),
        "figures": Feature("float32", (2,)),
    }
    rng = np.random.default_rng(3)
    plans = []
    with DatasetWriter(tmp_path / "ds", 10, _cameras(), "test", features=features) as writer:
        for tasks, success in ((["a", "a", "b"], True), (["c", "c"], False)):
            for t, task in enumerate(tasks):
                images = {"front": np.zeros((24, 32, 3), np.uint8), "hand": np.zeros((16, 16, 3), np.uint8)}
                plans.append(rng.normal(size=(3, 2)).astype(np.float32))
                extra = {"held": t == 0, "why": "wait" if t == 0 else "", "seq": t - 1, "plan": plans[-1]}
                writer.add_frame(images, np.zeros(7), np.zeros(7), {**extra, "figures": [t, np.nan]}, task=task)
            writer.save_episode(tasks[-1], {"success": success})
        with pytest.raises(ValueError, match=r"extra values for \['held'\], the dataset declares features"):
            writer.add_frame(images, np.zeros(7), np.zeros(7), {"held": True})
        with pytest.raises(ValueError, match=r"feature 'plan' must have shape \(3, 2\), got \(2, 3\)"):
            writer.add_frame(images, np.zeros(7), np.zeros(7), {**extra, "figures": [0, 0], "plan": np.zeros((2, 3))})
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["plan"] == {"dtype": "float32", "shape": [3, 2], "names": ["step", "xy"]}
    assert info["features"]["why"] == {"dtype": "string", "shape": [1], "names": None}
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet").to_pydict()
    assert data["held"] == [True, False, False, True, False] and data["why"][:2] == ["wait", ""]
    assert data["seq"] == [-1, 0, 1, -1, 0] and np.allclose(np.array(data["plan"]), np.stack(plans))
    assert data["figures"][1][0] == 1.0 and np.isnan(data["figures"][1][1])
    assert data["task_index"] == [0, 0, 1, 2, 2]
    episodes = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["tasks"] for e in episodes] == [["a", "b"], ["c"]]

    everything = DemonstrationDataset(tmp_path / "ds", chunk_size=2)
    assert [everything.instruction(i) for i in range(5)] == list("aabcc")
    successful = DemonstrationDataset(tmp_path / "ds", chunk_size=2, successful_only=True, load_images=False)
    assert len(successful) == 3 and [e["episode_index"] for e in successful.episodes] == [0]
    with pytest.raises(ValueError, match=r"feature dtype must be one of"):
        Feature("float64", (1,))
    with pytest.raises(ValueError, match=r"a string feature is a scalar"):
        Feature("string", (2,))


def test_training_on_episodes_none_of_which_succeeded_says_how_to_train_on_all(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path / "ds", 10, _cameras(), "test") as writer:
        for _ in range(3):
            writer.add_frame(
                {"front": np.zeros((24, 32, 3), np.uint8), "hand": np.zeros((16, 16, 3), np.uint8)},
                np.zeros(7),
                np.zeros(7),
            )
        writer.save_episode("a", {"success": False})
    with pytest.raises(DatasetError, match=r"none of its 1 episodes is labelled successful .*\(--episodes all\)"):
        DemonstrationDataset(tmp_path / "ds", chunk_size=2, successful_only=True)
    assert len(DemonstrationDataset(tmp_path / "ds", chunk_size=2)) == 3


def test_reader_reads_back_exactly_what_the_writer_wrote(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    written = _write(root, [5, 4, 6])
    ds = DemonstrationDataset(root, chunk_size=3)
    assert len(ds) == 15 and [c.name for c in ds.cameras] == ["front", "hand"]
    assert np.array_equal(ds.images["front"], np.stack(written["front"]))  # PNG is lossless
    assert np.array_equal(ds.images["hand"], np.stack(written["hand"]))
    assert np.allclose(ds.states, np.stack(written["state"]), atol=1e-6)
    assert np.allclose(ds.commanded, np.stack(written["action"]), atol=1e-6)
    assert [ds.instruction(i) for i in (0, 5, 9)] == [
        "put the red block in the bowl",
        "push the blue block to the left",
        "put the red block in the bowl",
    ]
    assert np.allclose(ds.extrinsic, _extrinsic())
    assert ds.episode_seeds() == [100, 102]
    sample = ds[6]
    assert sample["actions"].shape == (3, 7) and sample["trajectory"].shape == (3, 6)
    assert sample["images"]["front"].shape == (24, 32, 3)
    numbers_only = DemonstrationDataset(root, chunk_size=3, load_images=False)
    assert numbers_only.images == {} and np.array_equal(numbers_only.actions, ds.actions)


def test_video_features_are_read_frame_by_frame_from_mp4(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    written = _write(root, [5, 7], video=True)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert (root / "videos/observation.images.front/chunk-000/file-000.mp4").exists()
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episodes[1]["videos/observation.images.front/from_timestamp"] == pytest.approx(0.5)
    ds = DemonstrationDataset(root)
    means = ds.images["front"].reshape(12, -1).mean(axis=1)
    expected = np.stack(written["front"]).reshape(12, -1).mean(axis=1)
    assert np.abs(means - expected).max() < 6  # lossy, but every frame is the right one (levels differ by >= 5)
    assert np.allclose(ds.states, np.stack(written["state"]), atol=1e-6)


def test_writer_refuses_a_directory_that_holds_something_else(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not empty"):
        DatasetWriter(tmp_path, 10, _cameras(), "test")
    with pytest.raises(FileExistsError, match="no LeRobot dataset"):
        DatasetWriter(tmp_path, 10, _cameras(), "test", overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_writer_rejects_frames_that_do_not_match_the_cameras(tmp_path: Path) -> None:
    writer = DatasetWriter(tmp_path / "ds", 10, _cameras(), "test")
    good = {"front": np.zeros((24, 32, 3), np.uint8), "hand": np.zeros((16, 16, 3), np.uint8)}
    with pytest.raises(ValueError, match="no image for camera"):
        writer.add_frame({"front": good["front"]}, np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="'hand' image must be uint8"):
        writer.add_frame({**good, "hand": np.zeros((16, 15, 3), np.uint8)}, np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="float32\\[7\\]"):
        writer.add_frame(good, np.zeros(6), np.zeros(7))
    with pytest.raises(ValueError, match="no frames"):
        writer.save_episode("a task")


def test_reader_names_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="info.json is missing"):
        DemonstrationDataset(tmp_path)
    root = tmp_path / "ds"
    _write(root, [3])
    with pytest.raises(DatasetError, match="has no recorded extrinsic: pass one"):
        DemonstrationDataset(root, cameras=["hand"])
    with pytest.raises(DatasetError, match=r"camera\(s\) \['top'\] not in the dataset"):
        DemonstrationDataset(root, cameras=["top"])
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="is not LeRobot v3"):
        DemonstrationDataset(root)


def _rename(root: Path, key: str, names: object) -> None:
    """Give ``key`` other value names in meta/info.json, as another recorder would have written them."""
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][key]["names"] = names
    (root / "meta/info.json").write_text(json.dumps(info))


def test_state_and_action_are_read_by_their_names(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    written = _write(root, [4])
    state = np.stack(written["state"])
    for names in (
        ["ee.x", "ee.y", "ee.z", "ee.wx", "ee.wy", "ee.wz", "ee.gripper_pos"],  # LeRobot's EE processors
        ["eef_pos_0", "eef_pos_1", "eef_pos_2", "eef_axis_angle_0", "eef_axis_angle_1", "eef_axis_angle_2", "gripper"],
        {"motors": ["x", "y", "z", "rx", "ry", "rz", "gripper"]},
    ):
        _rename(root, "observation.state", names)
        assert np.allclose(DemonstrationDataset(root, load_images=False).states, state, atol=1e-6), names
    # By name, not by position: a gripper stored first is still the gripper.
    _rename(root, "observation.state", ["gripper", "x", "y", "z", "rx", "ry", "rz"])
    permuted = DemonstrationDataset(root, load_images=False).states
    assert np.allclose(permuted, state[:, [1, 2, 3, 4, 5, 6, 0]], atol=1e-6)


ARM_MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "elbow_roll", "gripper"]


@pytest.mark.parametrize(
    ("key", "names"),
    [
        ("observation.state", ["joint_0", "joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "gripper"]),
        ("observation.state", ["x", "y", "z", "qx", "qy", "qz", "qw"]),
        ("observation.state", ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
        ("action", [f"{motor}.pos" for motor in ARM_MOTORS]),
    ],
)
def test_a_state_or_action_of_another_layout_is_refused_naming_what_it_holds(
    tmp_path: Path, key: str, names: list[str]
) -> None:
    root = tmp_path / "ds"
    _write(root, [3])
    _rename(root, key, names)
    message = (
        rf"meta/info.json: {re.escape(key)} names {re.escape(str(names))}: expected an end-effector pose "
        r"named \['x', 'y', 'z', 'rx', 'ry', 'rz', 'gripper'\]"
    )
    with pytest.raises(DatasetError, match=message):
        DemonstrationDataset(root, load_images=False)
    _rename(root, key, None)  # no names at all: nothing says what the numbers are
    with pytest.raises(DatasetError, match=rf"{re.escape(key)} names None do not name its 7 values"):
        DemonstrationDataset(root, load_images=False)


def _small_mock_config() -> RobotConfig:
    """configs/robot/mock.yaml with 32 px cameras (intrinsics scaled), so rendering is cheap."""
    config = RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml")
    for cam in config.cameras:
        scale = 32 / cam.width
        cam.intrinsics = (np.diag([scale, scale, 1.0]) @ np.asarray(cam.intrinsics)).tolist()
        cam.width = cam.height = 32
    return config


def test_record_episodes_writes_balanced_successful_expert_demonstrations(tmp_path: Path) -> None:
    robot = MockRobot(_small_mock_config(), seed=3)
    summary = record_episodes(robot, 3, tmp_path / "demos", seed=500, progress=False)
    assert summary.episodes == 3 and summary.failed == 0
    assert summary.per_family == {"put_in_bowl": 1, "push": 1, "stack": 1}
    ds = DemonstrationDataset(tmp_path / "demos")
    assert len(ds) == summary.frames and [c.name for c in ds.cameras] == ["cam_high", "cam_wrist"]
    assert np.allclose(ds.extrinsic, robot.config.cameras[0].extrinsic)
    tasks = sorted(ds.tasks.values())
    assert [t.split()[0] for t in tasks] == ["push", "put", "stack"]
    info = json.loads((tmp_path / "demos/meta/info.json").read_text())
    assert info["fps"] == robot.config.control_hz and info["robot_type"] == "mock"
    # The expert ends every episode with the gripper open after placing or pushing: the last command says so.
    ends = np.flatnonzero(np.diff(np.r_[ds.episode_index, -1]))
    assert ds.commanded[ends[0], 6] == 0.0
    # The recorded motion is the expert's: steps never exceed its pace (3 cm a tick at 10 Hz).
    pace = robot.settings.expert_speed_m_s / robot.config.control_hz
    assert np.abs(ds.actions[:, :, :3]).max() <= pace + 1e-4


def test_recording_in_two_processes_writes_the_same_dataset(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    kw = dict(seed=500, progress=False, hover_noise_m=0.04, tasks_per_scene=2)
    one = record_episodes(MockRobot(_small_mock_config(), seed=3), 5, tmp_path / "one", **kw)
    two = record_episodes(MockRobot(_small_mock_config(), seed=3), 5, tmp_path / "two", workers=2, **kw)
    assert (two.episodes, two.frames, two.scenes, two.seeds) == (one.episodes, one.frames, one.scenes, one.seeds)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*.parquet"))
    assert files and files == sorted(p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*.parquet"))
    for name in files:
        assert pq.read_table(tmp_path / "one" / name).equals(pq.read_table(tmp_path / "two" / name)), name
    for name in ("info.json", "stats.json"):
        assert (tmp_path / "one/meta" / name).read_text() == (tmp_path / "two/meta" / name).read_text()


def test_record_episodes_takes_the_families_of_the_robots_config(tmp_path: Path) -> None:
    config = _small_mock_config()
    config.adapter = {**config.adapter, "blocks_per_scene": [1, 1], "families": ["put_in_bowl", "push"]}
    summary = record_episodes(MockRobot(config, seed=3), 4, tmp_path / "demos", seed=500, progress=False)
    assert summary.episodes == 4 and summary.per_family == {"put_in_bowl": 2, "push": 2}
    info = json.loads((tmp_path / "demos/meta/info.json").read_text())
    assert info["oasis"]["robot_settings"]["families"] == ["put_in_bowl", "push"]


def test_family_weights_record_more_scenes_of_one_family_and_name_a_bad_weight(tmp_path: Path) -> None:
    robot = MockRobot(_small_mock_config(), seed=3)
    summary = record_episodes(robot, 5, tmp_path / "demos", seed=500, progress=False, family_weights={"stack": 2})
    assert summary.per_family == {"put_in_bowl": 2, "push": 1, "stack": 2}
    ds = DemonstrationDataset(tmp_path / "demos", load_images=False)
    assert [e["family"] for e in ds.episodes] == ["put_in_bowl", "push", "stack", "stack", "put_in_bowl"]
    assert [e["seed"] for e in ds.episodes] == [500, 501, 502, 503, 504]  # one scene each, as without weights
    info = json.loads((tmp_path / "demos/meta/info.json").read_text())
    assert info["oasis"]["recording"]["family_weights"] == {"stack": 2}
    for weights, message in [
        ({"stak": 2}, r"name \['stak'\], which this robot does not pose"),
        ({"stack": 0}, r"whole numbers of at least 1, got \{'stack': 0\}"),
    ]:
        with pytest.raises(ValueError, match=message):
            record_episodes(robot, 1, tmp_path / "bad", seed=0, progress=False, family_weights=weights)
    assert not (tmp_path / "bad").exists()


def test_perturbed_recording_keeps_the_experts_commands_and_shows_the_way_back(tmp_path: Path) -> None:
    clean = record_episodes(MockRobot(_small_mock_config(), seed=3), 3, tmp_path / "clean", seed=500, progress=False)
    noisy = record_episodes(
        MockRobot(_small_mock_config(), seed=3), 3, tmp_path / "noisy", seed=500, progress=False, noise_m=0.04
    )
    assert noisy.episodes == 3 and noisy.failed == 0 and noisy.frames > clean.frames  # the way back takes ticks
    ds = DemonstrationDataset(tmp_path / "noisy", pose_source="action", action_frame="base")
    # The arm left the expert's path (measured vs the previous tick's command), by up to about noise_m ...
    off_path = np.linalg.norm(ds.states[1:, :3] - ds.commanded[:-1, :3], axis=1)[np.diff(ds.episode_index) == 0]
    assert 0.015 < off_path.max() < 0.05
    clean_ds = DemonstrationDataset(tmp_path / "clean", pose_source="action", action_frame="base")
    clean_off = np.linalg.norm(clean_ds.states[1:, :3] - clean_ds.commanded[:-1, :3], axis=1)
    assert clean_off[np.diff(clean_ds.episode_index) == 0].max() < 0.006
    # ... while the commands stay the expert's own: never more than its pace from one tick to the next.
    steps = np.linalg.norm(np.diff(ds.commanded[:, :3], axis=0), axis=1)[np.diff(ds.episode_index) == 0]
    config = _small_mock_config()
    assert steps.max() <= config.adapter["expert_speed_m_s"] / config.control_hz + 1e-6
    # With pose_source action the first action of a chunk leads from where the arm is back to the expert's target.
    assert np.abs(ds.actions[:, 0, :3]).max() > 0.02


def test_record_rejects_negative_noise(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="noise_m"):
        record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "d", seed=0, noise_m=-0.01)
    with pytest.raises(ValueError, match="hover_noise_m"):
        record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "d", seed=0, hover_noise_m=-0.01)


def test_hover_offsets_show_the_gripper_beside_its_target_on_the_way_down_and_at_the_bottom(tmp_path: Path) -> None:
    config = _small_mock_config()
    hover = record_episodes(
        MockRobot(config, seed=3), 6, tmp_path / "hover", seed=500, progress=False, hover_noise_m=0.04
    )
    assert hover.episodes == 6 and hover.failed == 0
    ds = DemonstrationDataset(tmp_path / "hover", pose_source="action", action_frame="base")
    # Only horizontally: the arm stands beside the expert's previous command, by up to hover_noise_m ...
    same_episode = np.diff(ds.episode_index) == 0
    beside = (ds.states[1:, :3] - ds.commanded[:-1, :3])[same_episode]
    far = np.linalg.norm(beside[:, :2], axis=1) > 0.01
    assert far.sum() >= 6 and np.linalg.norm(beside[:, :2], axis=1).max() < 0.041
    assert np.abs(beside[far, 2]).max() < 0.031  # (the command goes on down: 3 cm a tick at most)
    # ... while the expert goes on down (straight down: its command keeps its place horizontally), never waiting
    # above the point for the arm to come back.
    offset_frames = np.flatnonzero(same_episode)[far] + 1
    assert np.all(ds.commanded[offset_frames, 2] <= ds.commanded[offset_frames - 1, 2])
    assert np.allclose(ds.commanded[offset_frames, :2], ds.commanded[offset_frames - 1, :2])
    assert np.any(ds.commanded[offset_frames, 2] < ds.commanded[offset_frames - 1, 2])
    # At the bottom the offset is still there (the command has stopped, at grasp or release height), and the expert
    # changes the gripper only once the arm is back on its point.
    at_bottom = offset_frames[ds.commanded[offset_frames, 2] == ds.commanded[offset_frames - 1, 2]]
    assert len(at_bottom) >= 3 and np.all(ds.commanded[at_bottom, 2] < 0.12)
    np.testing.assert_array_equal(ds.actions[at_bottom, 0, 6], ds.actions[at_bottom - 1, 0, 6])
    # The commands stay the expert's own pace, and the first action from an offset frame leads back onto the line.
    steps = np.linalg.norm(np.diff(ds.commanded[:, :3], axis=0), axis=1)[same_episode]
    assert steps.max() <= config.adapter["expert_speed_m_s"] / config.control_hz + 1e-6
    back = ds.actions[offset_frames, 0, :2]
    assert np.allclose(back, -beside[far, :2], atol=0.002)


def test_camera_jitter_renders_each_scene_from_a_moved_camera_and_labels_the_trajectory_in_its_frame(
    tmp_path: Path,
) -> None:
    kw = dict(seed=500, progress=False, tasks_per_scene=2)
    clean = record_episodes(MockRobot(_small_mock_config(), seed=3), 4, tmp_path / "clean", **kw)
    moved = record_episodes(
        MockRobot(_small_mock_config(), seed=3),
        4,
        tmp_path / "moved",
        camera_jitter_m=0.04,
        camera_jitter_deg=6.0,
        **kw,
    )
    assert moved.episodes == clean.episodes == 4 and moved.frames == clean.frames  # the expert does not look
    calibrated = np.asarray(_small_mock_config().cameras[0].extrinsic)
    ds = DemonstrationDataset(tmp_path / "moved", pose_source="action", action_frame="base")
    clean_ds = DemonstrationDataset(tmp_path / "clean", pose_source="action", action_frame="base")
    np.testing.assert_array_equal(ds.extrinsic, calibrated)  # what the robot reports: its calibration
    assert "cameras/cam_high/extrinsic" not in clean_ds.episodes[0]
    poses = [ds.episode_extrinsic(e["episode_index"]) for e in ds.episodes]
    for pose in poses:  # moved within the bounds, in the camera's own frame
        move = se3.matrix_to_pose(se3.inverse(calibrated) @ pose)
        assert 0.0 < np.linalg.norm(move[:3]) <= 0.04 + 1e-9 and 0.0 < np.linalg.norm(move[3:]) <= np.deg2rad(6.0)
    # One move a scene, both of its tasks (the first frames stay identical), another for the next scene.
    np.testing.assert_array_equal(poses[0], poses[1])
    assert not np.allclose(poses[0], poses[2])
    starts = np.r_[0, np.flatnonzero(np.diff(ds.episode_index)) + 1]
    np.testing.assert_array_equal(ds.images["cam_high"][starts[1]], ds.images["cam_high"][starts[0]])
    # The fixed camera renders from the moved pose, the wrist camera as before; the arm moves as before.
    assert not np.array_equal(ds.images["cam_high"][0], clean_ds.images["cam_high"][0])
    np.testing.assert_array_equal(ds.images["cam_wrist"][0], clean_ds.images["cam_wrist"][0])
    np.testing.assert_array_equal(ds.actions, clean_ds.actions)
    # The labels are the same base-frame motion seen from where the camera was.
    for e, pose in zip(ds.episodes, poses):
        rows = ds.episode_index == e["episode_index"]
        in_base = se3.camera_to_world(se3.pose_to_matrix(ds.trajectories[rows].astype(np.float64)), pose)
        clean_base = se3.camera_to_world(se3.pose_to_matrix(clean_ds.trajectories[rows].astype(np.float64)), calibrated)
        np.testing.assert_allclose(in_base[..., :3, 3], clean_base[..., :3, 3], atol=1e-5)
    with pytest.raises(ValueError, match="camera_jitter_m and camera_jitter_deg must be zero or positive"):
        record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "d", seed=0, camera_jitter_deg=-1.0)
    with pytest.raises(ValueError, match=r"camera_jitter_share must be within \[0, 1\], got 1.5"):
        record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "d", seed=0, camera_jitter_share=1.5)


def test_camera_jitter_share_moves_the_cameras_of_that_share_of_the_scenes_each_by_its_seed() -> None:
    robot = MockRobot(_small_mock_config(), seed=3)

    def moved(share: float) -> list[bool]:
        jobs = [SceneJob(seed, "push", 1, 0.0, 0.0, 0.04, 6.0, share) for seed in range(200)]
        return [bool(scene_camera_moves(robot, job)) for job in jobs]

    assert sum(moved(1.0)) == 200 and sum(moved(0.0)) == 0
    half = moved(0.5)
    assert 80 < sum(half) < 120 and half == moved(0.5)  # about half, the same scenes every time
    job = SceneJob(7, "push", 1, 0.0, 0.0, 0.04, 6.0)
    assert list(scene_camera_moves(robot, job)) == ["cam_high"]  # the fixed camera; the wrist one moves with the hand


def test_tasks_per_scene_records_each_scene_with_different_instructions_from_one_start(tmp_path: Path) -> None:
    robot = MockRobot(_small_mock_config(), seed=3)
    summary = record_episodes(robot, 5, tmp_path / "demos", seed=500, progress=False, tasks_per_scene=3)
    assert summary.episodes == 5 and summary.scenes == 2 and summary.seeds == (500, 501)
    assert summary.per_family == {"put_in_bowl": 3, "push": 2, "stack": 0}
    ds = DemonstrationDataset(tmp_path / "demos")
    assert [(e["seed"], e["family"], e["scene_task"]) for e in ds.episodes] == [
        (500, "put_in_bowl", 0),
        (500, "put_in_bowl", 1),
        (500, "put_in_bowl", 2),
        (501, "push", 0),
        (501, "push", 1),
    ]
    starts = np.r_[0, np.flatnonzero(np.diff(ds.episode_index)) + 1]
    instructions = [ds.instruction(int(i)) for i in starts]
    assert len(set(instructions[:3])) == 3 and len(set(instructions[3:])) == 2
    # The first of them is what the scene's seed poses on its own (as with one task per scene) ...
    single = record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "single", seed=500, progress=False)
    assert single.episodes == 1 and list(DemonstrationDataset(tmp_path / "single").tasks.values()) == instructions[:1]
    # ... and the episodes of one scene start from the same frame: only the instruction tells them apart.
    for frames in ds.images.values():
        np.testing.assert_array_equal(frames[starts[1]], frames[starts[0]])
        np.testing.assert_array_equal(frames[starts[2]], frames[starts[0]])
    np.testing.assert_array_equal(ds.states[starts[0]], ds.states[starts[1]])


def test_record_rejects_fewer_than_one_task_per_scene(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="tasks_per_scene"):
        record_episodes(MockRobot(_small_mock_config(), seed=3), 1, tmp_path / "d", seed=0, tasks_per_scene=0)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_is_redrawn_on_a_terminal_and_a_line_per_tenth_in_a_log(tmp_path: Path) -> None:
    log, terminal = io.StringIO(), _Terminal()
    record_episodes(MockRobot(_small_mock_config(), seed=3), 12, tmp_path / "log", seed=500, stream=log)
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 10, lines  # one per tenth of 12: not 12, not one long line
    counts = [int(re.match(r"record (\d+)/12 episodes, \d+ frames", line)[1]) for line in lines]
    assert counts == [2, 3, 4, 5, 6, 8, 9, 10, 11, 12]
    record_episodes(MockRobot(_small_mock_config(), seed=3), 2, tmp_path / "tty", seed=500, stream=terminal)
    redraws = terminal.getvalue()
    assert redraws.startswith("\rrecord 1/2 episodes") and "\rrecord 2/2 episodes" in redraws
    assert redraws.count("\n") == 1 and redraws.endswith("\n")
