"""Training: dataset targets, LoRA, schedule, the loop (save / resume / export), the ablation, closed-loop eval."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch
import yaml

from oasis_client import se3
from oasis_client.lerobot_writer import DatasetWriter
from oasis_client.robots.base import CameraConfig, RobotConfig
from oasis_client.sim.demonstrations import RECORDER_VERSION
from oasis_client.sim.robot import MockRobot
from oasis_client.sim.scoring import EXPERT, ZERO, format_table, run_expert_episode, run_zero_action_episode
from oasis_server.checkpoint.format import load_checkpoint
from oasis_server.policy import Observation, Policy
from oasis_server.tokenizer import tokenizer_from_json
from oasis_server.train import trainer
from oasis_server.train.batches import trajectory_scale
from oasis_server.train.config import TrainConfig
from oasis_server.train.dataset import MIN_RANGE, DemonstrationDataset
from oasis_server.train.evaluate import evaluate
from oasis_server.train.lora import LoRALinear, apply_lora, merge_lora
from oasis_server.train.mock_recipe.stage import stages
from oasis_server.train.state import train_state_paths
from oasis_server.train.trainer import OasisWithoutTrajectory, build_model, lr_at, train

REPO = Path(__file__).resolve().parents[2]
CAMERAS = ["cam_high", "cam_wrist"]


def _extrinsic() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = se3.so3_exp(np.array([2.2, -0.3, 0.4]))
    pose[:3, 3] = [-0.15, 0.05, 0.7]
    return pose


def _states(length: int, phase: float) -> np.ndarray:
    """A smooth path with real rotation, so both action frames differ and every component is exercised."""
    t = np.arange(length)[:, None]
    position = np.c_[0.4 + 0.01 * t, 0.1 * np.sin(0.3 * t + phase), 0.2 - 0.005 * t]
    rotvec = np.c_[2.8 + 0.02 * t, 0.1 * np.cos(0.2 * t), 0.05 * t + phase]
    gripper = (t > length // 2).astype(float)
    return np.c_[position, rotvec, gripper]


def _cameras() -> list[CameraConfig]:
    return [
        CameraConfig("cam_high", 28, 28, [[30, 0, 14], [0, 30, 14], [0, 0, 1]], _extrinsic().tolist()),
        CameraConfig("cam_wrist", 28, 28, [[20, 0, 14], [0, 20, 14], [0, 0, 1]]),
    ]


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "ds"
    cams = _cameras()
    rng = np.random.default_rng(0)
    with DatasetWriter(root, 20, cams, "test") as writer:
        episodes = [(11, "put the red block in the bowl"), (9, "stack the blue block on the red block")]
        for e, (length, task) in enumerate(episodes):
            states = _states(length, 0.5 * e)
            for state in states:
                action = state.copy()
                action[:3] += 0.003  # the command leads the measured pose
                images = {c: rng.integers(0, 256, (28, 28, 3), dtype=np.uint8) for c in CAMERAS}
                writer.add_frame(images, state, action)
            writer.save_episode(task, {"seed": 10 + e})
    return root


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """oasis-tiny with the mock's camera names at 28 px (2 x 2 patches): fast enough to train in a test."""
    data = yaml.safe_load((REPO / "configs/model/oasis-tiny.yaml").read_text())
    data.update(name="oasis-tiny-test", image_size=28, cameras=CAMERAS, trajectory_frame="cam_high")
    path = tmp_path_factory.mktemp("config") / "tiny.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _expected_targets(
    states: np.ndarray, commanded: np.ndarray, f: int, horizon: int, frame: str, source: str
) -> tuple[np.ndarray, np.ndarray]:
    """The sample at frame f built by hand, one pose at a time."""
    last = len(states) - 1
    poses = [se3.pose_to_matrix(states[min(f + h, last), :6]) for h in range(horizon + 1)]
    if source == "action":
        poses = [poses[0]] + [se3.pose_to_matrix(commanded[min(f + h, last), :6]) for h in range(horizon)]
    rel = []
    for h in range(1, horizon + 1):
        prev, nxt = poses[h - 1], poses[h]
        if frame == "ee":
            rel.append(se3.matrix_to_pose(se3.inverse(prev) @ nxt))
        else:
            rotation = se3.so3_log(nxt[:3, :3] @ prev[:3, :3].T)
            rel.append(np.r_[nxt[:3, 3] - prev[:3, 3], rotation])
    gripper = [commanded[min(f + h - 1, last), 6] for h in range(1, horizon + 1)]
    camera_from_base = np.linalg.inv(_extrinsic())
    trajectory = [se3.matrix_to_pose(camera_from_base @ poses[h]) for h in range(1, horizon + 1)]
    return np.c_[np.array(rel), gripper], np.array(trajectory)


@pytest.mark.parametrize(("frame", "source"), [("ee", "state"), ("base", "state"), ("ee", "action")])
def test_targets_equal_a_direct_se3_computation(synthetic_dataset: Path, frame: str, source: str) -> None:
    ds = DemonstrationDataset(synthetic_dataset, action_frame=frame, chunk_size=8, pose_source=source)
    for index in (0, 5, 9, 10, 11, 17, 19):  # inside, near and at the ends of both episodes
        episode = int(ds.episode_index[index])
        rows = np.flatnonzero(ds.episode_index == episode)
        actions, trajectory = _expected_targets(ds.states[rows], ds.commanded[rows], index - rows[0], 8, frame, source)
        sample = ds[index]
        assert np.allclose(sample["actions"], actions, atol=1e-5), (index, frame, source)
        assert np.allclose(sample["trajectory"], trajectory, atol=1e-5), (index, frame, source)
    if source == "state":  # past the episode's end the arm holds: zero motion
        assert np.allclose(ds[10]["actions"][:, :6], 0.0, atol=1e-6)
    assert ds[0]["instruction"] == "put the red block in the bowl" and ds[12]["instruction"].startswith("stack")


def test_trajectory_targets_stay_continuous_where_the_camera_sees_a_half_turn(tmp_path: Path) -> None:
    # A camera looking straight down, its x along the base's -y: a gripper pointing down whose yaw sweeps 1.2 rad
    # either side of 90 degrees is a half-turn about the camera's z in the middle of the sweep.
    down = np.array([[0.0, -1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0.0, 0.0, 0.0, 1.0]])
    cams = [CameraConfig("cam_high", 28, 28, [[30, 0, 14], [0, 30, 14], [0, 0, 1]], down.tolist())]
    yaws = np.linspace(math.pi / 2 - 1.2, math.pi / 2 + 1.2, 25)
    with DatasetWriter(tmp_path / "ds", 10, cams, "test") as writer:
        for yaw in yaws:
            pose = np.eye(4)
            pose[:3, :3] = se3.so3_exp(np.array([0.0, 0.0, yaw])) @ np.diag([1.0, -1.0, -1.0])
            pose[:3, 3] = [0.5, 0.0, 0.2]
            state = np.r_[se3.matrix_to_pose(pose), 0.0]
            writer.add_frame({"cam_high": np.zeros((28, 28, 3), np.uint8)}, state, state)
        writer.save_episode("put the red block in the bowl")
    ds = DemonstrationDataset(tmp_path / "ds", chunk_size=8)
    rotvecs = ds.trajectories[:, 0, 3:].astype(np.float64)  # the pose one tick ahead, frame by frame
    assert np.abs(se3.so3_log(se3.so3_exp(rotvecs))[:, 2]).max() > 3.1  # so3_log alone flips sign mid-sweep
    assert np.abs(np.diff(rotvecs, axis=0)).max() < 0.15  # 0.1 rad a frame, no jump
    camera = se3.world_to_camera(se3.pose_to_matrix(ds.states[1:, :6].astype(np.float64)), down)
    np.testing.assert_allclose(se3.so3_exp(rotvecs[:-1]), camera[:, :3, :3], atol=1e-5)


