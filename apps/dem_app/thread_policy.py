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
import statistics
import time
from dataclasses import dataclass, field
from typing import Callable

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
    seconds: float = 0.0
    per: list = field(default_factory=list)     # s/step of each piece

    def add(self, steps: int, seconds: float) -> None:
        self.seconds += seconds
        self.per.append(seconds / max(1, steps))

    @property
    def pieces(self) -> int:
        return len(self.per)

    def per_step(self) -> float:
        """The median piece: a burst of another process in one piece does not decide (the pieces alternate, so
        a load that lasts weighs on both counts' pieces alike)."""
        return statistics.median(self.per) if self.per else float("inf")


PROBE_ORDER = (0, 1, 1, 0)      # pieces on (T threads, 1 thread): each count's pieces run in pairs
CLEAR_RATIO = 1.5              # a probe ends early once one count's step is this much faster (after 3 pieces each)
PROBE_MIN_STEPS = 3            # a probe piece covers at least this many steps (50k: a step is 6-12 ms)
CHECK_PIECES = 4               # a check alternates at most this many pieces: running count, other, running, other
SETTLE_ONE = 3                 # untimed steps on 1 thread after a switch from T (its caches warm over ~3 steps)


@dataclass
class ThreadGovernor:
    """Runs the step on ``threads`` threads while that is clearly faster than one thread, measured now and then.

    Warm-up: the first piece (compile / cache load) and then ``warm_s`` of steps on ``threads`` are not timed
    (a fresh team's first steps run several times slower than later ones). Probe (at the start, when nothing is
    known): the next steps alternate between ``threads`` and 1 thread (real steps of the run, none wasted) in
    pieces of about ``probe_piece_s`` and at least ``PROBE_MIN_STEPS`` steps, ``threads``, 1, 1, ``threads``,
    ..., until each count has ``probe_s`` of timing in at least three pieces (just three once one count is 1.5x
    faster); the decision takes the median, over pairs of neighbouring pieces on different counts, of their
    ratio (a burst of another process in one piece, or a load that changes over a second, does not decide), the
    figures reported are each count's median piece. Not timed: the first step after a switch to ``threads``
    (it waits ~15-30 % longer, wall clock only, for the sleeping worker to wake), the first ``SETTLE_ONE`` after
    a switch to 1 thread (10k: +13, +9, +5 % CPU, the data the other core held coming back), and a probe piece
    in which the neighbour lists were rebuilt (the engine says
    so: a serial rebuild costs ~8 steps at 10k, and landing in one count's pieces it decided the probe; the same
    count runs again instead). Only when rebuilds fall in most pieces do they count (they then weigh on both
    counts alike). ``threads`` wins only if its step is ``margin`` times faster than one thread's: a tie goes
    to one thread, which leaves a competing process its core. A run on ``threads`` leaves them only when one
    thread is faster (a band of hysteresis: within it the running count stays).

    After a decision the chosen count runs in pieces of ``watch_s``, doubling up to ``piece_s`` (of the probe's
    step: a step that slows is seen within that many steps), so the run's own steady step is judged within
    ~``watch_s`` (a probe's short pieces can flatter a count: a competitor the scheduler has not yet moved in).
    Later decisions are checks: probe pieces that alternate the running count R and the other count O (R, O, R, O;
    no run piece is used, so neither a piece picked for being slow nor one from before a pause decides), judged by
    the fastest piece of each count: a transient of the host (a peer vCPU taken for tens of ms) slows a piece, so
    one slowed piece cannot decide either way. (Nor did a switch flatter the steps after it: 10k with a busy
    competitor, the first three 2-thread steps after 30 on one thread took 4.4 / 3.1 / 4.0 ms (medians over 40
    switches), later ones 3.3-3.4; in calls of one step 2.9 / 3.0 / 3.2 against 3.1-3.2.) A check ends as soon as
    its next piece could only confirm the answer: after (R, O) if R stays (another R piece can only make R look
    faster), after (R, O, R) if R is left, else after ``CHECK_PIECES``; a piece that the end of a call cuts short is
    not timed (a piece of a few steps is the likeliest to miss the host's interruptions). Its cost: 2 to 4 pieces of
    ``probe_piece_s`` (at least ``PROBE_MIN_STEPS`` steps each), plus ``SETTLE_ONE`` untimed steps at each switch to
    1 thread and one at each switch to ``threads`` (a slowdown check at most 2 x 20 ms on each count and 7 untimed
    steps; 10k: ~90 ms). A check runs on ``threads`` when a run piece (its rebuilds taken off at the probe's
    estimate of their cost) is slower than the last 1-thread step measured, or ``slowdown`` times the first run
    piece after the decision (then a check that keeps the count makes the next such check wait 1 s, doubling to a
    minute); on 1 thread after ``retry_s``, doubling up to ``retry_max_s`` while the answer stays 1 thread (a
    2-thread choice that its first run piece sends back to 1 thread does not reset it). Every decision is logged
    with both figures and its reason; choosing one thread as a warning.

    >>> def run(g, cost, left):             # cost: seconds per step on each thread count, no rebuilds
    ...     plan = []
    ...     while left:
    ...         t, k = g.next_piece(left)
    ...         g.record(t, k, k * cost[t])
    ...         plan.append((t, k))
    ...         left -= k
    ...     return plan
    >>> g = ThreadGovernor(threads=2, bodies=10000)
    >>> plan = run(g, {1: 1e-3, 2: 0.6e-3}, 2000)
    >>> g.chosen, sum(k for t, k in plan if t == 1)     # 1 thread: 3 pieces + 2 x 3 settle steps (1.67x: early)
    (2, 79)
    >>> [k for t, k in plan[-4:]]                        # then run pieces of 0.1 s, doubling to 0.25 s
    [333, 416, 416, 388]
    >>> g = ThreadGovernor(threads=2, bodies=10000)
    >>> plan = run(g, {1: 1e-3, 2: 0.95e-3}, 2000)            # 5 % faster on two threads: not clearly
    >>> g.chosen, g.decisions[0]["reason"], plan[-1]
    (1, 'start', (1, 125))
    >>> ThreadGovernor(threads=2, bodies=300).next_piece(10)     # too small to share
    (1, 10)
    """
    threads: int
    bodies: int
    probe_s: float = 0.1
    probe_piece_s: float = 0.02
    margin: float = 1.1
    slowdown: float = 1.25
    warm_s: float = 0.05
    retry_s: float = 10.0
    retry_max_s: float = 300.0
    watch_s: float = 0.1
    piece_s: float = 0.25
    adaptive: bool = True
    clock: Callable[[], float] = field(default=time.monotonic, repr=False)   # seconds; a test's box passes its own
    chosen: int = 0
    decisions: list = field(default_factory=list)
    _phase: str = field(default="compile", init=False, repr=False)   # compile, warm, probe, check, run; fixed
    _reason: str = field(default="start", init=False, repr=False)
    _tally: dict = field(default_factory=dict, init=False, repr=False)
    _aside: list = field(default_factory=list, init=False, repr=False)   # probe pieces holding a rebuild
    _sequence: list = field(default_factory=list, init=False, repr=False)  # (threads, s/step) of timed pieces
    _with_rebuilds: bool = field(default=False, init=False, repr=False)
    _steps: dict = field(default_factory=dict, init=False, repr=False)  # steps of a probe piece, by count
    _pos: int = field(default=0, init=False, repr=False)
    _last: int = field(default=0, init=False, repr=False)              # thread count of the last piece
    _settling: bool = field(default=False, init=False, repr=False)
    _cut: bool = field(default=False, init=False, repr=False)          # a check piece cut short by a call's end
    _left: int = field(default=0, init=False, repr=False)              # steps of the call after the last piece
    _warm: float = field(default=0.0, init=False, repr=False)
    _one: float = field(default=0.0, init=False, repr=False)           # the last measured 1-thread s/step
    _ref: float = field(default=0.0, init=False, repr=False)           # s/step of the chosen count
    _steady: float = field(default=0.0, init=False, repr=False)        # the first run piece's s/step
    _try: int = field(default=0, init=False, repr=False)               # the count a check tries (O)
    _run_s: float = field(default=0.0, init=False, repr=False)         # length of the next run piece
    _rebuild: float = field(default=0.0, init=False, repr=False)       # extra seconds of a rebuild step
    _next_probe: float = field(default=float("inf"), init=False, repr=False)
    _quiet_until: float = field(default=0.0, init=False, repr=False)
    _gap: float = field(default=0.0, init=False, repr=False)
    _retry: float = field(default=0.0, init=False, repr=False)

    def __post_init__(self) -> None:
        self.threads = max(1, min(int(self.threads), self.bodies // MIN_BODIES_PER_THREAD or 1))
        self.chosen = self.threads
        self._retry = self.retry_s
        if not (self.adaptive and self.threads > 1):
            self._phase = "fixed"

    def next_piece(self, left: int) -> tuple[int, int]:
        """(threads, steps) of the next piece of a call that has ``left`` steps to go."""
        threads, steps = self._piece(left)
        self._left = left - steps
        return threads, steps

    def _piece(self, left: int) -> tuple[int, int]:
        if self._phase == "fixed":
            return self.chosen, left
        if self._phase == "compile":
            return self.threads, 1
        if self._phase == "warm":
            return self.threads, min(left, self._steps.get(self.threads, 2))
        if self._phase in ("probe", "check"):
            if self._phase == "probe":
                want = (self.threads, 1)[PROBE_ORDER[self._pos % 4]]
            else:                                                   # R, O, R, O
                want = self._try if self._pos % 2 else self.chosen
            self._settling = want != self._last
            planned = (SETTLE_ONE if want == 1 else 1) if self._settling else self._steps.get(want, 2)
            # a check piece that the end of a call cuts short (the call began before it) is not timed: the
            # fastest piece decides, and a piece of a few steps is the likeliest to miss the host's interruptions;
            # a call shorter than a piece is timed whole (else calls of a few steps would never finish a check)
            self._cut = self._phase == "check" and left < planned and self._left > 0
            return want, min(left, planned)
        return self.chosen, min(left, max(PROBE_MIN_STEPS, int(self._run_s / max(self._ref, 1e-6))))

    def record(self, threads: int, steps: int, seconds: float, rebuilds: int = 0) -> None:
        """Time of one piece and how many neighbour-list rebuilds it held; probes and watches for slowdowns."""
        self._last = threads
        if self._phase in ("fixed", "compile"):
            self._phase = "warm" if self._phase == "compile" else "fixed"
            return
        per = seconds / max(1, steps)
        if self._phase == "warm":
            self._warm += seconds
            self._steps = {self.threads: self._piece_steps(per), 1: self._piece_steps(per)}
            if self._warm >= self.warm_s:
                self._start("probe", "start")
        elif self._phase in ("probe", "check"):
            if self._settling or self._cut:
                self._settling = self._cut = False
                return
            if self._phase == "probe":
                self._probe_piece(threads, steps, seconds, rebuilds)
            else:
                self._check_piece(threads, steps, seconds, rebuilds)
        else:
            self._watch(steps, seconds, rebuilds)

    def _piece_steps(self, per: float) -> int:
        return max(PROBE_MIN_STEPS, min(4096, int(self.probe_piece_s / per))) if per > 0 else 2

    def _start(self, phase: str, reason: str, tried: int = 0) -> None:
        self._phase, self._reason, self._pos, self._try = phase, reason, 0, tried
        self._tally, self._aside, self._with_rebuilds, self._sequence = {}, [], False, []

    def _probe_piece(self, threads: int, steps: int, seconds: float, rebuilds: int) -> None:
        if rebuilds and not self._with_rebuilds:
            self._aside.append((threads, steps, seconds, rebuilds))     # the same count runs again
            clean = sum(t.pieces for t in self._tally.values())
            if len(self._aside) >= 4 and len(self._aside) > clean:        # rebuilds in most pieces
                self._with_rebuilds = True
                for t, k, s, _ in self._aside:
                    self._tally.setdefault(t, _Tally()).add(k, s)
                    self._sequence.append((t, s / max(1, k)))
                self._aside = []
            return
        self._tally.setdefault(threads, _Tally()).add(steps, seconds)
        self._sequence.append((threads, seconds / max(1, steps)))
        self._pos += 1
        self._steps[threads] = self._piece_steps(seconds / max(1, steps))
        par, one = self._tally.get(self.threads), self._tally.get(1)
        if not (par and one and min(par.pieces, one.pieces) >= 3):
            return
        ratio = self._paired_ratio()
        if min(par.seconds, one.seconds) >= self.probe_s or max(ratio, 1 / ratio) >= CLEAR_RATIO:
            self._decide(par.per_step(), one.per_step(), ratio, par.per, one.per)

    def _check_piece(self, threads: int, steps: int, seconds: float, rebuilds: int) -> None:
        """A piece of a check (its rebuilds taken off at the probe's estimate, alike on either count); decides on
        the fastest piece of each count once the next piece could only confirm the answer."""
        self._tally.setdefault(threads, _Tally()).add(steps, self._net(seconds, rebuilds))
        self._steps[threads] = self._piece_steps(seconds / max(1, steps))
        self._pos += 1
        par, one = self._tally.get(self.threads), self._tally.get(1)
        if not (par and one):
            return
        fast_par, fast_one = max(min(par.per), 1e-12), max(min(one.per), 1e-12)
        ratio = fast_par / fast_one
        stays = self._choice(ratio) == self.chosen
        next_is_running = self._pos % 2 == 0
        if next_is_running == stays or self._pos >= CHECK_PIECES:
            self._decide(fast_par, fast_one, ratio, par.per, one.per)

    def _choice(self, ratio: float) -> int:
        """The count a parallel / one-thread ratio picks. Hysteresis: to take ``threads`` (a probe, a retry) they
        must be ``margin`` times faster; to leave them (a slowdown check on ``threads``), one thread must be
        faster. Within the band the running count stays: a noisy host's one slow piece would otherwise flip a
        run that pays."""
        staying = self._phase == "check" and self._try == 1
        return self.threads if ratio < (1.0 if staying else 1.0 / self.margin) else 1

    def _net(self, seconds: float, rebuilds: int) -> float:
        """A piece's seconds without its rebuilds at the probe's estimate (which may take at most half of it)."""
        return max(0.5 * seconds, seconds - rebuilds * self._rebuild)

    def _paired_ratio(self) -> float:
        """Median over pairs of neighbouring pieces on different counts of parallel / one-thread s/step: the
        two pieces of a pair ran ~20 ms apart, so a load that changes over a second weighs on both."""
        ratios, i, seq = [], 0, self._sequence
        while i + 1 < len(seq):
            (ta, a), (tb, b) = seq[i], seq[i + 1]
            if ta == tb:
                i += 1
                continue
            ratios.append(a / b if ta > 1 else b / a)
            i += 2
        return statistics.median(ratios) if ratios else 1.0

    def _decide(self, par: float, one: float, ratio: float, par_pieces: list, one_pieces: list) -> None:
        before, kind = self.chosen, self._phase
        self.chosen = self._choice(ratio)
        self._one, self._ref, self._steady = one, (par if self.chosen > 1 else one), 0.0
        extra = [(s - k * (par if t > 1 else one)) / r for t, k, s, r in self._aside]
        if extra:
            self._rebuild = max(0.0, sum(extra) / len(extra))
        now = self.clock()
        confirmed = self._reason == "slowdown" and self.chosen == before
        self._gap = min(60.0, max(1.0, 2 * self._gap)) if confirmed else 0.0
        self._quiet_until = now + self._gap
        event = {"time": time.time(), "threads": self.threads, "ms_per_step_parallel": 1e3 * par,
                 "ms_per_step_one": 1e3 * one, "paired_ratio": ratio, "chosen": self.chosen, "reason": self._reason,
                 "kind": kind, "ms_pieces_parallel": [round(1e3 * x, 4) for x in par_pieces],
                 "ms_pieces_one": [round(1e3 * x, 4) for x in one_pieces],
                 "rebuild_pieces_not_timed": len(self._aside), "ms_rebuild": 1e3 * self._rebuild}
        self.decisions.append(event)
        self._phase, self._tally, self._aside, self._sequence, self._run_s = "run", {}, [], [], self.watch_s
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        if self.chosen == 1:
            self._next_probe = now + self._retry
            how = "slower than" if par >= one else f"not {self.margin:g}x faster than"
            log.warning("DEM step on %d threads took %.3g ms, %s on 1 thread (%.3g ms; %s %s; load average %.1f, "
                        "%s): running on 1 thread, trying %d again in %.0f s", self.threads, 1e3 * par, how,
                        1e3 * one, self._reason, kind, load, wait_policy(), self.threads, self._retry)
            self._retry = min(self.retry_max_s, 2 * self._retry)
        else:
            self._next_probe = float("inf")
            log.info("DEM step on %d threads: %.3g ms against %.3g ms on 1 thread (%.2fx; %s %s)", self.threads,
                     1e3 * par, 1e3 * one, one / par, self._reason, kind)

    def _watch(self, steps: int, seconds: float, rebuilds: int) -> None:
        now = self.clock()
        self._run_s = min(self.piece_s, 2 * self._run_s)
        if self.chosen == 1:
            if now >= self._next_probe:
                # the check times 1 thread too: the run's last pieces may be from before a pause (the bench's
                # other runs, a coupled app's other solver) in which the host's speed changed; a slow figure from
                # then let a retry take 2 threads slower than 1 (10k, loaded: 2 threads 8.4 against 10.5 ms/step
                # of the last round, the 1-thread rounds around it 4.1-5.6)
                self._start("check", "retry", self.threads)
            return
        judged = seconds >= self.probe_piece_s and steps >= PROBE_MIN_STEPS   # not e.g. a call of one step
        if not judged:
            return
        per = self._net(seconds, rebuilds) / max(1, steps)
        if not self._steady:
            self._steady = per
        if per > self._one or (per > self.slowdown * self._steady and now >= self._quiet_until):
            # the piece is only the trigger: picked for being slow, it overstates the step (a one-off burst would
            # send an idle box to one thread for 10 s); the check times both counts afresh
            self._start("check", "slowdown", 1)
        else:
            self._retry = self.retry_s          # the parallel step holds: a later fall-back retries soon again
