"""The person at the arm during ``oasis-robot run``: single keys on a terminal, or command lines on stdin for scripts.

Keys (no Enter needed; Ctrl-C still interrupts at once and holds the arm)::

    Enter  start the next episode (a real robot waits for it; the mock poses its own task)
    space  pause / resume (the arm holds while paused)
    s / f  end the episode as a success / a failure (the operator's label)
    r      retry: discard the episode and run it again
    h      go home: a slow move to the robot config's ``home`` pose through the safety clamp, then paused there
    i      change the instruction: type it, Enter (Esc cancels); the arm holds while you type
    q      quit: the arm holds, then the client disconnects

A script writes the same as lines on stdin: ``start``, ``pause``, ``resume``, ``success``, ``failure``, ``retry``,
``home``, ``instruction TEXT``, ``quit``. :class:`TerminalKeys` and :class:`LineCommands` both only queue what was
asked; the runner acts on it at its next control tick.
"""

from __future__ import annotations

import logging
import os
import queue
import select
import sys
import threading
from dataclasses import dataclass
from typing import Literal, Protocol, TextIO

log = logging.getLogger(__name__)

Action = Literal["start", "pause", "resume", "toggle", "success", "failure", "retry", "home", "instruction", "quit"]
KEYS: dict[str, Action] = {
    "\r": "start",
    "\n": "start",
    " ": "toggle",  # pause, or resume when paused
    "s": "success",
    "f": "failure",
    "r": "retry",
    "h": "home",
    "i": "instruction",
    "q": "quit",
}
WORDS: tuple[Action, ...] = ("start", "pause", "resume", "success", "failure", "retry", "home", "instruction", "quit")
KEY_HINT = "keys: space pause, s success, f failure, r retry, h home, i instruction, q quit"
ESC, BACKSPACES = "\x1b", ("\x7f", "\b")


@dataclass(frozen=True)
class Command:
    """One thing the operator asked for; ``text``: the new instruction."""

    action: Action
    text: str = ""


class Operator(Protocol):
    """Where the operator's commands come from."""

    typing: bool  # an instruction is being typed (the arm holds meanwhile)
    exhausted: bool  # no command can come any more (a script's stdin ended)

    def poll(self) -> list[Command]:
        """The commands given since the last poll; never blocks."""
        ...

    def close(self) -> None: ...


class TerminalKeys:
    """Keys from a terminal (``stream``, stdin by default) in cbreak mode: one key acts at once, nothing echoes
    but a typed instruction. The terminal's settings come back on :meth:`close` (use it as a context manager)."""

    def __init__(self, stream: TextIO | None = None, echo: TextIO | None = None) -> None:
        import termios
        import tty

        self._fd = (stream or sys.stdin).fileno()
        self._echo = echo or sys.stderr
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)  # keeps ISIG: Ctrl-C still raises KeyboardInterrupt
        self._line: list[str] | None = None  # the instruction being typed
        self.typing = False
        self.exhausted = False

    def poll(self) -> list[Command]:
        commands: list[Command] = []
        while select.select([self._fd], [], [], 0)[0]:
            data = os.read(self._fd, 1024).decode(errors="replace")
            if not data:
                break
            for key in data:
                command = self._key(key)
                if command is not None:
                    commands.append(command)
        return commands

    def _key(self, key: str) -> Command | None:
        if self._line is None:
            action = KEYS.get(key.lower())
            if action == "instruction":
                self._line, self.typing = [], True
                self._show("\nnew instruction (Enter to use it, Esc to cancel): ")
                return None
            return Command(action) if action is not None else None
        if key in ("\r", "\n"):
            text, self._line, self.typing = "".join(self._line).strip(), None, False
            self._show("\n")
            return Command("instruction", text) if text else None
        if key == ESC:
            self._line, self.typing = None, False
            self._show("\ninstruction unchanged\n")
        elif key in BACKSPACES:
            if self._line:
                self._line.pop()
                self._show("\b \b")
        elif key.isprintable():
            self._line.append(key)
            self._show(key)
        return None

    def _show(self, text: str) -> None:
        self._echo.write(text)
        self._echo.flush()

    def close(self) -> None:
        import termios

        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)

    def __enter__(self) -> TerminalKeys:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LineCommands:
    """Command lines from ``stream`` (stdin by default), read by a daemon thread: a script's way to operate.
    An unknown line is logged and ignored; the end of the stream ends nothing."""

    typing = False

    def __init__(self, stream: TextIO | None = None) -> None:
        self.exhausted = False
        self._stream = stream or sys.stdin
        self._queue: queue.SimpleQueue[Command] = queue.SimpleQueue()
        threading.Thread(target=self._read, name="operator-lines", daemon=True).start()

    def _read(self) -> None:
        for line in self._stream:
            command = parse_line(line)
            if command is None:
                if line.strip():
                    log.warning("operator: ignored %r: use one of %s", line.strip(), ", ".join(WORDS))
                continue
            self._queue.put(command)
        self.exhausted = True

    def poll(self) -> list[Command]:
        commands = []
        while True:
            try:
                commands.append(self._queue.get_nowait())
            except queue.Empty:
                return commands

    def close(self) -> None:
        """Nothing to give back: the reader thread ends with the process."""


def parse_line(line: str) -> Command | None:
    """``"instruction put the red block in the bowl"`` -> Command("instruction", "put the ..."); None if unknown."""
    word, _, rest = line.strip().partition(" ")
    word = word.lower()
    if word == "instruction":
        return Command("instruction", rest.strip()) if rest.strip() else None
    return Command(word) if word in WORDS else None  # type: ignore[arg-type]
