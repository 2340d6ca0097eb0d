"""``oasis-fleet``: oasis-serve's app as a Ray Serve deployment, several replicas (one per GPU) behind one address.

Each replica runs the same FastAPI app and InferenceWorker as ``oasis-serve`` (``/v1/stream``, the openpi endpoint at
``/``, ``/healthz``, ``/readyz``, ``/metadata``, ``/metrics``), so batching stays per replica and the token is
checked in the replica before the WebSocket upgrade. The proxy routes each request, a WebSocket for its whole life,
to a replica. ``proxy: haproxy`` (the default) is Ray Serve's HAProxy ingress: a new connection goes to the replica
with the fewest open ones (``leastconn``: the fewest sessions, as counted since HAProxy last reloaded for a replica
that came or went), and it adds about 0.7 ms to a frame
(benchmarks/fleet_proxy.py); ``proxy: serve`` is Serve's Python proxy, whose router picks the less loaded of two
replicas it samples and adds milliseconds per frame. A replica that dies takes its sessions' WebSockets
with it: their clients hold the arm (the watchdog), reconnect through the same address and land on a live replica,
while Serve starts a new replica. A replica being drained (scaling down, a new version) waits up to
``drain_timeout_s`` for its sessions to end, then stops; the clients of sessions still open reconnect, as after a
crash.

Configured from one YAML file (:class:`FleetConfig`); ``pip install '.[fleet]'`` brings Ray Serve.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import queue
import signal
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, model_validator

from oasis_server.config_models import StrictModel

log = logging.getLogger("oasis_server.fleet")

APP_NAME = "oasis"


class Autoscaling(StrictModel):
    """Replicas follow the open sessions: ``target_sessions`` per replica, between the bounds. Serve averages the
    sessions over ``look_back_period_s`` and acts once a decision has stood for the delay (Serve's defaults: a new
    replica after 30 s of more sessions, one fewer after 10 minutes of fewer)."""

    min_replicas: int = Field(default=1, ge=0)
    max_replicas: int = Field(default=4, ge=1)
    target_sessions: float = Field(default=4.0, gt=0)
    upscale_delay_s: float = Field(default=30.0, ge=0)
    downscale_delay_s: float = Field(default=600.0, ge=0)
    look_back_period_s: float = Field(default=30.0, gt=0)

    @model_validator(mode="after")
    def _bounds(self) -> Autoscaling:
        if self.min_replicas > self.max_replicas:
            raise ValueError(f"autoscaling: min_replicas {self.min_replicas} > max_replicas {self.max_replicas}")
        return self


class FleetConfig(StrictModel):
    """One fleet: the checkpoint every replica serves, how many replicas and what each gets, the proxy's address."""

    config_name = "fleet config"

    checkpoint: str
    replicas: int = Field(default=1, ge=1)  # fixed; ignored under autoscaling
    autoscaling: Autoscaling | None = None
    gpus_per_replica: float = Field(default=1.0, ge=0)  # 0 on a CPU-only cluster
    cpus_per_replica: float = Field(default=1.0, ge=0)
    device: str = "auto"
    dtype: str = "auto"
    compile: Literal["off", "default", "reduce-overhead", "max-autotune"] = "off"
    threads: int = Field(default=0, ge=0)  # torch threads per replica (0: torch's default)
    rate_hz: float = Field(default=20.0, gt=0)
    max_sessions: int = Field(default=8, ge=1)  # per replica
    max_batch: int = Field(default=8, ge=1)
    proxy: Literal["haproxy", "serve"] = "haproxy"
    host: str = "127.0.0.1"  # the proxy's; a non-loopback one needs a token or insecure
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = None  # default: env OASIS_TOKEN
    insecure: bool = False
    drain_timeout_s: float = Field(default=20.0, gt=0)

    @classmethod
    def from_yaml(cls, path: str | Path) -> FleetConfig:
        try:
            data = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: {e}") from None
        try:
            config = cls.load(data)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        checkpoint = Path(config.checkpoint)
        if not checkpoint.is_absolute():  # relative to the file, so a config travels with its checkpoint
            config = config.replace(checkpoint=str((Path(path).resolve().parent / checkpoint).resolve()))
        return config

    def check_exposure(self) -> None:
        """oasis-serve's rule, where the fleet listens: beyond loopback only with a token or ``insecure``. Under
        ``proxy: haproxy`` Ray Serve binds each replica's own port (30000-31000) on every interface, whatever
        ``host`` says, so that fleet always listens beyond loopback."""
        settings = self.settings()
        settings.check_bind_safety()
        if self.proxy == "haproxy" and settings.token is None and not self.insecure:
            raise ValueError(
                "proxy haproxy: Ray Serve binds every replica's port (30000-31000) on all interfaces, so anyone on "
                "the network could reach a replica: set a token (token: or OASIS_TOKEN), or insecure: true, or "
                "proxy: serve for a fleet on loopback without one"
            )

    def settings(self) -> Any:
        """The replica's ServerSettings (the proxy owns the socket; host and port are the proxy's, for the check)."""
        from oasis_server.server.config import ServerSettings, token_or_env

        return ServerSettings(
            host=self.host,
            port=self.port,
            token=token_or_env(self.token),
            insecure=self.insecure,
            rate_hz=self.rate_hz,
            max_sessions=self.max_sessions,
            max_batch=self.max_batch,
            drain_timeout_s=self.drain_timeout_s,
            instance=f"replica {_replica_id()} pid {os.getpid()}",
        )