def test_normalization_bounds_are_quantiles_with_a_floor(synthetic_dataset: Path) -> None:
    ds = DemonstrationDataset(synthetic_dataset)
    stats = ds.normalization_stats()
    flat = ds.actions.reshape(-1, 7).astype(np.float64)
    assert stats["action"]["q01"][0] == pytest.approx(np.quantile(flat[:, 0], 0.01))
    assert stats["action"]["mask"] == [True] * 6 + [False]
    assert stats["state"]["q99"][1] == pytest.approx(np.quantile(ds.states[:, 1], 0.99))
    spans = np.array(stats["action"]["q99"]) - np.array(stats["action"]["q01"])
    assert np.all(spans >= MIN_RANGE - 1e-12)


def test_lora_starts_as_the_base_layer_and_merges_exactly() -> None:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 5), torch.nn.ReLU(), torch.nn.Linear(5, 3))
    x = torch.randn(4, 6)
    before = net(x)
    assert apply_lora(net, rank=2, alpha=4.0) == 2
    assert isinstance(net[0], LoRALinear)
    assert torch.equal(net(x), before)  # B = 0: no change until trained
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    assert trainable == {"0.lora_a", "0.lora_b", "2.lora_a", "2.lora_b"}
    with torch.no_grad():
        net[0].lora_b.normal_()
        net[2].lora_b.normal_()
    adapted = net(x)
    assert not torch.allclose(adapted, before)
    assert merge_lora(net) == 2
    assert type(net[0]) is torch.nn.Linear and set(net.state_dict()) == {"0.weight", "0.bias", "2.weight", "2.bias"}
    assert torch.allclose(net(x), adapted, atol=1e-6)


