"""Shared fixtures: a tiny random checkpoint, a real ``oasis-serve`` subprocess, an in-process stand-in server.

- ``tiny_checkpoint``: path of a random-weight ``oasis-tiny`` checkpoint (built once per test session).
- ``served(ckpt, *cli_args, env=None)``: context manager running ``oasis-serve`` on a free loopback port
  (``ckpt`` None: no --ckpt, the bundled checkpoint);
  yields a ``ServedProcess`` (``stream_url``, ``ws_url``, ``get(path)``, ``log()``, ``stop(sig)``) once
  ``/readyz`` says ready (bounded deadline), stops it with SIGTERM on exit. ``OASIS_TOKEN`` is only set
  when ``env`` sets it.
- ``launch_serve(*cli_args)``: starts ``oasis-serve`` without waiting (for refusals and exit codes).
- ``standin_server(policy=None, load_gate=None, **settings)``: the same app on a thread, serving a
  ``StandInPolicy`` (no model) so scheduling can be controlled (``load_gate`` holds the model load until set);
  yields an ``InProcessServer``.
- ``peer(url, token=None)``: context manager, a protocol-v1 WebSocket client that has read the hello.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
import websockets.sync.client

from oasis_client import wire

REPO = Path(__file__).resolve().parents[1]
TINY_CONFIG = REPO / "configs" / "model" / "oasis-tiny.yaml"
STARTUP_TIMEOUT_S = 120.0  # importing torch on a busy 2-core machine is slow


def poll_until(condition: Callable[[], Any], timeout_s: float = 10.0, interval_s: float = 0.02) -> Any:
    """Poll ``condition`` until it is truthy (returned) or the deadline passes (fails)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval_s)  # poll interval
    pytest.fail(f"condition not met within {timeout_s} s")


