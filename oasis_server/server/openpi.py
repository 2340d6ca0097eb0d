"""The openpi-compatible endpoint at ``/``: stock ``openpi-client`` works against it unchanged.

openpi's sequence: the server's metadata map first, then lockstep observation map -> result map. Errors are
text frames (openpi-client raises ``RuntimeError`` with the text). Unlike upstream openpi, a malformed
observation does not close the connection: the next observation is served as usual. Which keys feed the policy
is ``ServerSettings.openpi`` (``--openpi-keys``); the ``libero`` layout maps LIBERO's state to ours and the
reply's gripper to LIBERO's convention here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from fastapi import WebSocket

from oasis_client import wire
from oasis_client.wire import ErrorCode, ProtocolError
from oasis_server.server.config import DROID_REFUSAL, DROID_STATE_KEY, OpenpiKeys
from oasis_server.server.connection import Outbox, run_connection
from oasis_server.server.context import ServingContext
from oasis_server.server.mailbox import Frame, Result, Session
from oasis_server.server.monitoring import chunk_consistency
from oasis_server.server.observation import images_as_received, observation_from_obs
from oasis_server.server.visualise import visualise_after_send

log = logging.getLogger("oasis_server.openpi")

# LIBERO's Panda fingers: joint 1 opens to +0.04 m, joint 2 to -0.04 m, so their difference is the opening
LIBERO_GRIPPER_OPEN_M = 0.08


@dataclass
class _OpenpiState:
    next_seq: int = 0  # openpi frames carry no ids: number them for logs and errors
    prev_total_ms: float | None = None  # worker thread only
    libero_gripper: tuple[float, float] | None = None  # the checkpoint's (open, close) when replying LIBERO's


def libero_state(state: np.ndarray, key: str, seq: int) -> np.ndarray:
    """LIBERO's 8 state values as our 7: the finger opening becomes the gripper, 0 open (0.08 m) .. 1 closed."""
    if state.shape != (8,):
        raise ProtocolError(
            ErrorCode.BAD_OBSERVATION,
            f"'{key}' must have LIBERO's 8 values [eef x, y, z, axis-angle rx, ry, rz, finger joint 1, "
            f"finger joint 2], got {state.shape[0]}",
            seq,
        )
    gripper = np.clip(1.0 - (state[6] - state[7]) / LIBERO_GRIPPER_OPEN_M, 0.0, 1.0)
    return np.append(state[:6], gripper).astype(np.float32)


def libero_actions(actions: np.ndarray, open_close: tuple[float, float]) -> np.ndarray:
    """The actions with their gripper in LIBERO's convention: the checkpoint's open -> -1, its close -> +1."""
    opened, closed = open_close
    out = actions.copy()
    out[:, -1] = np.clip(2.0 * (actions[:, -1] - opened) / (closed - opened) - 1.0, -1.0, 1.0)
    return out


def obs_from_openpi(obj: Any, keys: OpenpiKeys, cameras: list[str], seq: int) -> wire.Obs:
    """An openpi observation map as a sync obs frame (the server's cameras take the image keys in order)."""
    if not isinstance(obj, dict):
        raise ProtocolError(
            ErrorCode.BAD_MESSAGE, f"an openpi observation must be a msgpack map, got {type(obj).__name__}"
        )
    if keys.state not in obj and DROID_STATE_KEY in obj:
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, DROID_REFUSAL, seq)
    if len(keys.images) < len(cameras):
        raise ProtocolError(
            ErrorCode.BAD_OBSERVATION,
            f"the server maps {len(keys.images)} openpi image keys to the model's {len(cameras)} cameras {cameras}",
        )
    images: dict[str, Any] = {}
    for key, camera in zip(keys.images, cameras, strict=False):  # extra keys: unused
        if key not in obj:
            raise ProtocolError(
                ErrorCode.BAD_OBSERVATION, f"openpi observation is missing '{key}' (camera '{camera}')", seq
            )
        images[camera] = obj[key]
    if keys.state not in obj:
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"openpi observation is missing '{keys.state}' (the state)", seq)
    prompt = obj.get(keys.prompt)
    if prompt is None:
        raise ProtocolError(
            ErrorCode.NO_INSTRUCTION, f"openpi observation is missing '{keys.prompt}' (the instruction)", seq
        )
    # RoboArena-style "endpoint" and any other extra keys are ignored
    frame = {
        "type": "obs",
        "seq": seq,
        "t": 0.0,
        "images": images,
        "state": obj[keys.state],
        "instruction": prompt,
        "sync": True,
    }
    obs = wire.Obs.from_dict(frame)
    if keys.layout == "libero":
        obs = replace(obs, state=libero_state(obs.state, keys.state, seq))
    return obs


