"""Rerun visualisation: recordings are written by the real SDK and read back with Rerun's own RrdReader."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import free_port
from rerun.chunk import LazyChunkStream, RrdReader

from oasis_client.se3 import so3_exp
from oasis_client.viz import (
    ExecutionViz,
    RerunSink,
    add_rerun_argument,
    import_rerun,
    new_recording_id,
    parse_rerun_spec,
)
from oasis_server.viz import InferenceViz, encode_jpeg, jpeg_size

TIMING = {"queue_ms": 0.4, "preprocess_ms": 1.5, "model_ms": 21.0, "postprocess_ms": 0.2, "server_ms": 23.1}


# ---------------------------------------------------------------- reading .rrd back


def _reader(path: Path) -> RrdReader:
    with warnings.catch_warnings():
        # Files written by the `rerun --save` recorder have no footer; stream() reads them all the same.
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return RrdReader(path)


def _stream(path: Path) -> LazyChunkStream:
    return _reader(path).stream()


def recording_ids(path: Path) -> list[str]:
    return [r.recording_id for r in _reader(path).recordings()]


def entity_paths(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in _stream(path)}


def rows(path: Path, entity: str, column: str, index: str = "step", static: bool = False) -> dict[Any, Any]:
    """{index value: cell} for one entity's column, merged over chunks (static data: {None: cell})."""
    out: dict[Any, Any] = {}
    for chunk in _stream(path).filter(content=entity, is_static=static):
        batch = chunk.to_record_batch()
        if chunk.entity_path != entity or column not in batch.schema.names:
            continue
        keys = [None] * batch.num_rows if static else batch.column(index).to_pylist()
        out.update(zip(keys, batch.column(column).to_pylist()))
    return dict(sorted(out.items(), key=lambda kv: (kv[0] is None, kv[0])))


# ---------------------------------------------------------------- payloads


def camera(width: int = 224, height: int = 224) -> dict[str, Any]:
    base_from_camera = np.eye(4)
    base_from_camera[:3, :3] = so3_exp(np.array([2.0, 0.3, -0.4]))
    base_from_camera[:3, 3] = [0.8, -0.1, 0.6]
    K = np.array([[210.0, 0.0, 112.0], [0.0, 205.0, 110.0], [0.0, 0.0, 1.0]])
    return {"name": "front", "K": K, "width": width, "height": height, "base_from_camera": base_from_camera}


def frame(rng: np.random.Generator, front_size: int = 224) -> dict[str, Any]:
    trajectory = np.concatenate([rng.uniform(-0.3, 0.3, (8, 3)) + [0, 0, 0.8], rng.uniform(-2.5, 2.5, (8, 3))], 1)
    targets = np.concatenate([rng.uniform(-0.5, 0.5, (8, 6)), (rng.uniform(size=(8, 1)) > 0.5)], 1)
    # A smooth image survives JPEG closely, so colour order can be checked after the round trip.
    yy, xx = np.mgrid[0:front_size, 0:front_size] * 255 // front_size
    front = np.stack([xx, yy, np.full_like(xx, rng.integers(0, 256))], axis=-1).astype(np.uint8)
    return {
        "images": {
            "front": front,
            "wrist": encode_jpeg(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)),
        },
        "trajectory": trajectory.astype(np.float32),
        "targets": targets.astype(np.float32),
        "state": rng.uniform(-1, 1, 7).astype(np.float32),
    }


def log_frames(viz: InferenceViz, frames: list[dict[str, Any]], cam: dict[str, Any]) -> None:
    for step, f in enumerate(frames):
        assert viz.log(step, 100.0 + 0.05 * step, f["images"], cam, f["trajectory"], f["targets"], f["state"], TIMING)


def as_array(cells: dict[Any, Any]) -> dict[Any, np.ndarray]:
    return {k: np.asarray(v, dtype=np.float64) for k, v in cells.items()}


# ---------------------------------------------------------------- the --rerun spec


