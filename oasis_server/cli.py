"""Command-line entry points: oasis-serve, oasis-ckpt, oasis-train. Thin: parse, then call the library."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

from oasis_client.viz import RerunSink, add_rerun_argument, rerun_sink
from oasis_server import checkpoint_to_load
from oasis_server.buckets import COMPILE_MODES, PROMPT_BUCKETS

if TYPE_CHECKING:
    from oasis_server.viz import InferenceViz


# --- oasis-ckpt -------------------------------------------------------------------------------------------


def _ckpt_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oasis-ckpt",
        description="Create, inspect, import and calibrate OASIS checkpoints (one self-describing model.safetensors).",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    init = commands.add_parser("init", help="write a random-weight checkpoint for a model config")
    init.add_argument("--config", required=True, help="model config YAML, e.g. configs/model/oasis-tiny.yaml")
    init.add_argument("--out", required=True, help="checkpoint file to write")
    init.add_argument("--seed", type=int, default=0, help="weight-init seed (same seed, same weights)")

    inspect = commands.add_parser("inspect", help="describe a checkpoint from its header (fast on big files)")
    inspect.add_argument("file", help="checkpoint file")
    inspect.add_argument("--json", action="store_true", help="print the description as JSON")

    calibrate = commands.add_parser(
        "calibrate-monitor",
        help="set the consistency monitor's thresholds from held-out demonstrations (stored in the checkpoint)",
        description="Run the policy on every frame of held-out episodes of a LeRobot v3 dataset; on the frames "
        "it was right on (its targets' mean position error against the demonstration's within --right-within-m) "
        "take the split-conformal quantiles (the ceil((n+1)q)-th smallest of n) of each chunk's position_mean_m, "
        "the gap between the trajectory head and the actions, as slow_above and hold_above, and over all frames the "
        "quantile of how far each chunk lies from the previous frame's as jump_above. They are stored as "
        "the checkpoint's oasis.monitor metadata: only the header is rewritten (atomically), every tensor stays "
        "byte-identical, but the file's sha256 changes.",
    )
    calibrate.add_argument("file", help="checkpoint file")
    calibrate.add_argument(
        "--dataset", required=True, help="LeRobot v3 dataset directory (e.g. from oasis-robot record)"
    )
    calibrate.add_argument(
        "--episodes",
        metavar="0-9,15,..",
        help="episode indices to calibrate on (default: those whose scene seed is outside the seeds the "
        "checkpoint's oasis.train says it trained on)",
    )
    calibrate.add_argument("--out", help="checkpoint to write (default: the file itself, replaced atomically)")
    calibrate.add_argument(
        "--right-within-m",
        type=float,
        default=0.02,
        help="a frame counts as right when its targets are this close to the demonstration's, mean over the "
        "chunk's steps (metres, default 0.02)",
    )
    calibrate.add_argument("--slow-quantile", type=float, default=0.95, help="quantile for slow_above (0.95)")
    calibrate.add_argument("--hold-quantile", type=float, default=0.995, help="quantile for hold_above (0.995)")
    calibrate.add_argument(
        "--jump-quantile",
        type=float,
        default=0.999,
        help="quantile of all frames' chunk jumps for jump_above (0.999, which needs 999 frames: 100 held-out "
        "episodes of the mock give 3,735)",
    )
    calibrate.add_argument(
        "--camera-map",
        nargs="+",
        metavar="MODEL=DATASET",
        help="the dataset camera that feeds a model camera of another name (default: the same names)",
    )
    calibrate.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    calibrate.add_argument("--dtype", choices=["auto", "fp32", "bf16"], default="auto")
    calibrate.add_argument("--batch-size", type=int, default=32, help="frames per forward pass (default 32)")

    params = commands.add_parser("params", help="parameter breakdown of a model config beside the paper's")
    params.add_argument("--config", required=True, help="model config YAML")

    upstream = commands.add_parser(
        "import",
        help="assemble a checkpoint from local upstream weights (Prismatic VLM + DA3METRIC-LARGE)",
        description="Assemble a checkpoint from local upstream weights. Every key mapping is strict: any "
        "missing or unexpected upstream key fails the import and is named.",
    )
    upstream.add_argument("--config", required=True, help="model config YAML, e.g. configs/model/oasis-base.yaml")
    upstream.add_argument(
        "--vlm",
        required=True,
        help="Prismatic prism-qwen25-extra-dinosiglip-224px+0_5b directory: HF layout (model.safetensors) "
        "or native layout (checkpoints/latest-checkpoint.pt)",
    )
    upstream.add_argument("--dino", help="native layout: timm vit_large_patch14_reg4_dinov2.lvd142m .safetensors")
    upstream.add_argument("--siglip", help="native layout: timm vit_so400m_patch14_siglip_224.webli .safetensors")
    upstream.add_argument("--tokenizer", help="tokenizer.json (default: the one in the --vlm directory)")
    upstream.add_argument("--lora", help="peft LoRA adapter directory to merge into the VLM weights")
    upstream.add_argument("--da3", required=True, help="DA3METRIC-LARGE directory or its model.safetensors")
    upstream.add_argument(
        "--heads", help="OASIS checkpoint to take the heads (and normalisation, cameras) from; default random"
    )
    upstream.add_argument("--stats", help="dataset_statistics.json giving the normalisation")
    upstream.add_argument("--dataset", help="which dataset entry of --stats to use")
    upstream.add_argument("--seed", type=int, default=0, help="seed of randomly initialised heads")
    upstream.add_argument("--out", required=True, help="checkpoint file to write")
    return parser


def ckpt_main(argv: list[str] | None = None) -> int:
    """oasis-ckpt: init | inspect | calibrate-monitor | params | import. Problems print one line, exit status 2."""
    parser = _ckpt_parser()
    args = parser.parse_args(argv)
    # Imported here so the other entry points do not pay for (or depend on) the model stack.
    import yaml

    from oasis_server.checkpoint.errors import CheckpointError
    from oasis_server.checkpoint.inspect import format_inspection, inspect_checkpoint
    from oasis_server.checkpoint.random_init import init_checkpoint
    from oasis_server.checkpoint.upstream import import_upstream

    try:
        if args.command == "init":
            out = init_checkpoint(args.config, args.out, seed=args.seed)
            print(f"wrote {out} (random weights, seed {args.seed})")
        elif args.command == "inspect":
            info = inspect_checkpoint(args.file)
            print(json.dumps(info, indent=2) if args.json else format_inspection(info))
        elif args.command == "calibrate-monitor":
            from oasis_server.train.calibrate import calibrate_monitor, parse_episodes

            pairs = [item.split("=", 1) for item in args.camera_map or []]
            if any(len(pair) != 2 for pair in pairs):
                parser.error("--camera-map takes MODEL=DATASET pairs")
            out, calibration = calibrate_monitor(
                args.file,
                args.dataset,
                args.out,
                episodes=None if args.episodes is None else parse_episodes(args.episodes),
                right_within_m=args.right_within_m,
                slow_quantile=args.slow_quantile,
                hold_quantile=args.hold_quantile,
                jump_quantile=args.jump_quantile,
                camera_map=dict(pairs),
                device=args.device,
                dtype=args.dtype,
                batch_size=args.batch_size,
            )
            print(calibration.summary())
            print(f"wrote {out} (oasis.monitor; tensors unchanged, sha256 changed)")
        elif args.command == "params":
            from oasis_server.model.config import OasisConfig
            from oasis_server.model.params import format_breakdown, param_breakdown

            print(format_breakdown(param_breakdown(OasisConfig.from_yaml(args.config))))
        elif args.command == "import":
            report = import_upstream(
                args.config,
                args.out,
                vlm=args.vlm,
                da3=args.da3,
                dino=args.dino,
                siglip=args.siglip,
                tokenizer=args.tokenizer,
                lora=args.lora,
                heads=args.heads,
                stats=args.stats,
                dataset=args.dataset,
                seed=args.seed,
            )
            print(report.summary())
    except (CheckpointError, FileNotFoundError, ValueError, yaml.YAMLError) as exc:
        return _fail(f"oasis-ckpt {args.command}", exc)
    return 0


def _fail(prog: str, exc: Exception) -> int:
    """A user's mistake (a file, a config value, a dataset) as one line on stderr; exit status 2."""
    import yaml

    from oasis_server.config_models import yaml_error_line

    if isinstance(exc, FileNotFoundError) and exc.filename:
        message = f"no such file: {exc.filename}"  # open()'s own reads "[Errno 2] No such file or directory: ..."
    elif isinstance(exc, yaml.YAMLError):
        message = yaml_error_line(exc)
    else:
        message = " ".join(str(exc).splitlines())
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


