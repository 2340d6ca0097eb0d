"""``scripts/demo.sh`` (``make demo``) end to end: a real oasis-serve and a real mock-robot run, on a free port.

Rerun stays off here but in one test, which serves it on free ports (OASIS_DEMO_RERUN_PORT, _WEB_PORT).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from conftest import StreamLines

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "scripts" / "demo.sh"
RUN_TIMEOUT_S = 120.0  # a server start imports torch: slow on a busy 2-core machine
# Ctrl-C must reach the script even when this test runner was started with SIGINT ignored (a background job).
WITH_DEFAULT_SIGINT = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); os.execvp('bash', ['bash', *sys.argv[1:]])"
)


class DemoRun:
    """``scripts/demo.sh`` in its own process group, its stdout and stderr collected line by line."""

    def __init__(self, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", WITH_DEFAULT_SIGINT, str(DEMO)],
            cwd=REPO,
            env=env,
            start_new_session=True,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        assert self.proc.stdout is not None
        self._stdout = StreamLines(self.proc, self.proc.stdout)

    @property
    def output(self) -> str:
        return self._stdout.text()

    def wait_for_output(self, text: str, timeout_s: float) -> None:
        self._stdout.first_match(re.escape(text), timeout_s)
        assert text in self.output, f"the demo never printed {text!r} (exit status {self.proc.poll()}):\n{self.output}"

    def wait(self, timeout_s: float) -> int:
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the demo did not finish within {timeout_s} s:\n{self.output}")
        self._stdout.reader.join(10)
        return code

    def group_alive(self) -> bool:
        """Whether anything the demo started (server, robot) is still running in its process group."""
        try:
            os.killpg(self.proc.pid, 0)
        except ProcessLookupError:
            return False
        return True

    def kill_group(self) -> None:
        if self.group_alive():
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self.proc.poll() is None:
            self.proc.wait(10)


StartDemo = Callable[[dict[str, str]], DemoRun]


@pytest.fixture
def demo_env(tiny_checkpoint: Path, tmp_path: Path) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    env.pop("OASIS_TOKEN", None)
    env.update(
        VENV=str(Path(sys.executable).parents[1]),
        OASIS_DEMO_PORT="0",
        OASIS_DEMO_RERUN="off",
        OASIS_DEMO_CKPT=str(tiny_checkpoint),
        OASIS_DEMO_DIR=str(tmp_path / "demo"),
    )
    return env


@pytest.fixture
def start_demo() -> Iterator[StartDemo]:
    runs: list[DemoRun] = []

    def start(env: dict[str, str]) -> DemoRun:
        runs.append(DemoRun(env))
        return runs[-1]

    yield start
    for run in runs:
        run.kill_group()  # only after a failed assertion: a passing test has already seen the group gone


def test_demo_runs_the_episodes_then_stops_the_server(start_demo: StartDemo, demo_env: dict[str, str]) -> None:
    run = start_demo({**demo_env, "OASIS_DEMO_EPISODES": "2", "OASIS_DEMO_MAX_STEPS": "20"})
    code = run.wait(RUN_TIMEOUT_S)
    out = run.output
    assert code == 0, out
    assert "oasis-serve is ready at ws://127.0.0.1:" in out
    assert "episode 1/2: success=" in out and "episode 2/2: success=" in out
    assert "total: episodes=2" in out
    assert "demo: stopping oasis-serve" in out
    assert "UNTRAINED" not in out  # an explicit checkpoint is served as it is
    assert not run.group_alive(), "the demo left processes running"
    server_log = (Path(demo_env["OASIS_DEMO_DIR"]) / "server.log").read_text()
    assert "session 2 (native) closed" in server_log  # the probe, then the episodes' stream session


def test_ctrl_c_holds_the_robot_and_stops_the_server(start_demo: StartDemo, demo_env: dict[str, str]) -> None:
    run = start_demo({**demo_env, "OASIS_DEMO_EPISODES": "3"})
    run.wait_for_output("ep 1/3 step", RUN_TIMEOUT_S)  # the first status line: mid-episode
    os.killpg(run.proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends to the foreground group
    code = run.wait(60.0)
    out = run.output
    assert code == 130, out
    assert "stopped=interrupted" in out and "the robot holds" in out
    assert "episode 2/3" not in out
    assert not run.group_alive(), "the demo left processes running after Ctrl-C"


def test_bad_setting_is_refused_before_anything_starts(start_demo: StartDemo, demo_env: dict[str, str]) -> None:
    run = start_demo({**demo_env, "OASIS_DEMO_RERUN": "maybe"})
    assert run.wait(30.0) == 2
    assert "OASIS_DEMO_RERUN must be 'serve' or 'off', got 'maybe'" in run.output
    assert not (Path(demo_env["OASIS_DEMO_DIR"]) / "server.log").exists()


def test_demo_serves_rerun_on_the_ports_it_is_given(start_demo: StartDemo, demo_env: dict[str, str]) -> None:
    with socket.create_server(("0.0.0.0", 0)) as a, socket.create_server(("0.0.0.0", 0)) as b:
        grpc_port, web_port = a.getsockname()[1], b.getsockname()[1]
    env = {**demo_env, "OASIS_DEMO_RERUN": "serve", "OASIS_DEMO_EPISODES": "1", "OASIS_DEMO_MAX_STEPS": "10"}
    run = start_demo({**env, "OASIS_DEMO_RERUN_PORT": str(grpc_port), "OASIS_DEMO_RERUN_WEB_PORT": str(web_port)})
    code = run.wait(RUN_TIMEOUT_S)
    out = run.output
    assert code == 0, out
    assert f"Rerun web viewer:  http://127.0.0.1:{web_port}/?url=" in out
    assert f"--rerun connect rerun+http://127.0.0.1:{grpc_port}/proxy" in out  # the robot joins the server's recording
    assert "episode 1/1: success=" in out
