"""``oasis-robot run --record DIR`` against the real server (the bundled checkpoint) on the mock: every tick in a
LeRobot v3 dataset with the chunk behind it, the session report and ``oasis-robot report``, ``oasis-train``
fine-tuning on the recording, and the real ``lerobot`` package loading it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_robot_cli import address, assert_clean_error, fields, run_cli, summary_lines

from oasis_client import se3
from oasis_client.lerobot_writer import encode_png
from oasis_client.robots.base import RobotConfig
from oasis_client.session_report import wilson_interval
from oasis_server.checkpoint.header import file_sha256

REPO = Path(__file__).resolve().parents[2]
BUNDLED = REPO / "oasis_server" / "assets" / "oasis-tiny-mock.safetensors"
MOCK = RobotConfig.from_yaml(REPO / "configs" / "robot" / "mock.yaml")
EPISODES = 3
MOCK_CHUNK = 8  # the bundled checkpoint's chunk
HORIZON_MS = 1000 * MOCK_CHUNK / MOCK.control_hz  # a chunk's last step is this long after its frame
LEROBOT_LOAD = """
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/rollouts", root=sys.argv[1])
item = ds[5]
print(json.dumps({
    "episodes": ds.num_episodes, "frames": ds.num_frames, "fps": ds.fps,
    "shapes": {k: list(v.shape) for k, v in item.items() if hasattr(v, "shape")},
    "task": item["task"], "hold_reason": item["rollout.hold_reason"],
}))
"""


@pytest.fixture(scope="module")
def recorded(served: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    root = tmp_path_factory.mktemp("rollouts") / "session"
    with served(None, "--rate-hz", "10") as server:  # the bundled checkpoint: it does the mock's tasks
        result = run_cli(
            "run", "--server", address(server), "--robot", "mock", "--episodes", str(EPISODES), "--record", str(root)
        )
    assert result.returncode == 0, result.stderr
    return root, result


def data_rows(root: Path) -> dict[str, Any]:
    return pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()


def test_every_tick_is_recorded_with_the_command_and_the_chunk_behind_it(recorded: Any) -> None:
    root, result = recorded
    lines = summary_lines(result.stdout)
    assert len(lines) == EPISODES
    steps = [int(fields(line)["steps"]) for line in lines]
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (EPISODES, sum(steps), 10)
    recording = info["oasis"]["recording"]
    assert recording["model"]["sha256"] == file_sha256(BUNDLED) and recording["source"] == "oasis-robot run"
    assert recording["robot_config"]["safety"]["max_step_translation_m"] == MOCK.safety.max_step_translation_m
    assert f"recorded {EPISODES} episodes ({sum(steps)} frames) to {root}" in result.stdout

    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for line, episode in zip(lines, episodes):
        labels = fields(line)
        assert episode["success"] == (labels["success"] == "yes") and episode["stopped"] == labels["stopped"]
        assert (episode["length"], episode["holds"]) == (int(labels["steps"]), int(labels["holds"]))

    data = data_rows(root)
    columns = {k: np.asarray(v) for k, v in data.items() if not k.startswith("observation.images")}
    for episode in episodes:
        rows = np.flatnonzero(columns["episode_index"] == episode["episode_index"])
        commanded = columns["rollout.commanded"][rows].astype(bool)
        assert commanded.sum() > len(rows) // 3  # the bundled checkpoint drives the arm
        seqs = columns["rollout.chunk_seq"][rows]
        assert np.all(np.diff(seqs[commanded]) >= 0)  # a command comes from the newest chunk, never an older one
        assert np.all(seqs[~commanded] == -1) and np.all(seqs[commanded] >= 0)
        reasons = columns["rollout.hold_reason"][rows]
        assert all(reasons[~commanded]) and not any(reasons[commanded])
        assert reasons[0] == "waiting for the first chunk"
        times = columns["rollout.time_s"][rows]
        assert times[0] == 0 and np.all(np.diff(times) > 0)
        assert np.median(np.diff(times)) == pytest.approx(0.1, abs=0.01)  # control_hz 10
        for i in rows:
            state, action = columns["observation.state"][i], columns["action"][i]
            if not columns["rollout.commanded"][i]:
                assert np.allclose(action, state, atol=1e-5)  # a hold keeps the arm where it is
                assert np.all(np.isnan(columns["rollout.chunk_targets"][i]))
                continue
            targets = columns["rollout.chunk_targets"][i]
            step = columns["rollout.chunk_step"][i]
            assert 0 <= step < MOCK_CHUNK and np.all(np.isfinite(targets)) and targets.shape == (MOCK_CHUNK, 7)
            assert columns["rollout.chunk_actions"][i].shape == (MOCK_CHUNK, 7)
            assert np.all(np.isfinite(columns["rollout.chunk_trajectory"][i]))
            # The command is the chunk's target at that step, clamped to the per-tick limit from where the arm is.
            assert np.linalg.norm(action[:3] - state[:3]) <= MOCK.safety.max_step_translation_m + 1e-4
            latency, age = columns["rollout.latency_ms"][i], columns["rollout.chunk_age_ms"][i]
            assert 0 < latency <= age <= HORIZON_MS + 100
            assert np.isfinite(columns["rollout.consistency"][i][0])  # the bundled checkpoint has an extrinsic
        assert episode["tasks"] == [lines[episode["episode_index"]].split("instruction=")[1].strip("'")]

    # The images are the ticks' own renders, bit-exact (PNG).
    first = data["observation.images.cam_high"][0]["bytes"]
    assert first.startswith(b"\x89PNG") and len(first) > 1000
    assert encode_png(np.zeros((112, 112, 3), np.uint8)) != first


def test_the_session_report_gives_the_runs_figures_and_oasis_robot_report_rewrites_it(recorded: Any) -> None:
    root, result = recorded
    lines = summary_lines(result.stdout)
    successes = sum(fields(line)["success"] == "yes" for line in lines)
    report = json.loads((root / "report.json").read_text())
    assert report["episodes"] == EPISODES and report["unlabelled"] == 0
    overall = report["success"][-1]
    assert overall["instruction"] == "all" and (overall["successes"], overall["episodes"]) == (successes, EPISODES)
    assert overall["interval"] == pytest.approx(list(wilson_interval(successes, EPISODES)))
    assert sum(row["episodes"] for row in report["success"][:-1]) == EPISODES
    assert sum(h["holds"] for h in report["holds"].values()) == sum(int(fields(line)["holds"]) for line in lines)
    assert report["holds"]["waiting for the first chunk"]["holds"] == 0  # not a stop: the arm had not moved
    data = data_rows(root)
    commanded = sum(data["rollout.commanded"])
    assert report["chunk_age_ms"]["count"] == commanded
    assert report["tick_jitter_ms"]["count"] == sum(int(fields(line)["steps"]) - 1 for line in lines)
    assert 0 < report["latency_ms"]["p50"] <= report["latency_ms"]["p99"] <= report["latency_ms"]["max"]
    assert report["recording"]["model"]["sha256"] == file_sha256(BUNDLED)
    assert "session report:" in result.stdout and f"report: {root / 'report.html'}" in result.stdout

    page = (root / "report.html").read_text()
    assert page.count("<svg") == EPISODES + 2 and file_sha256(BUNDLED) in page  # a path per episode, 2 histograms
    assert "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")  # self-contained: nothing fetched

    before = (root / "report.json").read_text()
    (root / "report.json").unlink()
    again = run_cli("report", str(root))
    assert again.returncode == 0, again.stderr
    assert (root / "report.json").read_text() == before and "session report:" in again.stdout


def test_report_refuses_what_is_not_a_recorded_session_naming_it(tmp_path: Path) -> None:
    assert_clean_error(run_cli("report", str(tmp_path / "nowhere")), r"no meta/info.json: not a recorded session")
    demos = tmp_path / "demos"
    recorded = run_cli("record", "--expert", "--out", str(demos), "--episodes", "1", "-q")
    assert recorded.returncode == 0, recorded.stderr
    assert_clean_error(run_cli("report", str(demos)), r"a demonstration dataset, not a recorded rollout")


def test_a_recording_directory_that_is_not_empty_is_refused_before_the_robot_moves(
    standin_server: Any, tmp_path: Path
) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with standin_server() as server:
        result = run_cli("run", "--server", address(server), "--robot", "mock", "--record", str(tmp_path))
    assert_clean_error(result, r"--record .* is not empty: choose a new directory")
    assert (tmp_path / "notes.txt").read_text() == "keep me" and "episode 1" not in result.stdout


def test_oasis_train_fine_tunes_on_the_recording_and_the_result_serves(recorded: Any, tmp_path: Path) -> None:
    from oasis_server.checkpoint.format import load_checkpoint
    from oasis_server.policy import Observation, Policy

    root, result = recorded
    out = tmp_path / "tuned.safetensors"
    train = Path(sys.executable).with_name("oasis-train")
    args = ["--dataset", str(root), "--init", str(BUNDLED), "--out", str(out), "--steps", "2", "--batch-size", "4"]
    done = subprocess.run([str(train), *args, "--quiet"], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert done.returncode == 0, done.stderr
    tuned, bundled = load_checkpoint(out), load_checkpoint(BUNDLED)
    # A trained checkpoint keeps the frame and the scale its heads answer in (a few episodes' quantiles would not).
    assert tuned.action_space == bundled.action_space and tuned.action_space["frame"] == "base"
    assert tuned.normalization.to_json() == bundled.normalization.to_json()
    provenance = tuned.train
    successful = [line for line in summary_lines(result.stdout) if fields(line)["success"] == "yes"]
    assert provenance["episodes"] == "successful" and provenance["dataset_episodes"] == len(successful)
    assert provenance["dataset_frames"] == sum(int(fields(line)["steps"]) for line in successful)
    other_frame = subprocess.run(
        [str(train), *args, "--action-frame", "ee"], capture_output=True, text=True, timeout=600, cwd=REPO
    )
    assert other_frame.returncode == 2 and "was trained to answer in the 'base' frame" in other_frame.stderr
    policy = Policy.from_checkpoint(out, device="cpu")
    images = {c: np.zeros((112, 112, 3), np.uint8) for c in policy.config.cameras}
    state = np.r_[se3.matrix_to_pose(se3.pose_to_matrix(np.asarray(MOCK.home))), 0.0].astype(np.float32)
    (answer,) = policy.infer([Observation(images, state, "push the red block to the left")])
    assert np.all(np.isfinite(answer.targets))


def test_the_real_lerobot_package_loads_the_recording(recorded: Any) -> None:
    python = os.environ.get("OASIS_LEROBOT_PYTHON")
    if not python:
        pytest.skip("OASIS_LEROBOT_PYTHON is unset: `make test` creates .venv-lerobot with lerobot==0.4.0")
    root, _ = recorded
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}  # a local dataset: nothing fetched
    done = subprocess.run([python, "-c", LEROBOT_LOAD, str(root)], capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    info = json.loads((root / "meta/info.json").read_text())
    assert (loaded["episodes"], loaded["frames"], loaded["fps"]) == (EPISODES, info["total_frames"], 10)
    assert loaded["shapes"]["observation.images.cam_high"] == [3, 112, 112]
    assert loaded["shapes"]["rollout.chunk_targets"] == [MOCK_CHUNK, 7] and loaded["shapes"]["action"] == [7]
    assert loaded["task"] and isinstance(loaded["hold_reason"], str)
