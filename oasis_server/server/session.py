"""The serving context, the observation checks, the Rerun glue and the native protocol loop (the sessions and
their mailboxes are in mailbox.py)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect
from oasis_client import wire
from oasis_client.wire import ErrorCode, ProtocolError

from oasis_server.images import check_image, decode_jpeg
from oasis_server.policy import Observation, PolicyMetadata, PolicyOutput
from oasis_server.server.config import ServerSettings
from oasis_server.server.mailbox import Frame, Result, ServingCounters, Session, SessionTable, result_timing

if TYPE_CHECKING:
    from oasis_server.server.worker import InferenceWorker
    from oasis_server.viz import CameraInfo, InferenceViz

log = logging.getLogger("oasis_server.session")

# Stop reading a client's frames while this many replies wait to be written to it: a client that sends
# without reading gets TCP back-pressure instead of growing the server's memory.
OUTBOX_HIGH_WATER = 32


@dataclass
class ServingContext:
    """What every connection handler shares. Created by the app; ``worker`` and ``hello`` exist once ready."""

    settings: ServerSettings
    table: SessionTable
    counters: ServingCounters
    ready: asyncio.Event
    stopping: asyncio.Event
    metadata: PolicyMetadata | None = None
    hello: wire.ServerHello | None = None
    worker: InferenceWorker | None = None
    viz: InferenceViz | None = None  # Rerun visualiser; None when --rerun is off
    viz_step: int = 0  # the next inference's number on the recording's "step" timeline (event loop only)

    async def wait_ready(self) -> bool:
        """Wait until the model is warm (True) or the server is stopping (False)."""
        if not self.ready.is_set() and not self.stopping.is_set():
            waiters = [asyncio.ensure_future(self.ready.wait()), asyncio.ensure_future(self.stopping.wait())]
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            for waiter in waiters:
                waiter.cancel()
        return self.ready.is_set() and not self.stopping.is_set()


# --- observations -----------------------------------------------------------------------------------------


def observation_from_obs(obs: wire.Obs, instruction: str, metadata: PolicyMetadata, max_side: int) -> Observation:
    """Check a decoded obs frame against the served model and turn it into what the policy eats."""
    missing = [name for name in metadata.cameras if name not in obs.images]
    unknown = [name for name in obs.images if name not in metadata.cameras]
    if missing or unknown:
        problem = f"missing camera(s) {missing}" if missing else f"unknown camera(s) {unknown}"
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"{problem}; this model takes {metadata.cameras}", obs.seq)
    images: dict[str, np.ndarray] = {}
    for name, image in obs.images.items():
        if isinstance(image, wire.Jpeg):
            try:
                image = decode_jpeg(image.data, max_side)
            except ValueError as e:
                raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image '{name}': {e}", obs.seq) from None
        try:
            images[name] = check_image(image, max_side)
        except ValueError as e:
            raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image '{name}' {e}", obs.seq) from None
    if obs.state.shape != (metadata.state_dim,):
        raise ProtocolError(
            ErrorCode.BAD_OBSERVATION,
            f"state must have {metadata.state_dim} values [x, y, z, rx, ry, rz, gripper], got {obs.state.shape[0]}",
            obs.seq,
        )
    return Observation(images=images, state=obs.state, instruction=instruction)


def images_as_received(obs: wire.Obs, observation: Observation) -> dict[str, np.ndarray | bytes]:
    """What the visualiser logs: a JPEG's own bytes, else the checked array the policy sees (no copy)."""
    return {
        name: image.data if isinstance(image, wire.Jpeg) else observation.images[name]
        for name, image in obs.images.items()
    }


# --- visualisation (after the reply is on the wire) -------------------------------------------------------


def trajectory_camera(metadata: PolicyMetadata, client_hello: wire.ClientHello | None) -> CameraInfo | None:
    """The camera the predicted trajectory lives in, with the robot's own extrinsic when its hello sent one.

    None when the checkpoint lacks the intrinsics or the extrinsic: the visualiser then draws no pinhole.
    """
    name = metadata.trajectory_frame
    sent = client_hello.camera_extrinsics if client_hello is not None else {}
    base_from_camera = sent.get(name, metadata.extrinsics.get(name))
    K = metadata.intrinsics.get(name)
    if base_from_camera is None or K is None:
        return None
    height, width = metadata.image_size
    return {"name": name, "K": K, "width": width, "height": height, "base_from_camera": base_from_camera}


def log_inference(
    ctx: ServingContext, session: Session, frame: Frame, output: PolicyOutput, timing: wire.Timing
) -> None:
    """Event loop, once the reply has been written: hand the inference to the visualiser (it only enqueues)."""
    assert ctx.viz is not None and ctx.metadata is not None
    step, ctx.viz_step = ctx.viz_step, ctx.viz_step + 1
    images = frame.received_images if frame.received_images is not None else frame.observation.images
    camera = trajectory_camera(ctx.metadata, session.client_hello)
    state = frame.observation.state
    ctx.viz.log(step, frame.t, images, camera, output.trajectory, output.targets, state, timing.to_dict())


