"""oasis-serve --rerun: the real server writes its own recording; Rerun's RrdReader reads it back."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import websockets.sync.client
from conftest import metric, poll_until
from rerun.chunk import RrdReader

from oasis_client import se3, wire
from oasis_client.connection import PolicyClient
from oasis_server.viz import gap_colors

INSTRUCTION = "put the cup on the plate"


def _reader(path: Path) -> RrdReader:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return RrdReader(path)


def column(path: Path, entity: str, name: str, *, static: bool = False) -> list[tuple[Any, Any]]:
    """(step, cell) for every row of one entity's column in file order (step is None for static rows)."""
    out: list[tuple[Any, Any]] = []
    for chunk in _reader(path).stream().filter(content=entity, is_static=static):
        batch = chunk.to_record_batch()
        if chunk.entity_path != entity or name not in batch.schema.names:
            continue
        steps = [None] * batch.num_rows if static else batch.column("step").to_pylist()
        out += zip(steps, batch.column(name).to_pylist(), strict=True)
    return out


def by_step(path: Path, entity: str, name: str) -> dict[int, Any]:
    return dict(sorted(column(path, entity, name)))


def image(seed: int) -> np.ndarray:
    # smooth, so a JPEG of it is small and well-formed
    yy, xx = np.mgrid[0:56, 0:56] * 4
    return np.stack([xx, yy, np.full_like(xx, 40 * seed)], axis=-1).astype(np.uint8)


def jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return data.tobytes()


def axes_of(rotvecs: np.ndarray) -> np.ndarray:
    """(N,3) axis-angles -> (N,3,3) whose rows are each frame's x, y, z axes (the order Arrows3D logs them)."""
    return np.swapaxes(se3.so3_exp(rotvecs.astype(np.float64)), 1, 2)


