"""Each chunk's consistency figures (oasis_server.consistency), once per result on the worker thread: sent by both
endpoints, exported in /metrics, drawn by the visualiser.

The heads are compared through the trajectory camera's extrinsic the robot's hello sent, else the checkpoint's
(the visualiser's rule); without either the chunk goes out without figures. A chunk is compared with the
session's previous chunk of the same episode, shifted by the control ticks between their frames, when the robot
said its control rate (the native client's hello does; openpi clients say none).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oasis_client import wire
from oasis_server.consistency import chunk_shift, consistency
from oasis_server.policy import PolicyMetadata
from oasis_server.server.mailbox import Result, Session
from oasis_server.server.worker import LatencyHistogram

POSITION_BUCKETS_M = (0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5)
ROTATION_BUCKETS_RAD = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0)


@dataclass
class ConsistencyMetrics:
    """Histograms for /metrics: the heads' mean position and rotation gap per chunk, and the distance from the
    previous chunk."""

    position: LatencyHistogram = field(default_factory=lambda: LatencyHistogram(POSITION_BUCKETS_M))
    rotation: LatencyHistogram = field(default_factory=lambda: LatencyHistogram(ROTATION_BUCKETS_RAD))
    previous: LatencyHistogram = field(default_factory=lambda: LatencyHistogram(POSITION_BUCKETS_M))

    def observe(self, figures: wire.Consistency) -> None:
        self.position.observe(figures.position_mean_m)
        self.rotation.observe(figures.rotation_mean_rad)
        if figures.previous_m is not None:
            self.previous.observe(figures.previous_m)


def trajectory_extrinsic(metadata: PolicyMetadata, client_hello: wire.ClientHello | None) -> np.ndarray | None:
    """base_from_camera of the trajectory camera: the robot's own calibration when its hello sent one."""
    name = metadata.trajectory_frame
    sent = client_hello.camera_extrinsics if client_hello is not None else {}
    extrinsic = sent.get(name, metadata.extrinsics.get(name))
    return None if extrinsic is None else np.asarray(extrinsic, np.float64)


def chunk_consistency(
    metadata: PolicyMetadata, session: Session, result: Result, metrics: ConsistencyMetrics
) -> wire.Consistency | None:
    """Worker thread: ``result``'s figures (None without an extrinsic), remembered as the session's previous chunk."""
    out, frame = result.output, result.frame
    assert out is not None
    extrinsic = trajectory_extrinsic(metadata, session.client_hello)
    if extrinsic is None:
        return None
    hello = session.client_hello
    previous = None
    if session.previous_chunk is not None and hello is not None:
        epoch, t, targets = session.previous_chunk
        if epoch == frame.epoch:
            previous = (targets, chunk_shift(t, frame.t, hello.control_hz))
    figures = consistency(out.trajectory, out.targets, extrinsic, previous)
    session.previous_chunk = (frame.epoch, frame.t, out.targets)
    metrics.observe(figures)
    return figures
