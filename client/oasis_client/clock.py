"""When a control loop's ticks are: :class:`Pacer` in real time, :class:`SimulatedClock` in a simulation's own time."""

from __future__ import annotations

import time
from typing import Protocol

SPIN_S = 0.001  # the last stretch before a deadline is spun, not slept: sleep overshoots by up to a millisecond


class Clock(Protocol):
    """When the ticks are: :class:`Pacer` in real time, :class:`SimulatedClock` in a simulation's own time."""

    simulated: bool
    late: int  # stalls that re-anchored the schedule

    def wait(self) -> float: ...


class SimulatedClock:
    """A simulation's own time at ``hz``: tick ``k`` is at ``k / hz``, returned at once (no sleeping)."""

    simulated = True

    def __init__(self, hz: float) -> None:
        if hz <= 0:
            raise ValueError(f"simulated clock: hz must be positive, got {hz}")
        self.hz = float(hz)
        self.late = 0
        self._ticks = 0

    def now(self) -> float:
        """The time of the tick being run (the robot's observation clock in a simulated episode)."""
        return max(self._ticks - 1, 0) / self.hz

    def wait(self) -> float:
        self._ticks += 1
        return self.now()


class Pacer:
    """Absolute-deadline pacing at ``hz``: a tick up to two periods late is caught up (the next one fires at once,
    so the average rate holds through a hiccup); a longer stall re-anchors the schedule instead of bursting."""

    simulated = False

    def __init__(self, hz: float, spin_s: float = SPIN_S) -> None:
        if hz <= 0:
            raise ValueError(f"pacer: hz must be positive, got {hz}")
        self.period = 1.0 / hz
        self.spin_s = spin_s
        self.late = 0  # stalls that re-anchored the schedule (their slots were skipped)
        self._deadline: float | None = None

    def wait(self) -> float:
        """Wait for the next deadline (the first returns at once); returns the clock at the tick."""
        if self._deadline is None:
            now = time.monotonic()
            self._deadline = now + self.period
            return now
        remaining = self._deadline - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < self._deadline:
            pass
        now = time.monotonic()
        self._deadline += self.period
        if now > self._deadline + self.period:
            # Catching up more than one slot would fire a burst of ticks back to back: skip them instead.
            self.late += 1
            self._deadline = now + self.period
        return now
