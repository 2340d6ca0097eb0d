"""A client's session and its mailbox (latest frame wins), what passes through it (Frame in, Result out), the
session slots, the serving counters and each session's latency window: what the inference worker and the
connection handlers share.

Threading: the mailbox fields of ``Session`` are shared with the inference worker and are only touched with
the worker's lock held (the worker's methods take it); the counters and the latency windows have locks of their
own. Everything else runs on the event loop.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from oasis_client import wire
from oasis_client.wire import ErrorCode, ProtocolError
from oasis_server.policy import Observation, PolicyOutput


@dataclass
class Frame:
    """An accepted observation waiting for (or in) inference."""

    seq: int
    t: float  # the client's capture time, echoed back
    epoch: int
    observation: Observation
    received_at: float  # server monotonic time the frame's bytes arrived
    sync: bool
    dropped: int = 0  # frames superseded since the session's previous chunk; set when the worker takes it
    # the images as they came (JPEG bytes stay bytes, so the visualiser never re-encodes); kept only when visualising
    received_images: dict[str, np.ndarray | bytes] | None = None


@dataclass
class Result:
    """One frame's inference outcome: ``output``, or ``error`` when the batch failed."""

    frame: Frame
    output: PolicyOutput | None
    error: BaseException | None
    started_at: float  # monotonic, the batch's start
    finished_at: float


def result_timing(result: Result) -> wire.Timing:
    """Worker thread: where the frame's time went, up to now (its reply is about to go out)."""
    assert result.output is not None
    out, frame = result.output, result.frame
    return wire.Timing(
        queue_ms=(result.started_at - frame.received_at) * 1e3,
        preprocess_ms=out.preprocess_ms,
        model_ms=out.model_ms,
        postprocess_ms=out.postprocess_ms,
        server_ms=(time.monotonic() - frame.received_at) * 1e3,
    )


@dataclass
class ServingCounters:
    """Totals for /metrics; incremented from the event loop and the worker thread."""

    frames_received: int = 0
    frames_dropped: int = 0
    frames_inferred: int = 0
    sessions_opened: int = 0
    errors: dict[str, int] = field(default_factory=lambda: {code.value: 0 for code in ErrorCode})
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + n)

    def error(self, code: ErrorCode) -> None:
        with self._lock:
            self.errors[code.value] += 1


class LatencyWindow:
    """A session's served frames: latency (arrival to result) and queue wait (arrival to its batch's start).

    Quantiles are over the last ``SIZE`` frames (bounded memory and a sort per scrape of at most that many),
    count and sum over every frame since the session opened. The worker thread records, the event loop reads:
    a lock of its own, so a scrape never waits for a batch.
    """

    SIZE = 1000
    QUANTILES = (0.5, 0.9, 0.99)

    def __init__(self) -> None:
        self._latency: deque[float] = deque(maxlen=self.SIZE)
        self._queue: deque[float] = deque(maxlen=self.SIZE)
        self._count = 0
        self._sums = [0.0, 0.0]
        self._lock = threading.Lock()

    def record(self, latency_s: float, queue_s: float) -> None:
        with self._lock:
            self._latency.append(latency_s)
            self._queue.append(queue_s)
            self._count += 1
            self._sums[0] += latency_s
            self._sums[1] += queue_s

    def summaries(self) -> dict[str, tuple[list[float], float, int]]:
        """``{"latency": ..., "queue": ...}``, each (value per ``QUANTILES``, NaN before any frame; sum; count)."""
        with self._lock:
            windows = {"latency": sorted(self._latency), "queue": sorted(self._queue)}
            sums, count = list(self._sums), self._count
        return {
            name: ([nearest_rank(values, q) for q in self.QUANTILES], total, count)
            for (name, values), total in zip(windows.items(), sums, strict=True)
        }


def nearest_rank(ordered: list[float], q: float) -> float:
    """The ``q`` quantile of ascending ``ordered`` (the smallest value with at least q of them at or below it)."""
    if not ordered:
        return math.nan
    return ordered[max(0, math.ceil(q * len(ordered)) - 1)]


def next_grid_point(due: float | None, now: float, period_s: float) -> float:
    """A streaming session's next due time after an inference that started at ``now`` (``due`` <= ``now``).

    The session's starts keep to one grid, ``period_s`` apart from its first inference: a start delayed by the
    batch in flight is made up by the next period instead of pushing every later one back. Grid points that
    passed without an inference (no frame came, or the model is slower than the rate) are skipped, never made
    up in a burst. ``due`` None (no inference yet) starts the grid at ``now``.
    """
    if due is None:
        return now + period_s
    return due + (math.floor((now - due) / period_s) + 1) * period_s


