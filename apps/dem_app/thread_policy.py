"""Threads of the builtin DEM engine: the threading layer and its wait policy, the default thread count, and
a governor that measures whether the parallel step pays and runs one thread when it does not.

Layer: numba's ``omp`` (GNU libgomp) with ``OMP_WAIT_POLICY=PASSIVE`` and a short bounded spin
(``GOMP_SPINCOUNT=SPIN_COUNT``): a thread that waits at a barrier or between regions spins that many
iterations (a fraction of a millisecond), then sleeps. libgomp's default spins ~300000 iterations; on a core
shared with a busy process the spinner burns the time slice its descheduled peer needs — the 30x slowdown of
issue 15. Sleeping at once (spin 0) costs the idle box instead: a step has two regions, and waking a
sleeping thread in this VM takes ~0.15 ms, so a 10k-sphere step on 2 threads took 0.91-1.56 ms with spin 0
against 0.62-0.64 ms spinning (one-thread step 1.2 ms). Measured `bench dem --threads 1,2 --n 10000 50000
--load`, idle box: spin 3000 / 10000 / 30000 / 300000 gave speedups 1.74 / 1.92 / 1.86 / 1.82 (10k) and
2.37 / 2.26 / 1.97 / 2.23 (50k); with one busy process, 2 threads forced (no governor) 1.17 / 1.45 / 2.32 /
1.94 x the one-thread time at 10k — bounded, and the governor (below) takes one thread then. These are
defaults only: a NUMBA_THREADING_LAYER, OMP_WAIT_POLICY or GOMP_SPINCOUNT the user set wins (a user's
OMP_WAIT_POLICY also keeps libgomp's own spin for it). They take effect if set before the first parallel
call loads libgomp, which importing this module (the engine does) ensures.

Because a multi-threaded engine's sums follow a chunking that does not depend on how many threads run it
(parallel_step.py), its run is bit-identical on any number of threads, so the governor may switch counts
mid-run freely.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field

import numba

log = logging.getLogger("apps.dem_app.threads")

MIN_BODIES_PER_THREAD = 512    # below two chunks a thread has nothing to do: such scenes run on one thread


SPIN_COUNT = 10000             # libgomp spin iterations before a waiting thread sleeps (see the module docstring)


def _configure_layer() -> None:
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        os.environ.setdefault("GOMP_SPINCOUNT", str(SPIN_COUNT))
    os.environ.setdefault("KMP_BLOCKTIME", "0")       # the same for an Intel OpenMP runtime, if that is the one
    if not os.environ.get("NUMBA_THREADING_LAYER"):
        numba.config.THREADING_LAYER = "omp"


_configure_layer()


def available_cores() -> int:
    """The cores this process may run on (its affinity mask), as numba can use them."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, numba.config.NUMBA_NUM_THREADS))


def resolve_threads(requested: int | None) -> int:
    """``requested`` (None or 0: every available core), capped at numba's thread pool."""
    if requested is None or int(requested) == 0:
        return available_cores()
    if int(requested) < 0:
        raise ValueError(f"threads: must be >= 0 (0 = every available core), got {requested}")
    top = numba.config.NUMBA_NUM_THREADS
    if int(requested) > top:
        log.warning("threads: %d asked, numba's pool has %d (NUMBA_NUM_THREADS); using %d", requested, top, top)
    return min(int(requested), top)


def wait_policy() -> str:
    """The threading layer in use (after the first parallel call) and the wait policy it was given."""
    try:
        layer = numba.threading_layer()
    except ValueError:                      # no parallel region has run yet
        layer = f"{numba.config.THREADING_LAYER} (not yet loaded)"
    return (f"layer {layer}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
            f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}")


@dataclass
class _Tally:
    steps: int = 0
    seconds: float = 0.0

    def per_step(self) -> float:
        return self.seconds / self.steps if self.steps else float("inf")


