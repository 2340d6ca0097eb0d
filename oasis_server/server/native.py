"""Protocol v1 at ``/v1/stream`` (docs/protocol.md): hello, reset, ping, obs in; chunks, acks and errors out."""

from __future__ import annotations

import logging
import time
from functools import partial

from fastapi import WebSocket

from oasis_client import wire
from oasis_client.wire import ErrorCode, ProtocolError
from oasis_server.server.connection import Outbox, run_connection
from oasis_server.server.context import ServingContext
from oasis_server.server.mailbox import Frame, Result, Session, result_timing
from oasis_server.server.monitoring import chunk_consistency
from oasis_server.server.observation import images_as_received, observation_from_obs
from oasis_server.server.visualise import visualise_after_send

log = logging.getLogger("oasis_server.session")  # the server's log lines keep the name they had


def _chunk_frame(result: Result, timing: wire.Timing, figures: wire.Consistency | None) -> bytes:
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
        consistency=figures,
    )
    return wire.encode(chunk)


def _deliver_native(ctx: ServingContext, session: Session, outbox: Outbox, result: Result) -> None:
    """Worker thread: the chunk (or an internal error) to the client; the visualiser sees it once sent."""
    if result.output is None:
        message = f"inference failed: {type(result.error).__name__}: {result.error}"
        outbox.put_threadsafe(wire.encode(wire.Error(ErrorCode.INTERNAL.value, message, seq=result.frame.seq)))
        return
    assert ctx.metadata is not None
    figures = chunk_consistency(ctx.metadata, session, result, ctx.consistency)
    timing = result_timing(result)
    after_send = visualise_after_send(ctx, session, result, timing, figures)
    outbox.put_threadsafe(_chunk_frame(result, timing, figures), after_send)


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
            reply = wire.Error.from_protocol_error(e)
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
