"""``oasis-ckpt calibrate-monitor``: thresholds from held-out mock demonstrations, stored in ``oasis.monitor``."""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import websockets.sync.client

from oasis_client import wire
from oasis_client.robots.base import RobotConfig
from oasis_client.sim.demonstrations import record_episodes
from oasis_client.sim.robot import MockRobot
from oasis_server import BUNDLED_CHECKPOINT
from oasis_server.checkpoint.errors import CheckpointError
from oasis_server.checkpoint.format import load_checkpoint, write_monitor
from oasis_server.checkpoint.header import read_header
from oasis_server.cli import ckpt_main
from oasis_server.policy import Policy
from oasis_server.train.calibrate import (
    chunk_jumps,
    conformal_quantile,
    demonstrated_positions,
    held_out_episodes,
    minimum_frames,
    parse_episodes,
)
from oasis_server.train.dataset import DemonstrationDataset

REPO = Path(__file__).resolve().parents[2]
TRAINED_SEEDS = (1_000_000, 1_000_999)  # the bundled checkpoint's oasis.train dataset_seeds
# Loose quantiles, so a few episodes are enough: 0.9 needs 9 right frames (0.995 would need 199).
LOOSE = ("--slow-quantile", "0.5", "--hold-quantile", "0.9", "--jump-quantile", "0.9")


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five expert episodes on scene seeds 999,997 on: the first ones unseen by the bundled checkpoint, the last
    ones among the seeds it trained on."""
    out = tmp_path_factory.mktemp("calibrate") / "held-demos"
    robot = MockRobot(RobotConfig.from_yaml(REPO / "configs/robot/mock.yaml"), seed=0)
    record_episodes(robot, 5, out, seed=999_997, progress=False)
    return out


def _episode_seeds(root: Path) -> dict[int, int]:
    return {int(e["episode_index"]): int(e["seed"]) for e in DemonstrationDataset(root, load_images=False).episodes}


def _data_section(path: Path) -> bytes:
    raw = path.read_bytes()
    (length,) = struct.unpack("<Q", raw[:8])
    return raw[8 + length :]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture()
def bundled(tmp_path: Path) -> Path:
    return Path(shutil.copy(BUNDLED_CHECKPOINT, tmp_path / "oasis-tiny-mock.safetensors"))


def test_calibrate_monitor_stores_thresholds_that_inspect_and_the_policy_show(
    demos: Path, bundled: Path, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    seeds = _episode_seeds(demos)
    held_out = sorted(i for i, s in seeds.items() if not TRAINED_SEEDS[0] <= s <= TRAINED_SEEDS[1])
    assert held_out and len(held_out) < len(seeds)  # the fixture holds both kinds
    out = tmp_path / "calibrated.safetensors"
    before = _sha(bundled)
    args = ["calibrate-monitor", str(bundled), "--dataset", str(demos), "--out", str(out), "--device", "cpu", *LOOSE]
    assert ckpt_main(args) == 0
    printed = capsys.readouterr().out
    assert f"held-out episodes {held_out[0]}-{held_out[-1]} of held-demos" in printed
    assert "slow_above" in printed and "wrote" in printed

    monitor = load_checkpoint(out).monitor
    frames = sum(int((DemonstrationDataset(demos, load_images=False).episode_index == i).sum()) for i in held_out)
    assert monitor["signal"] == "position_mean_m" and monitor["episodes"] == held_out
    assert monitor["dataset"] == "held-demos" and monitor["frames"] == frames
    assert minimum_frames(0.9) <= monitor["frames_right"] <= frames
    assert 0.0 < monitor["slow_above"] <= monitor["hold_above"]
    assert (monitor["slow_quantile"], monitor["hold_quantile"], monitor["right_within_m"]) == (0.5, 0.9, 0.02)
    assert monitor["jump_quantile"] == 0.9 and 0.0 < monitor["jump_above"]
    compared = frames - len(held_out)  # an episode's first frame has no previous one to jump from
    assert f"of the jumps from the previous frame's chunk, {compared} frames" in printed

    # Only the header changed: every tensor byte is the same, the file's hash is not; the source is untouched.
    assert _data_section(out) == _data_section(bundled) and _sha(bundled) == before != _sha(out)
    a, b = safetensors.torch.load_file(bundled), safetensors.torch.load_file(out)
    assert a.keys() == b.keys() and all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)

    assert ckpt_main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"monitor      position_mean_m: slow above {monitor['slow_above']:.4g}" in text
    assert f"jump above {monitor['jump_above']:.4g} (quantile 0.9 of all frames)" in text
    assert f"dataset held-demos, episodes {held_out[0]}-{held_out[-1]}" in text
    assert ckpt_main(["inspect", str(tiny_checkpoint), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["monitor"] == {}
    assert ckpt_main(["inspect", str(tiny_checkpoint)]) == 0
    assert "monitor      not calibrated" in capsys.readouterr().out

    assert Policy.from_checkpoint(out, device="cpu").metadata.monitor == monitor
    # The source keeps its own calibration (the bundled checkpoint ships with one); an uncalibrated one loads as it was.
    assert Policy.from_checkpoint(bundled, device="cpu").metadata.monitor == load_checkpoint(BUNDLED_CHECKPOINT).monitor
    assert Policy.from_checkpoint(tiny_checkpoint, device="cpu").metadata.monitor == {}


def test_calibrate_monitor_in_place_with_explicit_episodes(
    demos: Path, bundled: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _data_section(bundled)
    args = ["calibrate-monitor", str(bundled), "--dataset", str(demos), "--episodes", "0-1,4", "--device", "cpu"]
    assert ckpt_main([*args, *LOOSE]) == 0
    captured = capsys.readouterr()
    assert "episodes 0-1,4 of held-demos (--episodes)" in captured.out
    assert "warning: episodes 4 have scene seeds the checkpoint trained on" in captured.err  # seed 1,000,001
    assert load_checkpoint(bundled).monitor["episodes"] == [0, 1, 4]
    assert _data_section(bundled) == data
    assert [p.name for p in bundled.parent.iterdir()] == [bundled.name]  # no partial file left beside it


def test_too_few_right_frames_is_refused_and_leaves_the_file(
    demos: Path, bundled: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _sha(bundled)
    args = ["calibrate-monitor", str(bundled), "--dataset", str(demos), "--right-within-m", "1e-6", "--device", "cpu"]
    assert ckpt_main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("oasis-ckpt calibrate-monitor: error: only 0 of ") and err.count("\n") == 1
    assert "were right within 1e-06 m; the 0.995 quantile needs at least 199" in err
    assert _sha(bundled) == before


def test_a_malformed_monitor_is_refused_naming_the_field(tiny_checkpoint: Path, tmp_path: Path) -> None:
    assert load_checkpoint(tiny_checkpoint).monitor == {}
    good = {
        "signal": "position_mean_m",
        "slow_above": 0.01,
        "hold_above": 0.02,
        "slow_quantile": 0.95,
        "hold_quantile": 0.995,
        "right_within_m": 0.02,
        "frames": 10,
        "frames_right": 9,
        "episodes": [0, 1],
        "dataset": "demos",
    }
    tensors = safetensors.torch.load_file(tiny_checkpoint)
    metadata = read_header(tiny_checkpoint).metadata

    def with_monitor(text: str) -> Path:
        path = tmp_path / "bad.safetensors"
        safetensors.torch.save_file(tensors, path, metadata={**metadata, "oasis.monitor": text})
        return path

    cases = {
        "not json": r"metadata field 'oasis.monitor' is not valid JSON",
        json.dumps({**good, "slow_above": 0.05}): r"oasis.monitor.slow_above 0.05 must not exceed .*hold_above 0.02",
        json.dumps({**good, "hold_above": "high"}): r"oasis.monitor.hold_above must be a number",
        json.dumps({**good, "signal": "vibes"}): r"oasis.monitor.signal must be one of \['position_mean_m'\]",
        json.dumps({**good, "frames_right": 11}): r"oasis.monitor.frames_right 11 exceeds oasis.monitor.frames",
        json.dumps({**good, "dataset": "/home/me/demos"}): r"oasis.monitor.dataset must be a dataset directory's name",
    }
    for text, message in cases.items():
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(with_monitor(text))
    assert load_checkpoint(with_monitor(json.dumps(good))).monitor == good

    # write_monitor validates before it writes: the file keeps its bytes.
    before = _sha(tiny_checkpoint)
    with pytest.raises(CheckpointError, match=r"oasis.monitor.episodes must be a list"):
        write_monitor(tiny_checkpoint, {**good, "episodes": "all"})
    assert _sha(tiny_checkpoint) == before


@pytest.mark.parametrize(("frame", "source"), [("base", "action"), ("ee", "state")])
def test_demonstrated_targets_are_the_poses_one_to_eight_ticks_on(demos: Path, frame: str, source: str) -> None:
    data = DemonstrationDataset(demos, action_frame=frame, pose_source=source, load_images=False)
    rows = np.flatnonzero(data.episode_index == 0)
    got = demonstrated_positions(data, rows, frame)
    poses = data.commanded if source == "action" else data.states
    last = rows[-1]
    for t in (rows[0], rows[0] + 3, last - 3, last):
        # step h (1..8) is the state h ticks on, or the command of tick t + h - 1; clamped at the episode's end
        ticks = [min(t + h - (source == "action"), last) for h in range(1, 9)]
        assert np.allclose(got[t - rows[0]], poses[ticks, :3], atol=1e-5), (t, frame, source)


def test_a_frames_jump_is_from_the_previous_frame_of_its_own_episode() -> None:
    steps = np.arange(1, 9, dtype=np.float64)[:, None] * np.array([0.01, 0.0, 0.0])  # (8, 3): 1 cm a step along x
    targets = np.stack([steps, steps + [0.01, 0, 0], steps + [0.05, 0, 0], steps])
    jumps = chunk_jumps(targets, episode=np.array([0, 0, 0, 1]), frame=np.array([0, 1, 2, 0]))
    # Frame 1 is frame 0's plan one step on (no jump); frame 2 lies 3 cm past its; frame 3 starts an episode.
    np.testing.assert_allclose(jumps[1:3], [0.0, 0.03], atol=1e-12)
    assert np.isnan(jumps[0]) and np.isnan(jumps[3])


def test_conformal_quantile_is_the_corrected_rank() -> None:
    scores = np.arange(1.0, 20.0)[::-1]  # 19 scores, shuffled order must not matter
    assert conformal_quantile(scores, 0.95) == 19.0  # ceil(20 * 0.95) = 19th smallest
    assert conformal_quantile(np.arange(1.0, 100.0), 0.9) == 90.0  # ceil(100 * 0.9) = 90
    assert minimum_frames(0.95) == 19 and minimum_frames(0.995) == 199
    with pytest.raises(ValueError, match="needs at least 19 scores, got 18"):
        conformal_quantile(np.arange(18.0), 0.95)


def test_held_out_episodes_by_seed_and_its_refusals() -> None:
    episodes = [{"episode_index": i, "seed": s} for i, s in enumerate([5, 1_000_000, 7])]
    train = {"dataset_seeds": list(TRAINED_SEEDS)}
    chosen, note = held_out_episodes(episodes, train, None, "/x/demos")
    assert chosen == [0, 2] and "outside the training's 1000000..1000999" in note
    with pytest.raises(ValueError, match="records no dataset_seeds, .*pass --episodes"):
        held_out_episodes(episodes, {"kind": "random-init"}, None, "demos")
    with pytest.raises(ValueError, match="every episode's scene seed is one the checkpoint trained on"):
        held_out_episodes(episodes[1:2], train, None, "demos")
    with pytest.raises(ValueError, match="record no scene seed"):
        held_out_episodes([{"episode_index": 0, "seed": None}], train, None, "demos")
    with pytest.raises(ValueError, match="does not have: 3-4"):
        held_out_episodes(episodes, train, [0, 3, 4], "demos")
    assert held_out_episodes(episodes, {}, [2, 0], "demos")[0] == [0, 2]
    assert parse_episodes("0-2,5, 7") == [0, 1, 2, 5, 7]
    with pytest.raises(ValueError, match="indices and ranges"):
        parse_episodes("first")


def test_the_bundled_checkpoint_ships_calibrated_as_docs_training_md_says() -> None:
    monitor = load_checkpoint(BUNDLED_CHECKPOINT).monitor
    assert (monitor["dataset"], monitor["episodes"], monitor["frames"]) == ("held-out-2000000", list(range(100)), 3835)
    assert (monitor["slow_quantile"], monitor["hold_quantile"], monitor["jump_quantile"]) == (0.95, 0.995, 0.999)
    assert (monitor["slow_above"], monitor["hold_above"], monitor["jump_above"]) == pytest.approx(
        (0.0211, 0.0336, 0.0473), abs=1e-4
    )


def test_a_calibrated_checkpoint_turns_the_default_robot_configs_monitor_on(
    demos: Path, bundled: Path, served: Any
) -> None:
    """Calibrate, serve, run the mock with its default config: the hello carries the thresholds and the robot
    takes them (the default configs say `calibrated`)."""
    assert ckpt_main(["calibrate-monitor", str(bundled), "--dataset", str(demos), "--device", "cpu", *LOOSE]) == 0
    stored = load_checkpoint(bundled).monitor
    with served(bundled) as running:
        with websockets.sync.client.connect(running.stream_url, open_timeout=30) as ws:
            hello = wire.decode_server_message(ws.recv(timeout=30))
        assert isinstance(hello, wire.ServerHello)
        keys = ("signal", "slow_above", "hold_above", "jump_above")
        assert hello.model["monitor"] == {k: stored[k] for k in keys}
        run = subprocess.run(
            [str(Path(sys.executable).with_name("oasis-robot")), "run", "--server", f"ws://127.0.0.1:{running.port}"]
            + ["--robot", "mock", "--max-steps", "10"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
            stdin=subprocess.DEVNULL,
        )
    assert run.returncode == 0, run.stderr
    on = [line for line in run.stderr.splitlines() if "monitor: on:" in line]
    slow, hold = stored["slow_above"] * 100, stored["hold_above"] * 100
    assert len(on) == 1 and f"{slow:.1f} cm" in on[0] and f"{hold:.1f} cm" in on[0], run.stderr
    assert "checkpoint's calibration" in on[0]
    assert f"hold on a chunk that jumps {stored['jump_above'] * 100:.1f} cm" in on[0]
