"""Transport cost of oasis-serve: round trip minus model time, against a plain websockets server, same run.

Both servers run as subprocesses on loopback and receive the same frames: two 224x224x3 uint8 images + state +
instruction, once raw and once as JPEG (q90). The baseline is a plain ``websockets`` server (compression off)
that answers every frame with a chunk-sized reply without looking at it. oasis-serve answers ``sync`` frames
through its whole path (decode, checks, JPEG decode, mailbox, worker thread, encode) serving ``NullPolicy``, a
benchmark-only stand-in that returns zeros at once, or ``--ckpt`` for a real model; the policy's own time
(preprocess + model + postprocess, as the chunk reports it) is subtracted from the round trip.

    python benchmarks/transport.py [--iterations 1000] [--ckpt model.safetensors]

Targets: oasis-serve's overhead over the baseline <= 1 ms at p50, and its round trip <= 2x the baseline's.
Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import websockets.asyncio.server
import websockets.sync.client

from oasis_client import wire

CAMERAS = ["front", "wrist"]


def _zeros_chunk(seq: int) -> wire.Chunk:
    return wire.Chunk(
        seq=seq,
        t=0.0,
        epoch=1,
        actions=np.zeros((8, 7), np.float32),
        trajectory=np.zeros((8, 6), np.float32),
        targets=np.zeros((8, 7), np.float32),
        timing=wire.Timing(0.0, 0.0, 0.0, 0.0, 0.0),
        dropped=0,
    )


class NullPolicy:
    """Benchmark-only stand-in: zeros at once, so a round trip is all transport."""

    def __init__(self) -> None:
        from oasis_server.policy import PolicyMetadata

        self.metadata = PolicyMetadata(
            name="null",
            sha256="0" * 64,
            params=0,
            cameras=CAMERAS,
            image_size=(224, 224),
            chunk_size=8,
            state_dim=7,
            action_dim=7,
            action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
            trajectory_frame=CAMERAS[0],
        )

    def infer(self, batch: list) -> list:
        from oasis_server.policy import PolicyOutput

        zeros = _zeros_chunk(0)
        return [PolicyOutput(zeros.actions, zeros.trajectory, zeros.targets) for _ in batch]


# --- the two servers (run as subprocesses of this script) -------------------------------------------------


def serve_oasis(ckpt: str | None) -> None:
    from oasis_server.server import ServerSettings
    from oasis_server.server.app import bind_socket, run_server

    def load() -> object:
        if ckpt is None:
            return NullPolicy()
        from oasis_server.policy import Policy

        policy = Policy.from_checkpoint(ckpt)
        policy.warmup()
        return policy

    sock = bind_socket("127.0.0.1", 0)
    print(f"PORT {sock.getsockname()[1]}", flush=True)
    run_server(ServerSettings(port=0), load, sock, on_ready=lambda policy: print("READY", flush=True))


def serve_echo() -> None:
    reply = wire.encode(_zeros_chunk(0))

    async def answer(ws: websockets.asyncio.server.ServerConnection) -> None:
        async for _ in ws:
            await ws.send(reply)

    async def main() -> None:
        async with websockets.asyncio.server.serve(answer, "127.0.0.1", 0, compression=None, max_size=16 << 20) as s:
            print(f"PORT {s.sockets[0].getsockname()[1]}", flush=True)
            print("READY", flush=True)
            await asyncio.get_running_loop().create_future()

    asyncio.run(main())


def start(role: list[str]) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, __file__, "--serve", *role], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    port = 0
    for line in proc.stdout:
        if line.startswith("PORT "):
            port = int(line.split()[1])
        if line.startswith("READY"):
            return proc, port
    raise RuntimeError(f"server {role} exited with {proc.wait()} before it was ready")


# --- the client -------------------------------------------------------------------------------------------


def frames(jpeg: bool) -> tuple[list[bytes], int]:
    """Encoded obs frames (seq 0..63, reused round robin) and their size."""
    rng = np.random.default_rng(0)
    images: dict[str, wire.Image] = {}
    for name in CAMERAS:
        # a smooth image with noise compresses like a camera frame, not like white noise
        ramp = np.linspace(0, 200, 224, dtype=np.float32)
        base = (ramp[:, None, None] + ramp[None, :, None] * 0.25 + rng.normal(0, 8, (224, 224, 3))).clip(0, 255)
        array = base.astype(np.uint8)
        if jpeg:
            ok, data = cv2.imencode(".jpg", array, [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            images[name] = wire.Jpeg(data.tobytes())
        else:
            images[name] = array
    state = np.zeros(7, np.float32)
    encoded = [
        wire.encode(wire.Obs(seq, 0.0, images, state, instruction="pick up the red block", sync=True))
        for seq in range(64)
    ]
    return encoded, len(encoded[0])


def measure(url: str, payloads: list[bytes], iterations: int, oasis: bool) -> np.ndarray:
    """Round trips in ms (for oasis-serve minus the policy's own time)."""
    samples = []
    with websockets.sync.client.connect(url, compression=None, max_size=16 << 20) as ws:
        if oasis:
            assert isinstance(wire.decode_server_message(ws.recv(timeout=30)), wire.ServerHello)
        for i in range(iterations + 50):  # the first 50 warm up
            data = payloads[i % len(payloads)]
            start = time.perf_counter()
            ws.send(data)
            reply = ws.recv(timeout=30)
            elapsed_ms = (time.perf_counter() - start) * 1e3
            if oasis:
                chunk = wire.decode_server_message(reply)
                assert isinstance(chunk, wire.Chunk), chunk
                elapsed_ms -= chunk.timing.preprocess_ms + chunk.timing.model_ms + chunk.timing.postprocess_ms
            if i >= 50:
                samples.append(elapsed_ms)
    return np.asarray(samples)


def jpeg_decode_ms(frame: bytes, iterations: int) -> np.ndarray:
    """What the server's JPEG decoding alone costs for one frame's images."""
    obs = wire.decode_client_message(frame)
    assert isinstance(obs, wire.Obs)
    buffers = [np.frombuffer(image.data, np.uint8) for image in obs.images.values() if isinstance(image, wire.Jpeg)]
    samples = []
    for _ in range(iterations):
        start = time.perf_counter()
        for buffer in buffers:
            cv2.imdecode(buffer, cv2.IMREAD_COLOR_RGB)
        samples.append((time.perf_counter() - start) * 1e3)
    return np.asarray(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--ckpt", help="serve this checkpoint instead of NullPolicy")
    parser.add_argument("--serve", nargs="+", help=argparse.SUPPRESS)  # internal: run one of the servers
    args = parser.parse_args()
    if args.serve:
        serve_echo() if args.serve[0] == "echo" else serve_oasis(args.serve[1] if len(args.serve) > 1 else None)
        return

    echo, echo_port = start(["echo"])
    oasis, oasis_port = start(["oasis", *([str(Path(args.ckpt).resolve())] if args.ckpt else [])])
    try:
        print(f"{args.iterations} round trips per row, loopback, sync frames; policy: {args.ckpt or 'NullPolicy'}")
        print(f"{'payload':<8} {'bytes':>8}  {'server':<16} {'p50 ms':>7} {'p99 ms':>7}")
        verdicts = []
        for jpeg in (False, True):
            payloads, size = frames(jpeg)
            kind = "jpeg" if jpeg else "raw"
            base = measure(f"ws://127.0.0.1:{echo_port}", payloads, args.iterations, oasis=False)
            ours = measure(f"ws://127.0.0.1:{oasis_port}/v1/stream", payloads, args.iterations, oasis=True)
            for name, rtt in (("websockets echo", base), ("oasis-serve", ours)):
                print(f"{kind:<8} {size:>8}  {name:<16} {np.percentile(rtt, 50):7.3f} {np.percentile(rtt, 99):7.3f}")
            if jpeg:
                decode = jpeg_decode_ms(payloads[0], args.iterations)
                print(
                    f"{'':<8} {'':>8}  {'(JPEG decode)':<16} {np.percentile(decode, 50):7.3f} "
                    f"{np.percentile(decode, 99):7.3f}   both images, cv2, in this process: the echo does none"
                )
            overhead = np.percentile(ours, 50) - np.percentile(base, 50)
            ratio = np.percentile(ours, 50) / np.percentile(base, 50)
            verdicts.append(
                f"{kind}: overhead p50 {overhead:.3f} ms (target <= 1 ms: {'ok' if overhead <= 1 else 'MISSED'}), "
                f"ratio {ratio:.2f}x (target <= 2x: {'ok' if ratio <= 2 else 'MISSED'})"
            )
        print("\n".join(verdicts))
    finally:
        for proc in (echo, oasis):
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
