"""The Rerun glue: after a reply is on the wire, hand its inference to the visualiser (both endpoints)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING

from oasis_client import wire
from oasis_server.policy import PolicyMetadata, PolicyOutput
from oasis_server.server.context import ServingContext
from oasis_server.server.mailbox import Frame, Result, Session, result_timing

if TYPE_CHECKING:
    from oasis_server.viz import CameraInfo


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
    ctx: ServingContext,
    session: Session,
    frame: Frame,
    output: PolicyOutput,
    timing: wire.Timing,
    consistency: wire.Consistency | None,
) -> None:
    """Event loop, once the reply has been written: hand the inference to the visualiser (it only enqueues)."""
    assert ctx.viz is not None and ctx.metadata is not None
    step, ctx.viz_step = ctx.viz_step, ctx.viz_step + 1
    images = frame.received_images if frame.received_images is not None else frame.observation.images
    camera = trajectory_camera(ctx.metadata, session.client_hello)
    state = frame.observation.state
    ctx.viz.log(step, frame.t, images, camera, output.trajectory, output.targets, state, timing.to_dict(), consistency)


def visualise_after_send(
    ctx: ServingContext,
    session: Session,
    result: Result,
    timing: wire.Timing | None = None,
    consistency: wire.Consistency | None = None,
) -> Callable[[], None] | None:
    """Worker thread: the callback that logs ``result`` once its reply is sent, or None when not visualising.

    ``timing`` is the reply's own, when it has one (default: measured now); ``consistency`` its figures.
    """
    if ctx.viz is None or result.output is None:
        return None
    timing = timing if timing is not None else result_timing(result)
    return partial(log_inference, ctx, session, result.frame, result.output, timing, consistency)
