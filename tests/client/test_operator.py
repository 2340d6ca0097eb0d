"""The operator at the arm (oasis_client.operator): keys on a real pseudo-terminal, command lines, the runner acting
on them tick by tick, and ``oasis-robot run`` driven by keys under a pseudo-terminal against the real server."""

from __future__ import annotations

import dataclasses
import fcntl
import io
import json
import logging
import os
import re
import signal
import subprocess
import termios
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import poll_until
from test_robot_cli import ROBOT_CLI, address, cli_env, fields

from oasis_client import se3
from oasis_client.clock import SimulatedClock
from oasis_client.executor import ChunkExecutor, Command, Hold
from oasis_client.operator import Command as Order
from oasis_client.operator import LineCommands, TerminalKeys, parse_line
from oasis_client.robots.base import RobotConfig
from oasis_client.runner import HOME_SPEED, EpisodeRunner, TickRecord
from oasis_client.safety import Safety
from oasis_client.session_report import wilson_interval
from oasis_client.sim.episodes import ExpertPolicy, InProcessStream
from oasis_client.sim.robot import MockRobot
from oasis_server.train.dataset import DemonstrationDataset

REPO = Path(__file__).resolve().parents[2]
MOCK_CONFIG = REPO / "configs" / "robot" / "mock.yaml"


def test_command_lines_are_parsed_and_unknown_ones_ignored() -> None:
    assert parse_line("  Pause\n") == Order("pause")
    assert parse_line("instruction push the red block to the left") == Order(
        "instruction", "push the red block to the left"
    )
    assert parse_line("instruction   ") is None and parse_line("jump") is None and parse_line("toggle") is None
    lines = LineCommands(io.StringIO("start\nnonsense\nsuccess\nquit\n"))
    got = poll_until(lambda: lines.exhausted and lines.poll() or None, timeout_s=5)
    assert got == [Order("start"), Order("success"), Order("quit")] and lines.exhausted


def test_terminal_keys_act_at_once_and_an_instruction_is_typed_and_restored() -> None:
    master, slave = os.openpty()
    with open(slave, closefd=False) as stream, io.StringIO() as echo:
        before = termios.tcgetattr(slave)
        with TerminalKeys(stream, echo) as keys:
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # cbreak: no Enter needed
            os.write(master, b" sq")
            assert poll_until(lambda: keys.poll() or None, timeout_s=5) == [
                Order("toggle"),
                Order("success"),
                Order("quit"),
            ]
            os.write(master, b"ipush the rex\x7fd block\r")
            assert poll_until(lambda: keys.poll() or None, timeout_s=5) == [Order("instruction", "push the red block")]
            assert not keys.typing and "new instruction" in echo.getvalue()
            os.write(master, b"iabc\x1b")  # Esc: nothing changes
            poll_until(lambda: "unchanged" in echo.getvalue() or keys.poll(), timeout_s=5)
            assert not keys.typing and keys.poll() == []
        assert termios.tcgetattr(slave) == before
    os.close(master)
    os.close(slave)


class Scripted:
    """An operator whose commands come at given ticks of the mock (the runner's input, deterministic)."""

    typing = False
    exhausted = False

    def __init__(self, robot: MockRobot, at: dict[int, list[Order]]) -> None:
        self.robot, self.at = robot, at

    def poll(self) -> list[Order]:
        return self.at.pop(self.robot.steps, [])

    def close(self) -> None:
        pass


def run(robot: MockRobot, at: dict[int, list[Order]]) -> tuple[Any, list[TickRecord], InProcessStream]:
    config = robot.config
    clock = SimulatedClock(config.control_hz)
    robot.clock = clock.now
    stream = InProcessStream(ExpertPolicy(robot))
    executor = ChunkExecutor(
        config.control_hz, safety=Safety(config.safety, chunk_size=1), chunk_size=1, crossfade_steps=0
    )
    records: list[TickRecord] = []
    runner = EpisodeRunner(
        robot,
        stream,
        executor,
        robot.instruction,
        simulated=True,
        clock=clock,
        cameras={},
        on_tick=records.append,
        operator=Scripted(robot, at),
    )
    return runner.run(), records, stream


