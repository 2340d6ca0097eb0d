"""Caller-side cost of Rerun logging on the server: ``InferenceViz.log`` (on) vs no visualiser at all (off).

One run measures both. A loop paced at the server's rate does a stand-in for the reply path (postprocess the
chunk, msgpack the reply), then logs a realistic payload (two 224x224 RGB frames or their JPEGs, camera,
8x6 trajectory, 8x7 targets, state, timing). Reported per mode: the iteration's p50/p99 and, for "on", the
``log()`` call's own p50/p99; the added ms is on minus off (target <= 0.3 ms at p50). The worker's GIL use
shows up in the iteration time, not in ``log()``. Not a test: it prints figures and a ratio, never gates.

    python benchmarks/viz.py [--steps 300] [--rate-hz 20] [--images raw|jpeg] [--connect URL]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from oasis_client import se3
from oasis_client.viz import RerunSink, new_recording_id, parse_rerun_spec
from oasis_server.viz import InferenceViz, encode_jpeg


def payload(rng: np.random.Generator, images: str) -> dict[str, Any]:
    frames = {name: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for name in ("front", "wrist")}
    if images == "jpeg":
        frames = {name: encode_jpeg(img) for name, img in frames.items()}
    base_from_camera = se3.pose_to_matrix(np.array([0.8, -0.1, 0.6, 2.0, 0.3, -0.4]))
    K = [[210.0, 0.0, 112.0], [0.0, 210.0, 112.0], [0.0, 0.0, 1.0]]
    return {
        "images": frames,
        "camera": {"name": "front", "K": K, "width": 224, "height": 224, "base_from_camera": base_from_camera},
        "trajectory": rng.normal(0, 0.2, (8, 6)).astype(np.float32),
        "actions": rng.normal(0, 0.01, (8, 7)).astype(np.float32),
        "state": np.array([0.4, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0], dtype=np.float32),
    }


def reply_path(p: dict[str, Any]) -> tuple[bytes, np.ndarray]:
    """Stand-in for the server's own per-chunk work: compose targets, pack the reply."""
    poses = se3.apply_actions(se3.pose_to_matrix(p["state"][:6].astype(np.float64)), p["actions"][:, :6])
    targets = np.concatenate([se3.matrix_to_pose(poses), p["actions"][:, 6:]], axis=1).astype(np.float32)
    reply = {
        "type": "chunk",
        "actions": p["actions"].tobytes(),
        "trajectory": p["trajectory"].tobytes(),
        "targets": targets.tobytes(),
    }
    return msgpack.packb(reply), targets


def run(viz: InferenceViz | None, p: dict[str, Any], steps: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Paced loop; returns per-iteration and per-log() wall times in ms."""
    iteration_ms, log_ms = np.zeros(steps), np.zeros(steps)
    timing = {"queue_ms": 0.3, "preprocess_ms": 1.2, "model_ms": 20.0, "postprocess_ms": 0.2, "server_ms": 22.0}
    period, next_tick = 1.0 / rate_hz, time.perf_counter()
    for step in range(steps):
        next_tick += period
        t0 = time.perf_counter()
        _, targets = reply_path(p)
        t1 = time.perf_counter()
        if viz is not None:
            viz.log(step, t0, p["images"], p["camera"], p["trajectory"], targets, p["state"], timing)
        t2 = time.perf_counter()
        iteration_ms[step], log_ms[step] = (t2 - t0) * 1e3, (t2 - t1) * 1e3
        time.sleep(max(0.0, next_tick - time.perf_counter()))  # pacing, like a camera-driven server
    return iteration_ms, log_ms


def pct(x: np.ndarray) -> str:
    return f"p50 {np.percentile(x, 50):6.3f}  p99 {np.percentile(x, 99):6.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rate-hz", type=float, default=20.0)
    parser.add_argument("--images", choices=["raw", "jpeg"], default="raw", help="what the server holds per frame")
    parser.add_argument("--connect", metavar="URL", help="log to a running viewer/recorder instead of a file")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    p = payload(rng, args.images)
    warm = max(10, args.steps // 10)
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        sink = parse_rerun_spec(["connect", args.connect]) if args.connect else RerunSink(mode="save", target=str(rrd))
        run(None, p, warm, args.rate_hz)
        off, _ = run(None, p, args.steps, args.rate_hz)
        viz = InferenceViz(sink, new_recording_id())
        run(viz, p, warm, args.rate_hz)
        on, log_call = run(viz, p, args.steps, args.rate_hz)
        viz.close()
        size_kib = rrd.stat().st_size / 1024 if rrd.exists() else float("nan")

    entries = warm + args.steps
    added = np.percentile(on, 50) - np.percentile(off, 50)
    added_p99 = np.percentile(on, 99) - np.percentile(off, 99)
    print(f"viz benchmark: {args.steps} steps at {args.rate_hz:g} Hz, {args.images} images, sink {sink.mode}")
    print(f"  off  iteration ms  {pct(off)}")
    print(f"  on   iteration ms  {pct(on)}")
    print(f"  on   log() ms      {pct(log_call)}")
    ratio = np.percentile(on, 50) / np.percentile(off, 50)
    print(f"  added p50 {added:+.3f} ms (target <= 0.300), p99 {added_p99:+.3f} ms, ratio on/off p50 {ratio:.2f}")
    print(f"  dropped {viz.dropped}, errors {viz.errors}, file {size_kib / max(1, entries - viz.dropped):.1f} KiB/step")


if __name__ == "__main__":
    main()