def free_port() -> int:
    """A loopback port nothing listens on just now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def metric(text: str, name: str) -> float:
    """One sample of the Prometheus text ``text`` (``/metrics``) by its full name."""
    match = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.MULTILINE)
    assert match, f"{name} missing from /metrics:\n{text}"
    return float(match.group(1))


def http_get(url: str, headers: dict[str, str] | None = None, timeout_s: float = 10.0) -> tuple[int, str]:
    """(status, body) of a GET, also for 4xx/5xx answers."""
    request = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from oasis_server.checkpoint.random_init import init_checkpoint

    return init_checkpoint(TINY_CONFIG, tmp_path_factory.mktemp("tiny-ckpt") / "oasis-tiny.safetensors", seed=0)


# --- oasis-serve as a subprocess --------------------------------------------------------------------------


class StreamLines:
    """A child process's text stream, read line by line on a thread, for bounded waits on what it printed."""

    def __init__(self, proc: subprocess.Popen[str], stream: IO[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.reader = threading.Thread(target=self._collect, args=(stream,), daemon=True)
        self.reader.start()

    def text(self) -> str:
        with self.cond:
            return "".join(self.lines)

    def first_match(self, pattern: str, timeout_s: float) -> re.Match[str] | None:
        """The first line matching ``pattern``, or None once the process exited or the deadline passed."""
        regex = re.compile(pattern)
        found: list[re.Match[str]] = []

        def seen() -> bool:
            found[:] = [m for m in map(regex.search, self.lines) if m][:1]
            return bool(found) or self.proc.poll() is not None

        with self.cond:
            self.cond.wait_for(seen, timeout_s)
        return found[0] if found else None

    def wait_for_exit(self, timeout_s: float) -> bool:
        with self.cond:  # notified at EOF, when the process ends
            return self.cond.wait_for(lambda: self.proc.poll() is not None, timeout_s)

    def _collect(self, stream: IO[str]) -> None:
        for line in stream:
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()  # EOF: the process has exited


@dataclass
class ServedProcess:
    """A running ``oasis-serve``; its stderr is collected line by line."""

    proc: subprocess.Popen[str]
    stderr: StreamLines
    host: str = ""
    port: int = 0

    @property
    def http_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def stream_url(self) -> str:
        return f"{self.ws_url}/v1/stream"

    def log(self) -> str:
        return self.stderr.text()

    def wait_for_log(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first log line matching ``pattern``; fails if the process exits or the deadline passes first."""
        found = self.stderr.first_match(pattern, timeout_s)
        if found is None:
            pytest.fail(f"oasis-serve never logged {pattern!r} (exit status {self.proc.poll()}):\n{self.log()}")
        return found

    def get(self, path: str, headers: dict[str, str] | None = None) -> tuple[int, str]:
        return http_get(self.http_url + path, headers)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            pytest.fail(f"oasis-serve ignored signal {sig} for {timeout_s} s:\n{self.log()}")


def start_oasis_serve(*args: str, env: dict[str, str] | None = None) -> ServedProcess:
    """Start ``oasis-serve`` with ``args`` (a free port unless ``--port`` is given); returns without waiting."""
    executable = Path(sys.executable).with_name("oasis-serve")
    assert executable.exists(), f"{executable} missing: install the package (pip install -e .)"
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    full_env.pop("OASIS_TOKEN", None)  # only the test decides whether the server wants a token
    full_env.update(env or {})
    proc = subprocess.Popen(
        [str(executable), "--port", "0", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=full_env,
    )
    assert proc.stderr is not None
    return ServedProcess(proc, StreamLines(proc, proc.stderr))


@contextlib.contextmanager
def serve_checkpoint(ckpt: Path | str | None, *args: str, env: dict[str, str] | None = None) -> Iterator[ServedProcess]:
    """``oasis-serve --ckpt ckpt`` (no --ckpt where ``ckpt`` is None: the bundled checkpoint), once ready."""
    served = start_oasis_serve(*(() if ckpt is None else ("--ckpt", str(ckpt))), *args, env=env)
    try:
        listening = served.wait_for_log(r"listening on http://([\d.]+):(\d+)", STARTUP_TIMEOUT_S)
        served.host, served.port = listening.group(1), int(listening.group(2))
        served.wait_for_log(r"ready at ws://", STARTUP_TIMEOUT_S)
        status, body = served.get("/readyz")
        assert status == 200, f"/readyz answered {status} {body} after the ready line"
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="session")
def served() -> Callable[..., contextlib.AbstractContextManager[ServedProcess]]:
    return serve_checkpoint


@pytest.fixture(scope="session")
def launch_serve() -> Callable[..., ServedProcess]:
    """Start ``oasis-serve`` with raw CLI args without waiting for it (for refusals and exit codes)."""
    return start_oasis_serve


# --- an in-process server with a stand-in policy ----------------------------------------------------------


class StandInPolicy:
    """A ``PolicyLike`` without a model. Its output encodes the frame (``actions[:, 0] = state[0]``).

    ``gate`` (set by default) holds inference while cleared; ``calls`` records each batch's start time and
    states, ``threads`` the threads it ran on (``loaded_on``: the one that loaded it, where a server did);
    ``fail_next`` makes the next call raise.
    """

    def __init__(self, cameras: tuple[str, ...] = ("front", "wrist"), delay_s: float = 0.0) -> None:
        from oasis_server.policy import PolicyMetadata  # imported late: oasis_server.policy imports torch

        self.metadata = PolicyMetadata(
            name="stand-in",
            sha256="0" * 64,
            params=0,
            cameras=list(cameras),
            image_size=(224, 224),
            chunk_size=8,
            state_dim=7,
            action_dim=7,
            trajectory_frame=cameras[0],
            action_space={"frame": "ee", "rotation": "axis_angle", "gripper": {"open": 0.0, "close": 1.0}},
        )
        self.delay_s = delay_s
        self.gate = threading.Event()
        self.gate.set()
        self.fail_next: Exception | None = None
        self.calls: list[tuple[float, list[np.ndarray]]] = []
        self.threads: set[int] = set()
        self.loaded_on: int | None = None
        self.cond = threading.Condition()

    def wait_calls(self, n: int, timeout_s: float = 10.0) -> list[tuple[float, list[np.ndarray]]]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.calls) >= n, timeout_s), f"only {len(self.calls)} of {n} calls"
            return list(self.calls)

    def infer(self, batch: list[Any]) -> list[Any]:
        from oasis_server.policy import PolicyOutput

        with self.cond:
            self.calls.append((time.monotonic(), [o.state.copy() for o in batch]))
            self.threads.add(threading.get_ident())
            self.cond.notify_all()
        assert self.gate.wait(30.0), "stand-in gate never opened"
        if self.delay_s:
            time.sleep(self.delay_s)  # stands for compute time, not synchronisation
        if self.fail_next is not None:
            error, self.fail_next = self.fail_next, None
            raise error
        outputs = []
        for obs in batch:
            actions = np.zeros((8, 7), np.float32)
            actions[:, 0] = obs.state[0]
            targets = np.tile(obs.state.astype(np.float32), (8, 1))
            outputs.append(PolicyOutput(actions, np.zeros((8, 6), np.float32), targets, 0.1, 0.2, 0.3))
        return outputs


@dataclass
class InProcessServer:
    port: int
    policy: Any
    server: Any  # GracefulServer
    thread: threading.Thread

    @property
    def ctx(self) -> Any:
        return self.server.ctx

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def stream_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    def get(self, path: str) -> tuple[int, str]:
        return http_get(self.http_url + path)

    def stop(self, timeout_s: float = 15.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "the in-process server did not stop"


@contextlib.contextmanager
def _standin_server(
    policy: StandInPolicy | None = None, *, load_gate: threading.Event | None = None, **settings: Any
) -> Iterator[InProcessServer]:
    from oasis_server.server import ServerSettings
    from oasis_server.server.app import GracefulServer, bind_socket, create_app, uvicorn_config

    policy = policy or StandInPolicy()

    def load() -> StandInPolicy:
        assert load_gate is None or load_gate.wait(30), "load gate never opened"
        policy.loaded_on = threading.get_ident()
        return policy

    config = ServerSettings(port=0, **settings)
    sock = bind_socket("127.0.0.1", 0)  # listening already: clients may connect before uvicorn starts
    app = create_app(config, load)
    server = GracefulServer(uvicorn_config(app, config), app.state.ctx)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    running = InProcessServer(sock.getsockname()[1], policy, server, thread)
    try:
        yield running
    finally:
        policy.gate.set()
        if thread.is_alive():
            running.stop()


@pytest.fixture()
def standin_server() -> Callable[..., contextlib.AbstractContextManager[InProcessServer]]:
    return _standin_server


# --- a protocol-v1 test peer ------------------------------------------------------------------------------


class Peer:
    """A raw protocol-v1 connection for tests: send messages or bytes, receive decoded messages."""

    def __init__(self, ws: websockets.sync.client.ClientConnection) -> None:
        self.ws = ws
        self.hello = self.recv()

    def send(self, msg: wire.ClientMessage | bytes | str) -> None:
        self.ws.send(msg if isinstance(msg, (bytes, str)) else wire.encode(msg))

    def recv(self, timeout_s: float = 30.0) -> wire.ServerMessage:
        return wire.decode_server_message(self.ws.recv(timeout=timeout_s))

    def request(self, msg: wire.ClientMessage | bytes | str, timeout_s: float = 30.0) -> wire.ServerMessage:
        self.send(msg)
        return self.recv(timeout_s)


@contextlib.contextmanager
def _peer(url: str, token: str | None = None) -> Iterator[Peer]:
    headers = {"Authorization": f"Bearer {token}"} if token else None
    with websockets.sync.client.connect(url, additional_headers=headers, compression=None, open_timeout=30) as ws:
        yield Peer(ws)


@pytest.fixture(scope="session")
def peer() -> Callable[..., contextlib.AbstractContextManager[Peer]]:
    return _peer