def test_learning_rate_warms_up_then_follows_a_cosine() -> None:
    cfg = TrainConfig(dataset="d", model_config="c", out="o", steps=100, lr=1e-3, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(55, cfg) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert lr_at(100, cfg) == pytest.approx(1e-4)
    assert all(lr_at(s, cfg) >= lr_at(s + 1, cfg) for s in range(10, 100))


def test_train_config_names_an_unknown_loss() -> None:
    with pytest.raises(ValueError, match=r"loss must be one of \('l1', 'mse'\), got 'huber'"):
        TrainConfig(dataset="d", model_config="c", out="o", loss="huber")  # type: ignore[arg-type]


def test_trajectory_scale_is_the_targets_spread_per_dim_with_a_floor() -> None:
    rng = np.random.default_rng(0)
    targets = np.zeros((500, 8, 6), np.float32)
    targets[..., 0] = rng.normal(0.5, 0.1, (500, 8))  # metres
    targets[..., 4] = rng.normal(0.0, 0.3, (500, 8))  # radians
    scale = trajectory_scale(targets).numpy()
    assert scale[0] == pytest.approx(0.1, rel=0.05) and scale[4] == pytest.approx(0.3, rel=0.05)
    assert (scale[[1, 2, 3, 5]] == np.float32(1e-3)).all()  # constant dims do not divide by zero


def _config(dataset: Path, model_config: Path, out: Path, **kw: object) -> TrainConfig:
    base = dict(
        dataset=str(dataset),
        model_config=str(model_config),
        out=str(out),
        batch_size=4,
        lr=1e-3,
        warmup_steps=2,
        save_every=2,
        threads=1,
    )
    return TrainConfig(**{**base, **kw})  # type: ignore[arg-type]


def test_training_exports_a_checkpoint_the_policy_serves(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path
) -> None:
    out = tmp_path / "model.safetensors"
    result = train(_config(synthetic_dataset, tiny_config, out, steps=6, shift_pixels=2), progress=False)
    assert result.out == out and len(result.history) == 6
    assert all(np.isfinite(h[1]) for h in result.history)
    ckpt = load_checkpoint(out)
    assert ckpt.train["kind"] == "trained" and ckpt.train["steps"] == 6
    assert ckpt.train["dataset_seeds"] == [10, 11] and ckpt.train["dataset_frames"] == 20
    assert ckpt.cameras["names"] == CAMERAS and np.allclose(ckpt.cameras["extrinsics"]["cam_high"], _extrinsic())
    assert "cam_wrist" not in ckpt.cameras["extrinsics"]  # it moves with the hand
    assert np.allclose(ckpt.cameras["intrinsics"]["cam_high"], [[30, 0, 14], [0, 30, 14], [0, 0, 1]])  # already 28 px
    stats = DemonstrationDataset(synthetic_dataset).normalization_stats()
    assert np.allclose(ckpt.normalization.action_q99, stats["action"]["q99"])
    policy = Policy(
        model=ckpt.model,
        config=ckpt.config,
        tokenizer=tokenizer_from_json(ckpt.tokenizer_json),
        normalization=ckpt.normalization,
        action_space=ckpt.action_space,
        cameras=ckpt.cameras,
        device="cpu",
        dtype="float32",
    )
    obs = Observation({c: np.zeros((64, 48, 3), np.uint8) for c in CAMERAS}, np.zeros(7, np.float32), "stack it")
    out_chunk = policy.infer([obs])[0]
    assert out_chunk.actions.shape == (8, 7) and np.all(np.isfinite(out_chunk.targets))
    # Training batches are what the Policy feeds the model for the same frame (images, prompt, state).
    ds = DemonstrationDataset(synthetic_dataset)
    maker = trainer.BatchMaker(
        ds, ckpt.config, tokenizer_from_json(ckpt.tokenizer_json), ckpt.normalization, CAMERAS, torch.device("cpu")
    )
    with torch.no_grad():
        trained_view = ckpt.model(*maker([3])["inputs"]).actions[0].numpy()
    sample = ds[3]
    served = policy.infer([Observation(sample["images"], sample["state"], sample["instruction"])])[0]
    assert np.allclose(ckpt.normalization.unnormalize_actions(trained_view)[:, :6], served.actions[:, :6], atol=1e-5)
    tensors_path, json_path = train_state_paths(out)
    assert json.loads(json_path.read_text())["step"] == 6
    assert any(k.startswith("optim/") for k in safetensors.torch.load_file(tensors_path))


class _Interrupted(Exception):
    pass


def _train_until_a_crash_after_step_2(cfg: TrainConfig, monkeypatch: pytest.MonkeyPatch) -> None:
    """Train ``cfg`` as if the process died right after saving its state at step 2."""
    save = trainer.save_train_state

    def save_then_crash(cfg: TrainConfig, step: int, *args: object, **kwargs: object) -> None:
        save(cfg, step, *args, **kwargs)  # type: ignore[arg-type]
        if step == 2:
            raise _Interrupted

    monkeypatch.setattr(trainer, "save_train_state", save_then_crash)
    with pytest.raises(_Interrupted):
        train(cfg, progress=False, stages=stages(cfg))
    monkeypatch.undo()


def test_resume_from_a_mid_run_state_matches_the_uninterrupted_run(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    full = tmp_path / "full" / "model.safetensors"
    train(_config(synthetic_dataset, tiny_config, full, steps=4, shift_pixels=1), progress=False)

    cut = tmp_path / "cut" / "model.safetensors"
    _train_until_a_crash_after_step_2(
        _config(synthetic_dataset, tiny_config, cut, steps=4, shift_pixels=1), monkeypatch
    )
    assert json.loads(train_state_paths(cut)[1].read_text())["step"] == 2 and not cut.exists()
    resumed = train(_config(synthetic_dataset, tiny_config, cut, steps=4, shift_pixels=1, resume=True), progress=False)
    assert [h[0] for h in resumed.history] == [1, 2, 3, 4]
    a, b = safetensors.torch.load_file(full), safetensors.torch.load_file(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="batch_size was 4 when the state was saved, now 2"):
        train(_config(synthetic_dataset, tiny_config, cut, steps=6, batch_size=2, resume=True), progress=False)


@pytest.fixture(scope="module")
def pretrain_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One episode of another task, with the same cameras as ``synthetic_dataset``: a curriculum's first stage."""
    root = tmp_path_factory.mktemp("pretrain") / "ds"
    cams = _cameras()
    rng = np.random.default_rng(1)
    with DatasetWriter(root, 20, cams, "test") as writer:
        for state in _states(14, 1.5):
            images = {c: rng.integers(0, 256, (28, 28, 3), dtype=np.uint8) for c in CAMERAS}
            writer.add_frame(images, state, state)
        writer.save_episode("push the green block to the left")
    return root


def test_a_curriculum_trains_on_the_pretraining_dataset_first_and_resumes_inside_it(
    synthetic_dataset: Path,
    pretrain_dataset: Path,
    tiny_config: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    kw = dict(steps=5, pretrain_dataset=str(pretrain_dataset), pretrain_steps=3)
    sampled: list[Path] = []
    make = trainer.BatchMaker.__call__

    def recording(self: trainer.BatchMaker, indices: list[int], generator: object = None) -> dict[str, object]:
        sampled.append(self.dataset.root)
        return make(self, indices, generator)  # type: ignore[arg-type]

    monkeypatch.setattr(trainer.BatchMaker, "__call__", recording)
    full = tmp_path / "full" / "model.safetensors"
    train(_config(synthetic_dataset, tiny_config, full, **kw), progress=False)
    monkeypatch.undo()
    assert sampled == [pretrain_dataset] * 3 + [synthetic_dataset] * 2
    ckpt = load_checkpoint(full)
    assert ckpt.train["pretrain_steps"] == 3 and ckpt.train["pretrain_dataset"] == pretrain_dataset.name
    words = tokenizer_from_json(ckpt.tokenizer_json)
    assert 0 not in words.encode("push the green block to the left").ids  # no [UNK]: both stages' words
    main_stats = DemonstrationDataset(synthetic_dataset).normalization_stats()
    assert np.allclose(ckpt.normalization.action_q99, main_stats["action"]["q99"])  # the main dataset's

    cut = tmp_path / "cut" / "model.safetensors"
    _train_until_a_crash_after_step_2(_config(synthetic_dataset, tiny_config, cut, **kw), monkeypatch)
    train(_config(synthetic_dataset, tiny_config, cut, resume=True, **kw), progress=False)  # from step 2 of 3
    a, b = safetensors.torch.load_file(full), safetensors.torch.load_file(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="pretrain_steps was 3 when the state was saved, now 2"):
        train(_config(synthetic_dataset, tiny_config, cut, resume=True, **{**kw, "pretrain_steps": 2}), progress=False)


def test_train_config_names_a_bad_curriculum() -> None:
    with pytest.raises(ValueError, match=r"pretrain_steps must be in \[0, steps 5\), got 5"):
        TrainConfig(dataset="d", model_config="c", out="o", steps=5, pretrain_dataset="p", pretrain_steps=5)
    with pytest.raises(ValueError, match="pretrain_dataset and pretrain_steps go together"):
        TrainConfig(dataset="d", model_config="c", out="o", steps=5, pretrain_steps=2)


def test_fine_tuning_from_a_checkpoint_adapts_the_vlm_through_low_rank_updates_only(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path
) -> None:
    from oasis_server.checkpoint.random_init import init_checkpoint

    start = init_checkpoint(tiny_config, tmp_path / "start.safetensors", seed=5)
    out = tmp_path / "tuned.safetensors"
    train(_config(synthetic_dataset, tiny_config, out, steps=3, init=str(start), lora_rank=2, lr=5e-2), progress=False)
    before, after = safetensors.torch.load_file(start), safetensors.torch.load_file(out)
    assert before.keys() == after.keys()  # merged: no LoRA tensors left
    delta = after["vlm.llm.layers.0.mlp.up_proj.weight"] - before["vlm.llm.layers.0.mlp.up_proj.weight"]
    assert 0 < torch.linalg.matrix_rank(delta) <= 2
    assert torch.equal(after["vlm.llm.norm.weight"], before["vlm.llm.norm.weight"])  # not a Linear: frozen
    frozen_depth = "depth.backbone.blocks.0.attn.qkv.weight"
    assert torch.equal(after[frozen_depth], before[frozen_depth])
    assert not torch.equal(after["decoder.head.weight"], before["decoder.head.weight"])  # the heads train fully
    provenance = load_checkpoint(out).train
    assert provenance["init"] == "start.safetensors" and provenance["lora"]["rank"] == 2


def test_without_trajectory_the_decoder_reads_h3d_and_the_predictor_is_unused(tiny_config: Path) -> None:
    from oasis_server.model.config import OasisConfig

    config = OasisConfig.from_yaml(tiny_config)
    plain, ablated = build_model(config, "oasis", 3), build_model(config, "no_traj", 3)
    assert isinstance(ablated, OasisWithoutTrajectory)
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), ablated.state_dict().values()))
    b, s = 2, config.image_size
    inputs = (
        torch.randn(b, 2, 6, s, s),
        torch.randn(b, 2, 3, s, s),
        torch.randint(0, 250, (b, 12)),
        None,
        torch.randn(b, 7),
    )
    out = ablated.train()(*inputs)
    assert out.actions.shape == (b, 8, 7) and torch.equal(out.trajectory, torch.zeros(b, 8, 6))
    out.actions.sum().backward()
    assert all(p.grad is None for p in ablated.predictor.parameters())
    assert ablated.decoder.state_proj.weight.grad is not None and ablated.vlm.projector.fc1.weight.grad is not None
    assert not torch.allclose(plain.eval()(*inputs).actions, ablated.eval()(*inputs).actions)