# --- oasis-serve ------------------------------------------------------------------------------------------


def _serve_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oasis-serve",
        description="Serve an OASIS checkpoint over WebSocket: /v1/stream (native protocol v1), / (openpi), "
        "GET /healthz /readyz /metadata /metrics.",
    )
    parser.add_argument(
        "--ckpt",
        help="checkpoint file (model.safetensors; default: the bundled oasis-tiny-mock, where the install has one)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port to bind; 0 picks a free one (default 8000)")
    parser.add_argument("--token", help="bearer token clients must send (default: env OASIS_TOKEN)")
    parser.add_argument("--insecure", action="store_true", help="allow a non-loopback bind without a token")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="max streaming inferences per session per second")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    parser.add_argument("--dtype", choices=["auto", "fp32", "bf16"], default="auto")
    parser.add_argument("--max-sessions", type=int, default=8, help="concurrent sessions (more get 'busy')")
    parser.add_argument(
        "--max-batch", type=int, default=8, help="most frames (of ready sessions) per forward pass (default 8)"
    )
    parser.add_argument(
        "--compile",
        choices=COMPILE_MODES,
        default="off",
        help="torch.compile mode of the forward (default off: no mode is measured on CUDA yet); compiling warms up "
        "every shape bucket (see --prompt-buckets) before /readyz, which takes minutes",
    )
    parser.add_argument(
        "--prompt-buckets",
        type=_bucket_list,
        default=PROMPT_BUCKETS,
        metavar="N,N,...",
        help="when compiling, prompts are padded to the template's length + one of these instruction token "
        f"counts, batches to 1, 2, 4, .. --max-batch (default {','.join(map(str, PROMPT_BUCKETS))})",
    )
    parser.add_argument("--max-frame-mb", type=float, default=8.0, help="largest frame accepted, MiB (default 8)")
    parser.add_argument(
        "--request-timeout-s",
        type=float,
        default=10.0,
        help="close a connection whose request (or WebSocket upgrade) is not complete this long after it began "
        "(default 10)",
    )
    parser.add_argument(
        "--max-connections-per-ip",
        type=int,
        default=32,
        help="open connections from one client address; more get HTTP 429 (default 32; robots behind one NAT "
        "share an address)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch CPU threads (default 0: torch's choice; 1 is fastest for small models on a busy CPU)",
    )
    parser.add_argument(
        "--openpi-keys",
        default="libero",
        metavar="libero|droid|FILE",
        help="observation keys of the openpi endpoint /: 'libero' (default: openpi's LIBERO example, its 8-value "
        "state mapped to ours, the reply's gripper -1 open..+1 closed) or a YAML/JSON file with images (list), "
        "state, layout (oasis|libero) and prompt; 'droid' is refused: its client executes joint velocities",
    )
    add_rerun_argument(parser)
    return parser


