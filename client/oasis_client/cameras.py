"""Camera sources that keep only the newest frame, plus the JPEG and resize helpers the client sends images with.

Each source runs one reader thread that overwrites a single slot, so a slow consumer always gets the freshest
image and memory stays flat. Frames are HxWx3 uint8 RGB, read-only, stamped with their capture time in
``time.monotonic()`` as the source knows it (OpenCV and RealSense: when the read returned). A source that stops
delivering keeps its last frame, whose stamp then tells its consumer how old it is; the stop is logged once, and a
source opened with ``reconnect=True`` keeps reopening the device (bounded backoff) until frames come again. OpenCV
(the ``cameras`` extra) and ``pyrealsense2`` are imported only when used, so the client package imports without them.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from types import ModuleType, TracebackType
from typing import Any, Protocol

import numpy as np

Frame = tuple[np.ndarray, float]  # (HxWx3 uint8 RGB, time.monotonic() at capture)

log = logging.getLogger(__name__)

# Reopening a lost device: the first try after this long, doubling up to the cap (a replugged USB camera
# enumerates within a second or two; a camera that is gone for good costs one open attempt per cap).
REOPEN_BACKOFF_S = 0.5
REOPEN_BACKOFF_MAX_S = 5.0


class CameraError(RuntimeError):
    """A camera could not be opened or stopped delivering frames."""


class CameraSource(Protocol):
    """A threaded camera: ``start()``, then poll ``latest()``; ``stop()`` when done."""

    def start(self) -> None: ...

    def latest(self) -> Frame | None: ...

    def stop(self) -> None: ...


def _cv2() -> ModuleType:
    try:
        import cv2
    except ImportError as e:
        raise ImportError(
            "OpenCV is needed for cameras and JPEG images: pip install 'oasis-client[cameras]' "
            "(or opencv-python-headless)"
        ) from e
    return cv2


class _ThreadedCamera(ABC):
    """The latest-frame reader thread; subclasses open, read and close the device."""

    # A live device that fails this many reads in a row is treated as lost (a file: as ended).
    max_consecutive_failures = 10

    def __init__(self, description: str, reconnect: bool = False) -> None:
        self._description = description
        self.reconnect = reconnect  # reopen the device when it stops delivering, instead of ending the stream
        self._slot: Frame | None = None
        self._frame_count = 0
        self._error: str | None = None
        self._reopen_backoff_s = REOPEN_BACKOFF_S
        self._changed = threading.Condition()
        self._stop_requested = threading.Event()
        self._thread: threading.Thread | None = None

    @abstractmethod
    def _open(self) -> None:
        """Open the device or raise CameraError."""

    @abstractmethod
    def _read(self) -> Frame | None:
        """One RGB frame and its capture time (``time.monotonic()``), or None when this read failed."""

    @abstractmethod
    def _close(self) -> None:
        """Release the device."""

    def start(self) -> None:
        """Open the device (raising :class:`CameraError` if it can't) and start the reader thread."""
        if self._thread is not None:
            raise RuntimeError(f"{self._description} is already started")
        self._open()
        self._stop_requested.clear()
        with self._changed:
            self._slot, self._frame_count, self._error = None, 0, None
            self._reopen_backoff_s = REOPEN_BACKOFF_S
        self._thread = threading.Thread(target=self._run, name=f"camera {self._description}", daemon=True)
        self._thread.start()

    def latest(self) -> Frame | None:
        """The newest frame and its capture time, or None before the first frame arrives.

        After the reader stopped (see :attr:`error`) this stays the last frame: its capture time says how old it is.
        """
        with self._changed:
            return self._slot

    def wait_for_frame(self, timeout_s: float, newer_than: int = 0) -> Frame:
        """Block until more than ``newer_than`` frames have been read; raise TimeoutError or CameraError.

        CameraError when the reader stopped for good; a reconnecting source is waited for until the timeout.
        """
        with self._changed:
            self._changed.wait_for(lambda: self._frame_count > newer_than or self._ended(), timeout=timeout_s)
            if self._frame_count > newer_than and self._slot is not None:
                return self._slot
            if self._ended():
                raise CameraError(self._error)
            why = f" ({self._error})" if self._error is not None else ""
        raise TimeoutError(f"{self._description}: no new frame within {timeout_s} s{why}")

    def _ended(self) -> bool:
        """The reader stopped for good (the lock is held)."""
        return self._error is not None and not self.reconnect

    @property
    def frame_count(self) -> int:
        """Frames read since start (each one replaced the previous)."""
        with self._changed:
            return self._frame_count

    @property
    def error(self) -> str | None:
        """Why frames stopped coming (device lost, end of a file), or None while they come.

        Without ``reconnect`` the reader thread has ended; with it, the device is being reopened.
        """
        with self._changed:
            return self._error

    def stop(self) -> None:
        """Stop the reader thread and release the device; safe to call twice."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop_requested.set()
        # A blocking driver read returns within a frame period; the bound only guards a hung driver.
        thread.join(timeout=5.0)
        if thread.is_alive():
            raise CameraError(f"{self._description}: reader thread did not stop within 5 s; device left open")
        self._close()

    def __enter__(self) -> _ThreadedCamera:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def _run(self) -> None:
        failures = 0
        while not self._stop_requested.is_set():
            try:
                frame = self._read()
            except Exception as e:  # a driver exception ends the stream; the consumer sees it in .error
                if not self._lost(f"{self._description}: read failed: {e}"):
                    return
                failures = 0
                continue
            if frame is None:
                failures += 1
                if failures >= self.max_consecutive_failures:
                    lost = self._lost(
                        f"{self._description}: stopped delivering frames ({failures} failed reads in a row; "
                        "device unplugged, in use elsewhere, or end of file)"
                    )
                    if not lost:
                        return
                    failures = 0
                continue
            failures = 0
            rgb, captured_at = frame
            rgb.flags.writeable = False  # the same array is handed to every caller of latest()
            with self._changed:
                self._slot = (rgb, captured_at)
                self._frame_count += 1
                if self._error is not None:
                    log.info("%s: delivering frames again", self._description)
                    self._error = None
                    self._reopen_backoff_s = REOPEN_BACKOFF_S
                self._changed.notify_all()

    def _lost(self, reason: str) -> bool:
        """Frames stopped: report it (once until frames come again); with ``reconnect``, reopen the device.

        False: the reader ends. A device that reopens but still delivers nothing is retried with the backoff growing.
        """
        with self._changed:
            first = self._error is None
            self._error = reason
            self._changed.notify_all()
        if not self.reconnect:
            log.error("%s", reason)
            return False
        if first:
            log.error("%s; reopening it", reason)
        else:
            log.debug("%s", reason)
        while not self._stop_requested.wait(self._reopen_backoff_s):
            self._reopen_backoff_s = min(2.0 * self._reopen_backoff_s, REOPEN_BACKOFF_MAX_S)
            try:
                self._close()
                self._open()
            except Exception as e:  # still gone: try again later (the loss was already reported)
                log.debug("%s: reopening failed: %s", self._description, e)
                continue
            return True
        return False


class OpenCVCamera(_ThreadedCamera):
    """A ``cv2.VideoCapture`` source: a device index, a ``/dev/video*`` path, a video file or a stream URL.

    ``width``, ``height`` and ``fps`` are requests to the driver (None keeps its default); frames come back at
    whatever size the driver delivers, so resize them with :func:`resize` if needed. A file is read as fast as it
    decodes.
    """

    def __init__(
        self,
        device: int | str,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        reconnect: bool = False,
    ) -> None:
        super().__init__(f"OpenCV camera {device!r}", reconnect)
        self.device = device
        self.width, self.height, self.fps = width, height, fps
        self._capture: Any = None
        self._cv2: Any = None

    def _open(self) -> None:
        cv2 = _cv2()
        capture = cv2.VideoCapture(self.device)
        if not capture.isOpened():
            capture.release()
            hint = (
                "is it connected and not in use by another program? (`v4l2-ctl --list-devices` lists devices)"
                if isinstance(self.device, int) or str(self.device).startswith("/dev/")
                else "does the file or URL exist and is it a format OpenCV's FFmpeg backend reads?"
            )
            raise CameraError(f"OpenCV could not open video source {self.device!r}: {hint}")
        requests = {
            cv2.CAP_PROP_FRAME_WIDTH: self.width,
            cv2.CAP_PROP_FRAME_HEIGHT: self.height,
            cv2.CAP_PROP_FPS: self.fps,
        }
        for prop, value in requests.items():
            if value is not None:
                capture.set(prop, float(value))
        self._capture, self._cv2 = capture, cv2

    def _read(self) -> Frame | None:
        ok, bgr = self._capture.read()
        # OpenCV's own timestamps are not in this clock: the read's return is the closest capture time there is.
        captured_at = time.monotonic()
        if not ok or bgr is None:
            return None
        return self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB), captured_at

    def _close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class RealSenseCamera(_ThreadedCamera):
    """The colour stream of an Intel RealSense camera (needs ``pyrealsense2``); frames are RGB from the driver."""

    def __init__(
        self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30, reconnect: bool = False
    ) -> None:
        super().__init__(f"RealSense camera {serial or '(first found)'}", reconnect)
        self.serial = serial
        self.width, self.height, self.fps = width, height, fps
        self._pipeline: Any = None

    def _open(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise CameraError("RealSenseCamera needs the Intel RealSense SDK: pip install pyrealsense2") from e
        config = rs.config()
        if self.serial is not None:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        try:
            pipeline.start(config)
        except RuntimeError as e:
            raise CameraError(f"{self._description}: could not start the colour stream: {e}") from e
        self._pipeline = pipeline

    def _read(self) -> Frame | None:
        # The timeout bounds how long stop() waits for this thread.
        ok, frames = self._pipeline.try_wait_for_frames(1000)
        captured_at = time.monotonic()  # the SDK's frame timestamps are in the device's clock, not this one
        if not ok:
            return None
        color = frames.get_color_frame()
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy(), captured_at

    def _close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None  # forgotten first: an unplugged device may fail to stop
        if pipeline is not None:
            pipeline.stop()


def _check_rgb(rgb: np.ndarray, name: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name}: expected an HxWx3 uint8 RGB image, got {rgb.dtype} array of shape {rgb.shape}")
    return rgb


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """HxWx3 uint8 RGB -> JPEG bytes."""
    cv2 = _cv2()
    rgb = _check_rgb(rgb, "encode_jpeg")
    if not 1 <= quality <= 100:
        raise ValueError(f"encode_jpeg: quality must be in 1..100, got {quality}")
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"encode_jpeg: OpenCV could not encode an image of shape {rgb.shape}")
    return buffer.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> HxWx3 uint8 RGB."""
    cv2 = _cv2()
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise ValueError(f"decode_jpeg: {len(data)} bytes are not a decodable JPEG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def resize(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an HxWx3 uint8 image to ``height x width`` (area filter when shrinking, bilinear when enlarging)."""
    cv2 = _cv2()
    rgb = _check_rgb(rgb, "resize")
    if width <= 0 or height <= 0:
        raise ValueError(f"resize: size must be positive, got {width}x{height}")
    if rgb.shape[:2] == (height, width):
        return rgb
    shrinking = width * height < rgb.shape[0] * rgb.shape[1]
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
