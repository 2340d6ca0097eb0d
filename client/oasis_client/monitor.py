"""The consistency monitor: slows the arm, then holds it, while the policy's two heads disagree or its plan jumps.

Each chunk may carry :class:`wire.Consistency`: how far the trajectory head's poses are from the targets composed
from the action head. The signal is the mean of its ``position_mean_m`` over the last ``window`` chunks of the
episode that carry it. The mean, not the median: one chunk whose heads are far apart is exactly what the monitor
is there to catch, and a median over 5 would let 2 such chunks in 5 through unseen (each value is already a mean
over the chunk's steps, so a single noisy step does not move it much).

Past ``slow_above`` every command is ``slow_factor`` of the step the safety clamp allows (see
:meth:`Safety.clamp`'s ``speed``); past ``hold_above`` the arm holds, with a reason that starts ``monitor:``. The
signal changes only when a chunk arrives, so it does not flap tick by tick: the arm resumes on the first chunk that
brings it back to ``hold_above`` or below (no further hysteresis band).

With ``jump_above`` the arm also holds while the newest chunk's ``previous_m`` (how far its targets moved from the
previous chunk's over the steps both cover) is past it: the policy changed its mind at once, as it does when what
it sees changes under it (a swapped or covered camera, an instruction it cannot ground), often before its two
heads drift apart. One chunk decides, not a window: a jump is an event, and the next chunk that stays near its
predecessor ends the hold.

A robot config turns it on with a ``monitor:`` block (:class:`MonitorConfig`); a threshold given as ``calibrated``
is taken from the server hello's ``model["monitor"]`` (:func:`resolve_monitor`), and without one there the monitor
(or, for ``jump_above``, its jump check) stays off, saying so.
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
    checkpoint's, from the server hello); ``window`` in chunks; ``slow_factor`` the speed past ``slow_above``;
    ``jump_above``: the chunk-to-chunk jump that holds (metres or ``calibrated``; absent: no jump check)."""

    slow_above: float | Literal["calibrated"]
    hold_above: float | Literal["calibrated"]
    window: int = 5
    slow_factor: float = 0.5
    jump_above: float | Literal["calibrated"] | None = None

    def check(self) -> None:
        """ValueError naming the key when a value cannot work (types are load_strict's)."""
        for name in ("slow_above", "hold_above", "jump_above"):
            value = getattr(self, name)
            if value is not None and value != CALIBRATED and not value > 0:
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
        return CALIBRATED in (self.slow_above, self.hold_above, self.jump_above)


@dataclass(frozen=True)
class MonitorLimits:
    """The thresholds a run uses, resolved (metres); ``source`` says where they came from."""

    slow_above: float
    hold_above: float
    window: int
    slow_factor: float
    source: str = "the robot config"
    jump_above: float | None = None  # None: no jump check

    def __post_init__(self) -> None:
        if not 0 < self.slow_above <= self.hold_above < math.inf:
            raise ValueError(f"monitor: need 0 < slow_above <= hold_above, got {self.slow_above}, {self.hold_above}")
        if self.jump_above is not None and not 0 < self.jump_above < math.inf:
            raise ValueError(f"monitor: need jump_above > 0 (or none), got {self.jump_above}")
        if self.window < 1 or not 0 < self.slow_factor <= 1:
            raise ValueError(
                f"monitor: need window >= 1 and slow_factor in (0, 1], got {self.window}, {self.slow_factor}"
            )

    def describe(self) -> str:
        jump = "" if self.jump_above is None else f"; hold on a chunk that jumps {_cm(self.jump_above)}"
        return (
            f"{SIGNAL} over {self.window} chunks: slow to {self.slow_factor:g}x above {_cm(self.slow_above)}, "
            f"hold above {_cm(self.hold_above)}{jump} ({self.source})"
        )


