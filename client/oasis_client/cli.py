"""``oasis-robot``: drive a robot with a served OASIS policy (``run``), or record mock demonstrations (``record``).

Thin: parse, check, build the parts, then hand over to :class:`~oasis_client.runner.EpisodeRunner` (``record`` lives
in :mod:`oasis_client.record_cli`). Problems an operator can fix (server unreachable, token
refused, bad config, cameras that do not match the model) are one line on stderr and exit status 2. Ctrl-C holds
the arm, closes the connection and exits 130.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import cast

import numpy as np

from oasis_client import __version__, wire
from oasis_client.connection import AuthenticationError, stream_url
from oasis_client.executor import MODES, ChunkExecutor
from oasis_client.monitor import MonitorLimits, resolve_monitor
from oasis_client.operator import LineCommands, Operator, TerminalKeys
from oasis_client.preflight import (
    CliError,
    check_hello,
    check_mock_instruction,
    load_config,
    make_robot,
    map_cameras,
    probe_server,
)
from oasis_client.record_cli import add_record_command
from oasis_client.report import EpisodeSummary, StatusLine
from oasis_client.robots.base import Robot, RobotConfig, RobotError
from oasis_client.rollout import RolloutRecorder, provenance
from oasis_client.runner import EpisodeRunner, ServerUnavailable
from oasis_client.safety import Safety
from oasis_client.session_report import print_report
from oasis_client.streaming import StreamClient
from oasis_client.viz import ExecutionViz, add_rerun_argument, new_recording_id, rerun_sink

log = logging.getLogger("oasis_client.cli")

ROBOTS = ("mock", "franka", "kinova")
EXIT_FAILED = 1  # the run broke off (a robot or driver error)
EXIT_USAGE = 2  # an operator-fixable problem
EXIT_INTERRUPTED = 130  # the shell's code for SIGINT
JPEG_QUALITY = 90  # REFERENCE §11: 8x smaller than raw at ~35 dB


# --- parsing ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oasis-robot", description="Drive a robot with a served OASIS policy, or record mock demonstrations."
    )
    parser.add_argument("--version", action="version", version=f"oasis-robot {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    verbosity = common.add_mutually_exclusive_group()
    verbosity.add_argument("-v", "--verbose", action="store_true", help="debug logging (every refused chunk, clamp)")
    verbosity.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = commands.add_parser(
        "run", parents=[common], help="run episodes on a robot with the policy served at --server"
    )
    run.add_argument("--server", required=True, metavar="ws://HOST:PORT", help="oasis-serve address")
    run.add_argument("--robot", required=True, choices=ROBOTS)
    run.add_argument("--config", help="robot config YAML (default: configs/robot/<robot's file>)")
    run.add_argument(
        "--instruction",
        help="the task (the mock: an instruction or a family; default: the families in turn, each on a fresh scene)",
    )
    run.add_argument("--mode", choices=MODES, default="stream", help="chunk execution (default stream)")
    run.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    run.add_argument("--seed", type=int, default=0, help="mock scene seed; episode i uses seed + i (default 0)")
    run.add_argument("--token", help="bearer token for the server (default: env OASIS_TOKEN)")
    run.add_argument("--jpeg", action="store_true", help="send JPEG images (slow links) instead of raw ones")
    run.add_argument(
        "--max-steps",
        type=int,
        help="control ticks per episode at most (default: the mock's episode length; unlimited on a real robot)",
    )
    run.add_argument(
        "--operator",
        choices=["auto", "keys", "lines", "off"],
        default="auto",
        help="the operator's commands (pause, success, failure, retry, instruction, quit; docs/robot-client.md): "
        "keys on the terminal, or lines on stdin for scripts; auto: keys when stdin is a terminal, else lines",
    )
    run.add_argument(
        "--camera-map",
        nargs="+",
        default=[],
        metavar="SERVER=ROBOT",
        help="feed the model's camera SERVER from the robot's camera ROBOT (default: same names, else in order)",
    )
    run.add_argument(
        "--connect-timeout",
        type=float,
        default=300.0,
        metavar="SECONDS",
        help="how long to wait for the server: at start-up for its hello (it may still be loading), and when it is "
        "down as an episode starts, for it to come back (the arm holds and the client reconnects with capped "
        "backoff; a real checkpoint takes minutes to load); then the run ends, saying so (default 300)",
    )
    run.add_argument(
        "--record",
        metavar="DIR",
        help="record every episode into DIR (a new LeRobot v3 dataset): each tick's images, state and command, the "
        "chunk behind it, holds and their reasons, the success label; oasis-train --dataset DIR fine-tunes on the "
        "successful episodes (docs/robot-client.md, 'Recording rollouts')",
    )
    add_rerun_argument(run)
    run.set_defaults(func=run_command)

    report = commands.add_parser(
        "report",
        parents=[common],
        help="the session report of a recording (oasis-robot run --record DIR): success per instruction with "
        "Wilson intervals, latency, jitter, holds, paths; printed and written as DIR/report.json and DIR/report.html",
    )
    report.add_argument("dir", metavar="DIR", help="the recorded session's dataset directory")
    report.set_defaults(func=report_command)

    add_record_command(commands, common)
    return parser


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``oasis-robot`` console script."""
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (docker stop, systemd) stops like Ctrl-C: hold the arm, close the link, exit.
        signal.signal(signal.SIGTERM, _interrupt)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    line_format = "%(asctime)s %(levelname)s %(name)s: %(message)s"
    if sys.stderr.isatty():
        line_format = "\r\x1b[K" + line_format  # a log line first wipes the live status line it interrupts
    logging.basicConfig(level=level, format=line_format, stream=sys.stderr)
    try:
        return int(args.func(args))
    except CliError as e:
        print(f"oasis-robot: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("oasis-robot: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def run_command(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {args.episodes}")
    if args.max_steps is not None and args.max_steps < 1:
        raise CliError(f"--max-steps must be at least 1, got {args.max_steps}")
    try:
        stream_url(args.server)
    except ValueError as e:
        raise CliError(f"--server: {e}") from None
    config = load_config(args.robot, args.config)
    simulated = args.robot == "mock"
    if simulated:
        check_mock_instruction(args.instruction)
    elif not args.instruction:
        raise CliError(f"--instruction is required for --robot {args.robot}")
    try:
        sink = rerun_sink(args)
    except ValueError as e:
        raise CliError(str(e)) from None
    if args.jpeg:
        from oasis_client.cameras import encode_jpeg

        try:
            encode_jpeg(np.zeros((8, 8, 3), np.uint8))
        except ImportError as e:
            raise CliError(f"--jpeg: {e}") from None
    token = args.token or os.environ.get("OASIS_TOKEN") or None

    hello = probe_server(args.server, token, args.connect_timeout)
    check_hello(hello)
    cameras = map_cameras(hello.cameras, [c.name for c in config.cameras], args.camera_map)
    log.info(
        "server %s: model %s (%s params), cameras %s, chunk %d, action frame %s",
        hello.server,
        hello.model.get("name"),
        hello.model.get("params"),
        hello.cameras,
        hello.chunk_size,
        hello.action_space.get("frame"),
    )
    monitor, problem = resolve_monitor(config.monitor, hello.model)
    if problem is not None:
        log.warning("%s", problem)
    elif monitor is not None:
        log.info("monitor: on: %s", monitor.describe())

    with contextlib.ExitStack() as stack:
        robot = make_robot(config, args.seed, stack)
        safety = Safety(config.safety, chunk_size=hello.chunk_size, action_dim=hello.action_dim)
        executor = ChunkExecutor(
            config.control_hz, args.mode, safety=safety, chunk_size=hello.chunk_size, monitor=monitor
        )
        # Fixed cameras' calibration, under the names the server knows them by (wrist cameras have none).
        robot_extrinsics = {cam.name: cam.extrinsic for cam in config.cameras if cam.extrinsic is not None}
        client_hello = wire.ClientHello(
            client=f"oasis-robot {__version__}",
            robot=config.robot,
            control_hz=config.control_hz,
            camera_extrinsics={
                server_name: np.asarray(robot_extrinsics[robot_name], dtype=np.float64)
                for server_name, robot_name in cameras.items()
                if robot_name in robot_extrinsics
            },
        )
        stream = StreamClient(
            args.server, token=token, client_hello=client_hello, connect_timeout_s=args.connect_timeout
        )
        stack.callback(_close_stream, stream)
        stream.start()
        try:
            hello = stream.wait_connected(args.connect_timeout)
        except AuthenticationError as e:
            raise CliError(f"{e} (check --token or OASIS_TOKEN)") from None
        except (TimeoutError, ConnectionError) as e:
            raise CliError(f"cannot reach the server at {stream.url}: {e}") from None
        viz = None
        if sink.enabled:
            try:
                # Join the server's recording when it has one, so predicted and executed paths share a view.
                viz = ExecutionViz(sink, hello.rerun_recording_id or new_recording_id())
            except (ImportError, OSError, RuntimeError) as e:
                raise CliError(f"--rerun: {e}") from None
            stack.callback(viz.close)
        try:
            robot.connect()
        except (ImportError, RobotError) as e:
            raise CliError(str(e)) from None
        stack.callback(_disconnect_robot, robot)
        recorder = None
        if args.record:
            recorder = open_recorder(args, config, hello, monitor)
            stack.callback(_finish_recording, recorder)
        operator = make_operator(args.operator)
        if operator is not None:
            stack.callback(operator.close)  # before the robot disconnects: the terminal is the user's again
        try:
            summaries = run_episodes(args, robot, stream, executor, cameras, viz, simulated, operator, recorder)
        except KeyboardInterrupt:
            # Interrupted between episodes (the runner handles it inside one): the arm must not be left moving.
            robot.hold("operator interrupt (Ctrl-C)")
            print("oasis-robot: interrupted: the robot holds; disconnecting", file=sys.stderr)
            return EXIT_INTERRUPTED
        except CliError:
            raise
        except Exception as e:  # the robot or its driver failed mid-episode: stop it if it still listens
            with contextlib.suppress(Exception):
                robot.hold(f"client error: {e}")
            log.debug("the episode failed", exc_info=True)
            print(f"oasis-robot: error: {config.robot}: {type(e).__name__}: {e}", file=sys.stderr)
            return EXIT_FAILED
    if len(summaries) > 1:
        print(totals_line(summaries), flush=True)
    operated = [s for s in summaries if s.instructions or s.stopped.startswith("operator") or s.stopped == "quit"]
    if simulated and summaries and operated:
        print("mock baselines left out: the operator labelled, changed or quit episodes", file=sys.stderr)
    elif simulated and summaries:
        print(mock_success_table(args, summaries, hello.model.get("name") or "policy"), flush=True)
    if summaries and summaries[-1].stopped == "interrupted":
        print("oasis-robot: interrupted: the robot holds; disconnected", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def run_episodes(
    args: argparse.Namespace,
    robot: Robot,
    stream: StreamClient,
    executor: ChunkExecutor,
    cameras: dict[str, str],
    viz: ExecutionViz | None,
    simulated: bool,
    operator: Operator | None = None,
    recorder: RolloutRecorder | None = None,
) -> list[EpisodeSummary]:
    status = None if args.quiet else StatusLine(sys.stderr)
    summaries: list[EpisodeSummary] = []
    first_tick = 0
    index, retried = 0, False
    while index < args.episodes:
        if simulated:
            from oasis_client.sim.robot import MockRobot

            # The mock poses the task and reports whether it was done.
            mock = cast(MockRobot, robot)
            instruction = mock.reset(task=mock_task(args, index, mock.settings.families), seed=args.seed + index)
        else:
            if index > 0 or retried:
                waited = wait_for_start(operator, f"episode {index + 1}/{args.episodes}: reset the scene, then")
                if waited is None:
                    break
                args.instruction = waited or args.instruction
            instruction = args.instruction
        log.info("episode %d/%d: %r", index + 1, args.episodes, instruction)
        runner = EpisodeRunner(
            robot,
            stream,
            executor,
            instruction,
            viz,
            status,
            cameras=cameras,
            jpeg_quality=JPEG_QUALITY if args.jpeg else None,
            simulated=simulated,
            max_steps=args.max_steps,
            episode=index + 1,
            episodes=args.episodes,
            first_tick=first_tick,
            server_wait_s=args.connect_timeout,
            operator=operator,
            on_tick=None if recorder is None else recorder.on_tick,
            render_every_tick=recorder is not None,
        )
        try:
            summary = runner.run()
        except ServerUnavailable as e:
            raise CliError(
                f"{e}; --connect-timeout {args.connect_timeout:g} s ran out (give a longer one to wait for a server "
                "that restarts)"
            ) from None
        first_tick += summary.steps
        retried = summary.stopped == "retry"
        if retried:
            if recorder is not None:
                recorder.discard_episode()
            print(f"episode {index + 1}/{args.episodes}: discarded (retry): running it again", flush=True)
            continue
        if recorder is not None:
            recorder.save_episode(summary)
        summaries.append(summary)
        print(summary.line(args.episodes), flush=True)
        if summary.stopped in ("interrupted", "quit"):
            break
        index += 1
    return summaries


def open_recorder(
    args: argparse.Namespace, config: RobotConfig, hello: wire.ServerHello, monitor: MonitorLimits | None
) -> RolloutRecorder:
    """``--record DIR``: the dataset the episodes go to, with what they ran with (model, server, robot config)."""
    recording = provenance(f"oasis-robot {__version__}", hello, config, args.mode, monitor)
    try:
        return RolloutRecorder(args.record, config, hello.chunk_size, hello.action_dim, recording)
    except FileExistsError:
        raise CliError(
            f"--record {args.record} is not empty: choose a new directory (a recording never writes into one)"
        ) from None
    except (ImportError, ValueError) as e:
        raise CliError(f"--record: {e}") from None


def _finish_recording(recorder: RolloutRecorder) -> None:
    summary = recorder.finish()
    if summary is None:
        print(f"recorded nothing to {recorder.writer.root}: no episode ran to its end", file=sys.stderr)
        return
    print(f"recorded {summary.episodes} episodes ({summary.frames} frames) to {summary.root}", flush=True)
    print_report(summary.root)


def report_command(args: argparse.Namespace) -> int:
    try:
        print_report(args.dir)
    except (FileNotFoundError, ImportError, ValueError) as e:
        raise CliError(str(e)) from None
    return 0


def make_operator(choice: str) -> Operator | None:
    """``--operator``: keys on a terminal, lines on stdin, or none."""
    if choice == "off" or sys.stdin is None:
        return None
    if choice == "keys" or (choice == "auto" and sys.stdin.isatty()):
        if not sys.stdin.isatty():
            raise CliError("--operator keys: stdin is not a terminal (use --operator lines for scripts)")
        return TerminalKeys()
    return LineCommands()


def wait_for_start(operator: Operator | None, prompt: str) -> str | None:
    """Between a real robot's episodes, with the arm holding: the operator's go. "" to start, the new instruction if
    one was given meanwhile, None to quit. Without an operator, or with a script's stdin at its end, nothing waits."""
    if operator is None or operator.exhausted:
        return ""
    print(f"{prompt} press Enter (or send 'start'); q quits", file=sys.stderr, flush=True)
    instruction = ""
    while True:
        for command in operator.poll():
            if command.action == "start":
                return instruction
            if command.action == "quit":
                return None
            if command.action == "instruction":
                instruction = command.text
                print(f"next instruction: {instruction!r}", file=sys.stderr, flush=True)
        if operator.exhausted:
            return instruction
        time.sleep(0.05)  # a person's key, not a control tick: polling at 20 Hz is plenty


def mock_success_table(args: argparse.Namespace, summaries: Sequence[EpisodeSummary], policy: str) -> str:
    """Success per task: the served policy's episodes beside the scripted expert and a zero-action policy, both
    run here (in simulated time) on the same scenes and tasks."""
    from oasis_client.sim.robot import MockRobot
    from oasis_client.sim.scoring import EXPERT, EpisodeResult, format_table, run_baselines

    config = load_config("mock", args.config)
    config.adapter["advance_on_command"] = True
    robot = MockRobot(config)
    episodes = [(args.seed + i, mock_task(args, i, robot.settings.families)) for i in range(len(summaries))]
    baselines = run_baselines(robot, episodes)
    expert = baselines[EXPERT]
    if [r.instruction for r in expert] != [s.instruction for s in summaries]:
        raise CliError("the baselines drew other tasks than the run did (the mock is not deterministic per seed)")
    served = [
        EpisodeResult(r.seed, r.family, r.instruction, bool(s.success), s.steps) for r, s in zip(expert, summaries)
    ]
    return format_table({policy: served, **baselines})


def mock_task(args: argparse.Namespace, index: int, families: Sequence[str]) -> str:
    """What episode ``index`` asks of the mock: ``--instruction``, else its config's task families in turn (as the
    recorder and the evaluator do, so that a run of 3k episodes is balanced)."""
    return args.instruction or families[index % len(families)]


def totals_line(summaries: Sequence[EpisodeSummary]) -> str:
    judged = [s for s in summaries if s.success is not None]
    successes = sum(1 for s in judged if s.success)
    rate = f"{successes}/{len(judged)} ({100.0 * successes / len(judged):.0f}%)" if judged else "n/a"
    latencies = [ms for s in summaries for ms in s.latencies_ms]
    mean = sum(latencies) / len(latencies) if latencies else float("nan")
    return (
        f"total: episodes={len(summaries)} success={rate} steps={sum(s.steps for s in summaries)} "
        f"holds={sum(s.holds for s in summaries)} mean_latency_ms={mean:.1f}"
    )


def _close_stream(stream: StreamClient) -> None:
    stream.close()
    log.info("disconnected from %s", stream.url)


def _disconnect_robot(robot: Robot) -> None:
    robot.disconnect()
    log.info("robot disconnected")


# --- oasis-robot record -----------------------------------------------------------------------------------
