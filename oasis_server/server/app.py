"""The FastAPI app (routes only; the protocols live in native.py and openpi.py) and the uvicorn runner."""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import signal
import socket
import threading
from collections.abc import AsyncIterator, Callable, Mapping
from contextlib import asynccontextmanager
from types import FrameType
from typing import TYPE_CHECKING

import uvicorn
from fastapi import FastAPI, WebSocket
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from oasis_client import wire
from oasis_server import __version__
from oasis_server.policy import PolicyLike, PolicyMetadata, compiled_frames
from oasis_server.server.config import ServerSettings
from oasis_server.server.context import ServingContext
from oasis_server.server.limits import guarded_protocols
from oasis_server.server.mailbox import LatencyWindow, ServingCounters, Session, SessionTable
from oasis_server.server.native import serve_native
from oasis_server.server.openpi import serve_openpi
from oasis_server.server.worker import InferenceWorker, LatencyHistogram

if TYPE_CHECKING:
    from oasis_server.viz import InferenceViz

log = logging.getLogger("oasis_server.app")

PolicyLoader = Callable[[], PolicyLike]  # loads and warms up the policy; runs on a background thread


def build_hello(
    metadata: PolicyMetadata, settings: ServerSettings, rerun_recording_id: str | None = None
) -> wire.ServerHello:
    model: dict[str, object] = {"name": metadata.name, "sha256": metadata.sha256, "params": metadata.params}
    if metadata.monitor:  # the checkpoint's calibration, for robot configs that say `calibrated`
        keys = ("signal", "slow_above", "hold_above", "jump_above")
        model["monitor"] = {key: metadata.monitor[key] for key in keys if key in metadata.monitor}
    return wire.ServerHello(
        server=f"oasis-serve {__version__}" + (f" ({settings.instance})" if settings.instance else ""),
        model=model,
        chunk_size=metadata.chunk_size,
        state_dim=metadata.state_dim,
        action_dim=metadata.action_dim,
        cameras=list(metadata.cameras),
        image_size=list(metadata.image_size),
        rate_hz=settings.rate_hz,
        action_space=metadata.action_space,
        trajectory_frame=metadata.trajectory_frame,
        max_frame_bytes=settings.max_frame_bytes,
        extrinsics=metadata.extrinsics,
        intrinsics=metadata.intrinsics,
        rerun_recording_id=rerun_recording_id,
        openpi=settings.openpi.describe(list(metadata.cameras)),
    )


def authorized(headers: Mapping[str, str], token: str | None, schemes: tuple[str, ...]) -> bool:
    """Constant-time check of ``Authorization: <scheme> <token>`` for any accepted scheme."""
    if token is None:
        return True
    scheme, _, given = headers.get("authorization", "").partition(" ")
    token_ok = hmac.compare_digest(given.strip().encode(), token.encode())
    return token_ok and scheme.lower() in {s.lower() for s in schemes}


def render_metrics(ctx: ServingContext) -> str:
    """Prometheus text exposition format, written by hand."""
    c = ctx.counters
    lines = [
        "# HELP oasis_ready 1 once the model is loaded and warmed up.",
        "# TYPE oasis_ready gauge",
        f"oasis_ready {int(ctx.ready.is_set() and not ctx.stopping.is_set())}",
    ]
    if ctx.worker is not None:
        lines += histogram_lines(
            "oasis_inference_seconds", "Wall time of one policy.infer call (one batch).", ctx.worker.latency
        )
        lines += [
            "# HELP oasis_inference_in_flight Frames being inferred now.",
            "# TYPE oasis_inference_in_flight gauge",
        ]
        lines.append(f"oasis_inference_in_flight {ctx.worker.in_flight}")
    for name, help_text in (
        ("frames_received", "Observation frames accepted."),
        ("frames_dropped", "Frames superseded by a newer one before inference (latest frame wins)."),
        ("frames_inferred", "Frames that went through the model."),
        ("sessions_opened", "Sessions opened since start."),
    ):
        lines += [f"# HELP oasis_{name}_total {help_text}", f"# TYPE oasis_{name}_total counter"]
        lines.append(f"oasis_{name}_total {getattr(c, name)}")
    compiled = compiled_frames()
    after_ready = compiled - ctx.compiled_at_ready if ctx.ready.is_set() else 0
    for name, help_text, value in (
        ("compiled_frames", "Frames torch.compile compiled (one per forward shape; 0 when not compiling).", compiled),
        ("compiles_after_ready", "Of those, compiled once ready: a shape no warm-up bucket covers.", after_ready),
    ):
        lines += [f"# HELP oasis_{name}_total {help_text}", f"# TYPE oasis_{name}_total counter"]
        lines.append(f"oasis_{name}_total {value}")
    lines += ["# HELP oasis_errors_total Error frames sent, by code.", "# TYPE oasis_errors_total counter"]
    lines += [f'oasis_errors_total{{code="{code}"}} {n}' for code, n in sorted(c.errors.items())]
    lines += ["# HELP oasis_sessions Open sessions.", "# TYPE oasis_sessions gauge", f"oasis_sessions {len(ctx.table)}"]
    lines += session_summary_lines(ctx.table.sessions())
    monitor = ctx.consistency
    for name, help_text, histogram in (
        (
            "position_meters",
            "Per chunk, the heads' mean position gap (trajectory head against targets).",
            monitor.position,
        ),
        ("rotation_radians", "Per chunk, the heads' mean rotation gap.", monitor.rotation),
        (
            "previous_meters",
            "Per chunk, its targets' mean distance from the session's previous chunk's.",
            monitor.previous,
        ),
    ):
        lines += histogram_lines(f"oasis_consistency_{name}", help_text, histogram)
    if ctx.viz is not None:
        for name, help_text, value in (
            ("viz_inferences", "Inferences handed to the Rerun logger (the dropped ones included).", ctx.viz_step),
            ("viz_dropped", "Inferences not visualised because the Rerun logger fell behind.", ctx.viz.dropped),
            ("viz_errors", "Inferences the Rerun logger failed to log.", ctx.viz.errors),
        ):
            lines += [f"# HELP oasis_{name}_total {help_text}", f"# TYPE oasis_{name}_total counter"]
            lines.append(f"oasis_{name}_total {value}")
    return "\n".join(lines) + "\n"