def _bucket_list(text: str) -> tuple[int, ...]:
    """ "16,32" -> (16, 32): ascending positive integers."""
    try:
        sizes = tuple(int(n) for n in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ascending integers like 16,32,64, got {text!r}") from None
    if not sizes or sizes[0] < 1 or list(sizes) != sorted(set(sizes)):
        raise argparse.ArgumentTypeError(f"expected ascending positive integers like 16,32,64, got {text!r}")
    return sizes


def _open_viz(sink: RerunSink) -> InferenceViz:
    """One visualiser for the whole process, in a fresh recording whose id every hello announces."""
    from oasis_client.viz import new_recording_id
    from oasis_server.viz import InferenceViz

    try:
        return InferenceViz(sink, new_recording_id())
    except RuntimeError as exc:  # rerun-sdk's error for a sink it cannot open (e.g. an unwritable file)
        raise OSError(f"--rerun {sink.mode}: {exc}") from None


def _describe_viz(viz: InferenceViz | None) -> str:
    """The ready line's note on where the visualisation goes."""
    if viz is None:
        return ""
    if viz.sink.mode == "serve":
        return f"; Rerun viewer {viz.viewer_url}"
    verb = "saved to" if viz.sink.mode == "save" else "sent to"
    return f"; Rerun recording {viz.recording_id} {verb} {viz.sink.target}"


def serve_main(argv: list[str] | None = None) -> int:
    """oasis-serve: bind, load + warm up the checkpoint, serve until SIGTERM/SIGINT (exit 0)."""
    import gc
    import logging
    import time

    parser = _serve_parser()
    args = parser.parse_args(argv)
    try:
        args.ckpt = checkpoint_to_load(args.ckpt)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        sink = rerun_sink(args)
    except ValueError as exc:
        parser.error(str(exc))

    from oasis_server.server.config import OpenpiKeys, ServerSettings, token_or_env

    try:
        openpi_keys = OpenpiKeys.from_spec(args.openpi_keys)
    except ValueError as exc:
        parser.error(f"--openpi-keys: {exc}")  # a file's errors name the file

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    log = logging.getLogger("oasis_server")
    try:
        settings = ServerSettings(
            host=args.host,
            port=args.port,
            token=token_or_env(args.token),
            insecure=args.insecure,
            rate_hz=args.rate_hz,
            max_sessions=args.max_sessions,
            max_batch=args.max_batch,
            max_frame_bytes=int(args.max_frame_mb * (1 << 20)),
            openpi=openpi_keys,
            request_timeout_s=args.request_timeout_s,
            max_connections_per_ip=args.max_connections_per_ip,
        )
        settings.check_bind_safety()
        from oasis_server.server.app import bind_socket, run_server  # imports torch: after the cheap checks

        sock = bind_socket(settings.host, settings.port)
        viz = _open_viz(sink) if sink.enabled else None
    except (ImportError, ValueError, OSError) as exc:
        print(f"oasis-serve: error: {exc}", file=sys.stderr)
        return 2
    host, port = sock.getsockname()[:2]
    base = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
    log.info("oasis-serve: listening on http://%s, loading %s", base, args.ckpt)

    def load_policy() -> Any:
        import torch

        from oasis_server.policy import Policy, resolve_compile, resolve_device

        if args.threads > 0:
            torch.set_num_threads(args.threads)
        device = resolve_device(args.device)
        policy = Policy.from_checkpoint(
            args.ckpt,
            device=device,
            dtype=args.dtype,
            compile_mode=resolve_compile(args.compile),
            max_batch=args.max_batch,
            prompt_buckets=args.prompt_buckets,
        )
        started = time.perf_counter()
        policy.warmup()
        log.info(
            "oasis-serve: warmed up (compile %s) in %.1f s", policy.compile_mode or "off", time.perf_counter() - started
        )
        return policy

    def on_ready(policy: Any) -> None:
        meta = policy.metadata
        log.info(
            "oasis-serve: ready at ws://%s/v1/stream (openpi: ws://%s/) model %s (%d params, sha256 %s) "
            "device %s dtype %s%s",
            base,
            base,
            meta.name,
            meta.params,
            meta.sha256[:12],
            policy.device,
            str(policy.dtype).removeprefix("torch."),
            _describe_viz(viz),
        )

    try:
        exit_code = run_server(settings, load_policy, sock, on_ready=on_ready, viz=viz)
    finally:
        if viz is not None:
            viz.close()  # logs what is queued and flushes: a saved .rrd is complete once the process exits
    # The interpreter's final garbage collection walks torch's whole object graph (seconds on a small CPU);
    # freezing skips it, so a stop signal ends the process promptly.
    gc.freeze()
    return exit_code


# --- oasis-train ------------------------------------------------------------------------------------------


def _train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oasis-train",
        description="Train OASIS on a LeRobot v3 dataset and export one model.safetensors. A --recipe YAML holds "
        "any of the options below (and an optional record: block that first records mock-expert demonstrations "
        "into --dataset when it does not exist); flags given on the command line override it.",
    )
    parser.add_argument("--recipe", help="training recipe YAML, e.g. configs/train/oasis-tiny-mock.yaml")
    parser.add_argument("--dataset", help="LeRobot v3 dataset directory")
    parser.add_argument("--config", dest="model_config", help="model config YAML, e.g. configs/model/oasis-tiny.yaml")
    parser.add_argument("--out", help="checkpoint to write; training state goes beside it as *.train.safetensors/json")
    parser.add_argument("--steps", type=int, help="optimizer steps in all (default 2000)")
    parser.add_argument("--pretrain-dataset", help="dataset the first --pretrain-steps steps sample (a curriculum)")
    parser.add_argument("--pretrain-steps", type=int, help="steps on --pretrain-dataset before --dataset (default 0)")
    parser.add_argument("--pointing-robot", help="mock robot config whose scenes a first pointing stage renders")
    parser.add_argument(
        "--pointing-steps",
        type=int,
        help="steps of that stage, the trajectory put at the named block, before any other (default 0)",
    )
    parser.add_argument("--pointing-scenes", type=int, help="scenes it renders (default 1500)")
    parser.add_argument(
        "--pointing-until",
        type=float,
        metavar="SHARE",
        help="end that stage early once its held-out scenes are pointed at right this often "
        "(checked every 250 steps; default 0: all its steps)",
    )
    parser.add_argument("--resume", action="store_true", default=None, help="continue from the saved training state")
    parser.add_argument(
        "--batch-size", type=int, help="samples per optimizer step, split across torchrun's processes (default 32)"
    )
    parser.add_argument("--lr", type=float, help="peak learning rate (default 2e-4)")
    parser.add_argument("--warmup-steps", type=int, help="linear warm-up steps (default 5%% of --steps)")
    parser.add_argument("--seed", type=int, help="weight-init and data-order seed (default 0)")
    parser.add_argument("--save-every", type=int, help="save the training state every N steps (default 500)")
    parser.add_argument(
        "--action-frame",
        choices=["ee", "base"],
        help="frame of the relative actions (default ee; when fine-tuning a trained --init, its own)",
    )
    parser.add_argument(
        "--pose-source",
        choices=["state", "action"],
        help="poses the actions are derived from: measured state (default) or the action column",
    )
    parser.add_argument(
        "--episodes",
        choices=["successful", "all"],
        help="which episodes to train on where the dataset labels success (oasis-robot run --record): the "
        "successful ones (default) or all",
    )
    parser.add_argument(
        "--camera-map",
        nargs="+",
        metavar="MODEL=DATASET",
        help="the dataset camera that feeds a model camera of another name, e.g. "
        "--camera-map third_person=front wrist=hand (default: the same names)",
    )
    parser.add_argument(
        "--extrinsic",
        metavar="FILE",
        help="JSON file with the trajectory camera's pose in the robot base frame (base_from_camera: "
        "metres, OpenCV camera axes x right, y down, z forward), a 4x4 matrix row by row, "
        "[[r11, r12, r13, tx], [r21, r22, r23, ty], [r31, r32, r33, tz], [0, 0, 0, 1]], or "
        '{"extrinsic": that matrix}; for datasets without camera.extrinsic, and over it',
    )
    parser.add_argument("--init", help="checkpoint to fine-tune (e.g. from oasis-ckpt import): LoRA on the VLM")
    parser.add_argument("--lora-rank", type=int, help="LoRA rank with --init (default 16)")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    return parser


