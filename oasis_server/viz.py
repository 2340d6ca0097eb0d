"""Server-side Rerun logging of each inference: images, the predicted SE(3) trajectory, targets, state, timing.

Never on the hot path: :meth:`InferenceViz.log` only enqueues (a few microseconds); a worker thread JPEG-encodes,
builds the archetypes and sends them, dropping (and counting) entries when it falls behind. Construct it only when
the sink is on: with visualisation off nothing is built at all.

Entity layout (``world`` is the robot base frame, Z up)::

    world/camera                  Transform3D base_from_camera (static, re-logged when it changes)
    world/camera/image            Pinhole (static) + EncodedImage of the trajectory camera
    world/camera/pred/{path,waypoints,axes}   the predicted trajectory, camera frame (a sibling of the image:
                                  anything below a Pinhole would be treated as 2D); with consistency figures the
                                  waypoints are coloured by the heads' gap at each step (green 1 cm, red 5 cm)
    world/targets/{path,waypoints,axes}       absolute targets, base frame (waypoint colour = gripper command)
    world/ee                      the frame's end-effector state
    cameras/<name>                the other cameras' images
    timing                        one series per timing key (ms)
    consistency                   the heads' gap: mean and max position (cm), mean rotation (deg), the distance
                                  from the previous chunk (cm)
    state/gripper, viz/dropped    scalars

Timelines: ``step`` (the server's inference counter) and ``capture_time`` (the client's monotonic capture time).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from oasis_client import wire
from oasis_client.se3 import so3_exp
from oasis_client.viz import AXIS_COLORS, BackgroundLogger, RerunSink, packed_rgba, rotation_arrows

if TYPE_CHECKING:
    import rerun as rr

PRED_COLOR = packed_rgba((255, 140, 0))
TARGET_COLOR = packed_rgba((70, 140, 255))
GRIPPER_COLORS = packed_rgba((60, 200, 90), (220, 50, 50))  # open, closed
JPEG_QUALITY = 90  # cv2 q90: ~170 us per 224x224 frame, ~8x smaller than raw (REFERENCE §11)
TRAJECTORY_AXIS_M = 0.03
GAP_GREEN_M, GAP_RED_M = 0.01, 0.05  # a waypoint's colour runs from green to red between these gaps
CONSISTENCY_SERIES = ["position mean cm", "position max cm", "rotation mean deg", "previous chunk cm"]
EE_AXIS_M = 0.06


class CameraInfo(TypedDict):
    """The trajectory camera: intrinsics ``K`` (3x3, pixels at width x height) and ``base_from_camera`` (4x4)."""

    name: str
    K: Any
    width: int
    height: int
    base_from_camera: Any


ImageLike = np.ndarray | bytes


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, without decoding; None if none is found."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        # SOF0..SOF15 carry the size; C4 (Huffman), C8 (reserved), CC (arithmetic) share the range but do not.
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """HxWx3 uint8 RGB -> JPEG bytes (cv2; it releases the GIL while encoding)."""
    import cv2

    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"images must be HxWx3 uint8 RGB, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"cv2 could not JPEG-encode an image of shape {rgb.shape}")
    return buf.tobytes()


def default_blueprint(image_names: list[str], trajectory_camera: str | None) -> Any:
    """3D scene, each camera's 2D view (the trajectory projected onto its own camera), latency plots."""
    import rerun.blueprint as rrb

    views_2d = []
    for name in image_names:
        if name == trajectory_camera:
            views_2d.append(
                rrb.Spatial2DView(
                    origin="/world/camera/image",
                    contents=["+ $origin/**", "+ /world/camera/pred/**"],
                    name=f"{name} + predicted trajectory",
                )
            )
        else:
            views_2d.append(rrb.Spatial2DView(origin=f"/cameras/{name}", name=name))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="scene (base frame)"),
            rrb.Vertical(
                *views_2d,
                rrb.TimeSeriesView(origin="/timing", name="latency (ms)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def gap_colors(position_m: np.ndarray) -> np.ndarray:
    """Packed colours per step: green at a gap of ``GAP_GREEN_M`` or less, red at ``GAP_RED_M`` or more."""
    share = np.clip((np.asarray(position_m, np.float64) - GAP_GREEN_M) / (GAP_RED_M - GAP_GREEN_M), 0.0, 1.0)
    green, red = np.array([60, 200, 90]), np.array([220, 50, 50])
    return packed_rgba(*(tuple(int(c) for c in green + s * (red - green)) for s in share))


class InferenceViz(BackgroundLogger):
    """Logs one entry per inference into a private recording; ``log`` never blocks (``dropped`` counts refusals)."""

    def __init__(self, sink: RerunSink, recording_id: str, app_id: str = "oasis", *, queue_size: int = 8) -> None:
        self._image_names: list[str] | None = None
        self._camera_transform: bytes | None = None
        self._pinhole: tuple[bytes, int, int] | None = None
        self._timing_keys: list[str] = []
        self._consistency_named = False
        super().__init__(sink, recording_id, app_id, queue_size=queue_size, thread_name="oasis-inference-viz")

    def log(
        self,
        step: int,
        capture_time: float,
        images: Mapping[str, ImageLike],
        camera: CameraInfo | None,
        trajectory: np.ndarray,
        targets: np.ndarray,
        state: np.ndarray,
        timing: Mapping[str, float],
        consistency: wire.Consistency | None = None,
    ) -> bool:
        """Enqueues one inference; False when the queue was full (counted in ``dropped``).

        ``images``: name -> HxWx3 uint8 RGB or JPEG bytes (passed by reference: don't modify them afterwards).
        ``camera``: the trajectory camera's calibration, or None when the server has none (no pinhole then).
        ``trajectory`` (8,6) camera frame [position, axis-angle]; ``targets`` (8,7) base frame; ``state`` (7,).
        ``consistency``: the chunk's figures, when the server compared its heads.
        """
        return self.submit(
            "step",
            (
                step,
                capture_time,
                dict(images),
                camera,
                np.array(trajectory, dtype=np.float32),
                np.array(targets, dtype=np.float32),
                np.array(state, dtype=np.float32),
                dict(timing),
                consistency,
            ),
        )

    def _write_step(
        self,
        rec: rr.RecordingStream,
        step: int,
        capture_time: float,
        images: dict[str, ImageLike],
        camera: CameraInfo | None,
        trajectory: np.ndarray,
        targets: np.ndarray,
        state: np.ndarray,
        timing: dict[str, float],
        consistency: wire.Consistency | None,
    ) -> None:
        rr = self.rr
        rec.set_time("step", sequence=int(step))
        rec.set_time("capture_time", duration=float(capture_time))
        trajectory_camera = camera["name"] if camera is not None else None
        names = list(images)
        if names != self._image_names:
            rec.send_blueprint(default_blueprint(names, trajectory_camera))
            self._image_names = names
        if camera is not None:
            self._log_camera_transform(rec, camera)
        for name, image in images.items():
            jpeg = bytes(image) if isinstance(image, (bytes, bytearray, memoryview)) else encode_jpeg(image)
            if camera is not None and name == trajectory_camera:
                self._log_pinhole(rec, camera, image, jpeg)
                entity = "world/camera/image"
            else:
                entity = f"cameras/{name}"
            rec.log(entity, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        # Only the targets carry waypoint numbers: the prediction is also drawn over the image, where labels clutter.
        pred_points = PRED_COLOR if consistency is None else gap_colors(consistency.position_m)
        self._log_poses(rec, "world/camera/pred", trajectory, PRED_COLOR, pred_points, labeled=False)
        gripper_colors = GRIPPER_COLORS[(targets[:, 6] > 0.5).astype(np.intp)]
        self._log_poses(rec, "world/targets", targets[:, :6], TARGET_COLOR, gripper_colors, labeled=True)
        rec.log(
            "world/ee",
            rr.Transform3D(translation=state[:3], mat3x3=so3_exp(state[3:6])),
            rr.TransformAxes3D(EE_AXIS_M),
        )
        rec.log("state/gripper", rr.Scalars(float(state[6])))
        # One entity, one series per key: a log call per key would cost more than all of them together.
        keys = list(timing)
        if keys != self._timing_keys:
            rec.log("timing", rr.SeriesLines(names=keys), static=True)
            self._timing_keys = keys
        rec.log("timing", rr.Scalars(np.array([timing[k] for k in keys], dtype=np.float64)))
        rec.log("viz/dropped", rr.Scalars(float(self.dropped)))
        if consistency is not None:
            if not self._consistency_named:
                rec.log("consistency", rr.SeriesLines(names=CONSISTENCY_SERIES), static=True)
                self._consistency_named = True
            previous = consistency.previous_m
            values = [
                consistency.position_mean_m * 100,
                consistency.position_max_m * 100,
                np.degrees(consistency.rotation_mean_rad),
                np.nan if previous is None else previous * 100,
            ]
            rec.log("consistency", rr.Scalars(np.array(values, dtype=np.float64)))

    def _log_poses(
        self,
        rec: rr.RecordingStream,
        root: str,
        poses6: np.ndarray,
        line_color: np.ndarray,
        point_colors: np.ndarray,
        *,
        labeled: bool,
    ) -> None:
        """A path, its waypoints and one triad per waypoint (a single Arrows3D: far cheaper than 8 transforms)."""
        rr = self.rr
        positions, rotvecs = poses6[:, :3], poses6[:, 3:6]
        rec.log(f"{root}/path", rr.LineStrips3D([positions], colors=line_color))
        labels = [str(k) for k in range(len(positions))] if labeled else None
        rec.log(f"{root}/waypoints", rr.Points3D(positions, colors=point_colors, radii=0.005, labels=labels))
        origins, vectors = rotation_arrows(positions, rotvecs, TRAJECTORY_AXIS_M)
        colors = np.tile(AXIS_COLORS, len(positions))
        rec.log(f"{root}/axes", rr.Arrows3D(origins=origins, vectors=vectors, colors=colors))

    def _log_camera_transform(self, rec: rr.RecordingStream, camera: CameraInfo) -> None:
        base_from_camera = np.asarray(camera["base_from_camera"], dtype=np.float64)
        if base_from_camera.shape != (4, 4):
            raise ValueError(f"camera {camera['name']!r}: base_from_camera must be 4x4, got {base_from_camera.shape}")
        key = base_from_camera.tobytes()
        if key != self._camera_transform:
            rec.log(
                "world/camera",
                self.rr.Transform3D(translation=base_from_camera[:3, 3], mat3x3=base_from_camera[:3, :3]),
                static=True,
            )
            self._camera_transform = key

    def _log_pinhole(self, rec: rr.RecordingStream, camera: CameraInfo, image: ImageLike, jpeg: bytes) -> None:
        """Pinhole at the logged image's resolution (K is given at width x height; frames may come at another)."""
        width, height = int(camera["width"]), int(camera["height"])
        size = (image.shape[1], image.shape[0]) if isinstance(image, np.ndarray) else jpeg_size(jpeg)
        image_w, image_h = size or (width, height)
        K = np.asarray(camera["K"], dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera {camera['name']!r}: K must be 3x3, got {K.shape}")
        K = np.diag([image_w / width, image_h / height, 1.0]) @ K
        key = (K.tobytes(), image_w, image_h)
        if key != self._pinhole:
            rec.log(
                "world/camera/image",
                self.rr.Pinhole(
                    image_from_camera=K, width=image_w, height=image_h, camera_xyz=self.rr.ViewCoordinates.RDF
                ),
                static=True,
            )
            self._pinhole = key
