"""``oasis-robot record``: scripted-expert demonstrations on the mock robot, as a LeRobot v3 dataset.

The flags and their checks; the recording itself is :func:`oasis_client.sim.demonstrations.record_episodes`.
"""

from __future__ import annotations

import argparse

from oasis_client.preflight import CliError, load_config


def add_record_command(commands: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """The ``record`` subcommand, with the shared verbosity flags of ``common``."""
    record = commands.add_parser(
        "record", parents=[common], help="record scripted-expert demonstrations on the mock robot"
    )
    record.add_argument(
        "--robot", choices=["mock"], default="mock", help="robot to record on (only the mock has a scripted expert)"
    )
    record.add_argument(
        "--expert", action="store_true", help="drive the robot with the scripted expert (the only demonstrator so far)"
    )
    record.add_argument("--out", required=True, help="new dataset directory (LeRobot v3)")
    record.add_argument("--episodes", type=int, default=10, help="successful episodes to record (default 10)")
    record.add_argument("--seed", type=int, default=0, help="first scene seed (default 0)")
    record.add_argument("--config", help="mock robot config YAML (default: configs/robot/mock.yaml)")
    record.add_argument("--fps", type=int, help="dataset frame rate (default: the robot's control_hz)")
    record.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="METRES",
        help="push the arm off the expert's path by up to this much now and then, recording the expert's corrections "
        "(DART-style; train with --pose-source action; default 0)",
    )
    record.add_argument(
        "--hover-noise",
        type=float,
        default=0.0,
        metavar="METRES",
        help="send the arm up to this far beside the points the expert descends onto now and then, kept to the "
        "bottom, recording the way back (train with --pose-source action; default 0)",
    )
    record.add_argument(
        "--camera-jitter",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("METRES", "DEGREES"),
        help="render each scene from fixed cameras moved off their calibration by up to METRES and turned by up to "
        "DEGREES, each episode storing where they were (trajectory labels in that frame), so the policy learns to "
        "read the camera's pose (default 0 0)",
    )
    record.add_argument(
        "--camera-jitter-share",
        type=float,
        default=1.0,
        metavar="SHARE",
        help="move the cameras in this share of the scenes only, the others as calibrated (default 1: all)",
    )
    record.add_argument(
        "--tasks-per-scene",
        type=int,
        default=1,
        metavar="K",
        help="record each scene K times with K different tasks of its family, from the same start pose, so the "
        "instruction is what tells them apart (default 1)",
    )
    record.add_argument(
        "--family-weight",
        action="append",
        default=[],
        metavar="FAMILY=N",
        help="record N scenes of FAMILY per scene of each other family (repeatable; default 1 each)",
    )
    record.add_argument(
        "--workers",
        type=int,
        default=1,
        help="record scenes in this many processes; the dataset is the same (default 1)",
    )
    record.add_argument(
        "--video",
        action="store_true",
        help="store the cameras as MP4 video features (LeRobot's usual layout; lossy, smaller) "
        "instead of lossless PNG images in the parquet files",
    )
    record.set_defaults(func=record_command)


def record_command(args: argparse.Namespace) -> int:
    from oasis_client.sim.demonstrations import record_episodes
    from oasis_client.sim.robot import MockRobot

    if not args.expert:
        raise CliError("record needs --expert: the scripted expert is the only demonstrator (no teleoperation yet)")
    if args.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {args.episodes}")
    if args.noise < 0:
        raise CliError(f"--noise must be zero or positive (metres), got {args.noise}")
    if args.hover_noise < 0:
        raise CliError(f"--hover-noise must be zero or positive (metres), got {args.hover_noise}")
    if min(args.camera_jitter) < 0:
        raise CliError(f"--camera-jitter takes zero or positive METRES DEGREES, got {args.camera_jitter}")
    if not 0.0 <= args.camera_jitter_share <= 1.0:
        raise CliError(f"--camera-jitter-share must be within [0, 1], got {args.camera_jitter_share}")
    if args.tasks_per_scene < 1:
        raise CliError(f"--tasks-per-scene must be at least 1, got {args.tasks_per_scene}")
    if args.workers < 1:
        raise CliError(f"--workers must be at least 1, got {args.workers}")
    weights = {}
    for item in args.family_weight:
        family, _, count = item.partition("=")
        if not count.strip().isdigit():
            raise CliError(f"--family-weight takes FAMILY=N with N a whole number, got {item!r}")
        weights[family.strip()] = int(count)
    config = load_config("mock", args.config)
    try:
        robot = MockRobot(config, seed=args.seed)
    except ValueError as e:
        raise CliError(f"bad mock robot config: {e}") from None
    try:
        summary = record_episodes(
            robot,
            args.episodes,
            args.out,
            args.seed,
            fps=args.fps,
            progress=not args.quiet,
            noise_m=args.noise,
            hover_noise_m=args.hover_noise,
            camera_jitter_m=args.camera_jitter[0],
            camera_jitter_deg=args.camera_jitter[1],
            camera_jitter_share=args.camera_jitter_share,
            tasks_per_scene=args.tasks_per_scene,
            family_weights=weights,
            workers=args.workers,
            video=args.video,
        )
    except FileExistsError:
        raise CliError(
            f"--out {args.out} is not empty: choose a new directory (record never writes into one)"
        ) from None
    except (ValueError, ImportError, RuntimeError) as e:  # RuntimeError: no MP4 writer here
        raise CliError(str(e)) from None
    families = ", ".join(f"{name} {n}" for name, n in summary.per_family.items())
    print(
        f"recorded {summary.episodes} episodes on {summary.scenes} scenes ({summary.frames} frames; "
        f"{summary.failed} failed expert episodes left out; {families}) to {summary.out_dir} in {summary.wall_s:.1f} s",
        flush=True,
    )
    return 0
