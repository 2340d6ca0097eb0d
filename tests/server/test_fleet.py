"""``oasis-fleet`` on a local Ray cluster (CPU, loopback, two replicas of the tiny model) behind Serve's proxy: six
streaming sessions spread over both replicas; one replica's process killed: its sessions hold, reconnect through the
same address and resume within 5 s while the others never stop; the token is checked before the upgrade; stock
openpi-client works through the proxy. Ray lives in a venv of its own (``make test`` builds .venv-fleet)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.sync.client
import yaml
from conftest import free_port
from test_openpi import run_stock_client

from oasis_client import wire
from oasis_client.streaming import StreamClient

FLEET_PYTHON = os.environ.get("OASIS_FLEET_PYTHON")
TOKEN = "fleet-test-token"
SESSIONS = 6
FRAME_PERIOD_S = 0.2  # each session sends 5 frames a second: 30 in all on 2 cores, with Ray beside them
RESUME_WITHIN_S = 5.0
STARTUP_TIMEOUT_S = 240.0
# Replicas report their open sessions to Serve's autoscaler every second (Serve's default: 10 s).
FLEET_ENV = {"RAY_SERVE_REPLICA_AUTOSCALING_METRIC_PUSH_INTERVAL_S": "1"}

REPO = Path(__file__).resolve().parents[2]
needs_ray = pytest.mark.skipif(
    not FLEET_PYTHON, reason="OASIS_FLEET_PYTHON is unset: `make test` creates .venv-fleet with ray[serve]==2.61.0"
)


@dataclass
class Fleet:
    proc: subprocess.Popen[bytes]
    port: int
    log: Path
    config: Path

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"


@contextlib.contextmanager
def running_fleet(root: Path, **config: Any) -> Iterator[Fleet]:
    """``oasis-fleet`` of the tiny model on a local Ray cluster (CPU, loopback), until the block ends."""
    port = free_port()
    config = {
        "gpus_per_replica": 0,
        "cpus_per_replica": 0.5,
        "threads": 1,
        "rate_hz": 5.0,
        "port": port,
        "token": TOKEN,
        "drain_timeout_s": 5.0,
        **config,
    }
    (root / "fleet.yaml").write_text(yaml.safe_dump(config))
    log = root / "fleet.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [str(FLEET_PYTHON), "-m", "oasis_server.fleet", "--config", str(root / "fleet.yaml")],
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ray's processes with it, so a failed test can take them all down
            env={**os.environ, "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0", **FLEET_ENV},
        )
    running = Fleet(proc, port, log, root / "fleet.yaml")
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while "oasis-fleet: ready at" not in log.read_text(errors="replace"):
            assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
            assert time.monotonic() < deadline, log.read_text(errors="replace")[-3000:]
            time.sleep(0.2)  # polling a log file, bounded by the deadline
        yield running
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever of Ray's is left
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def fleet(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    with running_fleet(tmp_path_factory.mktemp("fleet"), checkpoint=str(tiny_checkpoint), replicas=2) as running:
        yield running


@dataclass
class Session:
    """A streaming session as a robot keeps it: a frame every FRAME_PERIOD_S, the chunks as they come, and which
    replica (its pid, from the hello) answered each."""

    client: StreamClient
    chunks: list[tuple[float, int, int]] = field(default_factory=list)  # (arrival, replica pid, episode)
    stop: threading.Event = field(default_factory=threading.Event)

    @property
    def replica(self) -> int:
        hello = self.client.hello
        assert hello is not None
        return replica_pid(hello)

    def run(self) -> None:
        rng = np.random.default_rng(len(self.chunks))
        images = {c: rng.integers(0, 256, (56, 56, 3), dtype=np.uint8) for c in ("third_person", "wrist")}
        state = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0, 0.0], np.float32)
        due = time.monotonic()
        while not self.stop.is_set():
            if self.client.connected:
                self.client.send(images, state, t=time.monotonic())
            chunk = self.client.get_chunk(max(0.0, due - time.monotonic()))
            if chunk is not None:
                self.chunks.append((chunk.received_at, self.replica, chunk.episode))
            if time.monotonic() >= due:
                due += FRAME_PERIOD_S

    def chunks_after(self, t: float) -> list[tuple[float, int, int]]:
        return [c for c in self.chunks if c[0] > t]


def replica_pid(hello: wire.ServerHello) -> int:
    found = re.search(r"\(replica \S+ pid (\d+)\)", hello.server)
    assert found, hello.server
    return int(found.group(1))


def live_replicas(fleet: Fleet, count: int, timeout_s: float) -> None:
    """Until ``count`` replicas answer: ``count`` connections held at once (a new one goes to the replica with the
    fewest) say hello from that many pids."""
    headers = {"Authorization": f"Bearer {TOKEN}"}
    connect = websockets.sync.client.connect
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.ExitStack() as held:
            connections = [
                held.enter_context(connect(fleet.url, additional_headers=headers, open_timeout=30))
                for _ in range(count)
            ]
            hellos = [wire.decode_server_message(ws.recv(timeout=30)) for ws in connections]
        if len({replica_pid(h) for h in hellos if isinstance(h, wire.ServerHello)}) >= count:
            return
        assert time.monotonic() < deadline, f"{count} replicas did not answer within {timeout_s} s"
        time.sleep(1.0)  # a replica still starting up: poll, bounded by the deadline


def wait_for(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)  # polling shared state, bounded by the deadline


def open_sessions(fleet: Fleet, count: int) -> tuple[list[Session], list[threading.Thread]]:
    sessions = []
    for _ in range(count):
        client = StreamClient(fleet.url, token=TOKEN, connect_timeout_s=10.0, backoff_max_s=0.5).start()
        client.wait_connected(60)
        client.reset("pick up the red block", timeout_s=30)
        sessions.append(Session(client))
    threads = [threading.Thread(target=s.run, daemon=True) for s in sessions]
    for t in threads:
        t.start()
    return sessions, threads


def close_sessions(sessions: list[Session], threads: list[threading.Thread]) -> None:
    for s in sessions:
        s.stop.set()
    for t in threads:
        t.join(10)
    for s in sessions:
        s.client.close()


@needs_ray
def test_sessions_spread_over_the_replicas_and_a_killed_replicas_resume_through_the_same_address(fleet: Fleet) -> None:
    sessions, threads = open_sessions(fleet, SESSIONS)
    try:
        wait_for(lambda: all(len(s.chunks) >= 5 for s in sessions), 60, "every session streams chunks")
        by_replica: dict[int, list[Session]] = {}
        for s in sessions:
            by_replica.setdefault(s.replica, []).append(s)
        assert len(by_replica) == 2, {pid: len(group) for pid, group in by_replica.items()}  # both replicas serve

        victim = sessions[0].replica
        hit, spared = by_replica[victim], [s for s in sessions if s.replica != victim]
        killed_at = time.monotonic()
        os.kill(victim, signal.SIGKILL)
        wait_for(
            lambda: all(any(pid != victim for _, pid, _ in s.chunks_after(killed_at)) for s in hit),
            RESUME_WITHIN_S + 5,
            "the killed replica's sessions resume on a live one",
        )
        resumed = [min(t for t, pid, _ in s.chunks_after(killed_at) if pid != victim) - killed_at for s in hit]
        assert max(resumed) <= RESUME_WITHIN_S, resumed
        assert all(s.client.stats().connects >= 2 for s in hit)  # they reconnected, through the same address
        window_end = time.monotonic()
        for s in spared:
            times = [killed_at - 1.0] + [t for t, _, _ in s.chunks if killed_at - 1.0 < t <= window_end] + [window_end]
            assert max(np.diff(times)) < 1.0, np.diff(times)  # never stopped: no gap near the client's watchdog
            assert s.client.stats().connects == 1
    finally:
        close_sessions(sessions, threads)
    print(f"resumed after {', '.join(f'{r:.2f}' for r in resumed)} s")  # shown with pytest -s


@needs_ray
def test_the_token_is_checked_in_the_replica_before_the_upgrade(fleet: Fleet) -> None:
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        websockets.sync.client.connect(fleet.url, open_timeout=30).close()
    assert refused.value.response.status_code == 401
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with websockets.sync.client.connect(fleet.url, additional_headers=headers, open_timeout=30) as ws:
        hello = wire.decode_server_message(ws.recv(timeout=30))
    assert isinstance(hello, wire.ServerHello) and replica_pid(hello) > 0


@needs_ray
def test_stock_openpi_client_works_through_the_proxy(fleet: Fleet, tmp_path: Path) -> None:
    out = run_stock_client("127.0.0.1", fleet.port, TOKEN, tmp_path)
    assert out["metadata"]["protocol"] == 1 and len(out["replies"]) == 3
    assert all(r["actions"][0] == [8, 7] and r["actions"][2] for r in out["replies"])


def test_the_deployment_files_describe_the_same_application() -> None:
    from oasis_server.fleet import FleetConfig

    fleet_config = FleetConfig.from_yaml(REPO / "deploy/fleet.yaml")
    assert fleet_config.host == "127.0.0.1" and fleet_config.gpus_per_replica == 1
    assert fleet_config.checkpoint == "/models/model.safetensors"
    serve_config = yaml.safe_load((REPO / "deploy/ray-serve.yaml").read_text())
    rayservice = yaml.safe_load((REPO / "deploy/kuberay-rayservice.yaml").read_text())
    in_kubernetes = yaml.safe_load(rayservice["spec"]["serveConfigV2"])
    for config in (serve_config, in_kubernetes):
        (app,) = config["applications"]
        assert app["import_path"] == "oasis_server.fleet:build_app" and app["route_prefix"] == "/"
    assert (REPO / serve_config["applications"][0]["args"]["config"]).exists()
    assert serve_config["http_options"]["host"] == fleet_config.host  # the token rule is checked against it
    assert rayservice["spec"]["rayClusterConfig"]["rayVersion"] == "2.61.0"  # the [fleet] extra's pin


@needs_ray
def test_a_proxy_on_another_address_without_a_token_is_refused_before_ray_starts(tmp_path: Path) -> None:
    config = tmp_path / "open.yaml"
    config.write_text(
        yaml.safe_dump({"checkpoint": str(REPO / "oasis_server/assets/oasis-tiny-mock.safetensors"), "host": "0.0.0.0"})
    )
    env = {k: v for k, v in os.environ.items() if k != "OASIS_TOKEN"}
    done = subprocess.run(
        [str(FLEET_PYTHON), "-m", "oasis_server.fleet", "--config", str(config)],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert done.returncode == 2 and "oasis-fleet: error: refusing to bind 0.0.0.0 without a token" in done.stderr
    # Under HAProxy the replicas' own ports listen on every interface: no token, no fleet, on loopback too.
    config.write_text(yaml.safe_dump({"checkpoint": str(REPO / "oasis_server/assets/oasis-tiny-mock.safetensors")}))
    done = subprocess.run(
        [str(FLEET_PYTHON), "-m", "oasis_server.fleet", "--config", str(config)],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert done.returncode == 2 and "binds every replica's port (30000-31000) on all interfaces" in done.stderr
    built = subprocess.run(
        [str(FLEET_PYTHON), "-c", "from oasis_server.fleet import build_app; "
         f"print(type(build_app({{'config': {str(REPO / 'deploy/fleet.yaml')!r}}})).__name__)"],
        capture_output=True, text=True, timeout=120, env={**env, "OASIS_TOKEN": TOKEN},
    )  # fmt: skip
    assert built.returncode == 0 and built.stdout.strip() == "Application", built.stderr


@needs_ray
def test_a_reloaded_config_scales_down_moving_the_sessions_without_ending_their_episodes(fleet: Fleet) -> None:
    # Last in the module: the fleet ends with one replica. Serve restarted the one killed above; wait for both.
    live_replicas(fleet, 2, timeout_s=120)
    sessions, threads = open_sessions(fleet, 4)
    try:
        assert len({s.replica for s in sessions}) == 2  # fewest sessions first: two on each
        episodes = [s.client.reset("push the red block to the left", timeout_s=30) for s in sessions]
        wait_for(lambda: all(len(s.chunks) >= 3 for s in sessions), 60, "every session streams chunks")
        config = yaml.safe_load(fleet.config.read_text())
        fleet.config.write_text(yaml.safe_dump({**config, "replicas": 1}))
        reloaded_at = time.monotonic()
        fleet.proc.send_signal(signal.SIGHUP)
        # Serve replaces the replicas one by one (an imperatively run app is a new version each run), each drained
        # for at least Serve's 30 s under HAProxy before it stops: minutes, not seconds.
        wait_for(
            lambda: "oasis-fleet: reloaded" in fleet.log.read_text(errors="replace"),
            240,
            "the fleet reloads its config",
        )
        drain = yaml.safe_load(fleet.config.read_text())["drain_timeout_s"]
        wait_for(
            lambda: (
                len({s.replica for s in sessions}) == 1
                and all(s.chunks_after(time.monotonic() - 0.5) for s in sessions)
            ),
            drain + 20,
            "every session streams from the one replica left",
        )
        moved = [s for s in sessions if s.client.stats().connects > 1]
        assert moved  # off the replicas that went
        for s in moved:
            gap = max(np.diff([t for t, _, _ in s.chunks if t > reloaded_at - 1.0]))
            assert gap <= drain + RESUME_WITHIN_S, gap
        # The episode goes on: the client re-sent its reset on the new connection, and the chunks answer it.
        for s, episode in zip(sessions, episodes):
            assert {e for t, _, e in s.chunks if t > reloaded_at} == {episode}
    finally:
        close_sessions(sessions, threads)


def test_autoscaling_bounds_that_cannot_hold_are_refused_naming_them(tmp_path: Path) -> None:
    from oasis_server.fleet import FleetConfig

    config = tmp_path / "fleet.yaml"
    config.write_text(yaml.safe_dump({"checkpoint": "model.safetensors", "autoscaling": {"min_replicas": 5}}))
    with pytest.raises(ValueError, match=r"fleet.yaml: .*min_replicas 5 > max_replicas 4"):
        FleetConfig.from_yaml(config)
    config.write_text(yaml.safe_dump({"checkpoint": "model.safetensors", "autoscaling": {"upscale_delay_s": -1}}))
    with pytest.raises(ValueError, match="upscale_delay_s"):
        FleetConfig.from_yaml(config)
