"""Rerun visualisation shared by both sides: the ``--rerun`` sink spec, and a logger that never blocks its caller.

``--rerun off|serve|connect URL|save FILE.rrd`` (with ``serve``'s ``--rerun-port``, ``--rerun-web-port`` and
``--rerun-bind``) becomes a :class:`RerunSink`. Each side logs through a private
``rr.RecordingStream`` with an explicit recording id (the server announces its id in the hello, so server and
robot log into one recording). Every ``log`` call only enqueues into a bounded queue; a worker thread builds
the archetypes and sends them. When the queue is full the entry is dropped and counted (``dropped``): a slow
viewer must never slow down the control loop or the inference.

rerun-sdk is an optional extra (``pip install 'oasis-client[rerun]'``), imported only when a sink is opened.
The robot side's :class:`ExecutionViz` lives here; the server side's ``InferenceViz`` in ``oasis_server.viz``.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import logging
import os
import queue
import socket
import sys
import threading
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import quote, urlsplit

import numpy as np

from oasis_client.se3 import so3_exp

if TYPE_CHECKING:
    import rerun as rr

log = logging.getLogger(__name__)

SinkMode = Literal["off", "serve", "connect", "save"]
RERUN_USAGE = "off | serve | connect URL | save FILE.rrd"
_GRPC_SCHEMES = ("rerun", "rerun+http", "rerun+https")
_EXAMPLE_URL = "rerun+http://127.0.0.1:9876/proxy"


@dataclass(frozen=True)
class RerunSink:
    """Where a recording goes. ``target`` is the URL (``connect``) or the file (``save``).

    ``serve`` binds its gRPC server (the data) to ``bind`` and its web viewer (a static page; Rerun's SDK binds it
    on every interface) to ``web_port``.
    """

    mode: SinkMode = "off"
    target: str | None = None
    grpc_port: int = 9876
    web_port: int = 9090
    bind: str = "127.0.0.1"
    # the gRPC server buffers everything for late viewers; Rerun's default 1 GiB is ~2 min of raw images.
    server_memory_limit: str = "256MiB"

    def __post_init__(self) -> None:
        for flag, port in (("--rerun-port", self.grpc_port), ("--rerun-web-port", self.web_port)):
            if not 1 <= port <= 65535:
                raise ValueError(f"{flag} {port} is not in 1..65535")
        if self.grpc_port == self.web_port:
            raise ValueError(f"--rerun-port and --rerun-web-port must differ, both are {self.grpc_port}")
        try:
            ipaddress.IPv4Address(self.bind)
        except ValueError:
            raise ValueError(f"--rerun-bind {self.bind!r} is not an IPv4 address (e.g. 127.0.0.1)") from None

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    @property
    def grpc_host(self) -> str:
        """Where a viewer on this machine reaches ``serve``'s gRPC server."""
        return "127.0.0.1" if self.bind == "0.0.0.0" else self.bind

    @property
    def grpc_url(self) -> str:
        """``serve``'s gRPC server for a viewer on this machine, or for ``--rerun connect``."""
        return f"rerun+http://{self.grpc_host}:{self.grpc_port}/proxy"


def parse_rerun_spec(args: str | Sequence[str] | None) -> RerunSink:
    """``"save out.rrd"`` / ``["connect", URL]`` / ``None`` -> :class:`RerunSink`; ValueError names what is wrong."""
    if args is None:
        return RerunSink()
    words = args.split() if isinstance(args, str) else [str(a) for a in args]
    if not words:
        return RerunSink()
    mode, rest = words[0].lower(), words[1:]
    if mode in ("off", "serve"):
        if rest:
            raise ValueError(f"--rerun {mode} takes no argument, got {' '.join(rest)!r}")
        return RerunSink(mode=mode)
    if mode == "connect":
        if len(rest) != 1:
            raise ValueError(f"--rerun connect needs exactly one URL (e.g. {_EXAMPLE_URL}), got {len(rest)} arguments")
        url = rest[0]
        parts = urlsplit(url)
        if parts.scheme not in _GRPC_SCHEMES or not parts.hostname or parts.path != "/proxy":
            raise ValueError(
                f"--rerun connect: {url!r} is not a Rerun gRPC URL; expected "
                f"{' or '.join(s + '://HOST:PORT/proxy' for s in _GRPC_SCHEMES)} (e.g. {_EXAMPLE_URL})"
            )
        return RerunSink(mode="connect", target=url)
    if mode == "save":
        if len(rest) != 1:
            raise ValueError(f"--rerun save needs exactly one file name ending in .rrd, got {len(rest)} arguments")
        path = Path(rest[0])
        if path.suffix != ".rrd":
            raise ValueError(f"--rerun save: {str(path)!r} must end in .rrd (Rerun's recording format)")
        if not path.parent.is_dir():
            raise ValueError(f"--rerun save: directory {str(path.parent)!r} of {str(path)!r} does not exist")
        return RerunSink(mode="save", target=str(path))
    raise ValueError(f"--rerun: unknown mode {words[0]!r}; expected {RERUN_USAGE}")