def histogram_lines(metric: str, help_text: str, histogram: LatencyHistogram) -> list[str]:
    """A histogram in the exposition format: HELP, TYPE, cumulative buckets, sum and count."""
    buckets, total, count = histogram.snapshot()
    lines = [f"# HELP {metric} {help_text}", f"# TYPE {metric} histogram"]
    for le, n in zip([*map(str, histogram.buckets), "+Inf"], buckets, strict=True):
        lines.append(f'{metric}_bucket{{le="{le}"}} {n}')
    return [*lines, f"{metric}_sum {total:.6f}", f"{metric}_count {count}"]


SESSION_SUMMARIES = {
    "latency": "from its arrival to the end of its inference (the reply is encoded and sent next)",
    "queue": "from its arrival to the start of its inference (waiting for the worker and the rate limit)",
}


def session_summary_lines(sessions: list[Session]) -> list[str]:
    """Each open session's ``LatencyWindow`` as Prometheus summaries, labelled by session id."""
    lines: list[str] = []
    summaries = {s.id: s.latency.summaries() for s in sorted(sessions, key=lambda s: s.id)}
    for name, what in SESSION_SUMMARIES.items():
        metric = f"oasis_session_{name}_seconds"
        lines += [
            f"# HELP {metric} An open session's frames, {what}; quantiles over its last {LatencyWindow.SIZE} "
            "served frames (NaN before the first), count and sum over all since it opened.",
            f"# TYPE {metric} summary",
        ]
        for sid, by_name in summaries.items():
            values, total, count = by_name[name]
            for q, value in zip(LatencyWindow.QUANTILES, values, strict=True):
                shown = "NaN" if math.isnan(value) else f"{value:.6f}"
                lines.append(f'{metric}{{session="{sid}",quantile="{q}"}} {shown}')
            lines += [f'{metric}_sum{{session="{sid}"}} {total:.6f}', f'{metric}_count{{session="{sid}"}} {count}']
    return lines


async def drain(ctx: ServingContext) -> None:
    """Graceful stop: refuse new sessions, finish the inference in flight, close every session with 1001."""
    ctx.stopping.set()
    if ctx.worker is not None:
        await asyncio.to_thread(ctx.worker.pause, ctx.settings.drain_timeout_s)
    sessions = ctx.table.sessions()
    for session in sessions:
        session.request_close(1001, "server shutting down")
    if sessions:
        await asyncio.wait(
            [asyncio.ensure_future(s.finished.wait()) for s in sessions], timeout=ctx.settings.drain_timeout_s
        )