def visualise_after_send(
    ctx: ServingContext, session: Session, result: Result, timing: wire.Timing | None = None
) -> Callable[[], None] | None:
    """Worker thread: the callback that logs ``result`` once its reply is sent, or None when not visualising.

    ``timing`` is the reply's own, when it has one (default: measured now).
    """
    if ctx.viz is None or result.output is None:
        return None
    timing = timing if timing is not None else result_timing(result)
    return partial(log_inference, ctx, session, result.frame, result.output, timing)


# --- the connection's single writer -----------------------------------------------------------------------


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


# --- the native protocol ----------------------------------------------------------------------------------


def _chunk_frame(result: Result, timing: wire.Timing) -> bytes:
    """Worker thread: a result as a chunk frame."""
    frame, out = result.frame, result.output
    assert out is not None
    chunk = wire.Chunk(
        seq=frame.seq,
        t=frame.t,
        epoch=frame.epoch,
        actions=out.actions,
        trajectory=out.trajectory,
        targets=out.targets,
        timing=timing,
        dropped=frame.dropped,
    )
    return wire.encode(chunk)


def _deliver_native(ctx: ServingContext, session: Session, outbox: Outbox, result: Result) -> None:
    """Worker thread: the chunk (or an internal error) to the client; the visualiser sees it once sent."""
    if result.output is None:
        message = f"inference failed: {type(result.error).__name__}: {result.error}"
        outbox.put_threadsafe(wire.encode(wire.Error(ErrorCode.INTERNAL.value, message, seq=result.frame.seq)))
        return
    timing = result_timing(result)
    after_send = visualise_after_send(ctx, session, result, timing)
    outbox.put_threadsafe(_chunk_frame(result, timing), after_send)


async def serve_native(websocket: WebSocket, ctx: ServingContext) -> None:
    """Protocol v1 at /v1/stream (auth is checked by the route, before the upgrade)."""

    def greet(session: Session, outbox: Outbox) -> None:
        assert ctx.hello is not None
        session.on_result = partial(_deliver_native, ctx, session, outbox)
        outbox.put(wire.encode(ctx.hello))

    def handle(session: Session, outbox: Outbox, message: dict, arrived: float) -> None:
        try:
            reply = _handle_native(ctx, session, message, arrived)
        except ProtocolError as e:
            ctx.counters.error(e.code)
            reply = e.to_error()
        except Exception as e:  # a bug must not take the connection down: report it and keep serving
            log.exception("session %d: internal error", session.id)
            ctx.counters.error(ErrorCode.INTERNAL)
            reply = wire.Error(ErrorCode.INTERNAL.value, f"internal error: {type(e).__name__}: {e}")
        if reply is not None:
            outbox.put(wire.encode(reply))

    await run_connection(websocket, ctx, "native", greet, handle)


def _handle_native(ctx: ServingContext, session: Session, message: dict, arrived: float) -> wire.ServerMessage | None:
    assert ctx.worker is not None and ctx.metadata is not None
    data = message.get("bytes")
    if data is None:
        raise ProtocolError(
            ErrorCode.BAD_MESSAGE, "text frames are not part of the protocol: send msgpack in binary frames"
        )
    msg = wire.decode_client_message(data)
    if isinstance(msg, wire.Ping):
        return wire.Pong(t=msg.t, server_time=time.time())
    if isinstance(msg, wire.Reset):
        epoch = ctx.worker.begin_epoch(session, msg.instruction)
        log.info("session %d: epoch %d, instruction %r", session.id, epoch, msg.instruction)
        return wire.ResetAck(epoch=epoch, instruction=msg.instruction)
    if isinstance(msg, wire.ClientHello):
        session.client_hello = msg
        log.info("session %d: client %s, robot %s at %.0f Hz", session.id, msg.client, msg.robot, msg.control_hz)
        return None
    assert isinstance(msg, wire.Obs)
    if msg.instruction is not None:
        session.instruction = msg.instruction
    if session.instruction is None:
        raise ProtocolError(
            ErrorCode.NO_INSTRUCTION, "no instruction yet: send a reset (or an obs with 'instruction') first", msg.seq
        )
    observation = observation_from_obs(msg, session.instruction, ctx.metadata, ctx.settings.max_image_side)
    frame = Frame(msg.seq, msg.t, session.epoch, observation, arrived, msg.sync)
    if ctx.viz is not None:
        frame.received_images = images_as_received(msg, observation)
    ctx.worker.submit(session, frame)
    return None
