"""The wall time in which at least one app computes: the union of the apps' busy intervals within the
workflow's own timed windows (all on one host: the apps' perf_counter is the workflow's, CLOCK_MONOTONIC).

A workflow whose apps overlap their work (an FEM app forms its next product while the DEM detects) has
``fem_s + dem_s`` above its wall time; what is left of the wall outside this union is the coupling's own
cost (calls, transfers, the workflow's Python), the ``overhead_fraction`` that then means what it says.
Apps report intervals one step late at most and each app's come in order, so everything before the
earliest of the apps' latest reported ends is final and is folded into a number (memory stays bounded).
"""
from __future__ import annotations

import numpy as np

FOLD_EVERY = 512      # reports kept before the final part of them is folded


def covered(intervals: np.ndarray, windows: np.ndarray) -> float:
    """The length of (the union of ``intervals``) within (the union of disjoint increasing ``windows``),
    both (k, 2) [start, end] rows.

    >>> covered(np.array([[0.0, 2.0], [1.0, 3.0], [5.0, 6.0]]), np.array([[0.5, 5.5]]))
    3.0
    """
    if not len(intervals) or not len(windows):
        return 0.0
    iv = intervals[np.argsort(intervals[:, 0], kind="stable")]
    ends = np.maximum.accumulate(iv[:, 1])
    opens = np.r_[True, iv[1:, 0] > ends[:-1]]         # a merged interval starts where no earlier one reaches
    starts, stops = iv[opens, 0], ends[np.r_[opens[1:], True]]
    ws, we = windows[:, 0], windows[:, 1]
    before = np.r_[0.0, np.cumsum(we - ws)]

    def within(t: np.ndarray) -> np.ndarray:         # the windows' length before t
        i = np.maximum(np.searchsorted(ws, t, side="right") - 1, 0)
        return before[i] + np.clip(t - ws[i], 0.0, we[i] - ws[i])

    return float((within(stops) - within(starts)).sum())


class BusyTime:
    """The union of the apps' busy intervals inside the timed windows, in seconds.

    >>> b = BusyTime(["fem", "dem"])
    >>> b.window_start(0.0)
    >>> b.add("fem", np.array([[0.0, 2.0], [3.0, 4.0]])); b.add("dem", np.array([[1.0, 3.5]]))
    >>> b.window_stop(10.0)
    >>> b.seconds(10.0)
    4.0
    """

    def __init__(self, roles: list[str]) -> None:
        self.roles = set(roles)                # folding waits for a report of each
        self.folded = 0.0                      # final seconds (before every app's latest report)
        self._pending: list[np.ndarray] = []
        self._last_end: dict[str, float] = {}
        self._windows: list[list[float]] = []  # [start, end]; the open one ends at +inf
        self.reported: set[str] = set()
        self.dropped: dict[str, int] = {}      # intervals an app could not keep between two reports (BUSY_KEPT)

    def window_start(self, t: float) -> None:
        self._windows.append([t, np.inf])

    def window_stop(self, t: float) -> None:
        if self._windows and self._windows[-1][1] == np.inf:
            self._windows[-1][1] = t

    def add(self, role: str, intervals: np.ndarray, dropped: int = 0) -> None:
        """``role``'s intervals since its last report; ``dropped``: how many before them it could not keep (the
        union is then short by up to their length, so :attr:`complete` turns False for the rest of the run)."""
        iv = np.asarray(intervals, float).reshape(-1, 2)
        self.reported.add(role)
        if dropped:
            self.dropped[role] = self.dropped.get(role, 0) + int(dropped)
        if not len(iv):
            return
        self._pending.append(iv)
        self._last_end[role] = max(self._last_end.get(role, -np.inf), float(iv[:, 1].max()))
        if len(self._pending) > FOLD_EVERY and self.roles <= self.reported:
            self._fold(min(self._last_end.values()))

    @property
    def complete(self) -> bool:
        """Every role reported, and none dropped an interval."""
        return self.roles <= self.reported and not self.dropped

    def seconds(self, now: float) -> float:
        """Everything so far, the open window up to ``now``."""
        pending = np.concatenate(self._pending) if self._pending else np.zeros((0, 2))
        windows = np.array(self._windows, float).reshape(-1, 2)
        windows[:, 1] = np.minimum(windows[:, 1], now)
        return self.folded + covered(pending, windows)

    def _fold(self, horizon: float) -> None:
        pending = np.concatenate(self._pending)
        windows = np.array(self._windows, float).reshape(-1, 2)
        self.folded += covered(np.minimum(pending, horizon), np.minimum(windows, horizon))
        later = pending[pending[:, 1] > horizon]
        later[:, 0] = np.maximum(later[:, 0], horizon)
        self._pending = [later] if len(later) else []
        self._windows = [[max(s, horizon), e] for s, e in self._windows if e > horizon]
