"""A fleet at one oasis-serve: N simulated robots streaming 30 Hz frames, one server batching them.

For each N of ``--robots`` one real ``oasis-serve`` (the CLI, a subprocess on a free loopback port) serves the
checkpoint, and N ``StreamClient`` robots send two ``--image-size`` frames at ``--hz`` for ``--seconds``, their
cameras evenly out of phase. Printed per N, against N = 1 of the same run: the per-robot chunk rate (mean and
slowest), capture -> chunk latency p50/p99, staleness (the frame's wait in the server before inference) p50/p99,
the total inference rate and its ratio to N = 1, the mean batch (from /metrics), the GPU's utilisation
(nvidia-smi, where present; "n/a" otherwise), and the client side's own load (its CPU use, how late its camera
ticks ran), which must stay small for the figures to be the server's. Then, for each N of ``--separate``, N
servers with one robot each, at once, against one server with N robots: the ratio of total inference rates.

The checkpoint: ``--ckpt``, or by default a random one written on the fly by ``oasis-ckpt init --config CONFIG``
(``--config`` default configs/model/oasis-tiny.yaml): compute, not weights, is what is measured, and the same path
serves oasis-base (random weights) on a GPU without a multi-GB file in the repository.

    python benchmarks/fleet.py [--robots 1,2,4,8,16] [--seconds 10] [--hz 30] [--device auto] [--separate 4]
                               [--compile off] [--max-batch 8] [--prompt-buckets 32]

Not a test: it prints figures and never gates on them.
"""

from __future__ import annotations

import argparse
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oasis_client.executor import ChunkArrival
from oasis_client.streaming import StreamClient
from oasis_server.buckets import COMPILE_MODES

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"
SERVE = "import sys; from oasis_server.cli import serve_main; sys.exit(serve_main())"
CKPT = "import sys; from oasis_server.cli import ckpt_main; sys.exit(ckpt_main())"


@dataclass
class Server:
    proc: subprocess.Popen[str]
    port: int
    log: list[str]  # the server's log lines, drained by a thread so its pipe never fills


def launch_server(ckpt: str, args: argparse.Namespace, max_sessions: int) -> subprocess.Popen[str]:
    """``oasis-serve`` on a free loopback port (several start at once: loading is the slow part)."""
    command = [sys.executable, "-c", SERVE, "--ckpt", ckpt, "--port", "0", "--device", args.device]
    command += ["--dtype", args.dtype, "--rate-hz", str(args.rate_hz), "--max-sessions", str(max(max_sessions, 8))]
    command += ["--threads", str(args.threads), "--compile", args.compile, "--max-batch", str(args.max_batch)]
    command += ["--prompt-buckets", args.prompt_buckets]
    return subprocess.Popen(command, stderr=subprocess.PIPE, text=True)


def wait_ready(proc: subprocess.Popen[str]) -> Server:
    """Read the server's log until its ready line; a thread drains the rest so the pipe never fills."""
    assert proc.stderr is not None
    log: list[str] = []
    port = 0
    for line in proc.stderr:
        log.append(line)
        found = re.search(r"listening on http://127\.0\.0\.1:(\d+)", line)
        port = int(found.group(1)) if found else port
        if "oasis-serve: ready at" in line:
            threading.Thread(target=log.extend, args=(proc.stderr,), daemon=True).start()
            return Server(proc, port, log)
    raise RuntimeError(f"oasis-serve exited with {proc.wait()} before it was ready:\n{''.join(log[-20:])}")


def measure(ckpt: str, args: argparse.Namespace, servers: int, robots_per_server: int) -> Run:
    """Start ``servers`` oasis-serve processes, stream ``robots_per_server`` robots at each, stop them."""
    procs: list[subprocess.Popen[str]] = []
    try:
        procs = [launch_server(ckpt, args, robots_per_server) for _ in range(servers)]
        return stream_fleet([wait_ready(proc) for proc in procs], robots_per_server, args)
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(30)


