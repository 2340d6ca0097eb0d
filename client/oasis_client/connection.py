"""Connections to oasis-serve: ``PolicyClient`` (request/reply) and what it shares with
``oasis_client.streaming.StreamClient`` (errors, the URL, the token, round-trip statistics, the obs frame).

Both speak protocol v1 (``oasis_client.wire``) at ``/v1/stream``. A receive timeout always closes the socket:
a late reply must never pair with the next request.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np
import websockets.asyncio.client
import websockets.sync.client
from websockets.exceptions import ConnectionClosed, InvalidStatus

from oasis_client import wire

log = logging.getLogger("oasis_client.connection")

MAX_REPLY_BYTES = 4 << 20  # the server's replies are chunks, pongs and errors: a few KB


class ServerError(RuntimeError):
    """The server refused a frame (an ``error`` frame)."""

    def __init__(self, error: wire.Error) -> None:
        super().__init__(f"server error {error.code}: {error.message}")
        self.error = error


class AuthenticationError(ConnectionError):
    """The server refused the upgrade (HTTP 401/403): a missing or wrong token. Retrying will not help."""


def stream_url(url: str) -> str:
    """``ws://host:port`` -> ``ws://host:port/v1/stream``; a URL with a path is used as given."""
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss"):
        raise ValueError(f"server URL must start with ws:// or wss://, got {url!r}")
    if parts.path in ("", "/"):
        parts = parts._replace(path="/v1/stream")
    return urlunsplit(parts)


def auth_headers(token: str | None) -> dict[str, str] | None:
    """The upgrade request's headers for a bearer token (None: no token)."""
    return {"Authorization": f"Bearer {token}"} if token else None


def is_auth_refusal(exc: InvalidStatus) -> bool:
    """The upgrade was refused for the token (HTTP 401/403), which no retry mends."""
    return exc.response.status_code in (401, 403)


@dataclass(frozen=True)
class LatencyStats:
    """Round-trip times of ping/pong, milliseconds (the window holds the last 256)."""

    count: int
    last_ms: float
    p50_ms: float
    p99_ms: float
    max_ms: float


class RttWindow:
    """The last ``size`` ping round trips, for :class:`LatencyStats`."""

    def __init__(self, size: int = 256) -> None:
        self._samples: deque[float] = deque(maxlen=size)
        self._total = 0

    def add(self, ms: float) -> None:
        self._samples.append(ms)
        self._total += 1

    def stats(self) -> LatencyStats:
        if not self._samples:
            return LatencyStats(0, float("nan"), float("nan"), float("nan"), float("nan"))
        samples = np.asarray(self._samples)
        p50, p99 = np.percentile(samples, [50, 99])
        return LatencyStats(self._total, float(samples[-1]), float(p50), float(p99), float(samples.max()))


def encode_obs(
    seq: int, images: Mapping[str, wire.Image], state: Any, t: float, instruction: str | None, sync: bool
) -> bytes:
    obs = wire.Obs(
        seq=seq, t=t, images=dict(images), state=np.asarray(state, dtype=np.float32), instruction=instruction, sync=sync
    )
    return wire.encode(obs)


# --- request/reply ----------------------------------------------------------------------------------------


