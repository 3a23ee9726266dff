"""TimeStep: the step number, its end time, its length and the target (final) time."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TimeStep:
    """Step ``number`` ends at ``time`` after ``dt``; ``targetTime`` is the end of the whole analysis.

    >>> ts = TimeStep(1, 0.5, 0.5, targetTime=2.0)
    >>> ts.start_time
    0.0
    >>> ts.next()
    TimeStep(number=2, time=1.0, dt=0.5, targetTime=2.0)
    >>> ts.next(dt=0.25).time
    0.75
    """

    number: int
    time: float
    dt: float
    targetTime: float = float("inf")

    @property
    def start_time(self) -> float:
        return self.time - self.dt

    def next(self, dt: float | None = None) -> "TimeStep":
        dt = self.dt if dt is None else dt
        return TimeStep(self.number + 1, self.time + dt, dt, self.targetTime)