class Session:
    """A client's state. Mailbox: at most one streaming frame (latest wins) plus a short FIFO of sync frames."""

    def __init__(self, session_id: int, kind: str, max_sync_pending: int) -> None:
        self.id = session_id
        self.kind = kind  # "native" | "openpi"
        self.max_sync_pending = max_sync_pending
        self.epoch = 0
        self.instruction: str | None = None
        self.client_hello: wire.ClientHello | None = None
        self.finished = asyncio.Event()  # set when the connection handler has returned
        # set by the connection handler: called on the worker thread with each inference result
        self.on_result: Callable[[Result], None] = lambda result: None
        # set by the connection handler: asks it to close the connection (event loop only)
        self.request_close: Callable[[int, str], None] = lambda code, reason: None
        # mailbox, guarded by the worker's lock
        self.pending: Frame | None = None
        self.sync_queue: deque[Frame] = deque()
        self.dropped_unreported = 0
        # monotonic time the next streaming inference may start, a point on the session's grid (None: any time)
        self.next_due: float | None = None
        # the worker's count of frames taken, at this session's last take (-1: never served): its place in line
        self.turn = -1
        self.closed = False
        # (epoch, frame time, targets) of the session's last chunk, which the next is compared with (worker thread)
        self.previous_chunk: tuple[int, float, np.ndarray] | None = None
        self.latency = LatencyWindow()  # recorded by the worker thread, read by /metrics

    # --- mailbox (worker lock held) ------------------------------------------------------------------------

    def put(self, frame: Frame) -> int:
        """Queue a frame; returns how many frames it superseded (0 or 1)."""
        if frame.sync:
            if len(self.sync_queue) >= self.max_sync_pending:
                raise ProtocolError(
                    ErrorCode.BAD_MESSAGE,
                    f"sync frame refused: {self.max_sync_pending} sync frames already wait for replies",
                    frame.seq,
                )
            self.sync_queue.append(frame)
            return 0
        superseded = int(self.pending is not None)
        self.dropped_unreported += superseded
        self.pending = frame
        return superseded

    def ready(self, now: float) -> bool:
        return bool(self.sync_queue) or (self.pending is not None and (self.next_due is None or now >= self.next_due))

    def due_at(self) -> float | None:
        """When this session becomes ready without new input, if it is waiting on its rate limit."""
        return self.next_due if self.pending is not None and not self.sync_queue else None

    def line_position(self) -> tuple[int, float]:
        """Where a ready session stands in the worker's line (the smallest goes first).

        Served least recently first, so the sessions that stay ready take turns, one frame each, and share the
        model equally; never served ones first of all, oldest frame first. (Ordering by the oldest frame alone
        let a session whose streaming frames came just before each batch, each superseding the last, look
        youngest and be cut every time, and a client pipelining sync frames hold the front for good.)
        """
        return self.turn, self.oldest_arrival()

    def oldest_arrival(self) -> float:
        arrivals = [
            frame.received_at for frame in (self.sync_queue[0] if self.sync_queue else None, self.pending) if frame
        ]
        return min(arrivals)

    def take(self, now: float, period_s: float, turn: int) -> Frame:
        """The next frame to infer: sync frames in order first, else the newest streaming frame; ``turn``: the
        worker's count of frames taken so far."""
        if self.sync_queue:
            frame = self.sync_queue.popleft()
        else:
            assert self.pending is not None, "take() on a session that is not ready"
            frame, self.pending = self.pending, None
            self.next_due = next_grid_point(self.next_due, now, period_s)
        frame.dropped, self.dropped_unreported = self.dropped_unreported, 0
        self.turn = turn
        return frame

    def return_dropped(self, frame: Frame) -> None:
        """The frame's inference failed: its drop count goes to the next chunk so the totals still add up."""
        self.dropped_unreported += frame.dropped

    def begin_epoch(self, instruction: str) -> tuple[int, int]:
        """Start an episode: returns (new epoch, streaming frames dropped because they belong to the old one)."""
        self.epoch += 1
        self.instruction = instruction
        stale = int(self.pending is not None)
        self.pending = None
        self.dropped_unreported += stale
        return self.epoch, stale

    def close(self) -> None:
        self.closed = True
        self.pending = None
        self.sync_queue.clear()


class SessionTable:
    """The session slots (``busy`` when none is free)."""

    def __init__(self, max_sessions: int, max_sync_pending: int) -> None:
        self.max_sessions = max_sessions
        self.max_sync_pending = max_sync_pending
        self._sessions: dict[int, Session] = {}
        self._next_id = 1

    def open(self, kind: str) -> Session | None:
        if len(self._sessions) >= self.max_sessions:
            return None
        session = Session(self._next_id, kind, self.max_sync_pending)
        self._next_id += 1
        self._sessions[session.id] = session
        return session

    def remove(self, session: Session) -> None:
        self._sessions.pop(session.id, None)

    def sessions(self) -> list[Session]:
        return list(self._sessions.values())

    def __len__(self) -> int:
        return len(self._sessions)
