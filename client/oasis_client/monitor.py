"""The consistency monitor: slows the arm, then holds it, while the policy's two heads disagree.

Each chunk may carry :class:`wire.Consistency`: how far the trajectory head's poses are from the targets composed
from the action head. The signal is the mean of its ``position_mean_m`` over the last ``window`` chunks of the
episode that carry it. The mean, not the median: one chunk whose heads are far apart is exactly what the monitor
is there to catch, and a median over 5 would let 2 such chunks in 5 through unseen (each value is already a mean
over the chunk's steps, so a single noisy step does not move it much).

Past ``slow_above`` every command is ``slow_factor`` of the step the safety clamp allows (see
:meth:`Safety.clamp`'s ``speed``); past ``hold_above`` the arm holds, with a reason that starts ``monitor:``. The
signal changes only when a chunk arrives, so it does not flap tick by tick: the arm resumes on the first chunk that
brings it back to ``hold_above`` or below (no further hysteresis band). A robot config turns it on with a
``monitor:`` block (:class:`MonitorConfig`); a threshold given as ``calibrated`` is taken from the server hello's
``model["monitor"]`` (:func:`resolve_monitor`), and without one there the monitor stays off, saying so.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from oasis_client import wire

CALIBRATED = "calibrated"
SIGNAL = "position_mean_m"  # the Consistency field the signal is made of (and the hello's calibration names)
MonitorState = Literal["ok", "slow", "hold"]


@dataclass
class MonitorConfig:
    """The robot config's ``monitor:`` block: thresholds in metres of the signal, or ``calibrated`` (the
    checkpoint's, from the server hello); ``window`` in chunks; ``slow_factor`` the speed past ``slow_above``."""

    slow_above: float | Literal["calibrated"]
    hold_above: float | Literal["calibrated"]
    window: int = 5
    slow_factor: float = 0.5

    def check(self) -> None:
        """ValueError naming the key when a value cannot work (types are load_strict's)."""
        for name in ("slow_above", "hold_above"):
            value = getattr(self, name)
            if value != CALIBRATED and not value > 0:
                raise ValueError(f"monitor.{name}: expected a positive number of metres or 'calibrated', got {value!r}")
        if self.slow_above != CALIBRATED and self.hold_above != CALIBRATED and self.slow_above > self.hold_above:
            raise ValueError(
                f"monitor.slow_above ({self.slow_above}) must not exceed monitor.hold_above ({self.hold_above})"
            )
        if self.window < 1:
            raise ValueError(f"monitor.window: expected at least 1 chunk, got {self.window}")
        if not 0 < self.slow_factor <= 1:
            raise ValueError(f"monitor.slow_factor: expected a number in (0, 1], got {self.slow_factor!r}")

    @property
    def calibrated(self) -> bool:
        """A threshold is to come from the checkpoint."""
        return CALIBRATED in (self.slow_above, self.hold_above)


@dataclass(frozen=True)
class MonitorLimits:
    """The thresholds a run uses, resolved (metres); ``source`` says where they came from."""

    slow_above: float
    hold_above: float
    window: int
    slow_factor: float
    source: str = "the robot config"

    def __post_init__(self) -> None:
        if not 0 < self.slow_above <= self.hold_above < math.inf:
            raise ValueError(f"monitor: need 0 < slow_above <= hold_above, got {self.slow_above}, {self.hold_above}")
        if self.window < 1 or not 0 < self.slow_factor <= 1:
            raise ValueError(
                f"monitor: need window >= 1 and slow_factor in (0, 1], got {self.window}, {self.slow_factor}"
            )

    def describe(self) -> str:
        return (
            f"{SIGNAL} over {self.window} chunks: slow to {self.slow_factor:g}x above {_cm(self.slow_above)}, "
            f"hold above {_cm(self.hold_above)} ({self.source})"
        )


