"""Every way a connection to the real ``oasis-serve`` can end frees its session slot.

The clients here are raw sockets speaking WebSocket through websockets' sans-I/O protocol, so a test decides
every byte and when it goes: a burst of frames in one write, frames never read, a TCP reset, half a frame.
"""

from __future__ import annotations

import signal
import socket
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from conftest import metric, poll_until
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.uri import parse_uri

from oasis_client import wire

MAX_SESSIONS = 2  # few slots, so a leaked one shows at once as `busy` for the next client
BURST = 33  # one more ping than the server queues for a client before it stops reading its frames


class RawClient:
    """A WebSocket client on a plain socket: frames are queued, then written when (and how) the test says."""

    def __init__(self, url: str) -> None:
        uri = parse_uri(url)
        self.protocol = ClientProtocol(uri, max_size=None)
        self.sock = socket.create_connection((uri.host, uri.port), timeout=30)
        self.protocol.send_request(self.protocol.connect())
        self.flush()
        self.hello = self.recv()

    def queue(self, msg: wire.ClientMessage) -> None:
        self.protocol.send_binary(wire.encode(msg))

    def flush(self) -> None:
        """Write everything queued in one ``sendall``."""
        self.sock.sendall(b"".join(self.protocol.data_to_send()))

    def recv(self) -> wire.ServerMessage:
        """The next binary message from the server."""
        for _ in range(10_000):
            for event in self.protocol.events_received():
                if isinstance(event, Frame) and event.opcode == Opcode.BINARY:
                    return wire.decode_server_message(bytes(event.data))
            data = self.sock.recv(1 << 16)
            assert data, "the server closed the connection"
            self.protocol.receive_data(data)
        pytest.fail("no message from the server")

    def reset(self) -> None:
        """Abort the connection: SO_LINGER 0 makes close() send a TCP RST instead of a FIN."""
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.sock.close()


def obs(seq: int, cameras: list[str], sync: bool) -> wire.Obs:
    images = {c: np.zeros((56, 56, 3), np.uint8) for c in cameras}
    state = np.array([0, 0, 0.5, 0, 0, 0, 0], np.float32)
    return wire.Obs(seq=seq, t=float(seq), images=images, state=state, instruction="pick", sync=sync)


def burst_then_close(client: RawClient) -> None:
    """The report: pings and a close frame in one write, then the socket closed without reading anything."""
    for _ in range(BURST):
        client.queue(wire.Ping(1.0))
    client.protocol.send_close(1000)
    client.flush()
    client.sock.close()


def reset_after_a_reply(client: RawClient) -> None:
    client.queue(wire.Ping(1.0))
    client.flush()
    assert isinstance(client.recv(), wire.Pong)
    client.reset()


def flood_unread_then_reset(client: RawClient) -> None:
    """Resets echo their 4 KB instruction: never read, the replies fill both sockets' buffers, then the
    server stops reading; the client aborts."""
    for _ in range(4000):
        client.queue(wire.Reset("x" * 4000))
    client.sock.settimeout(1.0)
    try:
        client.flush()
    except TimeoutError:
        pass  # the server stopped reading: its replies back up, which is the point
    client.reset()


def reset_mid_frame(client: RawClient) -> None:
    client.queue(obs(1, client.hello.cameras, sync=True))
    data = b"".join(client.protocol.data_to_send())
    client.sock.sendall(data[: len(data) // 2])
    client.reset()


def reset_while_chunks_are_due(client: RawClient) -> None:
    """Sync frames in one write, then gone: their chunks are inferred and written for a client that left."""
    for seq in range(8):
        client.queue(obs(seq, client.hello.cameras, sync=True))
    client.flush()
    client.reset()


ENDINGS: dict[str, Callable[[RawClient], None]] = {
    "burst then close": burst_then_close,
    "reset": reset_after_a_reply,
    "flood unread then reset": flood_unread_then_reset,
    "reset mid-frame": reset_mid_frame,
    "reset while chunks are due": reset_while_chunks_are_due,
}


@pytest.fixture(scope="module")
def server(served, tiny_checkpoint) -> Iterator[Any]:
    with served(tiny_checkpoint, "--max-sessions", str(MAX_SESSIONS)) as running:
        yield running


def sessions(server: Any) -> float:
    return metric(server.get("/metrics")[1], "oasis_sessions")


def assert_every_slot_serves(server: Any) -> None:
    """All slots free again: as many clients as there are slots each get a hello and a pong."""
    clients = [RawClient(server.stream_url) for _ in range(MAX_SESSIONS)]
    for client in clients:
        assert isinstance(client.hello, wire.ServerHello), client.hello
        client.queue(wire.Ping(2.0))
        client.flush()
        pong = client.recv()
        assert isinstance(pong, wire.Pong) and pong.t == 2.0, pong
    for client in clients:
        client.protocol.send_close(1000)
        client.flush()
        client.sock.close()
    poll_until(lambda: sessions(server) == 0)


@pytest.mark.parametrize("ending", list(ENDINGS))
def test_every_way_a_connection_ends_frees_its_slot(server, ending: str) -> None:
    for _ in range(MAX_SESSIONS + 1):  # more endings than slots: a leak leaves the next client busy
        client = RawClient(server.stream_url)
        assert isinstance(client.hello, wire.ServerHello), f"{ending}: {client.hello}"
        ENDINGS[ending](client)
        poll_until(lambda: sessions(server) == 0, timeout_s=15.0)
    assert_every_slot_serves(server)


def test_sigterm_after_clients_vanished_is_prompt_and_quiet(served, tiny_checkpoint) -> None:
    with served(tiny_checkpoint, "--max-sessions", str(MAX_SESSIONS)) as running:
        for ending in ENDINGS.values():
            ending(RawClient(running.stream_url))
        poll_until(lambda: sessions(running) == 0, timeout_s=15.0)
        started = time.monotonic()
        assert running.stop(signal.SIGTERM, timeout_s=30.0) == 0
        assert time.monotonic() - started < 5.0, running.log()
    assert "Traceback" not in running.log() and "CancelledError" not in running.log(), running.log()