def test_a_pause_holds_the_arm_until_resumed_and_only_fresh_chunks_drive_it_after() -> None:
    robot = MockRobot(RobotConfig.from_yaml(MOCK_CONFIG), seed=0)
    robot.reset(task="stack", seed=1)
    summary, records, _ = run(robot, {5: [Order("toggle")], 9: [Order("resume")], 14: [Order("success")]})
    kinds = ["hold" if isinstance(r.outcome, Hold) else "run" for r in records]
    assert kinds[5:9] == ["hold"] * 4 and all(r.outcome.reason == "operator: paused" for r in records[5:9])
    assert all(r.sent_seq is None and not r.accepted for r in records[5:9])  # nothing sent or taken while paused
    assert "run" in kinds[1:5] and "run" in kinds[9:]
    resumed = next(r for r in records[9:] if isinstance(r.outcome, Command))
    first = records[9].sent_seq
    assert first is not None and all(part.seq >= first for part in resumed.outcome.contributions)  # frames after resume
    # The operator's label ends the episode, whatever the mock would judge (the stack is not done at tick 14).
    assert summary.stopped == "operator success" and summary.success is True and summary.steps == 14
    assert summary.hold_reasons["operator"] == 1
    assert summary.first_command_s == 0.0  # in simulated seconds: the expert answers the first frame at once


@pytest.mark.parametrize(
    ("order", "stopped", "success"),
    [(Order("failure"), "operator failure", False), (Order("retry"), "retry", None), (Order("quit"), "quit", None)],
)
def test_failure_retry_and_quit_end_the_episode_with_the_arm_held(order: Order, stopped: str, success: Any) -> None:
    robot = MockRobot(RobotConfig.from_yaml(MOCK_CONFIG), seed=0)
    robot.reset(task="put_in_bowl", seed=2)
    summary, records, _ = run(robot, {6: [order]})
    assert summary.stopped == stopped and summary.steps == 6
    if success is not None:
        assert summary.success is success
    assert robot.last_hold_reason == f"episode ended ({stopped})"  # the runner's last word to the robot


def test_a_new_instruction_resets_the_servers_episode_and_goes_on() -> None:
    robot = MockRobot(RobotConfig.from_yaml(MOCK_CONFIG), seed=0)
    first = robot.reset(task="push", seed=3)
    new = "push the red block to the right"
    summary, records, stream = run(robot, {4: [Order("instruction", new)], 12: [Order("failure")]})
    assert summary.instruction == new and summary.instructions == [new] and first != new
    assert stream._episode == 2 and stream._instruction == new  # a second reset, with the new words
    assert any(isinstance(r.outcome, Command) for r in records[5:])


# --- oasis-robot run under a pseudo-terminal ------------------------------------------------------------------


class PtyCli:
    """``oasis-robot`` on a pseudo-terminal of its own (stdin, stdout and stderr): its output collected as a
    person's terminal shows it, keys typed into it."""

    def __init__(self, *args: str) -> None:
        self.master, self.slave = os.openpty()
        self.proc = subprocess.Popen(
            [str(ROBOT_CLI), *args],
            stdin=self.slave,
            stdout=self.slave,
            stderr=self.slave,
            env=cli_env(),
            cwd=REPO,
            start_new_session=True,
            # Its controlling terminal, as a shell's: Ctrl-C typed into it interrupts the client.
            preexec_fn=lambda: fcntl.ioctl(0, termios.TIOCSCTTY, 0),
        )
        self._text = ""
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:  # EIO: every writer closed
                return
            if not data:
                return
            with self._lock:
                self._text += data.decode(errors="replace")

    @property
    def text(self) -> str:
        with self._lock:
            return self._text

    def wait_for(self, pattern: str, after: int = 0, timeout_s: float = 60.0) -> re.Match[str]:
        """The first match of ``pattern`` in the output past character ``after``."""
        compiled = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = compiled.search(self.text, after)
            if found:
                return found
            time.sleep(0.05)  # poll interval
        pytest.fail(f"no {pattern!r} within {timeout_s} s past {after}; the terminal showed:\n{self.text[-3000:]}")

    def press(self, keys: str) -> int:
        """Type ``keys``; where the output stood before them."""
        mark = len(self.text)
        os.write(self.master, keys.encode())
        return mark

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=30)
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture(scope="module")
def server(served: Any, tiny_checkpoint: Path) -> Iterator[Any]:
    with served(tiny_checkpoint, "--rate-hz", "10") as running:
        yield running


