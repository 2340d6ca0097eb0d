"""``oasis-robot`` as a real console-script subprocess against a real ``oasis-serve`` (tiny random checkpoint)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import StreamLines, free_port

REPO = Path(__file__).resolve().parents[2]
ROBOT_CLI = Path(sys.executable).with_name("oasis-robot")
MOCK_CONFIG = REPO / "configs" / "robot" / "mock.yaml"
FRANKA_CONFIG = REPO / "configs" / "robot" / "franka-fr3.yaml"
CONTROL_HZ = 10.0  # configs/robot/mock.yaml
TIMEOUT_S = 90.0


def cli_env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    env.pop("OASIS_TOKEN", None)  # only the test decides which token the client has
    env.update(extra)
    return env


def run_cli(*args: str, env: dict[str, str] | None = None, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    assert ROBOT_CLI.exists(), f"{ROBOT_CLI} missing: install the client (pip install -e client)"
    return subprocess.run(
        [str(ROBOT_CLI), *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=env or cli_env(),
        cwd=cwd,
        stdin=subprocess.DEVNULL,
    )


def fields(line: str) -> dict[str, str]:
    """``key=value`` pairs of a summary line."""
    return dict(re.findall(r"(\w+)=(\S+)", line))


def summary_lines(stdout: str) -> list[str]:
    return [line for line in stdout.splitlines() if line.startswith("episode ")]


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("oasis-robot: error:")]


def assert_clean_error(result: subprocess.CompletedProcess[str], pattern: str) -> None:
    """Exit status 2 and exactly one error line matching ``pattern``, no traceback."""
    assert result.returncode == 2, f"exit {result.returncode}\nstdout: {result.stdout}\nstderr: {result.stderr}"
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and re.search(pattern, errors[0]), result.stderr
    assert "Traceback" not in result.stderr


def address(server: Any) -> str:
    """The ``--server`` argument for a server of the fixtures (both listen on loopback)."""
    return f"ws://127.0.0.1:{server.port}"


@pytest.fixture(scope="module")
def server(served: Any, tiny_checkpoint: Path) -> Iterator[Any]:
    # 10 inferences a second keep the shared 2-core test machine free enough for the 20 Hz loop under test.
    with served(tiny_checkpoint, "--rate-hz", "10") as running:
        yield running


# --- whole episodes -----------------------------------------------------------------------------------------


def test_mock_episode_against_the_real_server_ticks_at_control_hz(server: Any) -> None:
    steps = 60
    started = time.monotonic()
    result = run_cli("run", "--server", address(server), "--robot", "mock", "--max-steps", str(steps), "--seed", "3")
    elapsed = time.monotonic() - started
    assert result.returncode == 0, result.stderr
    lines = summary_lines(result.stdout)
    assert len(lines) == 1 and lines[0].startswith("episode 1/1: success="), result.stdout
    summary = fields(lines[0])
    assert summary["stopped"] == "step" and int(summary["steps"]) == steps  # "stopped=step limit"
    assert summary["success"] in ("yes", "no")
    rate = float(summary["rate_hz"])
    assert abs(rate - CONTROL_HZ) <= 0.1 * CONTROL_HZ, f"ticked at {rate} Hz"
    # The episode ran in real time: the process cannot have been faster than the ticks it reports.
    assert elapsed >= (steps - 1) / CONTROL_HZ
    assert int(summary["chunks"]) >= 10 and int(summary["commands"]) >= steps // 2
    assert 0.0 < float(summary["mean_latency_ms"]) < 1000.0
    assert "cameras paired by order: model third_person <- robot cam_high" in result.stderr
    # The default config's monitor takes the checkpoint's thresholds, and the tiny checkpoint has none: off, said once.
    monitor = [line for line in result.stderr.splitlines() if "monitor:" in line]
    assert len(monitor) == 1 and "WARNING" in monitor[0], result.stderr
    assert monitor[0].endswith(
        "monitor: off: the robot config takes its thresholds from the checkpoint ('calibrated') but the server's "
        "checkpoint is not calibrated (its hello has no model.monitor)"
    )
    # Not a terminal: the live status comes as plain periodic lines.
    status = [line for line in result.stderr.splitlines() if line.startswith("ep 1/1 step ")]
    assert status and all(re.search(rf"step \d+/{steps} \| (run|HOLD .*) \| latency ", line) for line in status)
    assert "disconnected from" in result.stderr and "robot disconnected" in result.stderr
    print(f"\ncli episode: {lines[0]}")


def test_sync_mode_with_jpeg_and_a_rerun_recording(server: Any, tmp_path: Path) -> None:
    rrd = tmp_path / "robot.rrd"
    flags = ["--mode", "sync", "--jpeg", "--max-steps", "30", "--episodes", "2", "--rerun", "save", str(rrd)]
    result = run_cli("run", "--server", address(server), "--robot", "mock", *flags)
    assert result.returncode == 0, result.stderr
    lines = summary_lines(result.stdout)
    assert [line.split(":")[0] for line in lines] == ["episode 1/2", "episode 2/2"]
    for line in lines:
        summary = fields(line)
        assert int(summary["steps"]) == 30 and int(summary["chunks"]) >= 1
    assert re.search(r"^total: episodes=2 success=\d/2", result.stdout, re.M), result.stdout
    # The families in turn, each beside the expert and the zero-action policy on the same scene and task.
    assert re.search(r"^task +\S.* +scripted expert +zero-action$", result.stdout, re.M), result.stdout
    for family in ("put_in_bowl", "push"):
        assert re.search(rf"^{family} +\d/1 \d+% +1/1 100% +0/1 0%$", result.stdout, re.M), result.stdout
    assert re.search(r"^overall +\d/2 \d+% +2/2 100% +0/2 0%$", result.stdout, re.M), result.stdout

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        entities = {chunk.entity_path for chunk in RrdReader(rrd).stream()}
    assert {"/world/executed/ee", "/world/executed/path", "/events/hold"} <= entities


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_holds_the_robot_disconnects_and_exits_130(server: Any, stop_signal: int) -> None:
    proc = subprocess.Popen(
        [str(ROBOT_CLI), "run", "--server", address(server), "--robot", "mock", "--max-steps", "5000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        env=cli_env(),
    )
    lines: list[str] = []
    cond = threading.Condition()

    def collect() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            with cond:
                lines.append(line)
                cond.notify_all()
        with cond:
            cond.notify_all()

    collector = threading.Thread(target=collect, daemon=True)
    collector.start()
    try:
        with cond:
            commanding = cond.wait_for(
                lambda: any("first command" in line for line in lines) or proc.poll() is not None, TIMEOUT_S
            )
        assert commanding and proc.poll() is None, "".join(lines)
        proc.send_signal(stop_signal)
        proc.wait(30)
        assert proc.stdout is not None
        stdout = proc.stdout.read()  # a few lines: the pipe never filled
        collector.join(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    stderr = "".join(lines)
    assert proc.returncode == 130, stderr
    assert "stopped=interrupted" in stdout
    assert "the robot holds" in stderr
    assert "robot disconnected" in stderr, stderr
    assert "disconnected from" in stderr, stderr
    assert "Traceback" not in stderr


def test_token_from_the_environment_is_sent_and_a_wrong_one_is_a_clean_error(standin_server: Any) -> None:
    with standin_server(token="s3cret") as server:
        refused = run_cli("run", "--server", address(server), "--robot", "mock", "--token", "wrong", "--max-steps", "5")
        accepted = run_cli(
            "run",
            "--server",
            address(server),
            "--robot",
            "mock",
            "--max-steps",
            "10",
            env=cli_env(OASIS_TOKEN="s3cret"),
        )
    assert_clean_error(refused, r"refused the connection: HTTP 40[13].*--token or OASIS_TOKEN")
    assert accepted.returncode == 0, accepted.stderr
    assert int(fields(summary_lines(accepted.stdout)[0])["chunks"]) >= 1


# --- a server outage at the episode boundary -------------------------------------------------------------------


class LiveCli:
    """``oasis-robot`` running as a subprocess; its stderr collected line by line for bounded waits."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [str(ROBOT_CLI), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=cli_env(),
            cwd=REPO,
        )
        assert self.proc.stderr is not None
        self._stderr = StreamLines(self.proc, self.proc.stderr)

    def stderr(self) -> str:
        return self._stderr.text()

    def wait_for_line(self, pattern: str, timeout_s: float = TIMEOUT_S) -> None:
        found = self._stderr.first_match(pattern, timeout_s)
        assert found is not None, f"oasis-robot never logged {pattern!r}:\n{self.stderr()}"

    def exits_within(self, timeout_s: float) -> bool:
        return self._stderr.wait_for_exit(timeout_s)

    def finish(self, timeout_s: float = TIMEOUT_S) -> tuple[int, str, str]:
        """(exit status, stdout, stderr) once it has exited."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"oasis-robot still running after {timeout_s} s:\n{self.stderr()}")
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
        assert self.proc.stdout is not None
        stdout = self.proc.stdout.read()  # a few lines: the pipe never filled
        self._stderr.reader.join(10)
        return self.proc.returncode, stdout, self.stderr()


def test_a_server_down_at_the_episode_boundary_is_waited_for_and_the_next_episode_runs(
    served: Any, tiny_checkpoint: Path
) -> None:
    with served(tiny_checkpoint, "--rate-hz", "10") as first:
        port = first.port
        flags = ["--episodes", "2", "--max-steps", "30", "--connect-timeout", "240"]
        cli = LiveCli("run", "--server", f"ws://127.0.0.1:{port}", "--robot", "mock", *flags)
        cli.wait_for_line(r"episode 1: first command")
        first.stop(signal.SIGKILL)  # mid-episode 1: the outage runs past its end
    cli.wait_for_line(
        r"episode 2: the server is down: the arm holds while the client reconnects \(waiting up to 240 s\)"
    )
    # Longer than the 10 s that used to end the run here (exit 2, "reset not acknowledged within 10.0 s").
    assert not cli.exits_within(12.0), cli.stderr()
    with served(tiny_checkpoint, "--rate-hz", "10", "--port", str(port)) as second:
        assert second.port == port
        status, stdout, stderr = cli.finish()
    assert status == 0, stderr
    assert "Traceback" not in stderr
    lines = summary_lines(stdout)
    assert [line.split(":")[0] for line in lines] == ["episode 1/2", "episode 2/2"], stdout
    episode_2 = fields(lines[1])
    assert int(episode_2["steps"]) == 30 and int(episode_2["commands"]) >= 20 and int(episode_2["chunks"]) >= 5
    back = re.search(r"episode 2: the server is back after ([\d.]+) s", stderr)
    assert back and float(back.group(1)) > 12.0, stderr
    # In order: the wait, the server back, then the first command of episode 2 (nothing moved the arm before).
    order = [
        stderr.index(text) for text in ("episode 2: the server is down", back.group(0), "episode 2: first command")
    ]
    assert order == sorted(order), stderr


def test_a_server_down_past_connect_timeout_ends_the_run_saying_so(standin_server: Any) -> None:
    with standin_server() as server:
        flags = ["--episodes", "2", "--max-steps", "50", "--connect-timeout", "3"]
        cli = LiveCli("run", "--server", address(server), "--robot", "mock", *flags)
        cli.wait_for_line(r"episode 1: first command")
        server.stop()
        cli.wait_for_line(r"link lost")  # episode 1 holds: the outage began before its end
    status, stdout, stderr = cli.finish()
    assert status == 2, stderr
    assert [line.split(":")[0] for line in summary_lines(stdout)] == ["episode 1/2"], stdout
    errors = error_lines(stderr)
    assert len(errors) == 1 and re.fullmatch(
        rf"oasis-robot: error: episode 2: reset not acknowledged within 3\.0 s: not connected to "
        rf"ws://127\.0\.0\.1:{server.port}/v1/stream \(last attempt: .+\); --connect-timeout 3 s ran out \(give a "
        r"longer one to wait for a server that restarts\)",
        errors[0],
    ), stderr
    assert "Traceback" not in stderr


# --- refusals -------------------------------------------------------------------------------------------------


def test_unreachable_server_is_one_line_and_exit_2() -> None:
    port = free_port()  # nothing listens there any more
    result = run_cli("run", "--server", f"ws://127.0.0.1:{port}", "--robot", "mock", "--connect-timeout", "2")
    assert_clean_error(result, rf"cannot reach the server at ws://127\.0\.0\.1:{port}/v1/stream")


def test_bad_configs_and_arguments_are_one_line_and_exit_2(tmp_path: Path) -> None:
    unreachable = f"ws://127.0.0.1:{free_port()}"
    typo = tmp_path / "typo.yaml"
    typo.write_text(MOCK_CONFIG.read_text() + "\ncontrol_rate: 30\n")
    assert_clean_error(
        run_cli("run", "--server", unreachable, "--robot", "mock", "--config", str(typo)),
        r"bad robot config: .*unknown keys \['control_rate'\]",
    )
    for key, value, expected in [
        ("control_hz: 10.0", "control_hz: fast", "control_hz: expected a number, got 'fast'"),
        ("    width: 112", "    width: '112'", "cameras[0].width: expected an integer, got '112'"),
        ("  watchdog_s: 0.5", "  watchdog_s: soon", "safety.watchdog_s: expected a number, got 'soon'"),
        (
            "  advance_on_command: true",
            "  advance_on_command: sure",
            "adapter.advance_on_command: expected true or false, got 'sure'",
        ),
        (
            "  window: 5",
            "  windw: 5",
            "monitor: unknown keys ['windw'] (known: "
            "['hold_above', 'jump_above', 'slow_above', 'slow_factor', 'window'])",
        ),
        ("  slow_factor: 0.5", "  slow_factor: 2", "monitor.slow_factor: expected a number in (0, 1], got 2"),
    ]:
        wrong = tmp_path / "wrong.yaml"
        wrong.write_text(MOCK_CONFIG.read_text().replace(key, value, 1))
        for command in (
            ["run", "--server", unreachable, "--robot", "mock"],
            ["record", "--expert", "--out", str(tmp_path / "never")],
        ):
            result = run_cli(*command, "--config", str(wrong))
            assert_clean_error(result, rf"bad robot config: {re.escape(f'{wrong}: {expected}')}$")
            assert len(result.stderr.splitlines()) == 1, result.stderr
    broken = tmp_path / "broken.yaml"
    broken.write_text("robot: mock\ncameras: [\n")
    result = run_cli("run", "--server", unreachable, "--robot", "mock", "--config", str(broken))
    assert_clean_error(result, rf"{re.escape(str(broken))}: not valid YAML: .* \(line 3, column 1\)$")
    assert len(result.stderr.splitlines()) == 1, result.stderr
    assert_clean_error(
        run_cli("run", "--server", unreachable, "--robot", "mock", "--config", str(FRANKA_CONFIG)),
        r"configures robot 'franka', not --robot mock",
    )
    missing = tmp_path / "missing.yaml"
    assert_clean_error(
        run_cli("run", "--server", unreachable, "--robot", "mock", "--config", str(missing)), r"no such file"
    )
    assert_clean_error(
        run_cli("run", "--server", unreachable, "--robot", "mock", "--instruction", "dance"),
        r"--instruction for the mock: not a mock task instruction",
    )
    assert_clean_error(run_cli("run", "--server", unreachable, "--robot", "franka"), r"--instruction is required")
    assert_clean_error(run_cli("run", "--server", "http://example", "--robot", "mock"), r"ws:// or wss://")
    assert_clean_error(
        run_cli("run", "--server", unreachable, "--robot", "mock", "--episodes", "0"), r"--episodes must be at least 1"
    )


def test_an_arm_that_cannot_be_connected_is_one_line_and_exit_2(standin_server: Any, tmp_path: Path) -> None:
    pytest.importorskip("franky", reason="franky-control is not installed")
    import cv2
    import yaml
    from test_franka import free_loopback_address

    clip = tmp_path / "clip.avi"  # real OpenCV sources for both cameras, so only the arm is missing
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (224, 224))
    for i in range(60):
        writer.write(np.full((224, 224, 3), i, np.uint8))
    writer.release()
    config = yaml.safe_load(FRANKA_CONFIG.read_text())
    host = free_loopback_address()  # nothing answers there
    config["adapter"].update(host=host, sim=True, connect_timeout_s=0.3)
    for camera in config["cameras"]:
        camera["device"] = str(clip)
    path = tmp_path / "franka.yaml"
    path.write_text(yaml.safe_dump(config))
    with standin_server() as server:
        flags = ["--config", str(path), "--instruction", "pick", "--connect-timeout", "5"]
        result = run_cli("run", "--server", address(server), "--robot", "franka", *flags)
    assert_clean_error(result, rf"franka: cannot connect to {re.escape(host)}")


def test_cameras_the_model_cannot_take_are_refused(standin_server: Any) -> None:
    with standin_server() as server:  # the stand-in model takes cameras front and wrist
        result = run_cli("run", "--server", address(server), "--robot", "mock", "--camera-map", "front=nope")
    assert_clean_error(result, r"--camera-map 'front=nope': expected SERVER=ROBOT")


# --- record ---------------------------------------------------------------------------------------------------


def test_record_writes_a_dataset_and_refuses_to_overwrite_it(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    result = run_cli(
        "record", "--robot", "mock", "--expert", "--out", str(out), "--episodes", "1", "--seed", "0", "--quiet"
    )
    assert result.returncode == 0, result.stderr
    assert re.search(r"^recorded 1 episodes on 1 scenes \(\d+ frames", result.stdout, re.M), result.stdout
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["robot_type"] == "mock"
    again = run_cli("record", "--expert", "--out", str(out), "--episodes", "1", "--quiet")
    assert_clean_error(again, r"--out .*demos is not empty: choose a new directory")
    assert "overwrite=True" not in again.stderr  # the library's advice: the command has no such option
    assert_clean_error(run_cli("record", "--out", str(tmp_path / "other"), "--quiet"), r"record needs --expert")
    negative = run_cli("record", "--expert", "--out", str(tmp_path / "noisy"), "--noise", "-0.01", "--quiet")
    assert_clean_error(negative, r"--noise must be zero or positive")
    hover = run_cli("record", "--expert", "--out", str(tmp_path / "hover"), "--hover-noise", "-0.01", "--quiet")
    assert_clean_error(hover, r"--hover-noise must be zero or positive")
    tilted = run_cli("record", "--expert", "--out", str(tmp_path / "t"), "--camera-jitter", "0.04", "-6", "--quiet")
    assert_clean_error(tilted, r"--camera-jitter takes zero or positive METRES DEGREES, got \[0.04, -6.0\]")
    most = run_cli("record", "--expert", "--out", str(tmp_path / "m"), "--camera-jitter-share", "2", "--quiet")
    assert_clean_error(most, r"--camera-jitter-share must be within \[0, 1\], got 2.0")
    none = run_cli("record", "--expert", "--out", str(tmp_path / "none"), "--tasks-per-scene", "0", "--quiet")
    assert_clean_error(none, r"--tasks-per-scene must be at least 1")
    idle = run_cli("record", "--expert", "--out", str(tmp_path / "idle"), "--workers", "0", "--quiet")
    assert_clean_error(idle, r"--workers must be at least 1")
    unweighed = run_cli("record", "--expert", "--out", str(tmp_path / "w"), "--family-weight", "stack", "--quiet")
    assert_clean_error(unweighed, r"--family-weight takes FAMILY=N with N a whole number, got 'stack'")
    unknown = run_cli("record", "--expert", "--out", str(tmp_path / "w"), "--family-weight", "stak=2", "--quiet")
    assert_clean_error(unknown, r"family weights name \['stak'\], which this robot does not pose")


def test_record_logs_progress_without_carriage_returns_and_stores_video_the_trainer_reads(tmp_path: Path) -> None:
    import numpy as np

    from oasis_server.train.dataset import DemonstrationDataset

    # stderr is a pipe here, as in a log file: progress lines, each on its own, no "\r" redraws.
    runs = {}
    for name, extra in (("png", []), ("video", ["--video"])):
        runs[name] = run_cli(
            "record", "--expert", "--out", str(tmp_path / name), "--episodes", "2", "--seed", "3", *extra
        )
        assert runs[name].returncode == 0, runs[name].stderr
        assert "\r" not in runs[name].stderr and "\x1b" not in runs[name].stderr
        assert re.search(r"^record 2/2 episodes, \d+ frames", runs[name].stderr, re.M), runs[name].stderr
    info = json.loads((tmp_path / "video/meta/info.json").read_text())
    feature = info["features"]["observation.images.cam_high"]
    assert feature["dtype"] == "video" and feature["info"]["video.codec"] == "mpeg4"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (tmp_path / "video/videos/observation.images.cam_wrist/chunk-000/file-000.mp4").is_file()
    lossless, lossy = DemonstrationDataset(tmp_path / "png"), DemonstrationDataset(tmp_path / "video")
    assert np.array_equal(lossless.states, lossy.states) and len(lossy) == len(lossless)
    for camera in ("cam_high", "cam_wrist"):
        error = lossy.images[camera].astype(np.float64) - lossless.images[camera]
        psnr = 10 * np.log10(255.0**2 / np.mean(error**2, axis=(1, 2, 3)))
        # 31-34 dB here; a frame off by one tick is below 21 dB at some frame of either camera.
        assert psnr.min() > 28.0, (camera, psnr.min())
