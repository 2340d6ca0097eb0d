"""PolicyClient and StreamClient: against the real server, and against scripted peers that misbehave on cue."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response

from oasis_client import wire
from oasis_client.connection import AuthenticationError, PolicyClient, ServerError, stream_url
from oasis_client.streaming import StreamClient

HELLO = wire.ServerHello(
    server="scripted",
    model={"name": "m", "sha256": "0" * 64, "params": 0},
    chunk_size=8,
    state_dim=7,
    action_dim=7,
    cameras=["front"],
    image_size=[224, 224],
    rate_hz=20.0,
    action_space={"frame": "ee"},
    trajectory_frame="front",
    max_frame_bytes=1 << 20,
)
FRONT = {"front": np.zeros((8, 8, 3), np.uint8)}
STATE = np.zeros(7, np.float32)


def chunk(seq: int, epoch: int) -> bytes:
    timing = wire.Timing(0.0, 0.0, 0.0, 0.0, 0.0)
    arrays = np.zeros((8, 7), np.float32), np.zeros((8, 6), np.float32), np.zeros((8, 7), np.float32)
    return wire.encode(wire.Chunk(seq, 0.0, epoch, *arrays, timing, 0))


Script = Callable[[Any, int, "ScriptedServer"], Awaitable[None]]


class ScriptedServer:
    """A websockets server on its own thread; each connection runs ``script(ws, number, server)``."""

    def __init__(self, script: Script, process_request: Callable[..., Any] | None = None) -> None:
        self.script = script
        self.process_request = process_request
        self.cond = threading.Condition()
        self.opened = 0
        self.closed = 0
        self.received: list[tuple[int, wire.ClientMessage]] = []
        self.failures: list[BaseException] = []
        self.port = 0
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
        assert not self.failures, f"the script failed: {self.failures!r}"

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def wait_for(self, condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
        with self.cond:
            assert self.cond.wait_for(condition, timeout_s), "the scripted server never saw that"

    def record(self, number: int, data: bytes) -> wire.ClientMessage:
        msg = wire.decode_client_message(data)
        with self.cond:
            self.received.append((number, msg))
            self.cond.notify_all()
        return msg

    async def _handle(self, ws: Any) -> None:
        with self.cond:
            self.opened += 1
            number = self.opened
            self.cond.notify_all()
        try:
            await self.script(ws, number, self)
        except ConnectionClosed:
            pass
        except Exception as e:  # reported by __exit__: a broken script must fail the test
            self.failures.append(e)
        finally:
            await ws.wait_closed()
            with self.cond:
                self.closed += 1
                self.cond.notify_all()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with websockets.asyncio.server.serve(
            self._handle, "127.0.0.1", 0, compression=None, process_request=self.process_request
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()


async def serve_like_oasis(ws: Any, number: int, server: ScriptedServer) -> None:
    """The happy path: hello, reset acks with epochs counted per connection, a chunk per obs."""
    await ws.send(wire.encode(HELLO))
    epoch = 0
    async for data in ws:
        msg = server.record(number, data)
        if isinstance(msg, wire.Reset):
            epoch += 1
            await ws.send(wire.encode(wire.ResetAck(epoch, msg.instruction)))
        elif isinstance(msg, wire.Obs):
            await ws.send(chunk(msg.seq, epoch))
        elif isinstance(msg, wire.Ping):
            await ws.send(wire.encode(wire.Pong(msg.t, time.time())))


def received_of(server: ScriptedServer, kind: type, number: int | None = None) -> list[Any]:
    with server.cond:
        return [m for n, m in server.received if isinstance(m, kind) and (number is None or n == number)]


# --- URLs -------------------------------------------------------------------------------------------------


def test_stream_url_adds_the_native_path_only_when_missing() -> None:
    assert stream_url("ws://gpu:8000") == "ws://gpu:8000/v1/stream"
    assert stream_url("ws://gpu:8000/") == "ws://gpu:8000/v1/stream"
    assert stream_url("wss://gpu/proxy/v1/stream") == "wss://gpu/proxy/v1/stream"
    with pytest.raises(ValueError, match="ws:// or wss://"):
        stream_url("http://gpu:8000")


# --- against the real server ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint):
    with served(tiny_checkpoint) as running:
        yield running


def images_for(hello: wire.ServerHello) -> dict[str, np.ndarray]:
    return {name: np.full((56, 56, 3), 100, np.uint8) for name in hello.cameras}


def test_policy_client_request_reply(server) -> None:
    with PolicyClient(server.ws_url, timeout_s=60) as client:
        assert client.hello is not None and client.hello.cameras == ["third_person", "wrist"]
        assert client.reset("put the cup on the plate") == 1
        images = images_for(client.hello)
        first = client.infer(images, STATE, t=12.5)
        assert (first.seq, first.t, first.epoch, first.actions.shape) == (1, 12.5, 1, (8, 7))
        with pytest.raises(ServerError) as info:
            client.infer(images, np.zeros(6))
        assert info.value.error.code == "bad_observation" and "state must have 7 values" in info.value.error.message
        assert client.infer(images, STATE).seq == 3  # the connection survived the refusal
        assert 0 < client.ping() < 1000


def test_stream_client_streams_and_a_reset_starts_a_new_episode(server) -> None:
    with StreamClient(server.ws_url, ping_interval_s=0.1, recv_timeout_s=30) as client:
        hello = client.wait_connected(30)
        assert client.reset("fold the towel") == 1
        images = images_for(hello)
        arrivals = []
        for _ in range(200):
            if client.send(images, STATE) is None:
                pytest.fail("disconnected")
            arrival = client.get_chunk(timeout_s=0.05)
            if arrival is not None:
                arrivals.append(arrival)
            if len(arrivals) == 2:
                break
        assert len(arrivals) == 2 and all((a.episode, a.chunk.epoch) == (1, 1) for a in arrivals)
        assert client.reset("unfold the towel") == 2
        client.send(images, STATE)
        later = client.get_chunk(timeout_s=60)
        assert later is not None and (later.episode, later.chunk.epoch) == (2, 2)
        deadline = time.monotonic() + 10
        while client.stats().rtt.count < 3 and time.monotonic() < deadline:
            client.get_chunk(timeout_s=0.05)  # waits while pings go out
        stats = client.stats()
    assert stats.connected and stats.connects == 1 and stats.frames_sent >= 3 and stats.chunks >= 3
    assert stats.rtt.count >= 3 and 0 < stats.rtt.p50_ms <= stats.rtt.p99_ms <= stats.rtt.max_ms < 1000


# --- against scripted peers -------------------------------------------------------------------------------


def test_policy_client_timeout_closes_the_socket_and_the_next_call_reconnects() -> None:
    async def silent_on_obs(ws: Any, number: int, server: ScriptedServer) -> None:
        await ws.send(wire.encode(HELLO))
        async for data in ws:
            msg = server.record(number, data)
            if isinstance(msg, wire.Reset):
                await ws.send(wire.encode(wire.ResetAck(1, msg.instruction)))

    with ScriptedServer(silent_on_obs) as script:
        client = PolicyClient(script.url, timeout_s=0.3)
        client.reset("pick")
        with pytest.raises(TimeoutError, match="connection closed"):
            client.infer(FRONT, STATE)
        script.wait_for(lambda: script.closed == 1)  # the client hung up: no late reply can pair with a request
        with pytest.raises(TimeoutError):
            client.infer(FRONT, STATE)
        script.wait_for(lambda: script.opened == 2)
        assert [r.instruction for r in received_of(script, wire.Reset, 2)] == ["pick"]  # re-sent on reconnect
        client.close()


def test_stream_client_drops_chunks_of_an_older_epoch() -> None:
    async def late_chunks(ws: Any, number: int, server: ScriptedServer) -> None:
        await ws.send(wire.encode(HELLO))
        epoch = 0
        async for data in ws:
            msg = server.record(number, data)
            if isinstance(msg, wire.Reset):
                epoch += 1
                if epoch == 2:
                    await ws.send(chunk(100, 1))  # inferred before the reset arrived
                await ws.send(wire.encode(wire.ResetAck(epoch, msg.instruction)))
                if epoch == 2:
                    await ws.send(chunk(101, 1))  # late, from the old episode
                    await ws.send(chunk(102, 2))
            elif isinstance(msg, wire.Obs):
                await ws.send(chunk(msg.seq, epoch))

    with ScriptedServer(late_chunks) as script, StreamClient(script.url) as client:
        client.wait_connected(10)
        client.reset("first")
        client.send(FRONT, STATE)
        first = client.get_chunk(10)
        assert first is not None and (first.chunk.seq, first.episode) == (1, 1)
        client.reset("second")
        fresh = client.get_chunk(10)
        assert fresh is not None and (fresh.chunk.seq, fresh.chunk.epoch, fresh.episode) == (102, 2, 2)
        assert client.stats().chunks_stale == 2


def test_stream_client_reconnects_and_resends_its_instruction() -> None:
    async def drops_first_link(ws: Any, number: int, server: ScriptedServer) -> None:
        if number == 1:
            await ws.send(wire.encode(HELLO))
            async for data in ws:
                msg = server.record(number, data)
                if isinstance(msg, wire.Reset):
                    await ws.send(wire.encode(wire.ResetAck(1, msg.instruction)))
                    ws.transport.abort()  # the link dies without a close handshake
                    return
        await serve_like_oasis(ws, number, server)

    with ScriptedServer(drops_first_link) as script:
        with StreamClient(script.url, backoff_initial_s=0.05) as client:
            client.wait_connected(10)
            client.reset("sweep")
            script.wait_for(lambda: script.opened == 2)
            script.wait_for(lambda: bool(received_of(script, wire.Reset, 2)))
            assert received_of(script, wire.Reset, 2)[0].instruction == "sweep"
            assert client.wait_connected(10) is not None
            seq = None
            for _ in range(100):  # the client may still be between links
                seq = client.send(FRONT, STATE) or seq
                arrival = client.get_chunk(0.05)
                if arrival is not None:
                    break
            assert arrival is not None and arrival.episode == 1 and arrival.chunk.epoch == 1
            assert client.stats().connects == 2


def test_stream_client_closes_a_silent_link_and_reconnects() -> None:
    async def goes_silent(ws: Any, number: int, server: ScriptedServer) -> None:
        await ws.send(wire.encode(HELLO))
        if number > 1:
            await serve_like_oasis_after_hello(ws, number, server)
            return
        async for data in ws:
            server.record(number, data)  # answers nothing, not even pings

    with ScriptedServer(goes_silent) as script:
        with StreamClient(script.url, recv_timeout_s=0.4, ping_interval_s=0.1, backoff_initial_s=0.05) as client:
            client.wait_connected(10)
            script.wait_for(lambda: script.closed == 1)  # the client closed the silent link
            script.wait_for(lambda: script.opened == 2)
            deadline = time.monotonic() + 10
            while client.stats().rtt.count == 0 and time.monotonic() < deadline:
                client.get_chunk(0.05)
            assert client.stats().rtt.count >= 1  # the new link answers pings


async def serve_like_oasis_after_hello(ws: Any, number: int, server: ScriptedServer) -> None:
    async for data in ws:
        msg = server.record(number, data)
        if isinstance(msg, wire.Ping):
            await ws.send(wire.encode(wire.Pong(msg.t, time.time())))


def test_reconnect_backoff_doubles_up_to_its_cap() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    accepted: list[float] = []
    cond = threading.Condition()

    def refuse_handshakes() -> None:
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            conn.close()  # TCP accepted, WebSocket handshake fails
            with cond:
                accepted.append(time.monotonic())
                cond.notify_all()

    threading.Thread(target=refuse_handshakes, daemon=True).start()
    client = StreamClient(f"ws://127.0.0.1:{listener.getsockname()[1]}", backoff_initial_s=0.05, backoff_max_s=0.2)
    with client:
        with cond:
            assert cond.wait_for(lambda: len(accepted) >= 7, 10)
    listener.close()
    gaps = np.diff(accepted[:7])
    assert gaps[0] < gaps[1] < gaps[2]  # 0.05, 0.1, 0.2
    assert all(0.18 <= g <= 0.5 for g in gaps[2:]), gaps  # capped at 0.2 (+ scheduling slack)
    assert not client.connected


def test_refused_token_is_fatal_and_not_retried() -> None:
    def deny(connection: Any, request: Any) -> Response:
        return Response(401, "Unauthorized", Headers(), b"unauthorized\n")

    with ScriptedServer(serve_like_oasis, process_request=deny) as script:
        with pytest.raises(AuthenticationError, match="HTTP 401"):
            PolicyClient(script.url, token="wrong").connect()
        with StreamClient(script.url, token="wrong") as client:
            with pytest.raises(AuthenticationError):
                client.wait_connected(10)
        assert script.opened == 0


def test_send_while_disconnected_is_discarded_and_counted() -> None:
    closed_port = socket.create_server(("127.0.0.1", 0))
    url = f"ws://127.0.0.1:{closed_port.getsockname()[1]}"
    closed_port.close()  # nothing listens: every attempt is refused
    with StreamClient(url, backoff_initial_s=0.05) as client:
        assert client.send(FRONT, STATE) is None
        with pytest.raises(TimeoutError, match="not connected"):
            client.wait_connected(0.2)
        assert client.stats().frames_unsent == 1 and client.stats().frames_sent == 0
