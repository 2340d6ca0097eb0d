"""``StreamClient``: the streaming connection to oasis-serve that ``oasis-robot run`` keeps up for a whole run.

It reconnects with capped backoff, hands over chunks as they arrive (:class:`ChunkArrival`) and tells the runner
when the link is down; the request/reply client and what both share are in :mod:`oasis_client.connection`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import websockets.asyncio.client
import websockets.sync.client
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from oasis_client import wire
from oasis_client.connection import (
    MAX_REPLY_BYTES,
    AuthenticationError,
    LatencyStats,
    RttWindow,
    auth_headers,
    encode_obs,
    is_auth_refusal,
    stream_url,
)
from oasis_client.executor import ChunkArrival

log = logging.getLogger("oasis_client.connection")  # the client's log lines keep the name they had

# --- streaming --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamStats:
    connected: bool
    connects: int  # successful connections; more than 1 means it reconnected
    frames_sent: int
    frames_replaced: int  # superseded in the client by a newer frame before the socket took them
    frames_unsent: int  # offered while disconnected (discarded: a stale frame is worthless)
    chunks: int  # delivered
    chunks_stale: int  # dropped because they belong to an earlier epoch
    server_dropped: int  # sum of the chunks' ``dropped``
    errors: int
    rtt: LatencyStats


class _Link:
    """One connection's state (the network thread only)."""

    def __init__(self, ws: websockets.asyncio.client.ClientConnection) -> None:
        self.ws = ws
        self.send_lock = asyncio.Lock()
        self.resets_sent = 0  # the server's epoch after our resets: it starts at 0 per session
        self.episode = 0  # the StreamClient episode of the last reset sent here
        self.reset_episodes: deque[tuple[int, int]] = deque()  # (epoch, episode) awaiting acks


