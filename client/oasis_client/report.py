"""What an episode of the robot loop reports: the per-episode summary, hold reasons counted by kind, the live status."""

from __future__ import annotations

import math
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np


@dataclass
class EpisodeSummary:
    """One episode as the operator wants to read it."""

    episode: int
    instruction: str
    steps: int = 0  # control ticks
    commands: int = 0
    hold_ticks: int = 0
    slow_ticks: int = 0  # commands the consistency monitor slowed
    holds: int = 0  # times the arm stopped after it had started moving
    hold_reasons: Counter[str] = field(default_factory=Counter)  # reason kind -> times
    chunks: int = 0  # accepted by the executor
    chunks_refused: int = 0
    frames_sent: int = 0
    safety_events: int = 0
    late_ticks: int = 0
    latencies_ms: list[float] = field(default_factory=list)  # capture -> chunk arrival, per accepted chunk
    # |measured position at tick k+1 - target sent at tick k|, for every command followed by a tick
    tracking_mm: list[float] = field(default_factory=list)
    first_command_s: float | None = None  # episode start -> first command
    wall_s: float = 0.0  # first tick -> last tick
    success: bool | None = None  # None: the robot cannot tell (and no operator said)
    # "success" | "episode over" | "step limit" | "stopped" | "interrupted"; by the operator: "operator success" |
    # "operator failure" | "retry" | "quit"
    stopped: str = ""
    instructions: list[str] = field(default_factory=list)  # the instructions the operator changed to, in order

    @property
    def rate_hz(self) -> float:
        return (self.steps - 1) / self.wall_s if self.steps > 1 and self.wall_s > 0 else float("nan")

    @property
    def mean_latency_ms(self) -> float:
        return float(np.mean(self.latencies_ms)) if self.latencies_ms else float("nan")

    def tracking_stats_mm(self) -> tuple[float, float, float]:
        """Mean, p95 and max of :attr:`tracking_mm` (NaN without commands)."""
        if not self.tracking_mm:
            return math.nan, math.nan, math.nan
        errors = np.asarray(self.tracking_mm)
        return float(errors.mean()), float(np.percentile(errors, 95)), float(errors.max())

    def line(self, episodes: int | None = None) -> str:
        """The one-line summary printed after each episode."""
        of = f"/{episodes}" if episodes else ""
        success = "n/a" if self.success is None else ("yes" if self.success else "no")
        reasons = ", ".join(f"{kind} x{n}" for kind, n in self.hold_reasons.most_common()) or "-"
        first = "n/a" if self.first_command_s is None else f"{self.first_command_s:.2f}"
        track_mean, track_p95, track_max = self.tracking_stats_mm()
        return (
            f"episode {self.episode}{of}: success={success} stopped={self.stopped} steps={self.steps} "
            f"commands={self.commands} holds={self.holds} hold_ticks={self.hold_ticks} slow_ticks={self.slow_ticks} "
            f"chunks={self.chunks} "
            f"mean_latency_ms={self.mean_latency_ms:.1f} rate_hz={self.rate_hz:.2f} late_ticks={self.late_ticks} "
            f"first_command_s={first} wall_s={self.wall_s:.2f} tracking_mean_mm={track_mean:.1f} "
            f"tracking_p95_mm={track_p95:.1f} tracking_max_mm={track_max:.1f} hold_reasons=[{reasons}] "
            f"instruction={self.instruction!r}"
        )


def hold_kind(reason: str) -> str:
    """A hold reason without its numbers, for counting: ``"watchdog: no fresh chunk for 512 ms"`` -> ``"watchdog"``."""
    head = reason.split(":", 1)[0].split(" (", 1)[0]
    return re.sub(r"\d+", "N", head).strip()


class StatusLine:
    """A live status: rewritten in place on a terminal, a plain line every ``interval_s`` otherwise."""

    def __init__(
        self, stream: TextIO = sys.stderr, interactive: bool | None = None, interval_s: float | None = None
    ) -> None:
        self.stream = stream
        self.interactive = stream.isatty() if interactive is None else interactive
        self.interval_s = interval_s if interval_s is not None else (0.25 if self.interactive else 2.0)
        self._next = -math.inf
        self._width = 0

    def update(self, now: float, text: str) -> None:
        if now < self._next:
            return
        self._next = now + self.interval_s
        if self.interactive:
            # Pad over the previous text: a shorter line must not leave its tail on screen.
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def finish(self) -> None:
        """End the live line so the next output starts on a fresh one."""
        if self.interactive and self._width:
            self.stream.write("\n")
            self.stream.flush()
        self._width = 0
        self._next = -math.inf
