"""A streaming session's inferences keep to a fixed grid, ``1 / rate_hz`` apart, whatever else the worker does.

The real app serves in-process (loopback, real WebSockets) a policy whose compute time is a sleep that depends on
the batch, so a sync neighbour can keep the worker busy. The schedule is read where it happens: the policy
records the monotonic start of every batch and whose frames it holds.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from oasis_client import wire

CAMERAS = ("front", "wrist")
STREAM, SYNC = 1.0, 2.0  # state[0] says whose frame it is
RATE_HZ = 5.0
PERIOD_S = 1.0 / RATE_HZ
SYNC_COMPUTE_S = 0.08  # long sync batches: with the old scheduling each period grew by ~40 ms of waiting for one
STREAM_COMPUTE_S = 0.005
# a start up to this much after its grid point (float rounding, the worker thread's wake-up) still counts as on it
ON_GRID_S = 0.01


class SchedulePolicy:
    """A ``PolicyLike`` that records each batch's start and owners; its compute time is a sleep.

    A batch holding a sync frame takes ``SYNC_COMPUTE_S``, a streaming-only one ``STREAM_COMPUTE_S``; the
    ``stall_call``-th call (0-based) takes ``stall_s`` instead.
    """

    def __init__(self, stall_call: int = -1, stall_s: float = 0.0) -> None:
        from oasis_server.policy import PolicyMetadata  # imported late: oasis_server.policy imports torch

        self.metadata = PolicyMetadata(
            name="schedule",
            sha256="0" * 64,
            params=0,
            cameras=list(CAMERAS),
            image_size=(224, 224),
            chunk_size=8,
            state_dim=7,
            action_dim=7,
            trajectory_frame=CAMERAS[0],
            action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
        )
        self.stall_call, self.stall_s = stall_call, stall_s
        self.gate = threading.Event()  # never cleared here: the standin_server fixture sets it on its way out
        self.gate.set()
        self.calls: list[tuple[float, set[float]]] = []
        self.cond = threading.Condition()

    def starts(self, owner: float) -> list[float]:
        with self.cond:
            return [t for t, owners in self.calls if owner in owners]

    def wait_starts(self, owner: float, n: int, timeout_s: float) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.starts(owner)) >= n, timeout_s), f"fewer than {n} starts"

    def infer(self, batch: list[Any]) -> list[Any]:
        from oasis_server.policy import PolicyOutput

        owners = {float(o.state[0]) for o in batch}
        with self.cond:
            index = len(self.calls)
            self.calls.append((time.monotonic(), owners))
            self.cond.notify_all()
        compute_s = SYNC_COMPUTE_S if SYNC in owners else STREAM_COMPUTE_S
        time.sleep(self.stall_s if index == self.stall_call else compute_s)  # stands for compute time
        zeros = np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), np.zeros((8, 7), np.float32)
        return [PolicyOutput(*zeros, 0.1, 0.2, 0.3) for _ in batch]


def frame(owner: float, seq: int, sync: bool = False) -> wire.Obs:
    tiny = np.zeros((8, 8, 3), np.uint8)
    state = np.array([owner, 0, 0, 0, 0, 0, 0], np.float32)
    return wire.Obs(seq=seq, t=float(seq), images={c: tiny for c in CAMERAS}, state=state, sync=sync)


def stream_until(p: Any, done: Callable[[], bool], max_frames: int) -> int:
    """Keep the session's mailbox full (a frame every few ms, chunks read as they come) until ``done()``."""
    p.request(wire.Reset("stream"))
    sent = 0
    while not done():
        assert sent < max_frames, f"{max_frames} frames sent and still not done"
        p.send(frame(STREAM, sent))
        sent += 1
        with contextlib.suppress(TimeoutError):
            p.ws.recv(timeout=0.005)  # paces the sender; the chunk itself is not needed
    return sent


def grid_slots(starts: list[float]) -> list[int]:
    """Each start's grid point, counted in periods from the first start (the grid's origin)."""
    return [math.floor((t - starts[0] + ON_GRID_S) / PERIOD_S) for t in starts]


