"""Streaming at oasis-serve: 30 Hz camera frames against a policy of fixed 30 ms compute.

oasis-serve runs as a subprocess serving ``FixedDelayPolicy`` (a benchmark-only stand-in: sleeps 30 ms, returns
zeros); the robot side is the project's ``StreamClient`` sending two 224x224x3 frames at 30 Hz. Printed:

- achieved inference rate (chunks per second of streaming; target the server's 20 Hz within 5 %),
- staleness of the frame used at inference start (its wait from arrival to inference; p99 target <= one frame
  period), and the capture-to-chunk latency seen by the client,
- frames dropped by the server (must equal frames sent minus frames inferred),
- the server's RSS growth between the end of the first 10 % of the run and its end (target < 5 MB).

    python benchmarks/stream.py [--seconds 60] [--fps 30] [--rate-hz 20] [--compute-ms 30]

Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from oasis_client.executor import ChunkArrival
from oasis_client.streaming import StreamClient

CAMERAS = ["front", "wrist"]


class FixedDelayPolicy:
    """Benchmark-only stand-in: each batch takes ``compute_s`` (a sleep standing for GPU time), returns zeros."""

    def __init__(self, compute_s: float) -> None:
        from oasis_server.policy import PolicyMetadata

        self.compute_s = compute_s
        self.metadata = PolicyMetadata(
            name=f"fixed-delay-{compute_s * 1e3:.0f}ms",
            sha256="0" * 64,
            params=0,
            cameras=CAMERAS,
            image_size=(224, 224),
            chunk_size=8,
            state_dim=7,
            action_dim=7,
            trajectory_frame=CAMERAS[0],
            action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
        )

    def infer(self, batch: list) -> list:
        from oasis_server.policy import PolicyOutput

        start = time.perf_counter()
        time.sleep(self.compute_s)
        model_ms = (time.perf_counter() - start) * 1e3
        zeros = np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), np.zeros((8, 7), np.float32)
        return [PolicyOutput(*zeros, model_ms=model_ms) for _ in batch]


def serve(rate_hz: float, compute_ms: float) -> None:
    """The server subprocess."""
    from oasis_server.server import ServerSettings
    from oasis_server.server.app import bind_socket, run_server

    sock = bind_socket("127.0.0.1", 0)
    print(f"PORT {sock.getsockname()[1]}", flush=True)
    run_server(
        ServerSettings(port=0, rate_hz=rate_hz),
        lambda: FixedDelayPolicy(compute_ms / 1e3),
        sock,
        on_ready=lambda policy: print("READY", flush=True),
    )


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="how long to stream (default 60)")
    parser.add_argument("--fps", type=float, default=30.0, help="camera frame rate (default 30)")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="the server's --rate-hz (default 20)")
    parser.add_argument("--compute-ms", type=float, default=30.0, help="FixedDelayPolicy compute time (default 30)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)  # internal: the server process
    args = parser.parse_args()
    if args.serve:
        serve(args.rate_hz, args.compute_ms)
        return

    server = subprocess.Popen(
        [sys.executable, __file__, "--serve", "--rate-hz", str(args.rate_hz), "--compute-ms", str(args.compute_ms)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout is not None
    port = 0
    for line in server.stdout:
        port = int(line.split()[1]) if line.startswith("PORT ") else port
        if line.startswith("READY"):
            break
    arrivals: list[ChunkArrival] = []
    lock = threading.Lock()

    def on_chunk(arrival: ChunkArrival) -> None:
        with lock:
            arrivals.append(arrival)

    rng = np.random.default_rng(0)
    images = {name: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for name in CAMERAS}
    state = np.zeros(7, np.float32)
    period = 1.0 / args.fps
    try:
        with StreamClient(f"ws://127.0.0.1:{port}", on_chunk=on_chunk, recv_timeout_s=5.0) as client:
            client.wait_connected(30)
            client.reset("pick up the red block")
            start = time.monotonic()
            rss_start = None
            offered = int(args.seconds * args.fps)
            for tick in range(offered):
                deadline = start + tick * period
                time.sleep(max(0.0, deadline - time.monotonic()))  # pacing the camera, not synchronisation
                if client.send(images, state, t=time.monotonic()) is None:
                    raise SystemExit("lost the connection mid-run")
                if rss_start is None and tick >= 0.1 * args.seconds * args.fps:
                    rss_start = rss_mb(server.pid)
            streamed_s = time.monotonic() - start
            # the last frames still get their chunks: wait until every frame is on the wire and accounted for
            drain_deadline = time.monotonic() + 10
            while time.monotonic() < drain_deadline:
                stats = client.stats()
                with lock:
                    answered = sum(a.chunk.dropped for a in arrivals) + len(arrivals)
                if stats.frames_sent + stats.frames_replaced == offered and answered >= stats.frames_sent:
                    break
                client.get_chunk(timeout_s=0.05)
            sent = stats.frames_sent
            rss_end = rss_mb(server.pid)
    finally:
        server.terminate()
        server.wait(30)

    with lock:
        chunks = list(arrivals)
    inferred = len(chunks)
    dropped = sum(a.chunk.dropped for a in chunks)
    staleness = np.array([a.chunk.timing.queue_ms for a in chunks])
    latency = np.array([(a.received_at - a.chunk.t) * 1e3 for a in chunks])
    rate = inferred / streamed_s
    frame_ms = 1e3 / args.fps
    assert rss_start is not None
    setup = f"{args.fps:g} fps into a {args.compute_ms:g} ms policy, rate_hz {args.rate_hz:g}"
    print(f"streamed {streamed_s:.1f} s at {setup}")
    print(f"frames sent {sent} (client-side replaced {stats.frames_replaced}), inferred {inferred}, dropped {dropped}")
    print(
        f"inference rate     {rate:6.2f} Hz   target {args.rate_hz:g} Hz +-5 %: "
        f"{'ok' if abs(rate - args.rate_hz) <= 0.05 * args.rate_hz else 'MISSED'}"
    )
    print(
        f"staleness at start p50 {np.percentile(staleness, 50):5.1f} ms  p99 {np.percentile(staleness, 99):5.1f} ms  "
        f"max {staleness.max():5.1f} ms   target p99 <= {frame_ms:.1f} ms: "
        f"{'ok' if np.percentile(staleness, 99) <= frame_ms else 'MISSED'}"
    )
    print(f"capture -> chunk   p50 {np.percentile(latency, 50):5.1f} ms  p99 {np.percentile(latency, 99):5.1f} ms")
    verdict = "ok" if dropped == sent - inferred else "MISSED"
    print(f"dropped == sent - inferred: {dropped} == {sent - inferred}: {verdict}")
    growth = rss_end - rss_start
    print(
        f"server RSS {rss_start:.1f} -> {rss_end:.1f} MB (growth {growth:+.2f} MB, target < 5 MB: "
        f"{'ok' if growth < 5 else 'MISSED'})"
    )


if __name__ == "__main__":
    main()