class PolicyClient:
    """Blocking request/reply: each ``infer`` sends one ``sync`` frame and waits for exactly its chunk.

    A lost or timed-out connection is reopened on the next call (the last instruction is sent again).
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout_s: float = 10.0,
        connect_timeout_s: float = 10.0,
        client_hello: wire.ClientHello | None = None,
    ) -> None:
        self.url = stream_url(url)
        self.token = token
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.client_hello = client_hello
        self.hello: wire.ServerHello | None = None
        self.epoch = 0
        self._instruction: str | None = None
        self._episode: str | None = None
        self._seq = 0
        self._stack: contextlib.ExitStack | None = None
        self._ws: websockets.sync.client.ClientConnection | None = None

    def connect(self) -> wire.ServerHello:
        """Open the connection (closing any old one) and read the server's hello."""
        self.close()
        stack = contextlib.ExitStack()
        try:
            ws = stack.enter_context(
                websockets.sync.client.connect(
                    self.url,
                    additional_headers=auth_headers(self.token),
                    compression=None,
                    max_size=MAX_REPLY_BYTES,
                    open_timeout=self.connect_timeout_s,
                )
            )
        except InvalidStatus as e:
            if is_auth_refusal(e):
                raise AuthenticationError(f"{self.url} refused the connection: HTTP {e.response.status_code}") from None
            raise
        self._stack, self._ws = stack, ws
        hello = self._receive(lambda m: True, self.connect_timeout_s, "the server's hello")
        if not isinstance(hello, wire.ServerHello):
            self.close()
            raise ConnectionError(f"expected the server's hello first, got {hello.type}")
        self.hello = hello
        if self.client_hello is not None:
            ws.send(wire.encode(self.client_hello))
        if self._instruction is not None:
            self._reset_on_wire()
        return hello

    def reset(self, instruction: str, episode: str | None = None) -> int:
        """Start an episode; returns the server's epoch for it."""
        self._instruction, self._episode = instruction, episode
        if self._ws is None:
            self.connect()  # sends the reset
            return self.epoch
        return self._reset_on_wire()

    def _reset_on_wire(self) -> int:
        assert self._ws is not None and self._instruction is not None
        self._send(wire.Reset(self._instruction, self._episode))
        ack = self._receive(lambda m: isinstance(m, wire.ResetAck), self.timeout_s, "the reset's ack")
        assert isinstance(ack, wire.ResetAck)
        self.epoch = ack.epoch
        return ack.epoch

    def infer(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> wire.Chunk:
        """One frame -> its chunk. Raises ``ServerError`` (refused frame) or ``TimeoutError`` (socket closed)."""
        if self._ws is None:
            self.connect()
        self._seq += 1
        seq = self._seq
        capture_t = time.monotonic() if t is None else t
        self._send_bytes(encode_obs(seq, images, state, capture_t, instruction, sync=True))
        reply = self._receive(lambda m: getattr(m, "seq", None) == seq, self.timeout_s, f"the chunk for obs {seq}")
        assert isinstance(reply, wire.Chunk)
        return reply

    def ping(self) -> float:
        """Round trip through the server's event loop, milliseconds."""
        if self._ws is None:
            self.connect()
        t = time.monotonic()
        self._send(wire.Ping(t))
        self._receive(lambda m: isinstance(m, wire.Pong) and m.t == t, self.timeout_s, "the pong")
        return (time.monotonic() - t) * 1e3

    def close(self) -> None:
        if self._stack is not None:
            self._stack.close()
        self._stack = self._ws = None

    def __enter__(self) -> PolicyClient:
        if self._ws is None:
            self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _send(self, msg: wire.ClientMessage) -> None:
        self._send_bytes(wire.encode(msg))

    def _send_bytes(self, data: bytes) -> None:
        assert self._ws is not None
        try:
            self._ws.send(data)
        except ConnectionClosed as e:
            self.close()
            raise ConnectionError(f"connection to {self.url} lost: {e}") from None

    def _receive(self, wanted: Callable[[wire.ServerMessage], bool], timeout_s: float, what: str) -> wire.ServerMessage:
        """The next wanted message; an error frame raises ``ServerError``; others are skipped until the deadline."""
        assert self._ws is not None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                data = self._ws.recv(timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                self.close()  # a late reply must not pair with the next request
                raise TimeoutError(f"no {what} within {timeout_s:.1f} s; connection closed") from None
            except ConnectionClosed as e:
                self.close()
                raise ConnectionError(f"connection to {self.url} lost while waiting for {what}: {e}") from None
            if isinstance(data, str):
                continue  # not part of protocol v1
            msg = wire.decode_server_message(data)
            if isinstance(msg, wire.Error):
                if msg.fatal:
                    self.close()
                raise ServerError(msg)
            if wanted(msg):
                return msg