def add_rerun_argument(parser: argparse.ArgumentParser) -> None:
    """Adds ``--rerun MODE [ARG]`` (off by default) and the ports of ``serve``; :func:`rerun_sink` reads them."""
    parser.add_argument(
        "--rerun",
        nargs="+",
        default=["off"],
        metavar="MODE",
        help=f"Rerun visualisation: {RERUN_USAGE} (default: off)",
    )
    parser.add_argument(
        "--rerun-port",
        type=int,
        metavar="PORT",
        help=f"--rerun serve: port of Rerun's gRPC server, which carries the data (default {RerunSink.grpc_port})",
    )
    parser.add_argument(
        "--rerun-web-port",
        type=int,
        metavar="PORT",
        help=f"--rerun serve: port of Rerun's web viewer, on every interface (default {RerunSink.web_port})",
    )
    parser.add_argument(
        "--rerun-bind",
        metavar="ADDRESS",
        help=f"--rerun serve: IPv4 address the gRPC server binds (default {RerunSink.bind}; it has no auth)",
    )


def rerun_sink(args: argparse.Namespace) -> RerunSink:
    """The sink that :func:`add_rerun_argument`'s options describe; ValueError names what is wrong."""
    sink = parse_rerun_spec(args.rerun)
    serve_options = {"grpc_port": args.rerun_port, "web_port": args.rerun_web_port, "bind": args.rerun_bind}
    given = {name: value for name, value in serve_options.items() if value is not None}
    if given and sink.mode != "serve":
        raise ValueError(f"--rerun-port, --rerun-web-port and --rerun-bind apply to --rerun serve, not {sink.mode}")
    return dataclasses.replace(sink, **given)


def check_serve_ports(sink: RerunSink) -> None:
    """OSError naming the way out when ``serve``'s ports are taken: Rerun itself only logs errors and carries on."""
    for host, port, what in ((sink.bind, sink.grpc_port, "gRPC server"), ("0.0.0.0", sink.web_port, "web viewer")):
        try:
            socket.create_server((host, port)).close()
        except OSError as exc:
            raise OSError(
                f"--rerun serve: port {port} on {host} for Rerun's {what} is taken ({os.strerror(exc.errno or 0)}): "
                f"to log into the Rerun served there use --rerun connect {sink.grpc_url}, or serve on other ports with "
                "--rerun-port and --rerun-web-port"
            ) from None


def new_recording_id() -> str:
    """A fresh recording id; the server sends it in the hello so the robot logs into the same recording."""
    return str(uuid.uuid4())


def import_rerun() -> ModuleType:
    """``import rerun`` with telemetry off, or an ImportError that says how to install it."""
    # Rerun's analytics stay off whenever CI is set (its documented switch); set before the SDK initialises.
    os.environ.setdefault("CI", "1")
    try:
        import rerun
    except ImportError as e:
        raise ImportError(
            "Rerun visualisation needs rerun-sdk 0.41: pip install 'oasis-client[rerun]' (or 'rerun-sdk>=0.41,<0.42')"
        ) from e
    return rerun


def open_stream(rec: rr.RecordingStream, sink: RerunSink) -> str | None:
    """Attaches ``rec`` to ``sink``; returns the web viewer URL for ``serve``.

    ``connect`` blocks ~5 s when nothing listens, so loggers call it from their worker thread.
    """
    rr = import_rerun()
    if sink.mode == "save":
        rec.save(sink.target)
        return None
    if sink.mode == "connect":
        rec.connect_grpc(sink.target)
        return None
    if sink.mode == "serve":
        check_serve_ports(sink)
        rec.set_sinks(rr.GrpcServerSink(sink.bind, sink.grpc_port, server_memory_limit=sink.server_memory_limit))
        rr.serve_web_viewer(web_port=sink.web_port, open_browser=False, connect_to=sink.grpc_url)
        viewer_url = f"http://127.0.0.1:{sink.web_port}/?url={quote(sink.grpc_url, safe='')}"
        if not ipaddress.IPv4Address(sink.bind).is_loopback:
            log.warning(
                "--rerun serve: Rerun's gRPC server binds %s:%d without auth: anyone who can reach it sees the "
                "cameras; firewall the port or keep the default 127.0.0.1 and use an SSH tunnel",
                sink.bind,
                sink.grpc_port,
            )
        # A browser elsewhere reaches both ports through a tunnel (the gRPC one only that way on loopback).
        print(
            f"Rerun viewer: {viewer_url}\n  (from another machine: ssh -L {sink.web_port}:localhost:{sink.web_port} "
            f"-L {sink.grpc_port}:{sink.grpc_host}:{sink.grpc_port} HOST, then open the URL above)",
            file=sys.stderr,
            flush=True,
        )
        return viewer_url
    raise ValueError(f"Rerun sink is {sink.mode!r}: construct no visualiser at all when it is off")


