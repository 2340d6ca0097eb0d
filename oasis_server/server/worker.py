"""The InferenceWorker: the one thread that runs the model.

It batches the sessions that are ready (a sync frame waiting, or a streaming frame whose session's rate limit
has passed), runs ``policy.infer`` on the batch off the event loop, and hands each result to its session's
``on_result`` (which posts it back to the loop with ``call_soon_threadsafe``).
"""

from __future__ import annotations

import bisect
import itertools
import logging
import threading
import time
from collections.abc import Callable

from oasis_client.wire import ErrorCode
from oasis_server.policy import PolicyLike, PolicyOutput
from oasis_server.server.mailbox import Frame, Result, ServingCounters, Session

log = logging.getLogger("oasis_server.worker")

LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)


class LatencyHistogram:
    """A Prometheus-style cumulative histogram, safe to observe from any thread."""

    def __init__(self, buckets: tuple[float, ...] = LATENCY_BUCKETS_S) -> None:
        self.buckets = buckets
        self._counts = [0] * (len(buckets) + 1)  # the last one is +Inf
        self._sum = 0.0
        self._lock = threading.Lock()

    def observe(self, seconds: float) -> None:
        with self._lock:
            self._counts[bisect.bisect_left(self.buckets, seconds)] += 1
            self._sum += seconds

    def snapshot(self) -> tuple[list[int], float, int]:
        """(cumulative counts per bucket incl. +Inf, sum, count)."""
        with self._lock:
            cumulative, running = [], 0
            for n in self._counts:
                running += n
                cumulative.append(running)
            return cumulative, self._sum, running


class InferenceWorker:
    """Owns the policy; schedules sessions; at most ``rate_hz`` streaming inferences per session."""

    def __init__(
        self,
        policy: PolicyLike,
        *,
        rate_hz: float,
        max_batch: int,
        counters: ServingCounters,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy = policy
        self.period_s = 1.0 / rate_hz
        self.max_batch = max_batch
        self.counters = counters
        self.latency = LatencyHistogram()
        self._clock = clock
        self._cond = threading.Condition()
        self._sessions: list[Session] = []
        self._in_flight = 0
        self._turns = itertools.count()  # frames taken so far: each take's turn, the sessions' line order
        self._paused = False
        self._stopping = False
        self._thread: threading.Thread | None = None  # the thread in run()

    # --- event-loop side -----------------------------------------------------------------------------------

    def start(self) -> None:
        """Serve on a thread of its own (the app serves on the thread that loaded the policy: see ``run``)."""
        threading.Thread(target=self.run, name="oasis-inference", daemon=True).start()

    def attach(self, session: Session) -> None:
        with self._cond:
            self._sessions.append(session)

    def detach(self, session: Session) -> None:
        """The client left: its queued frames are discarded now; a result already in flight is ignored."""
        with self._cond:
            session.close()
            if session in self._sessions:
                self._sessions.remove(session)

    def submit(self, session: Session, frame: Frame) -> None:
        """Mailbox a frame (raises ``ProtocolError`` when a session has too many sync frames waiting)."""
        with self._cond:
            superseded = session.put(frame)
            self._cond.notify()
        self.counters.add("frames_received")
        if superseded:
            self.counters.add("frames_dropped", superseded)

    def begin_epoch(self, session: Session, instruction: str) -> int:
        with self._cond:
            epoch, stale = session.begin_epoch(instruction)
        if stale:
            self.counters.add("frames_dropped", stale)
        return epoch

    @property
    def in_flight(self) -> int:
        """Frames in the batch being inferred right now."""
        with self._cond:
            return self._in_flight

    def pause(self, timeout_s: float) -> bool:
        """Take no new batch and wait for the one in flight; True when idle. (Blocks: call via to_thread.)"""
        with self._cond:
            self._paused = True
            return self._cond.wait_for(lambda: self._in_flight == 0, timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread() and thread.is_alive():
            thread.join(timeout_s)

    # --- worker thread -------------------------------------------------------------------------------------

    def _next_batch(self) -> list[tuple[Session, Frame]] | None:
        """Wait (lock held) until some sessions are ready; take one frame from each, in line order.

        The line (``Session.line_position``) puts a served session behind every one that was not, so of N
        sessions, one that is ready is in one of the next ceil(N / max_batch) batches (the next one when
        N <= max_batch), and sessions that stay ready take turns.
        """
        while not self._stopping:
            timeout = None
            if not self._paused:
                now = self._clock()
                ready = [s for s in self._sessions if s.ready(now)]
                if ready:
                    ready.sort(key=Session.line_position)
                    batch = [(s, s.take(now, self.period_s, next(self._turns))) for s in ready[: self.max_batch]]
                    self._in_flight = len(batch)
                    return batch
                due = [t for t in (s.due_at() for s in self._sessions) if t is not None]
                if due:
                    timeout = max(0.0, min(due) - now)
            self._cond.wait(timeout)
        return None

    def run(self) -> None:
        """Serve on the calling thread until ``stop``. The app calls it on the thread that loaded the policy and
        warmed it up: torch.compile's CUDA graphs (``--compile reduce-overhead``) belong to the thread that recorded
        them, and another thread would record them all again on its first frames."""
        with self._cond:
            self._thread = threading.current_thread()
        while True:
            with self._cond:
                batch = self._next_batch()
            if batch is None:
                return
            started = self._clock()
            outputs: list[PolicyOutput] | None = None
            error: BaseException | None = None
            try:
                outputs = self.policy.infer([frame.observation for _, frame in batch])
                if len(outputs) != len(batch):
                    raise RuntimeError(f"policy returned {len(outputs)} outputs for a batch of {len(batch)}")
            except Exception as e:
                log.exception("inference failed for a batch of %d", len(batch))
                outputs, error = None, e
            finished = self._clock()
            self.latency.observe(finished - started)
            if outputs is not None:
                self.counters.add("frames_inferred", len(batch))
            for i, (session, frame) in enumerate(batch):
                output = outputs[i] if outputs is not None else None
                if output is None:
                    self.counters.error(ErrorCode.INTERNAL)
                    with self._cond:
                        session.return_dropped(frame)
                if session.closed:
                    continue
                if output is not None:
                    session.latency.record(finished - frame.received_at, started - frame.received_at)
                try:
                    session.on_result(Result(frame, output, error, started, finished))
                except Exception:
                    log.exception("session %d: delivering a result failed", session.id)
            with self._cond:
                self._in_flight = 0
                self._cond.notify_all()
