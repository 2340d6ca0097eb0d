"""A streaming session's chunk rate at oasis-serve, alone and beside a sync session, in one server process.

oasis-serve runs as a subprocess serving ``FixedDelayPolicy`` (stream.py's stand-in: each batch sleeps
``--compute-ms``, default 14, the tiny model's step on a GPU box) or, with ``--ckpt``, a real checkpoint (e.g.
one from ``oasis-ckpt init``). A streaming client (the project's ``StreamClient``) sends two 224x224x3 frames at
``--fps`` for ``--seconds``, first alone, then while a ``PolicyClient`` asks for one sync chunk after another.
Printed: the streaming session's chunk rate in both runs and their ratio (target: beside / alone >= 0.95, both
at the server's rate), and the mean ``policy.infer`` time from /metrics. Before sessions kept to a fixed grid,
each period grew by the wait for the sync batch in flight: 19.8 Hz alone, 17.8 Hz beside at 14 ms compute.

    python benchmarks/sync_neighbour.py [--seconds 10] [--fps 30] [--rate-hz 20] [--compute-ms 14] [--ckpt PATH]

Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import threading
import time
import urllib.request
from typing import TYPE_CHECKING

import numpy as np
from stream import FixedDelayPolicy  # benchmarks/ is this script's directory

from oasis_client.connection import PolicyClient
from oasis_client.streaming import StreamClient

if TYPE_CHECKING:
    from oasis_server.policy import PolicyLike


def serve(ckpt: str | None, compute_ms: float, rate_hz: float) -> None:
    """The server subprocess."""
    from oasis_server.server import ServerSettings
    from oasis_server.server.app import bind_socket, run_server

    def load() -> PolicyLike:
        if ckpt is None:
            return FixedDelayPolicy(compute_ms / 1e3)
        from oasis_server.policy import Policy

        policy = Policy.from_checkpoint(ckpt)
        policy.warmup()
        return policy

    sock = bind_socket("127.0.0.1", 0)
    print(f"PORT {sock.getsockname()[1]}", flush=True)
    run_server(ServerSettings(port=0, rate_hz=rate_hz), load, sock, on_ready=lambda policy: print("READY", flush=True))


def start_server(ckpt: str | None, compute_ms: float, rate_hz: float) -> tuple[subprocess.Popen[str], int]:
    command = [sys.executable, __file__, "--serve", "--compute-ms", str(compute_ms), "--rate-hz", str(rate_hz)]
    command += ["--ckpt", ckpt] if ckpt is not None else []
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = 0
    for line in proc.stdout:
        port = int(line.split()[1]) if line.startswith("PORT ") else port
        if line.startswith("READY"):
            return proc, port
    raise RuntimeError(f"the server exited with {proc.wait()} before it was ready")


def inference_seconds(port: int) -> tuple[float, int]:
    """(sum, count) of the server's oasis_inference_seconds histogram."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as response:
        text = response.read().decode()
    found = {name: float(v) for name, v in re.findall(r"^oasis_inference_seconds_(sum|count) (\S+)$", text, re.M)}
    return found["sum"], int(found["count"])


def streaming_rate(port: int, seconds: float, fps: float, beside_sync: bool) -> tuple[float, float]:
    """(chunks per second of the streaming session, mean policy.infer ms over the run)."""
    url = f"ws://127.0.0.1:{port}"
    stop = threading.Event()
    sync_chunks = 0

    def sync_neighbour() -> None:
        nonlocal sync_chunks
        with PolicyClient(url) as client:
            client.reset("stack the cups")
            assert client.hello is not None
            images = {name: np.zeros((224, 224, 3), np.uint8) for name in client.hello.cameras}
            while not stop.is_set():
                client.infer(images, np.zeros(7, np.float32))
                sync_chunks += 1

    rng = np.random.default_rng(0)
    with StreamClient(url, recv_timeout_s=5.0) as client:
        hello = client.wait_connected(30)
        client.reset("pick up the red block")
        images = {name: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for name in hello.cameras}
        neighbour = threading.Thread(target=sync_neighbour, daemon=True)
        if beside_sync:
            neighbour.start()
            while sync_chunks < 3 and neighbour.is_alive():  # the neighbour is busy before the clock starts
                time.sleep(0.01)  # polling a counter, bounded by the neighbour's own timeouts
        compute_before = inference_seconds(port)
        chunks_before = client.stats().chunks
        start = time.monotonic()
        for tick in range(int(seconds * fps)):
            time.sleep(max(0.0, start + tick / fps - time.monotonic()))  # pacing the camera, not synchronisation
            if client.send(images, np.zeros(7, np.float32), t=time.monotonic()) is None:
                raise SystemExit("lost the connection mid-run")
        elapsed = time.monotonic() - start
        chunks = client.stats().chunks - chunks_before
        compute_after = inference_seconds(port)
        stop.set()
    if beside_sync:
        neighbour.join(30)
    total_s, count = (after - before for after, before in zip(compute_after, compute_before, strict=True))
    return chunks / elapsed, total_s / max(count, 1) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="how long each run streams (default 10)")
    parser.add_argument("--fps", type=float, default=30.0, help="camera frame rate (default 30)")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="the server's --rate-hz (default 20)")
    parser.add_argument("--compute-ms", type=float, default=14.0, help="FixedDelayPolicy compute time (default 14)")
    parser.add_argument("--ckpt", help="serve this checkpoint instead of FixedDelayPolicy")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)  # internal: the server process
    args = parser.parse_args()
    if args.serve:
        serve(args.ckpt, args.compute_ms, args.rate_hz)
        return

    server, port = start_server(args.ckpt, args.compute_ms, args.rate_hz)
    try:
        alone, alone_ms = streaming_rate(port, args.seconds, args.fps, beside_sync=False)
        beside, beside_ms = streaming_rate(port, args.seconds, args.fps, beside_sync=True)
    finally:
        server.terminate()
        server.wait(30)
    served = args.ckpt or f"FixedDelayPolicy({args.compute_ms:g} ms)"
    print(f"{args.fps:g} fps into {served}, rate_hz {args.rate_hz:g}, {args.seconds:g} s a run")
    print(f"streaming alone          {alone:6.2f} Hz   policy.infer {alone_ms:5.1f} ms mean")
    print(f"streaming beside sync    {beside:6.2f} Hz   policy.infer {beside_ms:5.1f} ms mean")
    ratio = beside / alone
    print(f"beside / alone           {ratio:6.3f}     target >= 0.95: {'ok' if ratio >= 0.95 else 'MISSED'}")


if __name__ == "__main__":
    main()