def rotation_arrows(positions: np.ndarray, rotvecs: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) positions + (N,3) axis-angles -> origins and vectors of N x/y/z triads (one Arrows3D draws them all)."""
    rot = so3_exp(rotvecs)  # (N, 3, 3): columns are the frame's axes
    origins = np.repeat(positions, 3, axis=0)
    vectors = length * np.swapaxes(rot, 1, 2).reshape(-1, 3)
    return origins, vectors


def packed_rgba(*rgb: tuple[int, int, int]) -> np.ndarray:
    """Colours as packed 0xRRGGBBAA uint32: Rerun takes them as they are (tuples cost ~50 us to convert each log)."""
    return np.array([(r << 24) | (g << 16) | (b << 8) | 0xFF for r, g, b in rgb], dtype=np.uint32)


MONITOR_LEVELS = {"ok": 0, "slow": 1, "hold": 2}  # the consistency monitor's states, plotted as a level

AXIS_COLORS = packed_rgba((230, 40, 40), (40, 200, 40), (40, 90, 230))  # x, y, z
EXECUTED_COLOR = packed_rgba((60, 200, 90))
COMMANDED_COLOR = packed_rgba((240, 200, 40))

_STOP = object()


class BackgroundLogger:
    """A private RecordingStream fed by a worker thread from a bounded queue; ``submit`` never blocks.

    Subclasses enqueue ``(kind, args)`` with :meth:`submit` and implement ``_write_<kind>(rec, *args)``.
    """

    def __init__(self, sink: RerunSink, recording_id: str, app_id: str, *, queue_size: int, thread_name: str) -> None:
        if not sink.enabled:
            raise ValueError("Rerun sink is 'off': construct no visualiser at all, so logging costs nothing")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.rr = import_rerun()
        self.sink = sink
        self.recording_id = recording_id
        self.dropped = 0  # entries refused because the queue was full
        self.errors = 0  # entries the worker failed to log
        self.viewer_url: str | None = None
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._count_lock = threading.Lock()
        self._closed = False
        self.rec = self.rr.RecordingStream(app_id, recording_id=recording_id)
        if sink.mode != "connect":
            # save and serve fail fast (bad path, port taken) and print the viewer URL before the first frame.
            self.viewer_url = open_stream(self.rec, sink)
        self._worker = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self._worker.start()

    def submit(self, kind: str, args: tuple[Any, ...]) -> bool:
        """Enqueues one entry for the worker; False (and counted in ``dropped``) when the queue is full."""
        if self._closed:
            return False
        try:
            self._queue.put_nowait((kind, args))
        except queue.Full:
            with self._count_lock:
                self.dropped += 1
            return False
        return True

    def close(self, timeout_s: float = 10.0) -> None:
        """Logs what is queued, flushes and disconnects; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            log.warning("Rerun worker stuck for %.1f s; closing without its queued entries", timeout_s)
        self._worker.join(timeout=timeout_s)
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as e:  # a connect sink whose viewer never answered
            log.warning("Rerun flush failed: %s", e)
        self.rec.disconnect()

    def __enter__(self) -> BackgroundLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _setup(self, rec: rr.RecordingStream) -> None:
        """Static scene data, logged once by the worker before the first entry."""
        rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _run(self) -> None:
        attached = True
        try:
            if self.sink.mode == "connect":
                self.viewer_url = open_stream(self.rec, self.sink)
            self._setup(self.rec)
        except Exception:
            # An unattached stream buffers in memory forever: discard entries instead of logging them.
            attached = False
            log.error("Rerun sink %s could not be opened; visualisation is off", self.sink, exc_info=True)
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if not attached:
                self.errors += 1
                continue
            kind, args = item
            try:
                getattr(self, f"_write_{kind}")(self.rec, *args)
            except Exception:
                self.errors += 1
                # The first failure is worth a traceback; repeating it every frame would flood the log.
                log.log(logging.WARNING if self.errors == 1 else logging.DEBUG, "Rerun logging failed", exc_info=True)


def _pose_parts(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4,4) base_from_ee -> translation (3,), rotation (3,3), as float64."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be a 4x4 matrix, got shape {pose.shape}")
    return pose[:3, 3], pose[:3, :3]


