"""With more ready sessions than ``max_batch``, the worker serves them in turn: none waits more than
ceil(N / max_batch) batches, and those that stay ready share the model equally.

The scheduler tests drive the real ``InferenceWorker`` thread with a fake clock and a policy that holds each
batch until the test releases it, so the frames that arrive while a batch is in flight are known exactly when
the next batch forms. The server test streams from several real WebSocket sessions and reads the per-session
latency summaries from /metrics.
"""

from __future__ import annotations

import math
import re
import threading
from typing import Any

import numpy as np
import pytest
from conftest import StandInPolicy, metric, poll_until

from oasis_client import wire

CAMERAS = ("front", "wrist")
RELEASE_TIMEOUT_S = 30.0


class FakeClock:
    """The worker's clock; only the test thread moves it, while the worker is held inside ``infer``."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class HeldPolicy:
    """A ``PolicyLike`` that records whose frames (``state[0]``) each batch holds and returns once released."""

    def __init__(self) -> None:
        from oasis_server.policy import PolicyMetadata  # imported late: oasis_server.policy imports torch

        self.metadata = PolicyMetadata(
            name="held",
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
        self.batches: list[list[int]] = []
        self.released = 0
        self.cond = threading.Condition()

    def infer(self, batch: list[Any]) -> list[Any]:
        from oasis_server.policy import PolicyOutput

        with self.cond:
            self.batches.append([int(o.state[0]) for o in batch])
            self.cond.notify_all()
            n = len(self.batches)
            assert self.cond.wait_for(lambda: self.released >= n, RELEASE_TIMEOUT_S), "batch never released"
        zeros = np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), np.zeros((8, 7), np.float32)
        return [PolicyOutput(*zeros) for _ in batch]

    def wait_batches(self, n: int) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.batches) >= n, RELEASE_TIMEOUT_S), f"no batch {n}"

    def release(self) -> None:
        with self.cond:
            self.released += 1
            self.cond.notify_all()


def observation(owner: int) -> Any:
    from oasis_server.policy import Observation

    tiny = np.zeros((8, 8, 3), np.uint8)
    return Observation({c: tiny for c in CAMERAS}, np.array([owner, 0, 0, 0, 0, 0, 0], np.float32), "task")


def run_schedule(n_stream: int, n_sync: int, max_batch: int, batches: int) -> list[list[int]]:
    """The owners of each of ``batches`` batches, every session kept ready all along.

    Sessions 0 .. n_stream-1 stream: each sends one frame per batch in flight, in the same order every time
    (session 0 first, the last one just before the batch ends), so each new frame supersedes the unserved one.
    Sessions n_stream .. stream every batch a sync frame, keeping their sync queues full (pipelining clients).
    The rate limit (1 ms) is shorter than a batch (a few ms): it never holds a session back here.
    """
    from oasis_server.server.mailbox import Frame, ServingCounters, Session
    from oasis_server.server.worker import InferenceWorker

    clock, policy = FakeClock(), HeldPolicy()
    worker = InferenceWorker(policy, rate_hz=1000.0, max_batch=max_batch, counters=ServingCounters(), clock=clock)
    sync_depth = 4
    sessions = [Session(i, "native", sync_depth) for i in range(n_stream + n_sync)]
    for s in sessions:
        worker.attach(s)
    seq = 0

    def arrivals() -> None:
        """What arrives while a batch is in flight, a frame per ms of the fake clock; then 1 ms until it ends."""
        nonlocal seq
        for s in sessions:
            sync = s.id >= n_stream
            for _ in range(sync_depth - len(s.sync_queue) if sync else 1):
                clock.now += 0.001
                seq += 1
                worker.submit(s, Frame(seq, 0.0, 0, observation(s.id), clock.now, sync))
        clock.now += 0.001

    arrivals()  # the first batch forms from these once the worker starts
    worker.start()
    try:
        for k in range(1, batches + 1):
            policy.wait_batches(k)  # batch k is in flight: the worker holds no lock and reads no clock now
            arrivals()
            policy.release()
    finally:
        worker.stop()
        policy.release()  # a batch formed after the last release returns too
    return policy.batches[:batches]


@pytest.mark.parametrize(
    ("n_stream", "n_sync", "max_batch"),
    [(6, 0, 2), (7, 0, 3), (2, 1, 1), (3, 2, 2)],
    ids=["6-streams-batch-2", "7-streams-batch-3", "2-streams-1-sync-batch-1", "3-streams-2-sync-batch-2"],
)
def test_ready_sessions_take_turns_each_within_ceil_n_over_max_batch_batches(
    n_stream: int, n_sync: int, max_batch: int
) -> None:
    n = n_stream + n_sync
    batches = run_schedule(n_stream, n_sync, max_batch, batches=8 * n)
    window = math.ceil(n / max_batch)
    assert all(len(b) == max_batch and len(set(b)) == len(b) for b in batches), batches  # full, one frame each
    for session in range(n):
        served = [k for k, owners in enumerate(batches) if session in owners]
        gaps = [b - a for a, b in zip([-1, *served], [*served, len(batches)], strict=True)]
        # starved: a session whose frames always arrive last looked youngest at every batch and was always cut
        assert served and max(gaps) <= window, f"session {session} served in batches {served} of {batches}"
    # and they take turns: 8 * n batches of max_batch frames are 8 * max_batch frames each, whatever the phases
    # (first come, first served by the oldest waiting frame kept the bound but gave sessions 4-6 of 7 two
    # thirds of the others' share: ties between sessions served in one batch always went to the early phases)
    shares = [sum(owners.count(session) for owners in batches) for session in range(n)]
    assert shares == [8 * max_batch] * n, (shares, batches)


# --- per-session latency summaries in /metrics ---------------------------------------------------------------

SUMMARY = re.compile(r'^oasis_session_(latency|queue)_seconds\{session="(\d+)",quantile="([0-9.]+)"\} (\S+)$', re.M)


def session_samples(text: str) -> dict[tuple[str, int, str], float]:
    """(latency|queue, session id, quantile or "count"/"sum") -> value, from /metrics text."""
    samples = {(m[1], int(m[2]), m[3]): float(m[4]) for m in SUMMARY.finditer(text)}
    for m in re.finditer(r'^oasis_session_(latency|queue)_seconds_(count|sum)\{session="(\d+)"\} (\S+)$', text, re.M):
        samples[(m[1], int(m[3]), m[2])] = float(m[4])
    return samples


def stream_frame(owner: int, seq: int) -> wire.Obs:
    tiny = np.zeros((8, 8, 3), np.uint8)
    state = np.array([owner, 0, 0, 0, 0, 0, 0], np.float32)
    return wire.Obs(seq=seq, t=float(seq), images={c: tiny for c in CAMERAS}, state=state)


def test_metrics_report_each_open_sessions_latency_quantiles(standin_server, peer) -> None:
    chunks_each = 5
    with standin_server(StandInPolicy(delay_s=0.002), rate_hz=50.0, max_batch=2) as srv:
        with peer(srv.stream_url) as gone, peer(srv.stream_url) as b, peer(srv.stream_url) as c:
            streams = {1: gone, 2: b, 3: c}
            for p in streams.values():
                assert isinstance(p.request(wire.Reset("stream")), wire.ResetAck)
            for owner, p in streams.items():  # one frame each, the next once its chunk is back: nothing dropped
                p.send(stream_frame(owner, 0))
            for seq in range(1, chunks_each + 1):
                for owner, p in streams.items():
                    chunk = p.recv()
                    assert isinstance(chunk, wire.Chunk) and chunk.actions[0, 0] == owner, chunk
                    if seq < chunks_each:
                        p.send(stream_frame(owner, seq))
            status, text = srv.get("/metrics")
            assert status == 200
            samples = session_samples(text)
            ids = sorted({sid for _, sid, _ in samples})
            assert len(ids) == 3 and metric(text, "oasis_sessions") == 3, text
            for sid in ids:
                for kind in ("latency", "queue"):
                    assert samples[(kind, sid, "count")] == chunks_each, text
                    p50, p99 = samples[(kind, sid, "0.5")], samples[(kind, sid, "0.99")]
                    assert 0 <= p50 <= samples[(kind, sid, "0.9")] <= p99 <= samples[(kind, sid, "sum")], text
                # each frame's latency is its wait in the queue plus its batch's compute (at least the 2 ms sleep)
                assert samples[("latency", sid, "0.5")] >= samples[("queue", sid, "0.5")] + 0.002, text
                assert samples[("latency", sid, "sum")] >= samples[("queue", sid, "sum")] + chunks_each * 0.002
            gone.ws.close()
            poll_until(lambda: metric(srv.get("/metrics")[1], "oasis_sessions") == 2)
            left = session_samples(srv.get("/metrics")[1])
            # the closed session's lines are gone, the open ones keep theirs
            assert {sid for _, sid, _ in left} == set(ids[1:]), left
            with peer(srv.stream_url):
                poll_until(lambda: metric(srv.get("/metrics")[1], "oasis_sessions") == 3)
                fresh = session_samples(srv.get("/metrics")[1])
                new = {sid for _, sid, _ in fresh} - set(ids)
                assert len(new) == 1, fresh
                # a session with no frame served yet: count 0, no quantile to tell (NaN, as Prometheus has it)
                (sid,) = new
                assert fresh[("latency", sid, "count")] == 0 and math.isnan(fresh[("latency", sid, "0.99")]), fresh


def test_a_latency_window_keeps_quantiles_over_its_last_frames_and_totals_over_all() -> None:
    from oasis_server.server.mailbox import LatencyWindow

    window = LatencyWindow()
    assert all(math.isnan(v) for v in window.summaries()["latency"][0])  # nothing served: no quantile
    old = LatencyWindow.SIZE // 2
    for i in range(old + LatencyWindow.SIZE):  # a slow start (10 s each), then SIZE frames of 1..SIZE ms
        window.record(10.0 if i < old else (i - old + 1) / 1e3, 0.0)
    quantiles, total, count = window.summaries()["latency"]
    # the slow start has left the window, not the totals; nearest rank: p50 is the 500th of 1000, p99 the 990th
    assert quantiles == [0.5, 0.9, 0.99], quantiles
    assert count == old + LatencyWindow.SIZE and total == pytest.approx(10.0 * old + 500.5), (total, count)