def test_parse_rerun_spec_accepts_every_mode(tmp_path: Path) -> None:
    assert parse_rerun_spec(None) == RerunSink()
    assert not parse_rerun_spec("off").enabled
    assert parse_rerun_spec(["serve"]).mode == "serve"
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert parse_rerun_spec(["connect", url]) == RerunSink(mode="connect", target=url)
    target = tmp_path / "run.rrd"
    assert parse_rerun_spec(f"save {target}") == RerunSink(mode="save", target=str(target))

    parser = argparse.ArgumentParser()
    add_rerun_argument(parser)
    assert parse_rerun_spec(parser.parse_args([]).rerun) == RerunSink()
    assert parse_rerun_spec(parser.parse_args(["--rerun", "save", str(target)]).rerun).target == str(target)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("show", "unknown mode 'show'"),
        ("serve 9876", "--rerun serve takes no argument"),
        ("connect", "--rerun connect needs exactly one URL"),
        ("connect http://127.0.0.1:9876/proxy", "is not a Rerun gRPC URL"),
        ("connect rerun+http://127.0.0.1:9876", "is not a Rerun gRPC URL"),
        ("save", "--rerun save needs exactly one file name"),
        ("save run.mp4", "must end in .rrd"),
        ("save no_such_dir/run.rrd", "does not exist"),
    ],
)
def test_parse_rerun_spec_errors_name_the_problem(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace(".", r"\.").replace("+", r"\+")):
        parse_rerun_spec(spec)


def test_off_sink_is_refused_so_off_costs_nothing() -> None:
    with pytest.raises(ValueError, match="sink is 'off'"):
        InferenceViz(RerunSink(), new_recording_id())


def test_missing_rerun_sdk_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    with pytest.raises(ImportError, match=r"pip install 'oasis-client\[rerun\]'"):
        import_rerun()


def test_jpeg_size_reads_the_header_of_non_square_frames() -> None:
    assert jpeg_size(encode_jpeg(np.zeros((120, 160, 3), np.uint8))) == (160, 120)
    assert jpeg_size(b"not a jpeg at all") is None


# ---------------------------------------------------------------- server side