def test_saved_recording_holds_every_inference_as_sent(served, tiny_checkpoint, tmp_path: Path) -> None:
    path = tmp_path / "serve.rrd"
    robot_camera = se3.pose_to_matrix(np.array([0.9, 0.1, 0.7, 2.2, 0.1, -0.3]))
    sent_jpeg = jpeg(image(7))
    chunks: list[wire.Chunk] = []
    with served(tiny_checkpoint, "--rerun", "save", str(path)) as running:
        ready = running.wait_for_log(r"Rerun recording (\S+) saved to (\S+)", 10)
        assert ready.group(2) == str(path)
        trajectory_camera = "third_person"  # the tiny preset's
        hello = wire.ClientHello("test", "mock", 20.0, camera_extrinsics={trajectory_camera: robot_camera})
        with PolicyClient(running.stream_url, client_hello=hello, timeout_s=60) as client:
            server_hello = client.hello
            assert server_hello is not None and server_hello.trajectory_frame == trajectory_camera
            client.reset(INSTRUCTION)
            for k in range(3):
                images: dict[str, wire.Image] = {name: image(k) for name in server_hello.cameras}
                if k == 1:
                    images[trajectory_camera] = wire.Jpeg(sent_jpeg)
                state = np.array([0.4 + 0.01 * k, 0.0, 0.3, 3.1, 0.0, 0.0, k % 2], np.float32)
                chunks.append(client.infer(images, state, t=50.0 + k))
        # The openpi endpoint is visualised the same way, with the checkpoint's own extrinsic.
        with websockets.sync.client.connect(running.ws_url + "/", compression=None, open_timeout=30) as ws:
            ws.recv(timeout=30)  # the metadata map
            openpi_obs = {
                "observation/image": image(3),
                "observation/wrist_image": image(4),
                "observation/state": np.array([0, 0, 0, 0, 0, 0, 0.04, -0.04]),
                "prompt": INSTRUCTION,  # LIBERO's
            }
            ws.send(wire.packb(openpi_obs))
            openpi_reply = wire.unpackb(ws.recv(timeout=60))
        assert server_hello.rerun_recording_id == ready.group(1)
        poll_until(lambda: metric(running.get("/metrics")[1], "oasis_viz_inferences_total") == 4)
        metrics = running.get("/metrics")[1]
        # 4 entries never fill the logger's queue of 8: none may be dropped
        assert metric(metrics, "oasis_viz_dropped_total") == 0
        assert running.stop() == 0  # SIGTERM: the recording is flushed before the process exits

    assert [r.recording_id for r in _reader(path).recordings()] == [server_hello.rerun_recording_id]
    entities = {chunk.entity_path for chunk in _reader(path).stream()}
    expected = {
        "/world/camera",
        "/world/camera/image",
        "/world/camera/pred/path",
        "/world/camera/pred/waypoints",
        "/world/camera/pred/axes",
        "/world/targets/path",
        "/world/targets/waypoints",
        "/world/ee",
        "/cameras/wrist",
        "/timing",
        "/state/gripper",
        "/consistency",
    }
    assert expected <= entities, f"missing {sorted(expected - entities)}"

    trajectories = [c.trajectory for c in chunks] + [openpi_reply["trajectory"]]
    targets = [c.targets for c in chunks] + [openpi_reply["targets"]]
    waypoints = by_step(path, "/world/camera/pred/waypoints", "Points3D:positions")
    assert list(waypoints) == [0, 1, 2, 3]
    arrows = by_step(path, "/world/camera/pred/axes", "Arrows3D:vectors")
    target_points = by_step(path, "/world/targets/waypoints", "Points3D:positions")
    for step, (trajectory, target) in enumerate(zip(trajectories, targets, strict=True)):
        np.testing.assert_allclose(np.asarray(waypoints[step]), trajectory[:, :3], atol=1e-5)
        vectors = np.asarray(arrows[step]).reshape(8, 3, 3)
        unit = vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)
        np.testing.assert_allclose(unit, axes_of(trajectory[:, 3:]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(target_points[step]), target[:, :3], atol=1e-5)

    capture = by_step(path, "/state/gripper", "capture_time")
    assert [c.total_seconds() for c in capture.values()] == pytest.approx([50.0, 51.0, 52.0, 0.0])
    assert by_step(path, "/state/gripper", "Scalars:scalars") == {0: [0.0], 1: [1.0], 2: [0.0], 3: [0.0]}
    timing = by_step(path, "/timing", "Scalars:scalars")
    for step, chunk in enumerate(chunks):
        assert timing[step] == pytest.approx(list(chunk.timing.to_dict().values()), rel=1e-6)

    # The heads' gap: a series per chunk, and the predicted waypoints coloured by it, step by step.
    figures = [c.consistency for c in chunks] + [wire.Consistency.from_dict(openpi_reply["oasis_consistency"])]
    series = by_step(path, "/consistency", "Scalars:scalars")
    colors = by_step(path, "/world/camera/pred/waypoints", "Points3D:colors")
    for step, f in enumerate(figures):
        assert f is not None
        previous = np.nan if f.previous_m is None else f.previous_m * 100
        want = [f.position_mean_m * 100, f.position_max_m * 100, np.degrees(f.rotation_mean_rad), previous]
        np.testing.assert_allclose(series[step], want, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(colors[step]), gap_colors(f.position_m))
    # frames 1 s apart at 20 Hz share no control step, and an openpi client names no control rate
    assert all(f.previous_m is None and f.shared_steps == 0 for f in figures)

    # A JPEG is logged as the client sent it, byte for byte; raw frames are encoded off the reply path.
    blobs = {step: cell[0] for step, cell in by_step(path, "/world/camera/image", "EncodedImage:blob").items()}
    assert bytes(blobs[1]) == sent_jpeg
    assert cv2.imdecode(np.asarray(blobs[0], np.uint8), cv2.IMREAD_COLOR).shape == (56, 56, 3)

    # The camera pose: the robot's own extrinsic from its hello, then the checkpoint's for the openpi client.
    translations = [np.asarray(c) for _, c in column(path, "/world/camera", "Transform3D:translation", static=True)]
    assert len(translations) == 2
    np.testing.assert_allclose(translations[0], [robot_camera[:3, 3]], atol=1e-6)
    checkpoint_camera = np.asarray(server_hello.extrinsics[trajectory_camera])
    np.testing.assert_allclose(translations[1], [checkpoint_camera[:3, 3]], atol=1e-6)
    (K,) = [np.asarray(c) for _, c in column(path, "/world/camera/image", "Pinhole:image_from_camera", static=True)]
    # Rerun stores 3x3 matrices column-major; the frames come at the model's size, where K is given.
    np.testing.assert_allclose(K.reshape(3, 3).T, server_hello.intrinsics[trajectory_camera], atol=1e-4)


def test_hello_has_no_recording_id_when_visualisation_is_off(standin_server) -> None:
    with standin_server() as running:
        with websockets.sync.client.connect(running.stream_url, compression=None, open_timeout=30) as ws:
            raw_hello = wire.unpackb(ws.recv(timeout=30))
        assert raw_hello["type"] == "hello" and "rerun_recording_id" not in raw_hello
        assert wire.ServerHello.from_dict(raw_hello).rerun_recording_id is None
        status, metrics = running.get("/metrics")
        assert status == 200 and "oasis_viz_" not in metrics


def test_hello_recording_id_round_trips_and_is_checked() -> None:
    hello = wire.ServerHello(
        server="oasis-serve test",
        model={"name": "m", "sha256": "0" * 64, "params": 1},
        chunk_size=8,
        state_dim=7,
        action_dim=7,
        cameras=["front"],
        image_size=[224, 224],
        rate_hz=20.0,
        action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
        trajectory_frame="front",
        max_frame_bytes=1 << 20,
        rerun_recording_id="5b0c1c5e-recording",
    )
    decoded = wire.decode_server_message(wire.encode(hello))
    assert isinstance(decoded, wire.ServerHello) and decoded.rerun_recording_id == "5b0c1c5e-recording"
    with pytest.raises(wire.ProtocolError, match="'rerun_recording_id' must be a string"):
        wire.ServerHello.from_dict(hello.to_dict() | {"rerun_recording_id": 7})


def test_robot_client_logs_into_the_servers_recording(served, tiny_checkpoint, tmp_path: Path) -> None:
    import subprocess
    import sys

    server_rrd, robot_rrd = tmp_path / "serve.rrd", tmp_path / "robot.rrd"
    with served(tiny_checkpoint, "--rate-hz", "10", "--rerun", "save", str(server_rrd)) as running:
        recording_id = running.wait_for_log(r"Rerun recording (\S+) saved to", 10).group(1)
        robot_cli = str(Path(sys.executable).with_name("oasis-robot"))
        flags = ["--max-steps", "10", "--rerun", "save", str(robot_rrd), "--quiet"]
        command = [robot_cli, "run", "--server", running.ws_url, "--robot", "mock", *flags]
        result = subprocess.run(command, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        assert running.stop() == 0
    assert [r.recording_id for r in _reader(robot_rrd).recordings()] == [recording_id]
    assert [r.recording_id for r in _reader(server_rrd).recordings()] == [recording_id]
