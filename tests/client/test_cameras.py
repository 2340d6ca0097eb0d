"""Camera sources against a real cv2.VideoCapture on a video file, and the JPEG / resize helpers."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from oasis_client import cameras
from oasis_client.cameras import CameraError, OpenCVCamera, RealSenseCamera, decode_jpeg, encode_jpeg, resize

FRAMES = 12
WIDTH, HEIGHT = 64, 48
BLUE = 200  # constant blue level: tells RGB from BGR


def frame_rgb(index: int) -> np.ndarray:
    """Frame ``index`` of the test video: solid colour whose red level encodes the index."""
    return np.broadcast_to(np.array([20 * index, 40, BLUE], dtype=np.uint8), (HEIGHT, WIDTH, 3)).copy()


def frame_index(rgb: np.ndarray) -> int:
    return int(round(float(rgb[..., 0].mean()) / 20))


@pytest.fixture()
def video_file(tmp_path: Path) -> Path:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (WIDTH, HEIGHT))
    assert writer.isOpened(), "OpenCV cannot write MJPG .avi here"
    for i in range(FRAMES):
        writer.write(cv2.cvtColor(frame_rgb(i), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def smooth_image(height: int = 96, width: int = 128) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    r = 128 + 100 * np.sin(x / 9.0)
    g = 255 * y / (height - 1)
    b = 128 + 80 * np.cos((x + y) / 13.0)
    return np.clip(np.stack([r, g, b], axis=-1), 0, 255).astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


# ---------------------------------------------------------------- OpenCVCamera


def test_opencv_camera_keeps_only_the_newest_frame(video_file: Path) -> None:
    started = time.monotonic()
    camera = OpenCVCamera(str(video_file))
    assert camera.latest() is None
    camera.start()
    try:
        # Nobody consumes while the file is read: at the end only the last frame is left.
        camera.wait_for_frame(timeout_s=10.0, newer_than=FRAMES - 1)
        with pytest.raises(CameraError, match="stopped delivering frames"):
            camera.wait_for_frame(timeout_s=10.0, newer_than=FRAMES)
        assert camera.frame_count == FRAMES
        assert camera.error is not None
        latest = camera.latest()
        assert latest is not None
        rgb, stamp = latest
        assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.dtype == np.uint8
        assert frame_index(rgb) == FRAMES - 1
        assert abs(float(rgb[..., 2].mean()) - BLUE) < 8, "frames must be RGB, not OpenCV's BGR"
        assert started <= stamp <= time.monotonic()
        assert not rgb.flags.writeable
    finally:
        camera.stop()
    camera.stop()  # idempotent


def test_opencv_camera_consumer_sees_frames_in_order(video_file: Path) -> None:
    seen: list[tuple[int, float]] = []
    with OpenCVCamera(str(video_file), width=WIDTH, height=HEIGHT, fps=30) as camera:
        count = 0
        for _ in range(FRAMES):  # bounded: each wait returns a strictly newer frame or raises
            try:
                rgb, stamp = camera.wait_for_frame(timeout_s=10.0, newer_than=count)
            except CameraError:
                break
            count = camera.frame_count
            seen.append((frame_index(rgb), stamp))
    indices = [i for i, _ in seen]
    stamps = [s for _, s in seen]
    assert indices, "no frame arrived"
    assert indices == sorted(set(indices)), f"frames out of order or repeated: {indices}"
    assert stamps == sorted(stamps)
    assert all(0 <= i < FRAMES for i in indices)


def test_opencv_camera_restart_and_double_start(video_file: Path) -> None:
    camera = OpenCVCamera(str(video_file))
    camera.start()
    with pytest.raises(RuntimeError, match="already started"):
        camera.start()
    camera.wait_for_frame(timeout_s=10.0)
    camera.stop()
    camera.start()  # reopens the file from the beginning
    try:
        rgb, _ = camera.wait_for_frame(timeout_s=10.0)
        assert 0 <= frame_index(rgb) < FRAMES
    finally:
        camera.stop()


def test_a_camera_that_stops_is_reported_once_and_keeps_its_last_frame_with_its_capture_time(
    video_file: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with OpenCVCamera(str(video_file)) as camera:
        with pytest.raises(CameraError, match="stopped delivering frames"):
            camera.wait_for_frame(timeout_s=10.0, newer_than=FRAMES)
        ended_at = time.monotonic()
        latest = camera.latest()
        assert latest is not None and latest[1] < ended_at  # its age is there for the consumer to refuse it
        assert camera.latest() == latest  # nothing newer comes, and nothing is restamped
    lost = [r for r in caplog.records if r.name == "oasis_client.cameras"]
    assert [r.levelname for r in lost] == ["ERROR"] and "stopped delivering frames" in lost[0].message


def test_reconnect_reopens_a_source_that_stopped(
    video_file: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cameras, "REOPEN_BACKOFF_S", 0.01)
    caplog.set_level("INFO", logger="oasis_client.cameras")
    with OpenCVCamera(str(video_file), reconnect=True) as camera:
        # The file holds FRAMES frames and ends; each reopening plays it again (no CameraError while it does).
        _, second_pass_at = camera.wait_for_frame(timeout_s=10.0, newer_than=FRAMES)
        _, third_pass_at = camera.wait_for_frame(timeout_s=10.0, newer_than=2 * FRAMES)
    assert third_pass_at > second_pass_at
    messages = [r.message for r in caplog.records if r.name == "oasis_client.cameras"]
    assert any("stopped delivering frames" in m and "reopening it" in m for m in messages)
    assert any("delivering frames again" in m for m in messages)


def test_missing_device_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match=r"could not open video source 97: is it connected"):
        OpenCVCamera(97).start()
    missing = tmp_path / "no-such-clip.avi"
    with pytest.raises(CameraError, match="does the file or URL exist"):
        OpenCVCamera(str(missing)).start()


class _SilentCamera(cameras._ThreadedCamera):
    """A device that opens but never delivers a frame until released."""

    def __init__(self) -> None:
        super().__init__("silent test camera")
        self.released = threading.Event()
        self.closed = False

    def _open(self) -> None:
        pass

    def _read(self) -> cameras.Frame | None:
        self.released.wait(timeout=5.0)
        return None

    def _close(self) -> None:
        self.closed = True


def test_wait_for_frame_times_out_and_stop_joins_the_reader() -> None:
    camera = _SilentCamera()
    camera.start()
    with pytest.raises(TimeoutError, match="no new frame within 0.05 s"):
        camera.wait_for_frame(timeout_s=0.05)
    assert camera.latest() is None and camera.error is None
    camera.released.set()
    camera.stop()
    assert camera.closed


def test_realsense_without_sdk_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes the lazy import fail
    with pytest.raises(CameraError, match="pip install pyrealsense2"):
        RealSenseCamera().start()


# ---------------------------------------------------------------- JPEG and resize


def test_jpeg_round_trip_psnr() -> None:
    image = smooth_image()
    data = encode_jpeg(image, quality=90)
    assert data[:2] == b"\xff\xd8", "not a JPEG stream"
    decoded = decode_jpeg(data)
    assert decoded.shape == image.shape and decoded.dtype == np.uint8
    assert psnr(image, decoded) > 35.0
    low = encode_jpeg(image, quality=10)
    assert len(low) < len(data)
    assert psnr(image, decode_jpeg(low)) < psnr(image, decoded)


def test_jpeg_keeps_rgb_channel_order() -> None:
    red = np.zeros((32, 32, 3), dtype=np.uint8)
    red[..., 0] = 255
    decoded = decode_jpeg(encode_jpeg(red))
    assert decoded[..., 0].mean() > 240 and decoded[..., 2].mean() < 15


def test_jpeg_errors() -> None:
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        decode_jpeg(b"definitely not a jpeg")
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        decode_jpeg(b"")
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        encode_jpeg(np.zeros((8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="quality"):
        encode_jpeg(smooth_image(), quality=0)


def test_resize() -> None:
    image = smooth_image(96, 128)
    small = resize(image, 64, 48)
    assert small.shape == (48, 64, 3) and small.dtype == np.uint8
    assert resize(image, 128, 96) is image
    big = resize(small, 256, 192)
    assert big.shape == (192, 256, 3)
    flat = np.full((10, 20, 3), 77, dtype=np.uint8)
    np.testing.assert_array_equal(resize(flat, 7, 3), np.full((3, 7, 3), 77, dtype=np.uint8))
    with pytest.raises(ValueError, match="size must be positive"):
        resize(image, 0, 10)


def test_missing_opencv_has_an_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(ImportError, match=r"oasis-client\[cameras\]"):
        encode_jpeg(smooth_image())
    with pytest.raises(ImportError, match=r"oasis-client\[cameras\]"):
        OpenCVCamera(0).start()


def test_client_imports_without_opencv() -> None:
    code = (
        "import sys; sys.modules['cv2'] = None\n"
        "import oasis_client, oasis_client.cameras, oasis_client.se3\n"
        "try:\n"
        "    oasis_client.cameras.decode_jpeg(b'x')\n"
        "except ImportError as e:\n"
        "    print('hint:', e)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "hint: OpenCV is needed" in result.stdout