def resolve_monitor(config: MonitorConfig | None, model: Mapping[str, Any]) -> tuple[MonitorLimits | None, str | None]:
    """The limits for a run against a server whose hello carries ``model``, and a warning when the config asks for
    calibrated thresholds the server has not got (the monitor is then off: never on with made-up numbers)."""
    if config is None:
        return None, None
    slow, hold, source = config.slow_above, config.hold_above, "the robot config"
    if config.calibrated:
        calibration, problem = _calibration(model.get("monitor"))
        if calibration is None:
            return None, (
                f"monitor: off: the robot config takes its thresholds from the checkpoint ('calibrated') but {problem}"
            )
        slow = calibration[0] if slow == CALIBRATED else slow
        hold = calibration[1] if hold == CALIBRATED else hold
        source = "the checkpoint's calibration" if config.slow_above == config.hold_above else "config and checkpoint"
    assert not isinstance(slow, str) and not isinstance(hold, str)
    if slow > hold:
        return None, (
            f"monitor: off: slow_above {_cm(slow)} exceeds hold_above {_cm(hold)} once the checkpoint's "
            "calibration is filled in; give both thresholds in the robot config, or both as 'calibrated'"
        )
    return MonitorLimits(float(slow), float(hold), config.window, config.slow_factor, source), None


def _calibration(block: Any) -> tuple[tuple[float, float] | None, str]:
    """(slow_above, hold_above) from the hello's ``model["monitor"]``, or None and what is wrong with it."""
    if block is None:
        return None, "the server's checkpoint is not calibrated (its hello has no model.monitor)"
    if not isinstance(block, Mapping):
        return None, f"the server's model.monitor is not a mapping: {block!r}"
    if block.get("signal") != SIGNAL:
        return None, f"the server's model.monitor calibrates signal {block.get('signal')!r}, not {SIGNAL!r}"
    values = []
    for name in ("slow_above", "hold_above"):
        value = block.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
            return None, f"the server's model.monitor.{name} is {value!r}, not a positive number of metres"
        values.append(float(value))
    if values[0] > values[1]:
        return None, f"the server's model.monitor has slow_above {values[0]} above hold_above {values[1]}"
    return (values[0], values[1]), ""


class Monitor:
    """The signal over the episode's last chunks, and what it asks of the arm. Pure logic: the executor feeds it."""

    def __init__(self, limits: MonitorLimits) -> None:
        self.limits = limits
        self._values: deque[float] = deque(maxlen=limits.window)

    def reset(self) -> None:
        """A new episode: the last one's chunks say nothing of this one."""
        self._values.clear()

    def add(self, consistency: wire.Consistency | None) -> None:
        """An accepted chunk's consistency (None: the server sent none, and the chunk does not count)."""
        if consistency is None:
            return
        value = float(consistency.position_mean_m)
        # A distance that is negative or not a number is a broken comparison, not a small disagreement.
        self._values.append(value if 0 <= value < math.inf else math.inf)

    @property
    def chunks(self) -> int:
        """How many chunks the signal is over (at most ``window``)."""
        return len(self._values)

    @property
    def signal(self) -> float | None:
        """The mean of ``position_mean_m`` over the window (None before the first chunk that carries it)."""
        return sum(self._values) / len(self._values) if self._values else None

    @property
    def state(self) -> MonitorState:
        signal = self.signal
        if signal is None or signal <= self.limits.slow_above:
            return "ok"
        return "hold" if signal > self.limits.hold_above else "slow"

    @property
    def speed(self) -> float:
        """The share of the clamp's step a command may take (1 unless the signal is past ``slow_above``)."""
        return self.limits.slow_factor if self.state == "slow" else 1.0

    def hold_reason(self) -> str | None:
        """Why the arm must hold (``monitor: ...``), or None while the signal is at or below ``hold_above``."""
        if self.state != "hold":
            return None
        return f"monitor: {self.describe()} (hold above {_cm(self.limits.hold_above)})"

    def describe(self) -> str:
        """The signal in words: ``heads disagree by 4.2 cm over the last 5 chunks``."""
        signal = self.signal
        if signal is None:
            return "no chunk has compared the heads yet"
        over = f"over the last {self.chunks} chunk{'s' if self.chunks != 1 else ''}"
        if signal == math.inf:
            return f"a chunk's heads disagree by no finite distance, {over}"
        return f"heads disagree by {_cm(signal)} {over}"


def _cm(metres: float) -> str:
    return f"{metres * 100:.1f} cm"