def test_a_streaming_session_keeps_its_grid_beside_a_busy_sync_session(standin_server, peer) -> None:
    policy = SchedulePolicy()
    starts_wanted = 20  # 4 s at 5 Hz
    with standin_server(policy, rate_hz=RATE_HZ) as srv:
        stop = threading.Event()
        failures: list[BaseException] = []

        def sync_neighbour() -> None:  # one sync frame after another, each sent once the previous is answered
            try:
                with peer(srv.stream_url) as q:
                    q.request(wire.Reset("sync"))
                    seq = 0
                    while not stop.is_set():
                        reply = q.request(frame(SYNC, seq, sync=True))
                        assert isinstance(reply, wire.Chunk) and reply.seq == seq, reply
                        seq += 1
            except BaseException as e:  # reported by the test thread
                failures.append(e)

        neighbour = threading.Thread(target=sync_neighbour, daemon=True)
        neighbour.start()
        try:
            policy.wait_starts(SYNC, 2, timeout_s=30)  # the neighbour keeps the worker busy before streaming starts
            with peer(srv.stream_url) as p:
                stream_until(p, lambda: len(policy.starts(STREAM)) >= starts_wanted, max_frames=20_000)
        finally:
            stop.set()
            neighbour.join(30)
    assert not failures, failures
    starts = policy.starts(STREAM)[:starts_wanted]
    sync_beside = [t for t in policy.starts(SYNC) if starts[0] <= t <= starts[-1]]
    slots = grid_slots(starts)
    missed = slots[-1] - (len(starts) - 1)
    rate_hz = (len(starts) - 1) / (starts[-1] - starts[0])
    lateness_ms = [round((t - starts[0] - slot * PERIOD_S) * 1e3, 1) for t, slot in zip(starts, slots, strict=True)]
    detail = f"slots {slots}, lateness ms {lateness_ms}, {rate_hz:.2f} Hz"
    # the neighbour really kept the worker busy: most of the time between streaming starts went to sync batches
    assert len(sync_beside) * SYNC_COMPUTE_S >= 0.5 * (starts[-1] - starts[0]), (len(sync_beside), detail)
    # never early and at most one start per grid point: the rate limit holds and nothing is made up in a burst
    assert all(b > a for a, b in zip(slots, slots[1:], strict=False)), detail
    # no accumulated drift: the wait for the sync batch in flight is made up within the period. Counting from
    # when the batch formed (the old schedule) added ~40 ms to every period here: ~4 grid points missed in 20.
    assert missed <= 1, detail


def test_a_stalled_stream_skips_the_grid_points_it_missed_instead_of_bursting(standin_server, peer) -> None:
    # the third inference takes 2.5 periods: grid points 3 and 4 pass while it runs
    policy = SchedulePolicy(stall_call=2, stall_s=2.5 * PERIOD_S)
    with standin_server(policy, rate_hz=RATE_HZ) as srv, peer(srv.stream_url) as p:
        stream_until(p, lambda: len(policy.starts(STREAM)) >= 6, max_frames=20_000)
    starts = policy.starts(STREAM)[:6]
    slots = grid_slots(starts)
    lateness_ms = [round((t - starts[0] - slot * PERIOD_S) * 1e3, 1) for t, slot in zip(starts, slots, strict=True)]
    detail = f"slots {slots}, lateness ms {lateness_ms}"
    # the frame that waited through the stall starts at once (as the stalled batch ends, half a period after grid
    # point 4, however late that batch began on a loaded machine); grid point 5 is the next start (a burst would
    # start again at once), and 3 is skipped, not made up
    assert slots == [0, 1, 2, 4, 5, 6], detail
    assert policy.stall_s <= starts[3] - starts[2] <= policy.stall_s + PERIOD_S / 4, detail
    # after the stall the session is back on its original grid, not on a new one counted from the late start
    assert all(late <= PERIOD_S / 4 * 1e3 for late in lateness_ms[4:]), detail