def test_keys_label_retry_change_the_instruction_go_home_and_quit_a_recorded_mock_session(
    server: Any, tmp_path: Path
) -> None:
    # A random checkpoint never does the task, and a long mock episode never runs out: only the keys end episodes.
    config = tmp_path / "mock.yaml"
    config.write_text(MOCK_CONFIG.read_text().replace("episode_steps: 150", "episode_steps: 6000"))
    record = tmp_path / "session"
    cli = PtyCli(
        "run", "--server", address(server), "--robot", "mock", "--config", str(config), "--episodes", "3",
        "--record", str(record),
    )  # fmt: skip
    try:
        cli.wait_for(r"ep 1/3 step \d+ \| run .*keys: space pause")
        mark = cli.press(" ")
        cli.wait_for(r"operator: paused", mark)
        cli.wait_for(r"HOLD \(operator\)", mark)
        mark = cli.press(" ")
        cli.wait_for(r"operator: resumed", mark)
        cli.wait_for(r"ep 1/3 step \d+ \| run", cli.wait_for("operator: resumed", mark).end())
        mark = cli.press("s")
        first = cli.wait_for(r"episode 1/3: success=yes stopped=operator success .*", mark).group(0)

        mark = cli.wait_for(r"ep 2/3 step", mark).start()
        mark = cli.press("r")
        cli.wait_for(r"episode 2/3: discarded \(retry\): running it again", mark)
        mark = cli.press("ipush the red block to the left\r")
        cli.wait_for(r"new instruction 'push the red block to the left'", mark)
        mark = cli.press("f")
        second = cli.wait_for(r"episode 2/3: success=no stopped=operator failure .*", mark).group(0)

        mark = cli.wait_for(r"ep 3/3 step", mark).start()
        mark = cli.press("h")
        cli.wait_for(r"operator: going home", mark)
        cli.wait_for(r"operator: at home: the arm holds", mark)
        mark = cli.press("q")
        third = cli.wait_for(r"episode 3/3: success=\S+ stopped=quit .*", mark).group(0)
        assert cli.proc.wait(timeout=60) == 0, cli.text
        assert termios.tcgetattr(cli.slave)[3] & termios.ICANON  # the terminal is the user's again
    finally:
        cli.close()
    assert "robot disconnected" in cli.text
    assert "mock baselines left out: the operator labelled, changed or quit episodes" in cli.text
    assert fields(first)["success"] == "yes" and "instruction='push" not in first
    assert "instruction='push the red block to the left'" in second
    assert "hold_reasons=[" in third
    check_recorded_session(record, [first, second, third], cli.text)


def check_recorded_session(root: Path, lines: list[str], terminal: str) -> None:
    """The session's dataset holds the three episodes as the operator judged them (not the retried attempt), each
    tick's hold or command with its reason, and the report counts them so."""
    assert f"recorded 3 episodes ({sum(int(fields(line)['steps']) for line in lines)} frames)" in terminal
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["success"], e["stopped"], e["labelled"]) for e in episodes] == [
        (True, "operator success", True),
        (False, "operator failure", True),
        (False, "quit", False),  # the mock judged it: the task was not done
    ]
    assert len(episodes[1]["tasks"]) == 2 and episodes[1]["tasks"][1] == "push the red block to the left"
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    ticks = list(
        zip(data["episode_index"], data["rollout.commanded"], data["rollout.hold_reason"], data["rollout.chunk_seq"])
    )
    assert any(e == 0 and reason == "operator: paused" for e, _, reason, _ in ticks)
    assert any(e == 2 and reason == "operator: paused at home" for e, _, reason, _ in ticks)
    assert any(e == 2 and commanded and seq == -1 for e, commanded, _, seq in ticks)  # the moves home: no chunk
    report = json.loads((root / "report.json").read_text())
    assert report["success"][-1] == {
        "instruction": "all", "episodes": 3, "successes": 1, "rate": 1 / 3, "interval": list(wilson_interval(1, 3))
    }  # fmt: skip
    assert report["holds"]["operator"]["ticks"] >= 2 and report["unlabelled"] == 0
    assert DemonstrationDataset(root, chunk_size=8, successful_only=True, load_images=False).episodes[0]["length"] == (
        int(fields(lines[0])["steps"])
    )