def _replica_id() -> str:
    from ray import serve

    try:
        return str(serve.get_replica_context().replica_id.unique_id)
    except Exception:  # outside a replica (a check in the driver)
        return "-"


def replica_app(config: FleetConfig) -> Any:
    """The FastAPI app of one replica, built on the replica (Serve calls it there): oasis-serve's, whose start-up
    here lasts until the checkpoint is loaded and warm, so that Serve routes nothing to a replica that cannot answer
    (and restarts one whose load failed)."""
    from oasis_server.server.app import create_app

    def load_policy() -> Any:
        import torch

        from oasis_server.policy import Policy, resolve_compile, resolve_device

        if config.threads > 0:
            torch.set_num_threads(config.threads)
        policy = Policy.from_checkpoint(
            config.checkpoint,
            device=resolve_device(config.device),
            dtype=config.dtype,
            compile_mode=resolve_compile(config.compile),
            max_batch=config.max_batch,
        )
        policy.warmup()
        log.info("replica %s: ready (%s)", _replica_id(), policy.metadata.name)
        return policy

    failed: list[BaseException] = []
    app = create_app(config.settings(), load_policy, on_load_failure=failed.append)
    serving = app.router.lifespan_context

    @contextlib.asynccontextmanager
    async def until_ready(app: Any) -> AsyncIterator[Any]:
        async with serving(app) as state:
            ctx = app.state.ctx
            while not ctx.ready.is_set():
                if failed:
                    raise RuntimeError(f"replica {_replica_id()}: could not load the model: {failed[0]}")
                await asyncio.sleep(0.1)  # the load reports on this loop (call_soon_threadsafe)
            yield state

    app.router.lifespan_context = until_ready
    return app


def fleet_application(config: FleetConfig) -> Any:
    """The Serve application: one deployment of ``replica_app`` with the config's replicas and resources."""
    from ray import serve

    options: dict[str, Any] = {
        "name": "OasisReplica",
        "ray_actor_options": {"num_gpus": config.gpus_per_replica, "num_cpus": config.cpus_per_replica},
        # Every open session is one ongoing request for its whole life; plus the short HTTP ones.
        "max_ongoing_requests": config.max_sessions + 8,
        "graceful_shutdown_timeout_s": config.drain_timeout_s,
        "health_check_period_s": 2.0,
        "health_check_timeout_s": 10.0,
    }
    if config.autoscaling is not None:
        scaling = config.autoscaling.to_dict()
        scaling["target_ongoing_requests"] = scaling.pop("target_sessions")  # a session is one ongoing request
        options["autoscaling_config"] = scaling
    else:
        options["num_replicas"] = config.replicas

    @serve.ingress(lambda: replica_app(config))
    class OasisReplica:
        """One replica: the app above, nothing of its own."""

    return serve.deployment(**options)(OasisReplica).bind()