def create_app(
    settings: ServerSettings,
    load_policy: PolicyLoader,
    *,
    on_ready: Callable[[PolicyLike], None] = lambda policy: None,
    on_load_failure: Callable[[BaseException], None] = lambda error: None,
    viz: InferenceViz | None = None,
) -> FastAPI:
    """The app; the policy loads on a background thread once the app starts, so /healthz answers meanwhile.

    ``viz`` (owned and closed by the caller) gets every inference once its reply is sent; its recording id
    goes into the hello.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loop = asyncio.get_running_loop()

        def became_ready(policy: PolicyLike, worker: InferenceWorker) -> None:
            ctx.metadata = policy.metadata
            ctx.hello = build_hello(policy.metadata, settings, viz.recording_id if viz is not None else None)
            ctx.worker = worker
            ctx.compiled_at_ready = compiled_frames()
            ctx.ready.set()
            on_ready(policy)

        def load() -> None:
            try:
                policy = load_policy()
            except BaseException as e:  # reported, then the server exits
                loop.call_soon_threadsafe(on_load_failure, e)
                return
            worker = InferenceWorker(
                policy, rate_hz=settings.rate_hz, max_batch=settings.max_batch, counters=ctx.counters
            )
            loop.call_soon_threadsafe(became_ready, policy, worker)
            worker.run()  # the thread that loaded and warmed the model up runs it (see InferenceWorker.run)

        # a daemon thread: a SIGTERM during a long load must not wait for it
        threading.Thread(target=load, name="oasis-inference", daemon=True).start()
        yield
        ctx.stopping.set()
        if ctx.worker is not None:
            await asyncio.to_thread(ctx.worker.stop)

    ctx = ServingContext(
        settings=settings,
        table=SessionTable(settings.max_sessions, settings.max_sync_pending),
        counters=ServingCounters(),
        ready=asyncio.Event(),
        stopping=asyncio.Event(),
        viz=viz,
    )
    app = FastAPI(title="oasis-serve", version=__version__, lifespan=lifespan)
    app.state.ctx = ctx

    def denial(schemes: str) -> Response:
        return PlainTextResponse(
            f"unauthorized: send 'Authorization: {schemes} <token>'\n", 401, headers={"WWW-Authenticate": "Bearer"}
        )

    @app.get("/healthz")
    async def healthz() -> Response:
        return PlainTextResponse("ok\n")

    @app.get("/readyz")
    async def readyz() -> Response:
        if ctx.stopping.is_set():
            return JSONResponse({"status": "stopping"}, 503)
        if not ctx.ready.is_set():
            return JSONResponse({"status": "loading"}, 503)
        return JSONResponse({"status": "ready", "model": ctx.hello.model if ctx.hello else None})

    @app.get("/metadata")
    async def metadata() -> Response:
        if ctx.hello is None:
            return JSONResponse({"status": "loading"}, 503)
        return JSONResponse(ctx.hello.to_dict())

    @app.get("/metrics")
    async def metrics() -> Response:
        return PlainTextResponse(render_metrics(ctx), media_type="text/plain; version=0.0.4")

    @app.websocket("/v1/stream")
    async def stream(websocket: WebSocket) -> None:
        if not authorized(websocket.headers, settings.token, ("Bearer",)):
            await websocket.send_denial_response(denial("Bearer"))
        elif ctx.stopping.is_set():
            await websocket.send_denial_response(PlainTextResponse("server shutting down\n", 503))
        else:
            await serve_native(websocket, ctx)

    @app.websocket("/")
    async def openpi(websocket: WebSocket) -> None:
        if not authorized(websocket.headers, settings.token, ("Bearer", "Api-Key")):
            await websocket.send_denial_response(denial("Bearer|Api-Key"))
        elif ctx.stopping.is_set():
            await websocket.send_denial_response(PlainTextResponse("server shutting down\n", 503))
        else:
            await serve_openpi(websocket, ctx)

    return app


class GracefulServer(uvicorn.Server):
    """uvicorn, except that SIGTERM/SIGINT drain the sessions first and the process then exits 0."""

    def __init__(self, config: uvicorn.Config, ctx: ServingContext) -> None:
        super().__init__(config)
        self.ctx = ctx

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        # uvicorn re-raises a captured signal after shutdown (exit status -15); a requested stop is a clean exit
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True
        else:
            self.should_exit = True

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        for server in self.servers:
            server.close()  # stop accepting before draining
        await drain(self.ctx)
        await super().shutdown(sockets=sockets)


def bind_socket(host: str, port: int) -> socket.socket:
    """Bind before the model loads so the port (also a chosen free one, ``port=0``) is known at once."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.create_server((host, port), family=family, backlog=128)
    sock.set_inheritable(True)
    return sock


def uvicorn_config(app: FastAPI, settings: ServerSettings) -> uvicorn.Config:
    # h11 and websockets-sansio (REFERENCE §11: fastest, not deprecated), with the request deadline and the
    # per-address connection cap that uvicorn lacks; the WebSocket one closes so that a 1009 is read
    http, ws = guarded_protocols(settings.request_timeout_s, settings.max_connections_per_ip)
    return uvicorn.Config(
        app,
        http=http,
        ws=ws,
        ws_per_message_deflate=False,  # deflate costs 17-28 ms per 300 KB frame
        ws_max_size=settings.max_frame_bytes,  # a larger frame is closed with 1009
        lifespan="on",
        log_level="warning",
        access_log=False,
        timeout_graceful_shutdown=5,
    )


def run_server(
    settings: ServerSettings,
    load_policy: PolicyLoader,
    sock: socket.socket,
    *,
    on_ready: Callable[[PolicyLike], None] = lambda policy: None,
    viz: InferenceViz | None = None,
) -> int:
    """Serve on ``sock`` until SIGTERM/SIGINT (exit status 0) or a failed model load (1); see ``create_app``."""
    exit_code = 0

    def on_load_failure(error: BaseException) -> None:
        nonlocal exit_code
        log.error("oasis-serve: could not load the model: %s: %s", type(error).__name__, error)
        exit_code = 1
        server.should_exit = True

    app = create_app(settings, load_policy, on_ready=on_ready, on_load_failure=on_load_failure, viz=viz)
    server = GracefulServer(uvicorn_config(app, settings), app.state.ctx)
    server.run(sockets=[sock])
    return exit_code
