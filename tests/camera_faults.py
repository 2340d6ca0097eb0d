"""A camera that fails on cue: the real reader thread of ``oasis_client.cameras`` over a synthetic 30 fps device.

A test switches its faults on and off with :meth:`FaultyCamera.set_fault`: ``frozen`` (the driver's read hangs),
``dead`` (reads fail, and so does reopening the device, as when it is unplugged) and ``lag_s`` (frames arrive
stamped that long before their read returned, as from a driver that queues them).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from oasis_client.cameras import CameraError, Frame, _ThreadedCamera

FAULTS = {"freeze": {"frozen": True}, "die": {"dead": True}, "late": {"lag_s": 0.5}}
NO_FAULT = {"frozen": False, "dead": False, "lag_s": 0.0}


class FaultyCamera(_ThreadedCamera):
    """A grey ``height x width`` image at ``fps``; ``fresh_at``: the capture time of its last frame without a fault."""

    def __init__(self, height: int, width: int, fps: float = 30.0, reconnect: bool = False) -> None:
        super().__init__("faulty test camera", reconnect)
        self.image = np.full((height, width, 3), 90, dtype=np.uint8)
        self.period = 1.0 / fps
        self.fresh_at: float | None = None
        self.opens = 0
        self._fault = threading.Condition()
        self._frozen = self._dead = False
        self._lag_s = 0.0
        self._next = 0.0

    def set_fault(self, frozen: bool | None = None, dead: bool | None = None, lag_s: float | None = None) -> None:
        with self._fault:
            self._frozen = self._frozen if frozen is None else frozen
            self._dead = self._dead if dead is None else dead
            self._lag_s = self._lag_s if lag_s is None else lag_s
            self._fault.notify_all()

    def _open(self) -> None:
        with self._fault:
            if self._dead:
                raise CameraError("faulty test camera: no such device")
        self.opens += 1
        self._next = time.monotonic()

    def _read(self) -> Frame | None:
        with self._fault:
            # A hung driver: the read returns once the fault clears (or the camera is stopped).
            while self._frozen and not self._stop_requested.is_set():
                self._fault.wait(0.05)
            if self._dead:
                return None
            lag_s = self._lag_s
        self._next = max(self._next + self.period, time.monotonic() - self.period)
        self._stop_requested.wait(max(0.0, self._next - time.monotonic()))  # the device's frame rate
        captured_at = time.monotonic() - lag_s
        if lag_s == 0.0:
            self.fresh_at = captured_at
        return self.image, captured_at

    def _close(self) -> None:
        pass
