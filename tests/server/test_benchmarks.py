"""The GPU benchmarks are ready to run: the served-path script runs end to end (on the CPU, tiny model) and both
it and the one-command script say plainly when no CUDA device is there."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run(*command: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "VENV": sys.prefix}  # what a machine without a GPU sees
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_model_gpu_times_the_served_path_for_every_batch_and_both_depth_settings() -> None:
    done = run(
        sys.executable,
        "benchmarks/model_gpu.py",
        "--device=cpu",
        "--config=configs/model/oasis-tiny.yaml",
        "--modes=off",
        "--batches=1,2",
        "--iterations=2",
        "--camera=60x80",
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split() for line in done.stdout.splitlines()]
    eager = [row for row in rows if row[:1] == ["off"] and row[1].isdigit()]
    assert [row[1] for row in eager] == ["1", "2"]
    assert all(float(row[2]) > 0 and float(row[4]) == 1.0 for row in eager)  # p50 > 0; x eager of eager is 1
    one_view = [row for row in rows if row[:4] == ["off,", "DA3", "1", "view"]]
    assert [row[4] for row in one_view] == ["1", "2"]
    assert "parameters left on the host" in done.stdout


def test_without_cuda_the_benchmarks_say_so_and_measure_nothing() -> None:
    model = run(sys.executable, "benchmarks/model_gpu.py")
    assert model.returncode == 0 and "needs CUDA" in model.stdout and "p50" not in model.stdout
    script = run("bash", "scripts/gpu_bench.sh", os.devnull)
    assert script.returncode == 2 and "needs CUDA" in script.stderr


def test_gpu_bench_refuses_a_bad_command_line() -> None:
    done = run("bash", "scripts/gpu_bench.sh", "--fast")
    assert done.returncode == 2 and "usage: scripts/gpu_bench.sh [LOG]" in done.stderr