class ExecutionViz(BackgroundLogger):
    """Robot side: the executed end-effector path (``world/executed/...``), hold / safety events (``events/...``)
    and the consistency monitor (``monitor/...``).

    Timelines: ``tick`` (control tick) and ``capture_time`` (seconds on the robot's monotonic clock, the clock the
    server's ``capture_time`` also uses, so both sides line up in one recording).
    """

    def __init__(
        self,
        sink: RerunSink,
        recording_id: str,
        app_id: str = "oasis",
        *,
        path_length: int = 400,
        queue_size: int = 64,
    ) -> None:
        self._path: deque[np.ndarray] = deque(maxlen=path_length)
        self._monitor_state = "ok"  # the worker's: the last monitor state logged
        super().__init__(sink, recording_id, app_id, queue_size=queue_size, thread_name="oasis-execution-viz")

    def log_executed(
        self, tick: int, t: float, pose: np.ndarray, gripper: float, commanded: np.ndarray | None = None
    ) -> bool:
        """One control tick: measured ``pose`` (4x4 base_from_ee), gripper (0 open, 1 closed), commanded pose."""
        cmd = None if commanded is None else np.array(commanded, dtype=np.float64)
        return self.submit("executed", (int(tick), float(t), np.array(pose, dtype=np.float64), float(gripper), cmd))

    def log_hold(self, tick: int, t: float, reason: str) -> bool:
        """The robot holds its pose; ``reason`` says why (stale chunk, lost link, NaN output...)."""
        return self.submit("event", (int(tick), float(t), "events/hold", f"hold: {reason}", "WARN"))

    def log_safety(self, tick: int, t: float, reason: str) -> bool:
        """A safety intervention (clamp, workspace limit, debounce) that did not stop the robot."""
        return self.submit("event", (int(tick), float(t), "events/safety", reason, "WARN"))

    def log_monitor(
        self,
        tick: int,
        t: float,
        signal_m: float | None,
        state: str,
        slow_above_m: float,
        hold_above_m: float,
        jump_m: float | None = None,
        jump_above_m: float | None = None,
    ) -> bool:
        """The consistency monitor (``monitor/...``): its signal in metres (None before a chunk carried one) beside
        its thresholds, the newest chunk's jump beside ``jump_above`` (each where there is one), its state as a level
        (0 ok, 1 slow, 2 hold) and, when it changes, ``events/monitor``."""
        if state not in MONITOR_LEVELS:
            raise ValueError(f"monitor state must be one of {list(MONITOR_LEVELS)}, got {state!r}")
        signal = None if signal_m is None else float(signal_m)
        jump = None if jump_m is None else float(jump_m)
        jump_above = None if jump_above_m is None else float(jump_above_m)
        item = (int(tick), float(t), signal, state, float(slow_above_m), float(hold_above_m), jump, jump_above)
        return self.submit("monitor", item)

    def _write_executed(
        self, rec: rr.RecordingStream, tick: int, t: float, pose: np.ndarray, gripper: float, cmd: np.ndarray | None
    ) -> None:
        rr = self.rr
        rec.set_time("tick", sequence=tick)
        rec.set_time("capture_time", duration=t)
        translation, rotation = _pose_parts(pose)
        rec.log("world/executed/ee", rr.Transform3D(translation=translation, mat3x3=rotation), rr.TransformAxes3D(0.05))
        self._path.append(translation)
        rec.log("world/executed/path", rr.LineStrips3D([np.stack(self._path)], colors=EXECUTED_COLOR))
        if cmd is not None:
            cmd_translation, _ = _pose_parts(cmd)
            rec.log("world/executed/commanded", rr.Points3D([cmd_translation], colors=COMMANDED_COLOR, radii=0.006))
        rec.log("executed/gripper", rr.Scalars(gripper))

    def _write_monitor(
        self,
        rec: rr.RecordingStream,
        tick: int,
        t: float,
        signal: float | None,
        state: str,
        slow: float,
        hold: float,
        jump: float | None,
        jump_above: float | None,
    ) -> None:
        rr = self.rr
        rec.set_time("tick", sequence=tick)
        rec.set_time("capture_time", duration=t)
        if signal is not None:
            rec.log("monitor/position_mean_m", rr.Scalars(signal))
        rec.log("monitor/slow_above_m", rr.Scalars(slow))
        rec.log("monitor/hold_above_m", rr.Scalars(hold))
        if jump is not None:
            rec.log("monitor/previous_m", rr.Scalars(jump))
        if jump_above is not None:
            rec.log("monitor/jump_above_m", rr.Scalars(jump_above))
        rec.log("monitor/state", rr.Scalars(MONITOR_LEVELS[state]))
        if state != self._monitor_state:
            self._monitor_state = state
            rec.log("events/monitor", rr.TextLog(f"monitor: {state}", level="INFO" if state == "ok" else "WARN"))

    def _write_event(self, rec: rr.RecordingStream, tick: int, t: float, entity: str, text: str, level: str) -> None:
        rec.set_time("tick", sequence=tick)
        rec.set_time("capture_time", duration=t)
        rec.log(entity, self.rr.TextLog(text, level=level))