def test_home_moves_the_arm_slowly_through_the_clamp_and_pauses_it_there(caplog: pytest.LogCaptureFixture) -> None:
    robot = MockRobot(RobotConfig.from_yaml(MOCK_CONFIG), seed=0)
    robot.reset(task="push", seed=4)
    home = se3.pose_to_matrix(np.asarray(robot.config.home))
    assert np.linalg.norm(robot.get_observation().pose[:3, 3] - home[:3, 3]) > 0.02  # it starts away from home
    summary, records, _ = run(robot, {6: [Order("home")], 80: [Order("failure")]})
    moves = [r.outcome for r in records if isinstance(r.outcome, Command) and r.outcome.mode == "home"]
    assert len(moves) > 3
    limit = HOME_SPEED * robot.config.safety.max_step_translation_m
    for before, after in zip(moves, moves[1:]):
        assert np.linalg.norm(after.pose[:3, 3] - before.pose[:3, 3]) <= limit + 1e-9
    at_home = [r for r in records if isinstance(r.outcome, Hold) and r.outcome.reason == "operator: paused at home"]
    assert at_home and at_home[-1].index == 79  # paused there until the operator's label
    reached = robot.get_observation().pose
    assert np.linalg.norm(reached[:3, 3] - home[:3, 3]) <= 0.002
    assert summary.stopped == "operator failure"

    # A robot config without a home pose refuses the key, saying so, and the policy drives on.
    bare = MockRobot(dataclasses.replace(RobotConfig.from_yaml(MOCK_CONFIG), home=None), seed=0)
    bare.reset(task="push", seed=4)
    with caplog.at_level(logging.WARNING, logger="oasis_client.runner"):
        _, records, _ = run(bare, {6: [Order("home")], 12: [Order("failure")]})
    assert "operator: no home pose in the robot config" in caplog.text
    assert not any(isinstance(r.outcome, Command) and r.outcome.mode == "home" for r in records)


def test_a_home_outside_the_safety_workspace_is_refused_naming_it() -> None:
    data = yaml.safe_load(MOCK_CONFIG.read_text())
    with pytest.raises(ValueError, match=r"^home: position \[2.0, 0.0, 0.3\] lies outside the safety workspace"):
        RobotConfig.from_dict({**data, "home": [2.0, 0.0, 0.3, 3.14, 0.0, 0.0]})
    with pytest.raises(ValueError, match=r"^home: expected 6 finite numbers"):
        RobotConfig.from_dict({**data, "home": [0.4, 0.0, 0.3]})


def test_ctrl_c_typed_on_the_terminal_holds_the_arm_and_gives_the_terminal_back(server: Any) -> None:
    cli = PtyCli("run", "--server", address(server), "--robot", "mock", "--episodes", "2")
    try:
        cli.wait_for(r"ep 1/2 step \d+ \| run")
        mark = cli.press("\x03")
        cli.wait_for(r"episode 1/2: success=\S+ stopped=interrupted", mark)
        assert cli.proc.wait(timeout=60) == 130, cli.text
        assert termios.tcgetattr(cli.slave)[3] & termios.ICANON
    finally:
        cli.close()
    assert "oasis-robot: interrupted: the robot holds; disconnected" in cli.text
    assert "episode 2/2" not in cli.text