class StreamClient:
    """Streams frames and receives chunks on a background thread; reconnects with capped exponential backoff.

    ``send`` never blocks on the network (the newest frame replaces an unsent one). Chunks of an epoch older
    than the last ``reset`` are dropped. A link silent for ``recv_timeout_s`` (pings every ``ping_interval_s``
    keep a healthy one talking) is closed and reopened.
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        client_hello: wire.ClientHello | None = None,
        recv_timeout_s: float = 2.0,
        ping_interval_s: float = 0.5,
        connect_timeout_s: float = 5.0,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 2.0,
        on_chunk: Callable[[ChunkArrival], None] | None = None,
        on_error: Callable[[wire.Error], None] | None = None,
    ) -> None:
        if not recv_timeout_s > ping_interval_s > 0:
            raise ValueError(f"need recv_timeout_s ({recv_timeout_s}) > ping_interval_s ({ping_interval_s}) > 0")
        self.url = stream_url(url)
        self.token = token
        self.client_hello = client_hello
        self.recv_timeout_s = recv_timeout_s
        self.ping_interval_s = ping_interval_s
        self.connect_timeout_s = connect_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.on_chunk = on_chunk
        self.on_error = on_error

        self._cond = threading.Condition()
        # shared with callers, guarded by _cond
        self._hello: wire.ServerHello | None = None
        self._connected = False
        self._fatal: BaseException | None = None
        self._connect_error = ""  # why the last connection attempt failed (for error messages)
        self._instruction: tuple[str, str | None] | None = None
        self._episode = 0
        self._acked_episode = 0
        self._latest: ChunkArrival | None = None
        self._fresh = False
        self._last_error: wire.Error | None = None
        self._seq = 0
        self._counts = dict.fromkeys(
            (
                "connects",
                "frames_sent",
                "frames_replaced",
                "frames_unsent",
                "chunks",
                "chunks_stale",
                "server_dropped",
                "errors",
            ),
            0,
        )
        self._rtt = RttWindow()
        # the network thread's
        self._loop: asyncio.AbstractEventLoop | None = None
        self._link: _Link | None = None
        self._outgoing: bytes | None = None
        self._outgoing_ready: asyncio.Event | None = None
        self._closing: asyncio.Event | None = None
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._thread_main, name="oasis-stream", daemon=True)

    # --- caller side ---------------------------------------------------------------------------------------

    def start(self) -> StreamClient:
        self._thread.start()
        self._started.wait()
        return self

    def wait_connected(self, timeout_s: float) -> wire.ServerHello:
        """Block until connected; raises the fatal error (e.g. ``AuthenticationError``) or ``TimeoutError``."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._connected or self._fatal is not None, timeout_s):
                raise TimeoutError(f"not connected to {self.url} within {timeout_s:.1f} s")
            if self._fatal is not None:
                raise self._fatal
            assert self._hello is not None
            return self._hello

    @property
    def hello(self) -> wire.ServerHello | None:
        with self._cond:
            return self._hello

    @property
    def connected(self) -> bool:
        with self._cond:
            return self._connected

    @property
    def last_error(self) -> wire.Error | None:
        with self._cond:
            return self._last_error

    def reset(self, instruction: str, episode: str | None = None, timeout_s: float = 5.0) -> int:
        """Start an episode (also re-sent after every reconnect); returns its episode number once acked."""
        with self._cond:
            self._episode += 1
            number = self._episode
            self._instruction = (instruction, episode)
            self._latest, self._fresh = None, False
        self._call_soon(self._send_reset)
        with self._cond:
            if not self._cond.wait_for(lambda: self._acked_episode >= number or self._fatal is not None, timeout_s):
                link = "connected" if self._connected else f"not connected to {self.url}"
                if not self._connected and self._connect_error:
                    link += f" (last attempt: {self._connect_error})"
                raise TimeoutError(f"reset not acknowledged within {timeout_s:.1f} s: {link}")
            if self._fatal is not None:
                raise self._fatal
        return number

    def send(
        self, images: Mapping[str, wire.Image], state: Any, *, t: float | None = None, instruction: str | None = None
    ) -> int | None:
        """Offer a frame (``t``: its monotonic capture time). Returns its seq, or None when not connected."""
        with self._cond:
            if not self._connected:
                self._counts["frames_unsent"] += 1
                return None
            self._seq += 1
            seq = self._seq
        data = encode_obs(seq, images, state, time.monotonic() if t is None else t, instruction, sync=False)
        self._call_soon(self._offer, data)
        return seq

    def get_chunk(self, timeout_s: float | None = None) -> ChunkArrival | None:
        """The newest chunk not yet returned (waits up to ``timeout_s``), or None."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._fresh, timeout_s):
                return None
            self._fresh = False
            return self._latest

    @property
    def latest(self) -> ChunkArrival | None:
        with self._cond:
            return self._latest

    def stats(self) -> StreamStats:
        with self._cond:
            return StreamStats(connected=self._connected, rtt=self._rtt.stats(), **self._counts)

    def close(self, timeout_s: float = 5.0) -> None:
        if self._thread.is_alive():
            self._call_soon(self._request_close)
            self._thread.join(timeout_s)

    def __enter__(self) -> StreamClient:
        if not self._thread.is_alive():
            self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _call_soon(self, fn: Callable[[], Any] | Callable[[bytes], Any], *args: Any) -> None:
        assert self._loop is not None, "call start() first"
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the network thread has ended (closed)
            pass

    # --- network thread ------------------------------------------------------------------------------------

    def _thread_main(self) -> None:
        asyncio.run(self._main())

    def _request_close(self) -> None:
        assert self._closing is not None
        self._closing.set()

    def _offer(self, data: bytes) -> None:
        assert self._outgoing_ready is not None
        if self._outgoing is not None:
            with self._cond:
                self._counts["frames_replaced"] += 1
        self._outgoing = data
        self._outgoing_ready.set()

    def _send_reset(self) -> None:
        link = self._link
        if link is not None:
            asyncio.ensure_future(self._reset_on(link))

    async def _reset_on(self, link: _Link) -> None:
        with self._cond:
            if self._instruction is None:
                return
            (instruction, episode), number = self._instruction, self._episode
        link.resets_sent += 1
        link.episode = number
        link.reset_episodes.append((link.resets_sent, number))
        with contextlib.suppress(ConnectionClosed):
            await self._send(link, wire.encode(wire.Reset(instruction, episode)))

    async def _send(self, link: _Link, data: bytes) -> None:
        async with link.send_lock:
            await link.ws.send(data)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._outgoing_ready = asyncio.Event()
        self._closing = asyncio.Event()
        self._started.set()
        delay = self.backoff_initial_s
        while not self._closing.is_set():
            try:
                async with websockets.asyncio.client.connect(
                    self.url,
                    additional_headers=auth_headers(self.token),
                    compression=None,
                    max_size=MAX_REPLY_BYTES,
                    open_timeout=self.connect_timeout_s,
                    close_timeout=1.0,
                ) as ws:
                    if await self._run_link(_Link(ws)):
                        delay = self.backoff_initial_s
            except InvalidStatus as e:
                if is_auth_refusal(e):
                    self._fail(AuthenticationError(f"{self.url} refused the connection: HTTP {e.response.status_code}"))
                    return
                log.warning("connect to %s: %s", self.url, e)
                self._note_connect_error(e)
            except wire.ProtocolError as e:  # e.g. another protocol version: retrying will not help
                self._fail(ConnectionError(f"{self.url}: {e}"))
                return
            except (OSError, asyncio.TimeoutError, InvalidHandshake, ConnectionClosed) as e:
                log.info("connection to %s: %s: %s", self.url, type(e).__name__, e)
                self._note_connect_error(e)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._closing.wait(), delay)
            delay = min(delay * 2, self.backoff_max_s)

    def _note_connect_error(self, error: BaseException) -> None:
        with self._cond:
            self._connect_error = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__

    def _fail(self, error: BaseException) -> None:
        log.error("%s", error)
        with self._cond:
            self._fatal = error
            self._cond.notify_all()

    async def _run_link(self, link: _Link) -> bool:
        """Serve one connection until it ends; True if it got as far as the hello (resets the backoff)."""
        first = wire.decode_server_message(await asyncio.wait_for(link.ws.recv(), self.connect_timeout_s))
        if isinstance(first, wire.Error):
            log.warning("server refused the session: %s: %s", first.code, first.message)
            return False
        if not isinstance(first, wire.ServerHello):
            raise ConnectionError(f"expected the server's hello first, got {first.type}")
        if self.client_hello is not None:
            await self._send(link, wire.encode(self.client_hello))
        self._link = link
        await self._reset_on(link)
        with self._cond:
            self._hello, self._connected, self._connect_error = first, True, ""
            self._counts["connects"] += 1
            self._cond.notify_all()
        tasks = [asyncio.ensure_future(c) for c in (self._receive(link), self._send_frames(link), self._ping(link))]
        closing = asyncio.ensure_future(self._closing.wait())
        try:
            await asyncio.wait([*tasks, closing], return_when=asyncio.FIRST_COMPLETED)
        finally:
            with self._cond:
                self._connected = False
                self._cond.notify_all()
            self._link, self._outgoing = None, None
            for task in [*tasks, closing]:
                task.cancel()
            # Awaited, so every task's end is read: one that failed as it was cancelled (a receive that saw the
            # close frame first) would otherwise be reported as "Task exception was never retrieved".
            ended = await asyncio.gather(*tasks, closing, return_exceptions=True)
            for error in ended:
                if isinstance(error, Exception):
                    log.info("link ended: %s: %s", type(error).__name__, error)
        return True

    async def _receive(self, link: _Link) -> None:
        while True:
            try:
                data = await asyncio.wait_for(link.ws.recv(), self.recv_timeout_s)
            except asyncio.TimeoutError:
                # a dead link or a hung server: close it so nothing late pairs with what comes next
                log.warning("nothing from %s for %.1f s: closing the connection", self.url, self.recv_timeout_s)
                link.ws.transport.abort()
                return
            if isinstance(data, str):
                continue
            try:
                msg = wire.decode_server_message(data)
            except wire.ProtocolError as e:
                log.warning("undecodable frame from the server: %s", e)
                continue
            self._dispatch(link, msg)

    def _dispatch(self, link: _Link, msg: wire.ServerMessage) -> None:
        now = time.monotonic()
        if isinstance(msg, wire.Chunk):
            with self._cond:
                # stale: inferred before our last reset, or a reset() whose frame is not on the wire yet
                if msg.epoch != link.resets_sent or link.episode != self._episode:
                    self._counts["chunks_stale"] += 1
                    return
                arrival = ChunkArrival(msg, now, link.episode)
                self._latest, self._fresh = arrival, True
                self._counts["chunks"] += 1
                self._counts["server_dropped"] += msg.dropped
                self._cond.notify_all()
            self._callback(self.on_chunk, arrival)
        elif isinstance(msg, wire.Pong):
            with self._cond:
                self._rtt.add((now - msg.t) * 1e3)
        elif isinstance(msg, wire.ResetAck):
            while link.reset_episodes and link.reset_episodes[0][0] <= msg.epoch:
                _, number = link.reset_episodes.popleft()
                with self._cond:
                    self._acked_episode = max(self._acked_episode, number)
                    self._cond.notify_all()
        elif isinstance(msg, wire.Error):
            log.warning("server error %s: %s", msg.code, msg.message)
            with self._cond:
                self._last_error = msg
                self._counts["errors"] += 1
            self._callback(self.on_error, msg)

    @staticmethod
    def _callback(callback: Callable[[Any], None] | None, value: Any) -> None:
        """A user callback's exception is logged, never allowed to end the link."""
        if callback is not None:
            try:
                callback(value)
            except Exception:
                log.exception("StreamClient callback %r failed", callback)

    async def _send_frames(self, link: _Link) -> None:
        assert self._outgoing_ready is not None
        while True:
            await self._outgoing_ready.wait()
            self._outgoing_ready.clear()
            data, self._outgoing = self._outgoing, None
            if data is not None:
                await self._send(link, data)
                with self._cond:
                    self._counts["frames_sent"] += 1

    async def _ping(self, link: _Link) -> None:
        while True:
            await self._send(link, wire.encode(wire.Ping(time.monotonic())))
            await asyncio.sleep(self.ping_interval_s)
