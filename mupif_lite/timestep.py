"""TimeStep: the step number, its end time, its length and the target (final) time."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TimeStep:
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
