"""Connection limits: a request (or WebSocket upgrade) must be complete within --request-timeout-s, and one client
address may hold at most --max-connections-per-ip connections. Raw sockets on loopback against the real app."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Iterator

import pytest
import websockets.sync.client
from websockets.exceptions import InvalidStatus

from oasis_client import wire

TIMEOUT_S = 1.0  # the request timeout these tests serve with
SLACK_S = 5.0  # how much later than the timeout a close may come on a busy 2-core machine

UPGRADE_HEAD = (
    b"GET /v1/stream HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"  # ...and never Sec-WebSocket-Version nor the blank line
)
HALF_OPEN = {
    "silent": b"",
    "partial headers": b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nUser-Agent: slow",
    "partial upgrade": UPGRADE_HEAD,
}


def open_raw(port: int, first_bytes: bytes = b"", source: str = "127.0.0.1") -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
    if first_bytes:
        sock.sendall(first_bytes)
    return sock


def read_until_closed(sock: socket.socket, timeout_s: float) -> bytes:
    """Everything the server sends until it closes; fails if it is still open after ``timeout_s``."""
    sock.settimeout(timeout_s)
    received = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := sock.recv(4096):
            received += chunk
    return received


def read_response(sock: socket.socket) -> bytes:
    """One whole HTTP response (head and Content-Length body): ``recv`` may return the head alone."""
    received = b""
    while b"\r\n\r\n" not in received:
        chunk = sock.recv(4096)
        assert chunk, f"closed inside the response head: {received!r}"
        received += chunk
    head, _, body = received.partition(b"\r\n\r\n")
    length = next(
        int(line.split(b":", 1)[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")
    )
    while len(body) < length:
        chunk = sock.recv(4096)
        assert chunk, f"closed inside the response body: {received!r}"
        body += chunk
    assert len(body) == length, f"more than one response: {head + body!r}"
    return head + b"\r\n\r\n" + body


@contextlib.contextmanager
def ws_session(url: str, source: str = "127.0.0.1") -> Iterator[websockets.sync.client.ClientConnection]:
    with websockets.sync.client.connect(url, compression=None, open_timeout=10, source_address=(source, 0)) as ws:
        ws.recv(timeout=10)  # the hello: the session is up
        yield ws


def test_half_open_connections_are_closed_within_the_request_timeout(standin_server) -> None:
    with standin_server(request_timeout_s=TIMEOUT_S) as server:
        opened = time.monotonic()
        socks = {name: [open_raw(server.port, head) for _ in range(5)] for name, head in HALF_OPEN.items()}
        for name, group in socks.items():
            for sock in group:
                with sock:
                    # socket.timeout (a failure) if the server still holds it well past the deadline
                    assert read_until_closed(sock, TIMEOUT_S + SLACK_S) == b"", name
        elapsed = time.monotonic() - opened
        assert TIMEOUT_S * 0.9 <= elapsed <= TIMEOUT_S + SLACK_S
        assert server.get("/healthz") == (200, "ok\n")  # the server serves on


def test_a_trickled_request_is_closed_at_the_deadline_not_kept_alive_by_its_bytes(standin_server) -> None:
    with standin_server(request_timeout_s=TIMEOUT_S) as server, open_raw(server.port) as sock:
        opened = time.monotonic()
        sock.settimeout(0.1)
        head = HALF_OPEN["partial headers"]
        closed = False
        for sent in range(len(head)):  # one byte per 0.1 s receive wait: 4 s for the whole head
            try:
                sock.sendall(head[sent : sent + 1])
                closed = sock.recv(1) == b""
            except TimeoutError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                closed = True
            if closed:
                break
        assert closed, "the server kept a request trickling in for longer than its head takes"
        assert time.monotonic() - opened <= TIMEOUT_S + SLACK_S


def test_a_kept_alive_connection_gets_the_same_deadline_for_its_next_request(standin_server) -> None:
    with standin_server(request_timeout_s=TIMEOUT_S) as server, open_raw(server.port) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        sock.settimeout(10)
        assert read_response(sock).startswith(b"HTTP/1.1 200")
        sock.sendall(HALF_OPEN["partial headers"])  # before uvicorn's 5 s keep-alive timeout would close it
        started = time.monotonic()
        assert read_until_closed(sock, TIMEOUT_S + SLACK_S) == b""
        assert time.monotonic() - started <= TIMEOUT_S + SLACK_S


def test_a_websocket_session_outlives_the_request_timeout(standin_server) -> None:
    with standin_server(request_timeout_s=TIMEOUT_S) as server, ws_session(server.stream_url) as ws:
        with open_raw(server.port) as idle:  # its close marks the deadline passing for the session as well
            read_until_closed(idle, TIMEOUT_S + SLACK_S)
        ws.send(wire.encode(wire.Ping(t=12.5)))
        reply = wire.decode_server_message(ws.recv(timeout=10))
        assert isinstance(reply, wire.Pong) and reply.t == 12.5


def test_connections_over_the_per_address_limit_are_refused_with_429(standin_server) -> None:
    with standin_server(max_connections_per_ip=3, max_sessions=8) as server, contextlib.ExitStack() as stack:
        sessions = [stack.enter_context(ws_session(server.stream_url)) for _ in range(2)]
        stack.enter_context(open_raw(server.port))  # a plain HTTP connection counts as well: 3 of 3
        with open_raw(server.port, HALF_OPEN["partial headers"]) as refused:
            assert read_until_closed(refused, 10).startswith(b"HTTP/1.1 429 Too Many Requests\r\n")
        with open_raw(server.port) as silent:
            assert read_until_closed(silent, 1 + SLACK_S) == b""  # it gets a moment to send a request, no more
        assert server.get("/healthz")[0] == 429
        with pytest.raises(InvalidStatus) as info:
            websockets.sync.client.connect(server.stream_url, compression=None, open_timeout=10).close()
        assert info.value.response.status_code == 429
        with ws_session(server.stream_url, source="127.0.0.2"):  # another address is served as usual
            pass
        sessions[0].close()  # an upgraded connection gives its address's slot back when it closes
        deadline = time.monotonic() + 10
        while (status := server.get("/healthz")[0]) == 429 and time.monotonic() < deadline:
            continue  # the server may see the close a moment after the client
        assert status == 200


def test_oasis_serve_applies_the_limit_options(served, tiny_checkpoint) -> None:
    with served(tiny_checkpoint, "--request-timeout-s", "1", "--max-connections-per-ip", "2") as server:
        with open_raw(server.port) as silent, open_raw(server.port, HALF_OPEN["partial upgrade"]):
            with open_raw(server.port, b"GET /healthz HTTP/1.1\r\n") as third:
                assert read_until_closed(third, 10).startswith(b"HTTP/1.1 429")
            assert read_until_closed(silent, TIMEOUT_S + SLACK_S) == b""


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--request-timeout-s", "0", "request_timeout_s must be positive, got 0.0"),
        ("--max-connections-per-ip", "0", "max_connections_per_ip must be at least 1, got 0"),
    ],
)
def test_bad_limit_options_are_refused(launch_serve, flag: str, value: str, message: str) -> None:
    served = launch_serve(flag, value)
    assert served.proc.wait(60) == 2
    served.wait_for_log(message, 10)
