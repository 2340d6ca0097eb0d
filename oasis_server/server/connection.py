"""What both endpoints share per connection: the Outbox (the WebSocket's single writer) and the connection loop
(accept, wait for the model, take a session slot, read frames until the client leaves)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from fastapi import WebSocket, WebSocketDisconnect

from oasis_client import wire
from oasis_client.wire import ErrorCode
from oasis_server.server.context import ServingContext
from oasis_server.server.mailbox import Session

log = logging.getLogger("oasis_server.session")  # the server's log lines keep the name they had

# Stop reading a client's frames while this many replies wait to be written to it: a client that sends
# without reading gets TCP back-pressure instead of growing the server's memory.
OUTBOX_HIGH_WATER = 32


@dataclass(frozen=True)
class _Close:
    code: int
    reason: str


AfterSend = Callable[[], None]


class Outbox:
    """The one writer of a WebSocket. Frames come from the event loop or, thread-safely, from the worker.

    A frame may carry an ``after_send`` callback, run on the event loop once the frame has been written (work
    that must stay off the reply's path, such as visualisation); it is skipped when the client is gone.
    """

    def __init__(self, websocket: WebSocket, loop: asyncio.AbstractEventLoop) -> None:
        self._websocket = websocket
        self._loop = loop
        self._queue: asyncio.Queue[tuple[bytes | str, AfterSend | None] | _Close] = asyncio.Queue()
        self._closing = False
        # set while fewer than OUTBOX_HIGH_WATER frames wait, and for good once the writer has stopped
        self._room = asyncio.Event()
        self._room.set()

    def put(self, frame: bytes | str, after_send: AfterSend | None = None) -> None:
        if not self._closing:
            self._queue.put_nowait((frame, after_send))
            if self._queue.qsize() >= OUTBOX_HIGH_WATER:
                self._room.clear()

    def put_threadsafe(self, frame: bytes | str, after_send: AfterSend | None = None) -> None:
        try:
            self._loop.call_soon_threadsafe(self.put, frame, after_send)
        except RuntimeError:  # the loop is gone: the server is exiting and nobody is listening
            pass

    def close(self, code: int, reason: str) -> None:
        """Send what is queued, then close with ``code``; later frames are discarded."""
        if not self._closing:
            self._queue.put_nowait(_Close(code, reason))
            self._closing = True

    async def wait_for_room(self) -> None:
        """Until fewer than OUTBOX_HIGH_WATER frames wait, or the writer has stopped (then nothing waits)."""
        await self._room.wait()

    async def run(self) -> None:
        try:
            await self._write_until_closed()
        finally:
            # the close is sent, the client is gone or the connection handler ended: what is queued is
            # discarded, later frames too, and the receive loop must never wait for room again
            self._closing = True
            self._room.set()

    async def _write_until_closed(self) -> None:
        while True:
            item = await self._queue.get()
            if self._queue.qsize() < OUTBOX_HIGH_WATER:
                self._room.set()
            try:
                if isinstance(item, _Close):
                    await self._websocket.close(item.code, item.reason)
                    return
                frame, after_send = item
                if isinstance(frame, str):
                    await self._websocket.send_text(frame)
                else:
                    await self._websocket.send_bytes(frame)
            except (WebSocketDisconnect, RuntimeError, OSError):
                return  # the client went away mid-send; the receive loop sees the disconnect
            if after_send is not None:
                try:
                    after_send()
                except Exception:  # the reply is out: a failing side task must not stop the writer
                    log.exception("after sending a frame")


async def run_connection(
    websocket: WebSocket,
    ctx: ServingContext,
    kind: str,
    greet: Callable[[Session, Outbox], None],
    handle: Callable[[Session, Outbox, dict, float], None],
) -> None:
    """What both endpoints share: accept, wait for the model, take a slot, read frames until the client leaves."""
    await websocket.accept()
    if not await ctx.wait_ready():
        await websocket.close(1001, "server shutting down")
        return
    assert ctx.worker is not None
    session = ctx.table.open(kind)
    if session is None:
        ctx.counters.error(ErrorCode.BUSY)
        message = f"busy: all {ctx.table.max_sessions} session slots are in use; try again later"
        if kind == "native":
            await websocket.send_bytes(wire.encode(wire.Error(ErrorCode.BUSY.value, message, fatal=True)))
        await websocket.close(4409, message[:120])
        return
    ctx.counters.add("sessions_opened")
    outbox = Outbox(websocket, asyncio.get_running_loop())
    session.request_close = outbox.close
    sender = asyncio.create_task(outbox.run())
    ctx.worker.attach(session)
    log.info("session %d (%s) opened", session.id, kind)
    try:
        greet(session, outbox)
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                if message.get("code") == 1009:
                    ctx.counters.error(ErrorCode.TOO_LARGE)
                return
            handle(session, outbox, message, time.monotonic())
            await outbox.wait_for_room()
    finally:
        # the slot is freed the moment the client goes, whatever is still queued for it
        ctx.worker.detach(session)
        ctx.table.remove(session)
        sender.cancel()  # the client is gone: nothing queued can reach it
        session.finished.set()
        log.info("session %d (%s) closed", session.id, kind)