def train_main(argv: list[str] | None = None) -> int:
    """oasis-train: record what the recipe records, train, export. Problems print one line and exit with status 2."""
    import torch.distributed as dist
    import yaml

    from oasis_server.checkpoint.errors import CheckpointError
    from oasis_server.train.mock_recipe.stage import stages
    from oasis_server.train.recipe import load_recipe, prepare_datasets
    from oasis_server.train.trainer import distributed, train

    parser = _train_parser()
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None and k not in ("recipe", "quiet")}
    if args.camera_map:
        pairs = [item.split("=", 1) for item in args.camera_map]
        if any(len(p) != 2 for p in pairs):
            parser.error("--camera-map takes MODEL=DATASET pairs")
        overrides["camera_map"] = dict(pairs)
    # In a recipe, config, dataset or --init checkpoint: one line, exit status 2.
    mistakes = (OSError, ValueError, yaml.YAMLError, CheckpointError)
    try:
        cfg, record, pretrain_record = load_recipe(args.recipe, overrides)
        rank, _, world = distributed()  # under torchrun: rank 0 records, the others wait for its dataset
        if rank == 0:
            prepare_datasets(cfg, record, pretrain_record, progress=not args.quiet)
    except mistakes as exc:
        return _fail("oasis-train", exc)
    if world > 1:
        dist.barrier()
    try:
        result = train(cfg, progress=not args.quiet, stages=stages(cfg))
    except KeyboardInterrupt:
        print(
            "oasis-train: interrupted (the last saved training state is beside --out: continue with --resume)",
            file=sys.stderr,
        )
        return 130
    except mistakes as exc:
        return _fail("oasis-train", exc)
    if result.out is not None:  # rank 0 writes the checkpoint; under torchrun the other ranks stay quiet
        print(f"wrote {result.out} ({result.steps} steps, loss {result.final_loss:.4f}, {result.wall_s:.0f} s)")
    return 0