def _mock_robot() -> MockRobot:
    return MockRobot(RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml"), seed=0)


def test_evaluator_tells_the_expert_from_a_policy_that_never_moves() -> None:
    robot = _mock_robot()
    results = evaluate(robot, {EXPERT: run_expert_episode, ZERO: run_zero_action_episode}, 3, 900, progress=False)
    assert [r.family for r in results[EXPERT]] == ["put_in_bowl", "push", "stack"]
    assert [r.seed for r in results[ZERO]] == [900, 901, 902]
    assert all(r.success for r in results[EXPERT]) and not any(r.success for r in results[ZERO])
    assert all(r.steps == robot.settings.episode_steps for r in results[ZERO])
    table = format_table(results)
    assert "overall" in table and "3/3 100%" in table and "0/3 0%" in table


def test_oasis_train_cli_records_trains_and_resumes(tmp_path: Path, tiny_config: Path) -> None:
    recipe = {
        "dataset": str(tmp_path / "demos"),
        "model_config": str(tiny_config),
        "batch_size": 4,
        "warmup_steps": 1,
        "save_every": 2,
        "threads": 1,
        "record": {"robot": str(REPO / "configs/robot/mock.yaml"), "episodes": 2, "seed": 77, "image_size": 28},
    }
    (tmp_path / "recipe.yaml").write_text(yaml.safe_dump(recipe))
    out = tmp_path / "m.safetensors"
    exe = Path(sys.executable).with_name("oasis-train")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.run(
        [str(exe), "--recipe", str(tmp_path / "recipe.yaml"), "--out", str(out), "--steps", "2"],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    assert first.returncode == 0, first.stderr
    assert f"wrote {out} (2 steps" in first.stdout
    info = json.loads((tmp_path / "demos/meta/info.json").read_text())
    assert info["total_episodes"] == 2 and info["features"]["observation.images.cam_high"]["shape"] == [28, 28, 3]
    # The resume runs in-process (one torch import per test is enough).
    from oasis_server.cli import train_main

    argv = ["--recipe", str(tmp_path / "recipe.yaml"), "--out", str(out), "--steps", "3", "--resume", "--quiet"]
    assert train_main(argv) == 0
    assert json.loads(train_state_paths(out)[1].read_text())["step"] == 3
    assert load_checkpoint(out).train["dataset_seeds"] == [77, 78]


def test_recipe_records_several_tasks_per_scene_and_names_a_bad_record_block(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from oasis_server.train.recipe import load_recipe, prepare_dataset

    recipe = {
        "dataset": str(tmp_path / "demos"),
        "model_config": "c.yaml",
        "out": "m.safetensors",
        "record": {
            "robot": str(REPO / "configs/robot/mock.yaml"),
            "episodes": 2,
            "seed": 77,
            "image_size": 28,
            "tasks_per_scene": 2,
        },
    }
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    cfg, record, pretrain_record = load_recipe(str(path), {})
    assert record is not None and record.tasks_per_scene == 2 and pretrain_record is None
    prepare_dataset(cfg.dataset, record, progress=False)
    ds = DemonstrationDataset(cfg.dataset, load_images=False)
    assert ds.episode_seeds() == [77, 77] and len(set(ds.tasks.values())) == 2  # two tasks on one scene
    assert prepare_dataset(cfg.dataset, record, progress=False) == Path(cfg.dataset)  # there: used as it is
    faster = yaml.safe_load((REPO / "configs/robot/mock.yaml").read_text())
    faster["control_hz"] = 20.0
    (tmp_path / "mock20.yaml").write_text(yaml.safe_dump(faster))
    with pytest.raises(ValueError, match="demos was recorded at 10 fps, .*mock20.yaml runs at 20 Hz: delete it"):
        prepare_dataset(cfg.dataset, record.replace(robot=str(tmp_path / "mock20.yaml")), progress=False)
    two_blocks = yaml.safe_load((REPO / "configs/robot/mock.yaml").read_text())
    two_blocks["adapter"]["blocks_per_scene"] = [2, 2]
    (tmp_path / "mock2.yaml").write_text(yaml.safe_dump(two_blocks))
    with pytest.raises(
        ValueError,
        match=r"demos was recorded with other settings than .*mock2.yaml has "
        r"\(blocks_per_scene\): delete it",
    ):
        prepare_dataset(cfg.dataset, record.replace(robot=str(tmp_path / "mock2.yaml")), progress=False)
    with pytest.raises(
        ValueError,
        match=r"demos was recorded with other record: settings than the recipe's "
        r"\(hover_noise_m\): delete it",
    ):
        prepare_dataset(cfg.dataset, record.replace(hover_noise_m=0.03), progress=False)
    with pytest.raises(ValueError, match=r"other record: settings than the recipe's \(family_weights\)"):
        prepare_dataset(cfg.dataset, record.replace(family_weights={"stack": 2}), progress=False)
    with pytest.raises(ValueError, match=r"other record: settings than the recipe's \(camera_jitter_deg\)"):
        prepare_dataset(cfg.dataset, record.replace(camera_jitter_deg=6.0), progress=False)
    info = Path(cfg.dataset) / "meta" / "info.json"
    meta = json.loads(info.read_text())
    assert meta["oasis"]["recording"]["recorder"] == RECORDER_VERSION
    meta["oasis"]["recording"].pop("recorder")  # as an older recorder wrote it
    info.write_text(json.dumps(meta))
    with pytest.raises(
        ValueError,
        match=rf"demos was recorded by an older recorder \(version 1, this one is "
        rf"{RECORDER_VERSION}\) .*: delete it",
    ):
        prepare_dataset(cfg.dataset, record, progress=False)
    # oasis-train says so in one line and exits 2, like any other usage error.
    from oasis_server.cli import train_main

    recipe["record"]["robot"] = str(tmp_path / "mock20.yaml")
    path.write_text(yaml.safe_dump(recipe))
    assert train_main(["--recipe", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "recorded at 10 fps" in err
    for key, value, message in [
        ("tasks_per_scene", 0, "tasks_per_scene must be at least 1, got 0"),
        ("noise_m", -0.01, "noise_m must be zero or positive"),
        ("hover_noise_m", -0.01, "hover_noise_m must be zero or positive"),
        ("camera_jitter_m", -0.01, "camera_jitter_m and camera_jitter_deg must be zero or positive"),
        ("episodes", 0, "episodes must be at least 1"),
        ("family_weights", [2], "family_weights must be a mapping"),
    ]:
        path.write_text(yaml.safe_dump({**recipe, "record": {**recipe["record"], key: value}}))
        with pytest.raises(ValueError, match=f"recipe.yaml: record: {message}"):
            load_recipe(str(path), {})


def test_recipe_pretrain_block_records_its_own_dataset_first(tmp_path: Path) -> None:
    from oasis_server.train.recipe import load_recipe, prepare_datasets

    recipe = {
        "dataset": str(tmp_path / "suite"),
        "model_config": "c.yaml",
        "out": "m.safetensors",
        "steps": 10,
        "record": {"robot": str(REPO / "configs/robot/mock.yaml"), "episodes": 1, "seed": 5, "image_size": 28},
        "pretrain": {
            "dataset": str(tmp_path / "one"),
            "steps": 4,
            "record": {
                "robot": str(REPO / "configs/robot/mock.yaml"),
                "episodes": 2,
                "seed": 9,
                "image_size": 28,
                "adapter": {"blocks_per_scene": [1, 1], "families": ["put_in_bowl", "push"]},
            },
        },
    }
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    cfg, record, pretrain_record = load_recipe(str(path), {})
    assert cfg.pretrain_dataset == str(tmp_path / "one") and cfg.pretrain_steps == 4
    assert record is not None and pretrain_record is not None and pretrain_record.seed == 9
    prepare_datasets(cfg, record, pretrain_record, progress=False)
    pre = DemonstrationDataset(cfg.pretrain_dataset, load_images=False)
    assert sorted(t.split()[0] for t in pre.tasks.values()) == ["push", "put"]
    assert json.loads((Path(cfg.pretrain_dataset) / "meta/info.json").read_text())["oasis"]["robot_settings"][
        "blocks_per_scene"
    ] == [1, 1]
    assert DemonstrationDataset(cfg.dataset, load_images=False).episode_seeds() == [5, 5]
    path.write_text(yaml.safe_dump({**recipe, "pretrain": {**recipe["pretrain"], "epochs": 2}}))
    with pytest.raises(ValueError, match="pretrain: a mapping of dataset, steps and record"):
        load_recipe(str(path), {})
    path.write_text(yaml.safe_dump({**recipe, "pretrain": {**recipe["pretrain"], "record": {"episodes": 0}}}))
    with pytest.raises(ValueError, match="recipe.yaml: pretrain: "):
        load_recipe(str(path), {})


def test_a_recipe_under_torchrun_records_once_and_trains_on_both_ranks(tiny_config: Path, tmp_path: Path) -> None:
    recipe = {
        "dataset": str(tmp_path / "demos"),
        "model_config": str(tiny_config),
        "out": str(tmp_path / "m.safetensors"),
        "steps": 3,
        "batch_size": 2,
        "threads": 1,
        "save_every": 0,
        "record": {"robot": str(REPO / "configs/robot/mock.yaml"), "episodes": 2, "seed": 5, "image_size": 28},
    }
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    torchrun = Path(sys.executable).with_name("torchrun")
    oasis_train = Path(sys.executable).with_name("oasis-train")
    flags = ["--standalone", "--nproc_per_node", "2", "--no-python"]
    result = subprocess.run(
        [str(torchrun), *flags, str(oasis_train), "--recipe", str(path), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("wrote ") == 1  # rank 0 writes the checkpoint
    assert DemonstrationDataset(tmp_path / "demos", load_images=False).episode_seeds() == [5, 6]  # recorded once
    assert load_checkpoint(tmp_path / "m.safetensors").train["steps"] == 3


def test_ctrl_c_stops_oasis_train_with_a_resume_hint(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path
) -> None:
    exe = Path(sys.executable).with_name("oasis-train")
    flags = ["--out", str(tmp_path / "m.safetensors"), "--steps", "100000", "--batch-size", "2", "--threads", "1"]
    cmd = [str(exe), "--dataset", str(synthetic_dataset), "--config", str(tiny_config), *flags]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    try:
        assert proc.stderr is not None
        seen = ""
        while "step/s" not in seen:  # the progress line: training has started
            chunk = proc.stderr.read(64)
            assert chunk, f"oasis-train ended before training: {seen}"
            seen += chunk
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        rest = proc.stderr.read()
        assert "interrupted" in rest and "--resume" in rest and "Traceback" not in rest
    finally:
        proc.kill()
        proc.wait()


def test_oasis_train_cli_names_missing_options(capsys: pytest.CaptureFixture[str]) -> None:
    from oasis_server.cli import train_main

    assert train_main(["--dataset", "somewhere"]) == 2
    assert (
        capsys.readouterr().err
        == "oasis-train: error: missing --config, --out (on the command line or in the recipe)\n"
    )


def test_a_model_trained_from_scratch_reads_its_tasks_word_by_word() -> None:
    from oasis_server.tokenizer import UNKNOWN_WORD, prompt_ids, prompt_text

    tasks = ["put the red block in the bowl", "push the blue block to the left"]
    tokenizer = trainer.scratch_tokenizer(tasks, vocab_size=320)
    ids = prompt_ids(tokenizer, "Put the red block in the bowl")
    assert len(ids) < 45  # the byte tokenizer needs ~190 for the same prompt
    tokens = tokenizer.encode(prompt_text("put the red block in the bowl")).tokens
    assert {"red", "block", "bowl"} <= set(tokens) and UNKNOWN_WORD not in tokens
    assert tokenizer.encode(prompt_text("put the orange block in the bowl")).tokens.count(UNKNOWN_WORD) == 1
    with pytest.raises(ValueError, match="more than the model's vocab_size 10"):
        trainer.scratch_tokenizer(tasks, vocab_size=10)
    # The bare-instruction prompt: <|im_start|>, the instruction's words, <|im_end|>; no template words in the vocab.
    bare = trainer.scratch_tokenizer(tasks, vocab_size=320, prompt="instruction")
    tokens = bare.encode(prompt_text("Push the blue block to the left", "instruction")).tokens
    assert tokens == ["<|im_start|>", "push", "the", "blue", "block", "to", "the", "left", "<|im_end|>"]
    assert bare.token_to_id("robot") is None and tokenizer.token_to_id("robot") is not None
    assert prompt_ids(bare, "push the blue block to the left", "instruction")[0] == bare.token_to_id("<|im_start|>")
    with pytest.raises(ValueError, match="unknown prompt style 'chat'"):
        prompt_text("push the blue block to the left", "chat")
    from oasis_server.model.config import PROMPT_STYLES
    from oasis_server.tokenizer import PROMPT_TEMPLATES

    assert sorted(PROMPT_TEMPLATES) == sorted(PROMPT_STYLES)  # every style the config accepts has a template


def test_pointing_samples_ask_for_each_block_where_the_trajectory_camera_sees_it(tiny_config: Path) -> None:
    from oasis_client.sim.scene import MockTask
    from oasis_server.model.config import OasisConfig
    from oasis_server.tokenizer import build_word_tokenizer
    from oasis_server.train.mock_recipe import pointing

    config = OasisConfig.from_yaml(tiny_config)
    robot = _mock_robot()
    words = build_word_tokenizer(pointing.prompts(), config.prompt)
    samples = pointing.render_samples(robot, config, words, lambda state: state, range(7, 9), carry_frames=False)
    counts, families = [], set()
    for seed in (7, 8):
        robot.reset(task="put_in_bowl", seed=seed)
        counts.append(len(robot.scene.blocks))
        base_from_camera = robot.camera_pose("cam_high")
        first = sum(counts[:-1])
        for k, block in enumerate(robot.scene.blocks):
            named = samples.named[first + k].double().numpy()
            assert np.allclose((base_from_camera @ np.r_[named, 1.0])[:3], block.position, atol=1e-6)
            prompt = words.decode(samples.prompts[first + k])
            instruction = re.search(r"(put|push|stack) the \w+ block (in the bowl|to the \w+|on the \w+ block)", prompt)
            assert instruction is not None, prompt
            asked = MockTask.from_instruction(instruction[0])
            assert asked.color == block.color  # the block the instruction acts on
            families.add(asked.family)
            assert torch.equal(samples.views[first + k], samples.views[first])  # one frame, asked for each block
        assert np.allclose(samples.states[first].numpy(), robot.get_observation(render=False).state)
        # The dense term's target: the patch of the model's input where the renderer draws the block's centre.
        view = robot._cameras["cam_high"].camera
        for k, block in enumerate(robot.scene.blocks):
            camera_point = (np.linalg.inv(base_from_camera) @ np.r_[block.position, 1.0])[:3]
            u, v = view.project(camera_point[None])[0] * config.image_size / np.array([view.width, view.height])
            grid = config.image_size // config.featurizer.patch_size
            patch = int(v // config.featurizer.patch_size) * grid + int(u // config.featurizer.patch_size)
            assert int(samples.named_patch[first + k]) == patch
    assert families == {"put_in_bowl", "push", "stack"}  # the suite's instructions, not only "put"
    elsewhere = config.replace(cameras=["elsewhere", "cam_wrist"], trajectory_frame="elsewhere")
    with pytest.raises(ValueError, match="trajectory camera 'elsewhere' is not one of the mock robot's cameras"):
        pointing.render_samples(robot, elsewhere, words, lambda state: state, range(7, 8))
    assert len(samples) == sum(counts) and samples.views.shape[1:] == (2, 3, 28, 28)
    assert pointing.chance(samples) == pytest.approx(np.mean([1 / n for n in counts for _ in range(n)]))


def test_carry_frames_hold_the_block_to_stack_and_name_the_one_to_stack_it_on(tiny_config: Path) -> None:
    from oasis_client.sim.expert import CARRY_HEIGHT
    from oasis_client.sim.scene import MockTask
    from oasis_server.model.config import OasisConfig
    from oasis_server.tokenizer import build_word_tokenizer
    from oasis_server.train.mock_recipe import pointing

    config = OasisConfig.from_yaml(tiny_config)
    robot = _mock_robot()
    words = build_word_tokenizer(pointing.prompts(), config.prompt)
    seeds = range(7, 10)
    samples = pointing.render_samples(robot, config, words, lambda state: state, seeds)
    first_frames = pointing.render_samples(robot, config, words, lambda state: state, seeds, carry_frames=False)
    carried = torch.nonzero(samples.carrying).flatten().tolist()
    assert len(carried) == len(seeds) and len(samples) == len(first_frames) + len(seeds)  # one per scene
    assert torch.equal(samples.subset(torch.nonzero(~samples.carrying).flatten().tolist()).named, first_frames.named)
    for seed, row in zip(seeds, carried):
        asked = MockTask.from_instruction(
            re.search(r"stack the \w+ block on the \w+ block", words.decode(samples.prompts[row]))[0]
        )
        assert asked.family == "stack"
        robot.reset(task="put_in_bowl", seed=seed)
        base_from_camera = robot.camera_pose("cam_high")
        target = robot.scene.blocks[robot.scene.index(asked.target_color or "")].position
        assert np.allclose((base_from_camera @ np.r_[samples.named[row].double().numpy(), 1.0])[:3], target, atol=1e-6)
        state = samples.states[row].numpy()
        assert state[2] == pytest.approx(CARRY_HEIGHT, abs=pointing.POSITION_SLACK) and state[6] == 1.0  # up, closed
        held = robot.scene.blocks[robot.scene.index(asked.color)].position
        assert np.allclose(state[:2], held[:2], atol=0.005)  # straight above where the block stood
        assert not torch.equal(samples.views[row], samples.views[row - 1])
    hits, _ = pointing.nearest_is_named(samples.named[carried], samples.subset(carried))
    assert hits == 1.0  # the target is nearest itself, the lifted block (15 cm up) is not
    # The second dense score's target: the patch of the block to stack on, for every stack prompt (and only those).
    view, grid = robot._cameras["cam_high"].camera, config.image_size // config.featurizer.patch_size
    for i, seed in enumerate(seeds):
        robot.reset(task="put_in_bowl", seed=seed)
        camera_from_base = np.linalg.inv(robot.camera_pose("cam_high"))
        for row in range((carried[i - 1] + 1) if i else 0, carried[i] + 1):
            asked = MockTask.from_instruction(
                re.search(
                    r"(put|push|stack) the \w+ block (in the bowl|to the \w+|on "
                    r"the \w+ block)",
                    words.decode(samples.prompts[row]),
                )[0]
            )
            if asked.family != "stack":
                assert int(samples.target_patch[row]) == -1
                continue
            on = robot.scene.blocks[robot.scene.index(asked.target_color or "")].position
            u, v = view.project((camera_from_base @ np.r_[on, 1.0])[None, :3])[0] * config.image_size / view.width
            patch_size = config.featurizer.patch_size
            assert int(samples.target_patch[row]) == int(v // patch_size) * grid + int(u // patch_size)


def test_pointing_loss_pulls_the_trajectory_to_the_named_block(tiny_config: Path) -> None:
    from oasis_server.model.config import OasisConfig
    from oasis_server.tokenizer import build_word_tokenizer
    from oasis_server.train.mock_recipe import pointing

    config = OasisConfig.from_yaml(tiny_config)
    words = build_word_tokenizer(pointing.prompts(), config.prompt)
    samples = pointing.render_samples(_mock_robot(), config, words, lambda state: state, range(3, 4))
    model = build_model(config, "oasis", 0).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=pointing.LR)
    rows, scale = list(range(len(samples))), torch.full((3,), 0.1)
    losses = []
    for _ in range(30):
        loss = pointing.pointing_loss(
            model(*pointing.model_inputs(config, samples, rows, 0)).trajectory, samples.named[rows], scale
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.05 * losses[0]
    hits, error = pointing.accuracy(model, config, samples, 0)
    assert error < 0.5 * float(torch.linalg.norm(samples.named, dim=1).mean())


def test_the_dense_term_scores_the_named_blocks_patch_highest(tiny_config: Path) -> None:
    from oasis_server.model.config import OasisConfig
    from oasis_server.tokenizer import build_word_tokenizer
    from oasis_server.train.mock_recipe import pointing

    config = OasisConfig.from_yaml(tiny_config)
    words = build_word_tokenizer(pointing.prompts(), config.prompt)
    samples = pointing.render_samples(
        _mock_robot(), config, words, lambda state: state, range(3, 9), carry_frames=False
    )
    # One sample per scene, so each frame has one answer (telling a scene's blocks apart needs FiLM and more steps).
    rows = [i for i in range(len(samples)) if i == 0 or not np.array_equal(samples.blocks[i], samples.blocks[i - 1])]
    targets = samples.named_patch[rows]
    assert len(rows) == 6 and len(set(targets.tolist())) > 2
    torch.manual_seed(0)
    model = build_model(config, "oasis", 0).train()
    starts = model.patch_token_starts(len(samples.prompts[0]), config.trajectory_frame)
    scorer = pointing.PatchScorer(config.heads.hidden_dim, len(starts))
    optimizer = torch.optim.AdamW([*model.parameters(), *scorer.parameters()], lr=pointing.LR)
    n = config.tokens_per_image

    def loss_and_picks() -> tuple[torch.Tensor, torch.Tensor]:
        h3d = model(*pointing.model_inputs(config, samples, rows, 0)).h3d
        scores = torch.stack([head(h3d[:, a : a + n]).squeeze(-1) for head, a in zip(scorer.heads, starts)])
        return scorer.loss(h3d, starts, n, targets), scores.sum(dim=0).argmax(dim=1)

    first = float(loss_and_picks()[0].detach())
    for _ in range(100):
        loss, _ = loss_and_picks()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    loss, picks = loss_and_picks()
    assert float(loss.detach()) < 0.2 * first
    assert torch.equal(picks, targets)


def test_a_pointing_stage_comes_first_and_a_resume_after_it_does_not_repeat_it(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import io

    kw = dict(steps=4, pointing_robot=str(REPO / "configs/robot/mock.yaml"), pointing_steps=3, pointing_scenes=2)
    full = tmp_path / "full" / "model.safetensors"
    log = io.StringIO()
    cfg = _config(synthetic_dataset, tiny_config, full, **kw)
    train(cfg, stream=log, progress=False, stages=stages(cfg))
    assert "point: after 3 steps, on 200 held-out scenes the trajectory lies nearest the named block" in log.getvalue()
    assert json.loads(train_state_paths(full)[1].read_text())["train_config"]["pointing_steps"] == 3
    words = tokenizer_from_json(load_checkpoint(full).tokenizer_json)
    assert 0 not in words.encode("put the purple block in the bowl").ids  # the stage's words, not in the dataset

    cut = tmp_path / "cut" / "model.safetensors"
    _train_until_a_crash_after_step_2(_config(synthetic_dataset, tiny_config, cut, **kw), monkeypatch)
    log = io.StringIO()
    cfg = _config(synthetic_dataset, tiny_config, cut, resume=True, **kw)
    train(cfg, stream=log, progress=False, stages=stages(cfg))
    assert "point:" not in log.getvalue()
    a, b = safetensors.torch.load_file(full), safetensors.torch.load_file(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_train_config_and_recipe_name_a_bad_pointing_stage(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path
) -> None:
    from oasis_server.train.recipe import load_recipe

    franka = str(REPO / "configs/robot/franka-fr3.yaml")
    cfg = _config(
        synthetic_dataset, tiny_config, tmp_path / "m.safetensors", steps=2, pointing_robot=franka, pointing_steps=1
    )
    with pytest.raises(ValueError, match="pointing_robot must be a mock robot config, got robot 'franka'"):
        train(cfg, progress=False, stages=stages(cfg))

    with pytest.raises(ValueError, match="pointing_robot and pointing_steps go together"):
        TrainConfig(dataset="d", model_config="c", out="o", steps=5, pointing_steps=2)
    with pytest.raises(ValueError, match="w/o Traj. ablation has no trajectory to point with"):
        TrainConfig(dataset="d", model_config="c", out="o", pointing_robot="r", pointing_steps=2, variant="no_traj")
    with pytest.raises(ValueError, match="pointing_scenes >= 1"):
        TrainConfig(dataset="d", model_config="c", out="o", pointing_robot="r", pointing_steps=2, pointing_scenes=0)
    recipe = {
        "dataset": "d",
        "model_config": "c",
        "out": "o",
        "steps": 10,
        "pointing": {"robot": "configs/robot/mock.yaml", "steps": 4, "scenes": 30},
    }
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(recipe))
    cfg = load_recipe(str(path), {})[0]
    assert (cfg.pointing_robot, cfg.pointing_steps, cfg.pointing_scenes) == ("configs/robot/mock.yaml", 4, 30)
    path.write_text(yaml.safe_dump({**recipe, "pointing": {"steps": 4}}))
    with pytest.raises(ValueError, match="pointing: a mapping of robot, steps, scenes and until"):
        load_recipe(str(path), {})
    path.write_text(yaml.safe_dump({**recipe, "pointing": {**recipe["pointing"], "until": 0.9}}))
    assert load_recipe(str(path), {})[0].pointing_until == 0.9
    with pytest.raises(ValueError, match=r"pointing_until is a share of held-out scenes in \[0, 1\], got 90"):
        TrainConfig(dataset="d", model_config="c", out="o", pointing_robot="r", pointing_steps=2, pointing_until=90)


def test_pointing_until_ends_the_stage_once_held_out_scenes_are_pointed_at_that_often(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import io

    from oasis_server.train.mock_recipe import pointing, stage

    monkeypatch.setattr(stage, "POINTING_CHECK_EVERY", 2)
    checks: list[int] = []
    real = pointing.accuracy

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        checks.append(1)
        return (1.0, 0.01) if len(checks) == 2 else real(*args, **kwargs)  # the second check reaches the bar

    monkeypatch.setattr(pointing, "accuracy", counted)
    kw = dict(steps=2, pointing_robot=str(REPO / "configs/robot/mock.yaml"), pointing_steps=50, pointing_scenes=2)
    log = io.StringIO()
    cfg = _config(synthetic_dataset, tiny_config, tmp_path / "m.safetensors", pointing_until=0.9, **kw)
    train(cfg, stream=log, progress=False, stages=stages(cfg))
    assert "point: after 4 steps" in log.getvalue()  # checked at steps 2 and 4, stopped at 4, not 50
    assert len(checks) == 4  # the two checks and the closing report (all frames, then the carry frames)


def test_the_pointing_stage_is_the_mock_recipes_plugged_into_the_trainer_not_part_of_it(
    synthetic_dataset: Path, tiny_config: Path, tmp_path: Path
) -> None:
    mock = str(REPO / "configs/robot/mock.yaml")
    cfg = _config(
        synthetic_dataset, tiny_config, tmp_path / "m.safetensors", steps=2, pointing_robot=mock, pointing_steps=1
    )
    with pytest.raises(ValueError, match="pointing_steps asks for the mock recipe's pointing stage: pass stages="):
        train(cfg, progress=False)  # a config that asks for the stage does not silently train without it
    assert stages(cfg.replace(pointing_steps=0, pointing_robot=None)) == []
    research = "oasis_server.train.mock_recipe"
    loads = "import sys, oasis_server.train.trainer, oasis_server.cli"
    probe = f"{loads}; print([m for m in sys.modules if {research!r} in m])"
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120)
    assert loaded.stdout.strip() == "[]"  # the trainer's core does not import the research code


def test_a_steps_batch_is_split_evenly_across_torchruns_processes(monkeypatch: pytest.MonkeyPatch) -> None:
    from oasis_server.train import trainer

    assert trainer.process_batch(32) == 32  # outside torchrun
    monkeypatch.setattr(trainer.dist, "is_initialized", lambda: True)
    monkeypatch.setattr(trainer.dist, "get_world_size", lambda: 2)
    assert trainer.process_batch(32) == 16
    with pytest.raises(ValueError, match="batch_size 33 does not split evenly across 2 processes"):
        trainer.process_batch(33)


def _front_and_wrist_dataset(root: Path) -> None:
    """A dataset shaped like ``LeRobotDataset.create(..., use_videos=True)`` output: MP4 cameras named front and
    wrist, the front one without a recorded extrinsic (LeRobot records none)."""
    cams = [CameraConfig("front", 28, 28, [[30, 0, 14], [0, 30, 14], [0, 0, 1]]), CameraConfig("wrist", 28, 28)]
    with DatasetWriter(root, 20, cams, "test", video=True) as writer:
        for state in _states(12, 0.0):
            level = int(40 + 10 * state[0] * 100) % 256
            writer.add_frame({c.name: np.full((28, 28, 3), level, np.uint8) for c in cams}, state, state)
        writer.save_episode("put the red block in the bowl")


def test_oasis_train_feeds_the_model_dataset_cameras_of_other_names_through_camera_map_and_extrinsic(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from oasis_server.cli import train_main

    _front_and_wrist_dataset(tmp_path / "ds")
    data = yaml.safe_load((REPO / "configs/model/oasis-tiny.yaml").read_text())  # cameras third_person, wrist
    data.update(name="oasis-tiny-test", image_size=28)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(data))
    (tmp_path / "extrinsic.json").write_text(json.dumps({"extrinsic": _extrinsic().tolist()}))
    out = tmp_path / "m.safetensors"
    flags = ["--steps", "2", "--batch-size", "4", "--threads", "1", "--quiet"]
    base = ["--dataset", str(tmp_path / "ds"), "--config", str(tmp_path / "tiny.yaml"), "--out", str(out), *flags]

    # Without the map the model's third_person is not in the dataset; the map written the wrong way round, and
    # no extrinsic for a dataset that has none: each one line, exit 2.
    for extra, message in [
        ([], r"camera\(s\) \['third_person'\] not in the dataset \(it has \['front', 'wrist'\]\)"),
        (
            ["--camera-map", "front=third_person"],
            r"names \['front'\], which are not cameras of "
            r"the model \(it takes \['third_person', 'wrist'\]\)",
        ),
        (
            ["--camera-map", "third_person=front"],
            r"camera 'front' has no recorded extrinsic: "
            r"pass one \(--extrinsic FILE\)",
        ),
    ]:
        assert train_main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and re.search(message, err), err

    exe = Path(sys.executable).with_name("oasis-train")
    mapped = ["--camera-map", "third_person=front", "wrist=wrist", "--extrinsic", str(tmp_path / "extrinsic.json")]
    result = subprocess.run(
        [str(exe), *base, *mapped],
        capture_output=True,
        text=True,
        timeout=180,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr
    assert f"wrote {out} (2 steps" in result.stdout
    ckpt = load_checkpoint(out)
    assert ckpt.cameras["names"] == ["third_person", "wrist"] and ckpt.cameras["trajectory_frame"] == "third_person"
    assert np.allclose(ckpt.cameras["extrinsics"]["third_person"], _extrinsic())  # the file's, under the model's name
    assert np.allclose(ckpt.cameras["intrinsics"]["third_person"], [[30, 0, 14], [0, 30, 14], [0, 0, 1]])


def test_an_extrinsic_file_is_a_4x4_matrix_bare_or_under_extrinsic(tmp_path: Path) -> None:
    from oasis_server.train.dataset import DatasetError, load_extrinsic

    scaled = _extrinsic()
    scaled[:3, :3] *= 2.0
    bare, keyed = tmp_path / "bare.json", tmp_path / "keyed.json"
    bare.write_text(json.dumps(_extrinsic().tolist()))
    keyed.write_text(json.dumps({"extrinsic": _extrinsic().tolist()}))
    assert np.allclose(load_extrinsic(bare), _extrinsic()) and np.allclose(load_extrinsic(keyed), _extrinsic())
    for content, message in [
        ({"pose": _extrinsic().tolist()}, "must be a 4x4 homogeneous matrix"),
        ([["a"] * 4] * 4, "must be a 4x4 homogeneous matrix"),
        (scaled.tolist(), "not a rotation matrix"),
    ]:
        bare.write_text(json.dumps(content))
        with pytest.raises(DatasetError, match=rf"bare.json: .*{message}"):
            load_extrinsic(bare)


def _assert_one_line_error(result: subprocess.CompletedProcess[str], prog: str, *needles: str) -> None:
    """Exit status 2 and stderr one line ``PROG: error: ...`` holding every needle, no traceback."""
    assert result.returncode == 2, f"exit {result.returncode}: {result.stderr}"
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), result.stderr
    assert all(needle in lines[0] for needle in needles), (needles, lines[0])


def test_oasis_train_names_a_wrong_typed_config_value_and_a_dataset_it_cannot_read_in_one_line(
    synthetic_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from oasis_server.cli import train_main

    data = yaml.safe_load((REPO / "configs/model/oasis-tiny.yaml").read_text())
    data["featurizer"]["embed_dim"] = "32"
    (tmp_path / "quoted.yaml").write_text(yaml.safe_dump(data))
    exe = Path(sys.executable).with_name("oasis-train")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def oasis_train(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(exe), "--out", str(tmp_path / "m.safetensors"), "--steps", "1", "--quiet", *args],
            capture_output=True,
            text=True,
            timeout=180,
            env=env,
        )

    result = oasis_train("--dataset", str(synthetic_dataset), "--config", str(tmp_path / "quoted.yaml"))
    _assert_one_line_error(result, "oasis-train", "quoted.yaml: featurizer.embed_dim: expected an integer, got '32'")
    joints = tmp_path / "joints"
    joints.mkdir()
    for part in ("meta", "data"):
        subprocess.run(["cp", "-r", str(synthetic_dataset / part), str(joints)], check=True)
    info = json.loads((joints / "meta/info.json").read_text())
    info["features"]["observation.state"]["names"] = [f"joint_{i}" for i in range(6)] + ["gripper"]
    (joints / "meta/info.json").write_text(json.dumps(info))
    # In-process from here on (the same entry point; one torch import per test is enough).
    config_and_out = ["--config", str(REPO / "configs/model/oasis-tiny.yaml"), "--out", str(tmp_path / "m.safetensors")]
    assert train_main(["--dataset", str(joints), *config_and_out, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("oasis-train: error: "), err
    assert "joints/meta/info.json: observation.state names ['joint_0'" in err
    assert "expected an end-effector pose named ['x', 'y', 'z', 'rx', 'ry', 'rz', 'gripper']" in err

    # A recipe's values are checked the same way.
    recipe = tmp_path / "recipe.yaml"
    for content, needle in [
        ({"batch_size": "32"}, "recipe.yaml: batch_size: expected an integer, got '32'"),
        (
            {"record": {"robot": "mock.yaml", "episodes": "ten"}},
            "recipe.yaml: record.episodes: expected an integer, got 'ten'",
        ),
        ({"camera_map": ["front"]}, "recipe.yaml: camera_map: expected a mapping, got ['front']"),
        ("lr: 3e-4\n", "recipe.yaml: lr: expected a number, got '3e-4' (YAML reads 3e-4 as text: write 3.0e-4)"),
        ("steps: [1\n", "recipe.yaml: not valid YAML: "),
    ]:
        recipe.write_text(content if isinstance(content, str) else yaml.safe_dump(content))
        argv = ["--recipe", str(recipe), "--dataset", "d", "--config", "c.yaml", "--out", "m.safetensors"]
        assert train_main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("oasis-train: error: ") and needle in err, err
    notes = tmp_path / "notes.safetensors"  # --init of a file that is not a checkpoint
    notes.write_text("not weights")
    assert train_main(["--dataset", str(synthetic_dataset), *config_and_out, "--init", str(notes), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"oasis-train: error: {notes} is not a safetensors file: "), err