def test_inference_viz_records_what_it_was_given(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [frame(rng, front_size=448) for _ in range(4)]
    cam = camera()  # K at 224x224 while the frames come at 448x448
    path = tmp_path / "server.rrd"
    recording_id = new_recording_id()
    with InferenceViz(parse_rerun_spec(["save", str(path)]), recording_id) as viz:
        log_frames(viz, frames, cam)
    assert (viz.dropped, viz.errors) == (0, 0)

    assert recording_ids(path) == [recording_id]
    assert _reader(path).blueprints(), "the default blueprint must be in the file"
    expected = {
        "/world",
        "/world/camera",
        "/world/camera/image",
        "/cameras/wrist",
        "/world/camera/pred/path",
        "/world/camera/pred/waypoints",
        "/world/camera/pred/axes",
        "/world/targets/path",
        "/world/targets/axes",
        "/world/ee",
        "/state/gripper",
        "/viz/dropped",
        "/timing",
    }
    assert expected <= entity_paths(path)

    steps = range(len(frames))
    strips = rows(path, "/world/camera/pred/path", "LineStrips3D:strips")
    assert list(strips) == list(steps)
    for step, f in enumerate(frames):
        np.testing.assert_allclose(np.asarray(strips[step][0]), f["trajectory"][:, :3], atol=1e-6)
        vectors = np.asarray(rows(path, "/world/camera/pred/axes", "Arrows3D:vectors")[step]).reshape(8, 3, 3)
        axes = np.swapaxes(so3_exp(f["trajectory"][:, 3:].astype(np.float64)), 1, 2)  # rows = the frame's x, y, z
        np.testing.assert_allclose(vectors / np.linalg.norm(vectors, axis=-1, keepdims=True), axes, atol=1e-6)
        targets = np.asarray(rows(path, "/world/targets/path", "LineStrips3D:strips")[step][0])
        np.testing.assert_allclose(targets, f["targets"][:, :3], atol=1e-6)
        (ee,) = rows(path, "/world/ee", "Transform3D:translation")[step]
        np.testing.assert_allclose(ee, f["state"][:3], atol=1e-6)

    assert rows(path, "/timing", "SeriesLines:names", static=True) == {None: list(TIMING)}
    assert rows(path, "/timing", "Scalars:scalars") == {s: pytest.approx(list(TIMING.values())) for s in steps}
    capture = rows(path, "/state/gripper", "capture_time", index="step")
    assert [c.total_seconds() for c in capture.values()] == pytest.approx([100.0 + 0.05 * s for s in steps])

    # Rerun stores 3x3 matrices column-major.
    (translation,) = as_array(rows(path, "/world/camera", "Transform3D:translation", static=True)).values()
    (rotation,) = as_array(rows(path, "/world/camera", "Transform3D:mat3x3", static=True)).values()
    np.testing.assert_allclose(translation, [cam["base_from_camera"][:3, 3]], atol=1e-6)
    np.testing.assert_allclose(rotation.reshape(3, 3).T, cam["base_from_camera"][:3, :3], atol=1e-6)
    (K,) = as_array(rows(path, "/world/camera/image", "Pinhole:image_from_camera", static=True)).values()
    # The pinhole follows the frames' resolution: K given at 224x224, frames at 448x448.
    np.testing.assert_allclose(K.reshape(3, 3).T, np.diag([2.0, 2.0, 1.0]) @ cam["K"], atol=1e-4)
    (resolution,) = rows(path, "/world/camera/image", "Pinhole:resolution", static=True).values()
    assert resolution == [[448.0, 448.0]]

    (blob,) = rows(path, "/world/camera/image", "EncodedImage:blob")[0]
    decoded = cv2.imdecode(np.asarray(blob, dtype=np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (448, 448, 3)
    error = np.abs(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB).astype(int) - frames[0]["images"]["front"]).mean()
    assert error < 3, f"the logged image differs from the frame by {error:.1f} grey levels (colour order?)"
    (wrist,) = rows(path, "/cameras/wrist", "EncodedImage:blob")[0]
    assert bytes(wrist) == frames[0]["images"]["wrist"], "JPEG frames must be logged as they came"


class BlockingInferenceViz(InferenceViz):
    """An InferenceViz whose worker waits on ``release`` inside each entry, so the queue fills deterministically."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        super().__init__(*args, **kwargs)

    def _write_step(self, *args: Any) -> None:
        self.entered.set()
        assert self.release.wait(timeout=30), "test never released the worker"
        super()._write_step(*args)


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    frames = [frame(rng) for _ in range(6)]
    cam = camera()
    path = tmp_path / "drops.rrd"
    viz = BlockingInferenceViz(RerunSink(mode="save", target=str(path)), new_recording_id(), queue_size=2)
    try:
        f = frames[0]
        assert viz.log(0, 0.0, f["images"], cam, f["trajectory"], f["targets"], f["state"], TIMING)
        assert viz.entered.wait(timeout=10), "worker never picked up the first entry"
        accepted = []
        for step, f in enumerate(frames[1:], start=1):
            # A log() that waited for room would sit here until the worker's 30 s release timeout.
            enqueued = viz.log(step, step * 0.05, f["images"], cam, f["trajectory"], f["targets"], f["state"], TIMING)
            accepted.append(enqueued)
        assert accepted == [True, True, False, False, False]
        assert viz.dropped == 3
    finally:
        viz.release.set()
        viz.close()
    assert list(rows(path, "/world/camera/pred/path", "LineStrips3D:strips")) == [0, 1, 2]
    assert rows(path, "/viz/dropped", "Scalars:scalars")[2] == [3.0]


def test_a_bad_entry_is_counted_and_logging_goes_on(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    good, bad = frame(rng), frame(rng)
    path = tmp_path / "errors.rrd"
    with InferenceViz(RerunSink(mode="save", target=str(path)), new_recording_id()) as viz:
        broken = camera() | {"K": np.eye(2)}
        assert viz.log(0, 0.0, bad["images"], broken, bad["trajectory"], bad["targets"], bad["state"], TIMING)
        assert viz.log(1, 0.1, good["images"], camera(), good["trajectory"], good["targets"], good["state"], TIMING)
        # No calibration at all is not an error: the trajectory is still drawn, without a pinhole.
        assert viz.log(2, 0.2, good["images"], None, good["trajectory"], good["targets"], good["state"], TIMING)
    assert viz.errors == 1
    assert list(rows(path, "/world/camera/pred/path", "LineStrips3D:strips")) == [1, 2]


# ---------------------------------------------------------------- robot side


def executed_poses(n: int) -> list[np.ndarray]:
    poses = []
    for k in range(n):
        pose = np.eye(4)
        pose[:3, :3] = so3_exp(np.array([0.0, 0.0, 0.1 * k]))
        pose[:3, 3] = [0.4 + 0.01 * k, -0.02 * k, 0.3]
        poses.append(pose)
    return poses


def test_execution_viz_records_path_holds_and_safety_events(tmp_path: Path) -> None:
    path = tmp_path / "robot.rrd"
    poses = executed_poses(6)
    with ExecutionViz(RerunSink(mode="save", target=str(path)), "shared-id") as viz:
        for tick, pose in enumerate(poses):
            assert viz.log_executed(tick, 5.0 + tick / 20, pose, gripper=float(tick > 3), commanded=pose)
        assert viz.log_hold(6, 5.3, "no fresh chunk within 0.5 s")
        assert viz.log_safety(7, 5.35, "step clamped to 0.02 m")
    assert (viz.dropped, viz.errors) == (0, 0)
    assert recording_ids(path) == ["shared-id"]

    translations = as_array(rows(path, "/world/executed/ee", "Transform3D:translation", index="tick"))
    assert list(translations) == list(range(6))
    for tick, pose in enumerate(poses):
        np.testing.assert_allclose(translations[tick], [pose[:3, 3]], atol=1e-6)
    (last_strip,) = rows(path, "/world/executed/path", "LineStrips3D:strips", index="tick")[5]
    np.testing.assert_allclose(np.asarray(last_strip), [p[:3, 3] for p in poses], atol=1e-6)
    gripper = rows(path, "/executed/gripper", "Scalars:scalars", index="tick")
    assert gripper == {k: [float(k > 3)] for k in range(6)}

    assert rows(path, "/events/hold", "TextLog:text", index="tick") == {6: ["hold: no fresh chunk within 0.5 s"]}
    assert rows(path, "/events/hold", "TextLog:level", index="tick") == {6: ["WARN"]}
    assert rows(path, "/events/safety", "TextLog:text", index="tick") == {7: ["step clamped to 0.02 m"]}


# ---------------------------------------------------------------- both sides into one recorder


def _watch_for_line(proc: subprocess.Popen[str], needle: str) -> threading.Event:
    """An event set once ``proc`` writes ``needle`` to stderr; the thread keeps draining so the pipe never fills."""
    seen = threading.Event()

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if needle in line:
                seen.set()

    threading.Thread(target=drain, daemon=True).start()
    return seen


def _wait_recorded(path: Path, entities: set[str], recorder: subprocess.Popen[str], deadline_s: float) -> None:
    """Polls the recorder's file until ``entities`` are in it: a flushed sender says nothing of the file's writes."""
    deadline = time.monotonic() + deadline_s
    while True:
        try:
            if entities <= entity_paths(path):
                return
        except (OSError, ValueError, RuntimeError):
            pass  # the file does not exist yet, or its last message is half-written
        assert time.monotonic() < deadline, f"{sorted(entities)} not in {path.name} after {deadline_s} s"
        # The poll interval doubles as a check that the recorder is still alive.
        with contextlib.suppress(subprocess.TimeoutExpired):
            recorder.wait(timeout=0.05)
        assert recorder.poll() is None, "the rerun recorder exited before writing everything"


def test_server_and_robot_log_into_one_recording_over_grpc(tmp_path: Path) -> None:
    """A real `rerun` recorder on loopback; both sides connect with the id the server would send in its hello."""
    rerun_cli = Path(sys.executable).with_name("rerun")
    if not rerun_cli.exists():
        pytest.skip("the rerun CLI is not installed next to this Python")
    port, path = free_port(), tmp_path / "recorder.rrd"
    expected = {"/world/camera/pred/path", "/world/executed/ee", "/events/hold"}
    recorder = subprocess.Popen(
        [str(rerun_cli), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "CI": "1"},
        start_new_session=True,  # bin/rerun wraps the real binary: signal the whole group
    )
    listening = _watch_for_line(recorder, f"Listening for gRPC connections on 127.0.0.1:{port}")
    try:
        assert listening.wait(timeout=30), "the rerun recorder never said it was listening"
        sink = parse_rerun_spec(["connect", f"rerun+http://127.0.0.1:{port}/proxy"])
        recording_id = new_recording_id()
        rng = np.random.default_rng(3)
        frames = [frame(rng) for _ in range(2)]
        server = InferenceViz(sink, recording_id)
        robot = ExecutionViz(sink, recording_id)
        log_frames(server, frames, camera())
        for tick, pose in enumerate(executed_poses(3)):
            robot.log_executed(tick, 100.0 + tick / 20, pose, 0.0)
        robot.log_hold(3, 100.2, "link lost")
        server.close()
        robot.close()
        _wait_recorded(path, expected, recorder, deadline_s=20)
    finally:
        os.killpg(recorder.pid, signal.SIGINT)  # SIGINT: the recorder finishes its file
        try:
            recorder.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(recorder.pid, signal.SIGKILL)
            raise

    assert set(recording_ids(path)) == {recording_id}
    assert expected <= entity_paths(path)
    strips = rows(path, "/world/camera/pred/path", "LineStrips3D:strips")
    np.testing.assert_allclose(np.asarray(strips[1][0]), frames[1]["trajectory"][:, :3], atol=1e-6)