@dataclass
class ThreadGovernor:
    """Runs the step on ``threads`` threads while that is faster than one thread, measured now and then.

    Probe: the next steps alternate between ``threads`` and 1 thread (real steps of the run, none wasted, in
    pieces of 8 steps, doubled while a piece is shorter than ``probe_s`` / 2) until each count has ``probe_s``
    of timing; the faster count wins. A chosen count runs in pieces of about ``piece_s``. It probes at the start, when a
    piece's time per step exceeds ``slowdown`` times the probe's figure for the chosen count, and, while
    on one thread, again after ``retry_s`` (doubling up to ``retry_max_s``: the load may have gone).
    A parallel step slower than one thread is logged as a warning with both figures.

    >>> def run(g, cost, left):             # cost: seconds per step on each thread count
    ...     plan = []
    ...     while left:
    ...         t, k = g.next_piece(left)
    ...         g.record(t, k, k * cost[t])
    ...         plan.append((t, k))
    ...         left -= k
    ...     return plan
    >>> g = ThreadGovernor(threads=2, bodies=10000)
    >>> run(g, {1: 1e-3, 2: 0.5e-3}, 200)  # the first piece (compile / cache load) is not timed
    [(2, 1), (2, 8), (1, 16), (1, 16), (2, 16), (2, 32), (2, 111)]
    >>> g.chosen, run(ThreadGovernor(threads=2, bodies=10000), {1: 1e-3, 2: 3e-3}, 200)[-1]
    (2, (1, 167))
    >>> ThreadGovernor(threads=2, bodies=300).next_piece(10)     # too small to share
    (1, 10)
    """
    threads: int
    bodies: int
    probe_s: float = 0.02
    slowdown: float = 1.6
    retry_s: float = 10.0
    retry_max_s: float = 300.0
    piece_s: float = 1.0
    adaptive: bool = True
    chosen: int = 0
    decisions: list = field(default_factory=list)
    _tally: dict = field(default_factory=dict)
    _probe_steps: int = 8
    _probe_pos: int = 0
    _probing: bool = True
    _warm: bool = False
    _ref: float = 0.0
    _next_probe: float = float("inf")
    _retry: float = 0.0

    def __post_init__(self) -> None:
        self.threads = max(1, min(int(self.threads), self.bodies // MIN_BODIES_PER_THREAD or 1))
        self.chosen = self.threads
        self._retry = self.retry_s
        self._probing = self.adaptive and self.threads > 1
        self._warm = self.threads == 1

    def next_piece(self, left: int) -> tuple[int, int]:
        """(threads, steps) of the next piece of a call that has ``left`` steps to go."""
        if not self._warm:
            return self.threads, 1
        if self._probing:
            order = (self.threads, 1, 1, self.threads)
            return order[self._probe_pos % 4], min(left, self._probe_steps)
        if self.adaptive and self.threads > 1 and self._ref > 0:
            return self.chosen, min(left, max(self._probe_steps, int(self.piece_s / self._ref)))
        return self.chosen, left

    def record(self, threads: int, steps: int, seconds: float) -> None:
        """Time of one piece; ends a probe once both counts have ``probe_s``, watches for slowdowns."""
        if not self._warm:
            self._warm = True               # the first piece holds the compile / cache load
            return
        if self._probing:
            self._probe_pos += 1
            t = self._tally.setdefault(threads, _Tally())
            t.steps += steps
            t.seconds += seconds
            par, one = self._tally.get(self.threads), self._tally.get(1)
            if par and one and min(par.seconds, one.seconds) >= self.probe_s:
                self._decide(par.per_step(), one.per_step())
            elif seconds < 0.5 * self.probe_s:
                self._probe_steps = min(4096, 2 * self._probe_steps)
            return
        if not self.adaptive or self.threads == 1:
            return
        per = seconds / max(1, steps)
        if (seconds >= self.probe_s and per > self.slowdown * self._ref) or time.monotonic() >= self._next_probe:
            self._probing = True
            self._probe_pos = 0
            self._tally = {}

    def _decide(self, par: float, one: float) -> None:
        self._probing = False
        self._tally = {}
        self.chosen = self.threads if par < one else 1
        self._ref = min(par, one)
        event = {"time": time.time(), "threads": self.threads, "ms_per_step_parallel": 1e3 * par,
                 "ms_per_step_one": 1e3 * one, "chosen": self.chosen}
        self.decisions.append(event)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        if self.chosen == 1:
            self._next_probe = time.monotonic() + self._retry
            log.warning("DEM step on %d threads took %.3g ms, slower than on 1 thread (%.3g ms; load average %.1f, "
                        "%s): running on 1 thread, probing again in %.0f s", self.threads, 1e3 * par, 1e3 * one,
                        load, wait_policy(), self._retry)
            self._retry = min(self.retry_max_s, 2 * self._retry)
        else:
            self._next_probe = float("inf")
            self._retry = self.retry_s
            log.info("DEM step on %d threads: %.3g ms against %.3g ms on 1 thread (%.2fx)", self.threads, 1e3 * par,
                     1e3 * one, one / par)