def metrics(port: int) -> tuple[int, int]:
    """(frames inferred, batches run) from the server's /metrics."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as response:
        text = response.read().decode()
    frames = re.search(r"^oasis_frames_inferred_total (\S+)$", text, re.M)
    batches = re.search(r"^oasis_inference_seconds_count (\S+)$", text, re.M)
    assert frames is not None and batches is not None, "oasis_frames_inferred_total / inference_seconds missing"
    return int(float(frames.group(1))), int(float(batches.group(1)))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc), for the client-versus-server load check."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime, stime in clock ticks (USER_HZ = 100)


class GpuSampler:
    """Mean GPU utilisation over a run from ``nvidia-smi -lms``; None where there is no nvidia-smi."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self.proc: subprocess.Popen[str] | None = None
        if shutil.which("nvidia-smi") is None:
            return
        query = ["nvidia-smi", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits", "-lms", "200"]
        self.proc = subprocess.Popen(query, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            first = line.split(",")[0].strip()  # the first GPU
            if first.isdigit():
                self.samples.append(float(first))

    def stop(self) -> float | None:
        if self.proc is None:
            return None
        self.proc.terminate()
        self.proc.wait(10)
        return float(np.mean(self.samples)) if self.samples else None


@dataclass
class Run:
    robots: int
    seconds: float
    rates: list[float]  # chunks per second of each robot
    latency_ms: np.ndarray  # capture -> chunk arrival, all robots
    staleness_ms: np.ndarray  # the server's queue time of the frame inferred
    inferred: int  # frames through the model during the streaming window (/metrics)
    batches: int
    gpu: float | None
    client_cpu: float  # the client process's CPU seconds per second of streaming
    server_cpu: float
    tick_late_p99_ms: float  # how late the camera loop sent its frames: the client's own lag
    sent: int
    offered: int

    @property
    def total_hz(self) -> float:
        return self.inferred / self.seconds


def stream_fleet(servers: list[Server], robots_per_server: int, args: argparse.Namespace) -> Run:
    """N robots (``robots_per_server`` on each server) streaming for ``args.seconds``; one camera thread paces all."""
    urls = [f"ws://127.0.0.1:{s.port}" for s in servers for _ in range(robots_per_server)]
    n = len(urls)
    arrivals: list[list[ChunkArrival]] = [[] for _ in range(n)]
    clients = [StreamClient(url, recv_timeout_s=5.0, on_chunk=arrivals[i].append) for i, url in enumerate(urls)]
    rng = np.random.default_rng(0)
    size = args.image_size
    try:
        for client in clients:
            client.start()
        hellos = [client.wait_connected(30) for client in clients]
        for i, client in enumerate(clients):
            client.reset(f"pick up the block number {i}")
        images = {name: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for name in hellos[0].cameras}
        state = np.zeros(7, np.float32)
        period = 1.0 / args.hz
        ticks = int(args.seconds * args.hz)
        late: list[float] = []
        before = [metrics(s.port) for s in servers]
        server_cpu0 = sum(cpu_seconds(s.proc.pid) for s in servers)
        client_cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        gpu = GpuSampler()
        start = time.monotonic()
        counts0 = [len(a) for a in arrivals]
        for tick in range(ticks):
            for i, client in enumerate(clients):
                deadline = start + (tick + i / n) * period  # the robots' cameras, evenly out of phase
                time.sleep(max(0.0, deadline - time.monotonic()))  # pacing the cameras, not synchronisation
                late.append(time.monotonic() - deadline)
                if client.send(images, state, t=time.monotonic()) is None:
                    raise SystemExit(f"robot {i} lost its connection mid-run")
        elapsed = time.monotonic() - start
        counts1 = [len(a) for a in arrivals]
        after = [metrics(s.port) for s in servers]
        utilisation = gpu.stop()
        client_cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        server_cpu1 = sum(cpu_seconds(s.proc.pid) for s in servers)
        sent = sum(c.stats().frames_sent for c in clients)
    finally:
        for client in clients:
            client.close()
    window = [a[c0:c1] for a, c0, c1 in zip(arrivals, counts0, counts1, strict=True)]
    chunks = [x for robot in window for x in robot]
    client_cpu = sum(
        getattr(client_cpu1, f) - getattr(client_cpu0, f) for f in ("ru_utime", "ru_stime")
    )  # the whole client process: camera loop and every StreamClient thread
    return Run(
        robots=n,
        seconds=elapsed,
        rates=[len(robot) / elapsed for robot in window],
        latency_ms=np.array([(x.received_at - x.chunk.t) * 1e3 for x in chunks]),
        staleness_ms=np.array([x.chunk.timing.queue_ms for x in chunks]),
        inferred=sum(a[0] - b[0] for a, b in zip(after, before, strict=True)),
        batches=sum(a[1] - b[1] for a, b in zip(after, before, strict=True)),
        gpu=utilisation,
        client_cpu=client_cpu / elapsed,
        server_cpu=(server_cpu1 - server_cpu0) / elapsed,
        tick_late_p99_ms=float(np.percentile(late, 99) * 1e3),
        sent=sent,
        offered=ticks * n,
    )


def cpu_ms(run: Run) -> float:
    """The servers' CPU time per inference: what batching saves even where both keep up with the cameras."""
    return run.server_cpu * run.seconds / max(run.inferred, 1) * 1e3


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


def print_header(args: argparse.Namespace) -> None:
    print(
        "(Hz: chunks per second; lat: capture -> chunk ms; stale: the frame's wait in the server ms; batch: frames "
        "per policy.infer; CPU: cores busy, the server and this client process; late: the camera loop's lag ms; "
        f"target per robot: the server's {args.rate_hz:g} Hz)"
    )
    print(
        f"{'N':>3s} {'robot Hz':>8s} {'min Hz':>7s} {'lat p50':>8s} {'lat p99':>8s} {'stale p50':>9s} "
        f"{'stale p99':>9s} {'total Hz':>8s} {'x N=1':>7s} {'batch':>6s} {'GPU %':>6s} "
        f"{'srv CPU':>7s} {'cli CPU':>7s} {'late p99':>8s} {'sent %':>6s}"
    )


def print_row(run: Run, base: Run) -> None:
    """One line of the table, printed as soon as its run ends (a capped run keeps what it measured)."""
    gpu = f"{run.gpu:6.0f}" if run.gpu is not None else f"{'n/a':>6s}"
    print(
        f"{run.robots:3d} {np.mean(run.rates):8.2f} {min(run.rates):7.2f} {pct(run.latency_ms, 50):8.1f} "
        f"{pct(run.latency_ms, 99):8.1f} {pct(run.staleness_ms, 50):9.1f} {pct(run.staleness_ms, 99):9.1f} "
        f"{run.total_hz:8.1f} {run.total_hz / base.total_hz:7.2f} {run.inferred / max(run.batches, 1):6.2f} "
        f"{gpu} {run.server_cpu:7.2f} {run.client_cpu:7.2f} {run.tick_late_p99_ms:8.1f} "
        f"{100 * run.sent / run.offered:6.1f}",
        flush=True,
    )


def make_checkpoint(args: argparse.Namespace, directory: str) -> str:
    if args.ckpt is not None:
        return args.ckpt
    out = str(Path(directory) / "random.safetensors")
    subprocess.run([sys.executable, "-c", CKPT, "init", "--config", args.config, "--out", out], check=True)
    return out


def robot_counts(text: str) -> list[int]:
    counts = [int(x) for x in text.split(",") if x.strip()]
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"expected a comma list of robot counts >= 1, got {text!r}")
    return counts


def separate_counts(text: str) -> list[int]:
    return robot_counts(text) if text.strip() else []  # '' skips the comparison


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", help="checkpoint to serve (default: a random one from --config, made on the fly)")
    parser.add_argument("--config", default=str(CONFIGS / "oasis-tiny.yaml"), help="model config for that one")
    parser.add_argument("--robots", type=robot_counts, default=[1, 2, 4, 8, 16], help="default 1,2,4,8,16")
    parser.add_argument(
        "--separate", type=separate_counts, default=[4], help="N servers of 1 robot against 1 of N ('' for none)"
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="streaming time per run (default 10)")
    parser.add_argument("--hz", type=float, default=30.0, help="camera frame rate per robot (default 30)")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="the server's --rate-hz (default 20)")
    parser.add_argument("--image-size", type=int, default=224, help="camera frame side, pixels (default 224)")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="oasis-serve --device")
    parser.add_argument("--dtype", choices=["auto", "fp32", "bf16"], default="auto", help="oasis-serve --dtype")
    parser.add_argument("--threads", type=int, default=0, help="oasis-serve --threads of every server (default 0)")
    parser.add_argument("--compile", choices=COMPILE_MODES, default="off", help="oasis-serve --compile (default off)")
    parser.add_argument("--max-batch", type=int, default=8, help="oasis-serve --max-batch (default 8)")
    parser.add_argument(
        "--prompt-buckets", default="32", help="oasis-serve --prompt-buckets (default 32: the one instruction's)"
    )
    args = parser.parse_args()
    args.robots = sorted({1, *args.robots})  # N = 1 first: the baseline every ratio is against

    with tempfile.TemporaryDirectory(prefix="oasis-fleet-") as directory:
        ckpt = make_checkpoint(args, directory)
        print(
            f"{ckpt if args.ckpt else Path(args.config).name + ' (random weights)'} | device {args.device} "
            f"dtype {args.dtype} threads {args.threads} compile {args.compile} max-batch {args.max_batch} "
            f"| {args.hz:g} Hz cameras, 2 x {args.image_size} px, "
            f"rate_hz {args.rate_hz:g}, {args.seconds:g} s a run"
        )
        print_header(args)
        runs: dict[int, Run] = {}
        for n in args.robots:
            runs[n] = measure(ckpt, args, servers=1, robots_per_server=n)
            print_row(runs[n], runs[1])

        for n in args.separate:
            apart = measure(ckpt, args, servers=n, robots_per_server=1)
            together = runs[n] if n in runs else measure(ckpt, args, servers=1, robots_per_server=n)
            print(
                f"{n} robots: one server {together.total_hz:.1f} Hz total (batch "
                f"{together.inferred / max(together.batches, 1):.2f}, {cpu_ms(together):.1f} server CPU ms an "
                f"inference, p99 latency {pct(together.latency_ms, 99):.1f} ms), {n} servers of one "
                f"{apart.total_hz:.1f} Hz ({cpu_ms(apart):.1f} CPU ms an inference, p99 latency "
                f"{pct(apart.latency_ms, 99):.1f} ms): batched / separate = {together.total_hz / apart.total_hz:.2f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
