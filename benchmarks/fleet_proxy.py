"""What Ray Serve's proxy adds to a frame: the same checkpoint behind ``oasis-serve`` and behind ``oasis-fleet``.

One ``oasis-serve`` and one ``oasis-fleet`` (one replica, its proxy on loopback) serve the same checkpoint at once.
A client sends sync frames (two ``--image-size`` RGB cameras each) to both in turn and times each frame's round
trip, send to chunk; the frames alternate between the two, so both see the same machine. Printed: p50 / p90 / p99
of each, and the proxy's added latency (fleet minus direct) at p50 and p99 with their ratio. The checkpoint is a
random one from ``--config`` (compute, not weights, is measured) unless ``--ckpt`` names one.

    .venv-fleet/bin/python benchmarks/fleet_proxy.py [--frames 300] [--image-size 224] [--device cpu]

Run it with a Python that has Ray Serve (``pip install '.[fleet]'``; ``make test`` builds .venv-fleet). Not a test:
it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import websockets.sync.client
import yaml

from oasis_client import wire

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"
TOKEN = "fleet-proxy-benchmark"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start(command: list[str], ready: str, timeout_s: float = 300.0) -> tuple[subprocess.Popen[str], list[str]]:
    """A server subprocess, once its log shows ``ready``; a thread drains the log so its pipe never fills."""
    proc = subprocess.Popen(
        command, stderr=subprocess.STDOUT, stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    assert proc.stdout is not None
    log: list[str] = []
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        log.append(line)
        if ready in line:
            threading.Thread(target=log.extend, args=(proc.stdout,), daemon=True).start()
            return proc, log
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError(f"{command[2]} was not ready:\n{''.join(log[-30:])}")


def stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # what is left of Ray's processes
    except ProcessLookupError:
        pass


def round_trips(urls: list[str], frames: int, image_size: int) -> list[np.ndarray]:
    """Milliseconds from send to chunk per frame, per url; the frames alternate between the urls."""
    rng = np.random.default_rng(0)
    headers = {"Authorization": f"Bearer {TOKEN}"}  # the fleet's; oasis-serve without a token ignores it
    connections = [
        websockets.sync.client.connect(url, compression=None, open_timeout=60, additional_headers=headers)
        for url in urls
    ]
    try:
        cameras = [wire.decode_server_message(ws.recv(timeout=60)).cameras for ws in connections]
        for ws in connections:
            ws.send(wire.encode(wire.Reset(instruction="pick up the red block")))
            wire.decode_server_message(ws.recv(timeout=30))
        times: list[list[float]] = [[] for _ in urls]
        for seq in range(frames):
            images = {c: rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8) for c in cameras[0]}
            state = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0, 0.0], np.float32)
            for i, ws in enumerate(connections):
                frame = wire.encode(wire.Obs(seq=seq, t=time.monotonic(), images=images, state=state, sync=True))
                started = time.perf_counter()
                ws.send(frame)
                answer = wire.decode_server_message(ws.recv(timeout=60))
                elapsed = (time.perf_counter() - started) * 1e3
                assert isinstance(answer, wire.Chunk) and answer.seq == seq, answer
                if seq >= 10:  # the first frames warm both paths up
                    times[i].append(elapsed)
        return [np.asarray(t) for t in times]
    finally:
        for ws in connections:
            ws.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", help="checkpoint to serve (default: a random one from --config)")
    parser.add_argument("--config", default=str(CONFIGS / "oasis-tiny.yaml"), help="model config for that one")
    parser.add_argument("--frames", type=int, default=300, help="frames to each server (default 300)")
    parser.add_argument("--image-size", type=int, default=224, help="camera frame side, pixels (default 224)")
    parser.add_argument("--device", default="cpu", help="both servers' device (default cpu)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each (default 1)")
    parser.add_argument(
        "--proxy", choices=["haproxy", "serve"], default="haproxy", help="oasis-fleet's (default haproxy)"
    )
    args = parser.parse_args()
    try:
        import ray  # noqa: F401  (oasis-fleet's subprocess needs it; say so here, before anything starts)
    except ImportError:
        print("fleet_proxy.py: Ray Serve is not installed here: pip install '.[fleet]'", file=sys.stderr)
        return 2

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.ckpt or str(Path(tmp) / "random.safetensors")
        if not args.ckpt:
            init = "import sys; from oasis_server.cli import ckpt_main; sys.exit(ckpt_main())"
            command = [sys.executable, "-c", init, "init", "--config", args.config, "--out", ckpt, "--seed", "0"]
            subprocess.run(command, check=True, capture_output=True)
        direct_port, fleet_port = free_port(), free_port()
        config = Path(tmp) / "fleet.yaml"
        config.write_text(
            yaml.safe_dump(
                {
                    "checkpoint": ckpt,
                    "replicas": 1,
                    "gpus_per_replica": 1 if args.device == "cuda" else 0,
                    "cpus_per_replica": 1,
                    "device": args.device,
                    "threads": args.threads,
                    "port": fleet_port,
                    "proxy": args.proxy,
                    "token": TOKEN,  # under haproxy the replicas' ports listen on every interface
                }
            )
        )
        serve = [sys.executable, "-c", "import sys; from oasis_server.cli import serve_main; sys.exit(serve_main())"]
        serve += ["--ckpt", ckpt, "--port", str(direct_port), "--device", args.device, "--threads", str(args.threads)]
        direct, _ = start(serve, "oasis-serve: ready at")
        try:
            fleet, _ = start(
                [sys.executable, "-m", "oasis_server.fleet", "--config", str(config)], "oasis-fleet: ready"
            )
            try:
                urls = [f"ws://127.0.0.1:{port}/v1/stream" for port in (direct_port, fleet_port)]
                direct_ms, fleet_ms = round_trips(urls, args.frames, args.image_size)
            finally:
                stop(fleet)
        finally:
            stop(direct)

    frame_kb = 2 * args.image_size * args.image_size * 3 / 1024
    print(
        f"{len(direct_ms)} sync frames each ({frame_kb:.0f} KB of images a frame), alternating, {args.device}, "
        f"proxy {args.proxy}"
    )
    for name, ms in (("oasis-serve (baseline)", direct_ms), ("oasis-fleet via proxy", fleet_ms)):
        p50, p90, p99 = np.percentile(ms, [50, 90, 99])
        print(f"  {name:24s} p50 {p50:6.2f} ms  p90 {p90:6.2f} ms  p99 {p99:6.2f} ms")
    added50 = float(np.median(fleet_ms) - np.median(direct_ms))
    added99 = float(np.percentile(fleet_ms, 99) - np.percentile(direct_ms, 99))
    ratio = float(np.median(fleet_ms) / np.median(direct_ms))
    print(f"  the proxy adds {added50:.2f} ms at p50 (x{ratio:.3f} the baseline), {added99:.2f} ms at p99")
    return 0


if __name__ == "__main__":
    sys.exit(main())