def resolve_monitor(config: MonitorConfig | None, model: Mapping[str, Any]) -> tuple[MonitorLimits | None, str | None]:
    """The limits for a run against a server whose hello carries ``model``, and a warning when the config asks for
    calibrated thresholds the server has not got (the monitor is then off: never on with made-up numbers)."""
    if config is None:
        return None, None
    slow, hold, jump, source = config.slow_above, config.hold_above, config.jump_above, "the robot config"
    warning = None
    if config.calibrated:
        block = model.get("monitor")
        calibration, problem = _calibration(block)
        if calibration is None:
            return None, (
                f"monitor: off: the robot config takes its thresholds from the checkpoint ('calibrated') but {problem}"
            )
        slow = calibration[0] if slow == CALIBRATED else slow
        hold = calibration[1] if hold == CALIBRATED else hold
        if jump == CALIBRATED:
            jump, problem = _calibrated_jump(block)
            if jump is None:
                warning = (
                    f"monitor: jump check off: the robot config takes jump_above from the checkpoint but {problem}"
                )
        calibrated = [value == CALIBRATED for value in (config.slow_above, config.hold_above, config.jump_above)]
        source = "the checkpoint's calibration" if all(calibrated[:2]) else "config and checkpoint"
    assert not isinstance(slow, str) and not isinstance(hold, str) and not isinstance(jump, str)
    if slow > hold:
        return None, (
            f"monitor: off: slow_above {_cm(slow)} exceeds hold_above {_cm(hold)} once the checkpoint's "
            "calibration is filled in; give both thresholds in the robot config, or both as 'calibrated'"
        )
    limits = MonitorLimits(float(slow), float(hold), config.window, config.slow_factor, source, jump)
    return limits, warning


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


def _calibrated_jump(block: Mapping[str, Any]) -> tuple[float | None, str]:
    """``jump_above`` from the hello's (valid) ``model["monitor"]``, or None and why not."""
    value = block.get("jump_above")
    if value is None:
        return None, "its calibration has no jump_above (calibrated before it was measured: calibrate again)"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
        return None, f"the server's model.monitor.jump_above is {value!r}, not a positive number of metres"
    return float(value), ""


class Monitor:
    """The signal over the episode's last chunks, and what it asks of the arm. Pure logic: the executor feeds it."""

    def __init__(self, limits: MonitorLimits) -> None:
        self.limits = limits
        self._values: deque[float] = deque(maxlen=limits.window)
        self._jump: float | None = None  # the newest chunk's previous_m (None: it had no predecessor to compare)

    def reset(self) -> None:
        """A new episode: the last one's chunks say nothing of this one."""
        self._values.clear()
        self._jump = None

    def add(self, consistency: wire.Consistency | None) -> None:
        """An accepted chunk's consistency (None: the server sent none, and the chunk does not count)."""
        if consistency is None:
            return
        self._values.append(_distance(consistency.position_mean_m))
        jump = consistency.previous_m
        self._jump = None if jump is None else _distance(jump)

    @property
    def chunks(self) -> int:
        """How many chunks the signal is over (at most ``window``)."""
        return len(self._values)

    @property
    def signal(self) -> float | None:
        """The mean of ``position_mean_m`` over the window (None before the first chunk that carries it)."""
        return sum(self._values) / len(self._values) if self._values else None

    @property
    def jump(self) -> float | None:
        """How far the newest chunk moved from its predecessor (``previous_m``; None: not compared)."""
        return self._jump

    @property
    def jumped(self) -> bool:
        """The newest chunk jumped past ``jump_above`` (never, without a jump check)."""
        limit = self.limits.jump_above
        return limit is not None and self._jump is not None and self._jump > limit

    @property
    def state(self) -> MonitorState:
        if self.jumped:
            return "hold"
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
        if self.jumped:
            assert self._jump is not None and self.limits.jump_above is not None
            jumped = "no finite distance" if self._jump == math.inf else _cm(self._jump)
            return (
                f"monitor: the chunk jumped {jumped} from the previous one (hold above {_cm(self.limits.jump_above)})"
            )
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


def _distance(value: float) -> float:
    """A figure as a distance: one that is negative or not a number is a broken comparison, not a small one."""
    value = float(value)
    return value if 0 <= value < math.inf else math.inf


def _cm(metres: float) -> str:
    return f"{metres * 100:.1f} cm"