def _reply(state: _OpenpiState, result: Result, figures: wire.Consistency | None) -> bytes | str:
    """Worker thread: openpi's result map, or a text frame when inference failed."""
    if result.output is None:
        return f"{ErrorCode.INTERNAL.value}: inference failed: {type(result.error).__name__}: {result.error}"
    out = result.output
    server_timing: dict[str, float] = {"infer_ms": (result.finished_at - result.started_at) * 1e3}
    if state.prev_total_ms is not None:
        server_timing["prev_total_ms"] = state.prev_total_ms
    actions = out.actions if state.libero_gripper is None else libero_actions(out.actions, state.libero_gripper)
    reply: dict[str, object] = {
        "actions": actions,
        "trajectory": out.trajectory,
        "targets": out.targets,
        "server_timing": server_timing,
        "policy_timing": {"infer_ms": out.model_ms},
    }
    if figures is not None:
        reply["oasis_consistency"] = figures.to_dict()
    data = wire.packb(reply)
    state.prev_total_ms = (time.monotonic() - result.frame.received_at) * 1e3
    return data


async def serve_openpi(websocket: WebSocket, ctx: ServingContext) -> None:
    """openpi at / (auth, Bearer or Api-Key, is checked by the route before the upgrade)."""
    state = _OpenpiState()

    def deliver(session: Session, outbox: Outbox, result: Result) -> None:
        """Worker thread: the reply to the client; the visualiser sees the inference once it is sent."""
        assert ctx.metadata is not None
        figures = None if result.output is None else chunk_consistency(ctx.metadata, session, result, ctx.consistency)
        outbox.put_threadsafe(_reply(state, result, figures), visualise_after_send(ctx, session, result, None, figures))

    def greet(session: Session, outbox: Outbox) -> None:
        assert ctx.hello is not None and ctx.metadata is not None
        if ctx.settings.openpi.layout == "libero":
            gripper = ctx.metadata.action_space["gripper"]
            state.libero_gripper = (float(gripper["open"]), float(gripper["close"]))
        session.on_result = lambda result: deliver(session, outbox, result)
        outbox.put(wire.packb(ctx.hello.to_dict()))

    def handle(session: Session, outbox: Outbox, message: dict, arrived: float) -> None:
        assert ctx.worker is not None and ctx.metadata is not None
        seq, state.next_seq = state.next_seq, state.next_seq + 1
        try:
            data = message.get("bytes")
            if data is None:
                raise ProtocolError(ErrorCode.BAD_MESSAGE, "text frames are not part of the protocol: send msgpack")
            obs = obs_from_openpi(wire.unpackb(data), ctx.settings.openpi, ctx.metadata.cameras, seq)
            session.instruction = obs.instruction
            observation = observation_from_obs(obs, obs.instruction or "", ctx.metadata, ctx.settings.max_image_side)
            frame = Frame(seq, obs.t, session.epoch, observation, arrived, sync=True)
            if ctx.viz is not None:
                frame.received_images = images_as_received(obs, observation)
            ctx.worker.submit(session, frame)
        except ProtocolError as e:
            ctx.counters.error(e.code)
            outbox.put(f"{e.code.value}: {e.message}")
        except Exception as e:  # a bug must not take the connection down: report it and keep serving
            log.exception("session %d: internal error", session.id)
            ctx.counters.error(ErrorCode.INTERNAL)
            outbox.put(f"{ErrorCode.INTERNAL.value}: internal error: {type(e).__name__}: {e}")

    await run_connection(websocket, ctx, "openpi", greet, handle)