def build_app(args: dict[str, Any]) -> Any:
    """The application builder a Ray Serve config file names (``import_path: oasis_server.fleet:build_app``, ``args:
    {config: fleet.yaml}``; deploy/ray-serve.yaml): ``serve run`` / ``serve deploy`` and KubeRay's RayService."""
    if "config" not in args:
        raise ValueError("oasis_server.fleet:build_app needs args: {config: PATH} (the fleet config YAML)")
    config = FleetConfig.from_yaml(args["config"])
    config.check_exposure()
    return fleet_application(config)


def reload(path: str, running: FleetConfig) -> FleetConfig:
    """SIGHUP: the fleet follows its config file again (replicas, autoscaling, a new checkpoint); what the proxy was
    started with stays. Serve versions an app run from code anew each run, so it replaces the replicas one by one,
    draining each (under HAProxy for at least 30 s). Returns the config now running."""
    from ray import serve

    try:
        config = FleetConfig.from_yaml(path)
        fixed = [key for key in ("proxy", "host", "port") if getattr(config, key) != getattr(running, key)]
        if fixed:
            raise ValueError(f"{', '.join(fixed)} changed: the proxy keeps what it started with (restart to change)")
        config.check_exposure()
    except ValueError as e:
        print(f"oasis-fleet: reload refused, the fleet runs on as it was: {e}", file=sys.stderr, flush=True)
        return running
    serve.run(fleet_application(config), name=APP_NAME, route_prefix="/", blocking=False)
    scale = f"autoscaling {config.autoscaling.to_dict()}" if config.autoscaling else f"{config.replicas} replicas"
    print(f"oasis-fleet: reloaded {path}: {scale}, {config.checkpoint}", file=sys.stderr, flush=True)
    return config


def fleet_main(argv: list[str] | None = None) -> int:
    """oasis-fleet: start (or join) a Ray cluster, run the fleet behind Serve's proxy until SIGTERM / SIGINT; SIGHUP
    reloads the config file."""
    parser = argparse.ArgumentParser(
        prog="oasis-fleet",
        description="Serve one OASIS checkpoint from several replicas (one per GPU) behind one address, on Ray Serve.",
    )
    parser.add_argument("--config", required=True, help="fleet config YAML (e.g. deploy/fleet.yaml)")
    parser.add_argument(
        "--address",
        help="Ray cluster to join (ray start --head ... prints it; 'auto': the one on this machine; "
        "default: a local cluster of this machine's CPUs and GPUs, stopped on exit)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        config = FleetConfig.from_yaml(args.config)
        if not Path(config.checkpoint).is_file():
            raise ValueError(f"checkpoint {config.checkpoint}: no such file")
        config.check_exposure()
    except ValueError as e:
        print(f"oasis-fleet: error: {e}", file=sys.stderr)
        return 2
    if config.proxy == "haproxy":
        # Read when Ray Serve is imported, here and by the processes a local cluster starts from this one; a cluster
        # started elsewhere (ray start, KubeRay) needs it in its own environment.
        os.environ["RAY_SERVE_ENABLE_HA_PROXY"] = "1"
    try:
        import ray
        from ray import serve
    except ImportError:
        print("oasis-fleet: error: Ray Serve is not installed: pip install '.[fleet]'", file=sys.stderr)
        return 2

    ray.init(address=args.address, include_dashboard=False, logging_level=logging.WARNING)
    signals: queue.SimpleQueue[int] = queue.SimpleQueue()
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, lambda signum, _: signals.put(signum))
    try:
        serve.start(http_options={"host": config.host, "port": config.port})
        serve.run(fleet_application(config), name=APP_NAME, route_prefix="/", blocking=False)
        print(
            f"oasis-fleet: ready at ws://{config.host}:{config.port}/v1/stream (openpi: ws://{config.host}:"
            f"{config.port}/), {config.checkpoint}",
            file=sys.stderr,
            flush=True,
        )
        while True:
            try:
                signum = signals.get(timeout=1.0)  # wakes up for the signal handler: a blocked get may not
            except queue.Empty:
                continue
            if signum != signal.SIGHUP:
                break
            config = reload(args.config, config)
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0


if __name__ == "__main__":
    # As the importable module, not __main__: Serve pickles the replicas' app, and what it refers to by reference
    # only from a module the replicas can import (pickled by value, a pydantic model with a validator fails).
    from oasis_server.fleet import fleet_main as main_of_module

    sys.exit(main_of_module())
