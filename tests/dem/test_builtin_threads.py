"""The builtin engine on several threads: results bit-identical for a given thread count and for every
count of a chunked (multi-threaded) engine (its sums follow a chunking fixed by the sphere count,
parallel_step.py), equal to round-off between the one-chunk (single-thread) and the chunked engine, and
the thread governor's fallback when the parallel step is slower."""
from __future__ import annotations

import logging

import numba
import numpy as np
import pytest

from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.packing import deposition_scene
from apps.dem_app.parallel_step import chunk_count, chunk_size
from apps.dem_app.thread_policy import SETTLE_ONE, ThreadGovernor

N = 3000          # 8 chunks of 375: several per thread, pairs across chunk and thread boundaries
WARM = 4000       # the cloud has landed in part: sphere, wall contacts and rebuilds (checked below)
ONE_WARM = 1000   # the one-chunk engine's determinism run: falling, rebuilding (checked below)
DET = 600         # the 2-thread determinism runs from the landed state: ~12 rebuilds (checked below)

needs_two = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba has one thread here")


def _run(threads: int, steps: int = WARM) -> BuiltinBackend:
    scene, _ = deposition_scene(N, seed=3)
    b = BuiltinBackend(scene)
    b.governor = ThreadGovernor(threads, N, adaptive=False)
    b.track_energy(True)
    b.step(steps)
    return b


def _state(b: BuiltinBackend) -> list[np.ndarray]:
    return [b.pos, b.vel, b.angvel, b.force, b.torque, b.pf, b.wfs, b.energy]


@pytest.fixture(scope="module")
def warm_runs() -> dict:
    """The chunked 2-thread engine after WARM steps (``"warm"``, the landed workload), and two independent runs on
    each count that the determinism test compares: 2 threads DET steps on from ``warm`` (each its own engine and
    thread team), the one-chunk engine ONE_WARM steps from the start (still falling, already rebuilding and in
    contact). Later tests start engines of their own from ``warm``'s snapshot and leave these untouched."""
    warm = _run(2)
    twos = []
    for _ in range(2):
        e = _from(warm, 2)
        e.step(DET)
        twos.append(e)
    return {"warm": warm, 2: tuple(twos), 1: (_run(1, ONE_WARM), _run(1, ONE_WARM))}


def _from(b: BuiltinBackend, threads: int) -> BuiltinBackend:
    """A fresh engine on ``threads`` restored from ``b``'s state."""
    e = BuiltinBackend(deposition_scene(N, seed=3)[0])
    e.governor = ThreadGovernor(threads, N, adaptive=False)
    e.track_energy(True)
    e.restore(b.snapshot())
    return e


@needs_two
def test_bit_identical_for_a_count_and_across_counts_of_a_chunked_engine(warm_runs):
    warm, (two, two_again), (one, one_again) = warm_runs["warm"], warm_runs[2], warm_runs[1]
    c = warm.contact_counts()
    cs = chunk_size(N)
    touching = warm.pij[warm.pij[:, 2] != 0]
    crossing = np.count_nonzero(touching[:, 0] // cs != touching[:, 1] // cs)
    # a real workload: 2727 sphere and 394 wall contacts, ~530 of them across chunks, 79 rebuilds
    assert c["sphere_sphere"] > 1500 and c["sphere_wall"] > 200 and crossing > 300 and warm.counters[1] > 40
    assert two.counters[1] - warm.counters[1] >= 5
    ones = one.contact_counts()             # ONE_WARM steps: measured 7 rebuilds, 52 sphere and 78 wall contacts
    assert one.counters[1] >= 5 and ones["sphere_sphere"] > 20 and ones["sphere_wall"] > 20
    assert chunk_count(N, cs) >= 4 and two.flags[7] == cs and one.flags[7] == N
    for a, b in ((two, two_again), (one, one_again)):
        for x, y in zip(_state(a), _state(b)):
            assert np.array_equal(x, y)      # measured difference 0: nothing in a step depends on timing


@needs_two
def test_chunked_on_one_thread_equals_chunked_on_two_bit_for_bit():
    """What the governor does (pieces on 1 and 2 threads of an engine configured for 2) changes nothing."""
    ref = _run(2, 600)
    scene, _ = deposition_scene(N, seed=3)
    b = BuiltinBackend(scene)
    b.governor = ThreadGovernor(2, N, adaptive=False)
    b.track_energy(True)
    b.step(1)
    for t, k in [(1, 99), (2, 100), (1, 100), (1, 100), (2, 100), (1, 100)]:
        b._run(k, t)
    assert b.iteration == 600
    for x, y in zip(_state(ref), _state(b)):
        assert np.array_equal(x, y)


def test_chunked_on_one_thread_equals_two_with_forces_added_between_the_regions(warm_runs):
    """Ties (like bonds and facets) add to the forces between regions A and B, before T threads gather the cross
    pairs: one thread then gathers them as well (no direct add in A), so switching counts still changes nothing.
    Fails when one thread adds the cross pairs in A here (the soil-tire resume differed bit-wise that way)."""
    def tied() -> BuiltinBackend:
        b = _from(warm_runs["warm"], 2)               # landed: spheres in contact across chunks
        ids = np.arange(0, N, 3)
        b.set_ties(ids, np.full(len(ids), 1e3))
        b.set_tie_targets(ids, b.positions()[ids] + 1e-3)     # tie forces of the order of the contact forces
        return b
    ref, b = tied(), tied()
    ref.step(300)
    for t, k in [(1, 50), (2, 50), (1, 100), (2, 50), (1, 50)]:
        b._run(k, t)
    assert b.iteration == ref.iteration
    for x, y in zip(_state(ref), _state(b)):
        assert np.array_equal(x, y)


@needs_two
def test_a_governed_run_equals_a_forced_one_bit_for_bit():
    """The governor on the real engine (short probe: it switches counts on this box's timings, whatever they are,
    and is told of the rebuilds) gives the forced 2-thread run's state bit for bit."""
    ref = _run(2, 800)
    scene, _ = deposition_scene(N, seed=3)
    b = BuiltinBackend(scene)
    b.governor = ThreadGovernor(2, N, probe_s=0.005, probe_piece_s=0.002, warm_s=0.002)
    b.track_energy(True)
    for _ in range(8):
        b.step(100)
    assert b.governor.decisions and {d["reason"] for d in b.governor.decisions} <= {"start", "slowdown", "retry"}
    assert b.counters[1] >= 3                      # rebuilds happened (4 in these 800 steps)
    for x, y in zip(_state(ref), _state(b)):
        assert np.array_equal(x, y)


@needs_two
def test_one_chunk_and_chunked_engines_agree_to_round_off(warm_runs):
    """Same state, 20 steps by the one-chunk (1 thread) and the chunked (2 threads) engine: only the order of
    the force sums differs. Measured: forces 4.1e-17 of the largest, positions identical."""
    b = _from(warm_runs["warm"], 1)
    snap = b.snapshot()
    out = {}
    for t in (1, 2):
        b.governor = ThreadGovernor(t, N, adaptive=False)
        b.restore(snap)
        b.step(20)
        out[t] = (b.pos.copy(), b.force.copy())
    assert b.flags[7] == chunk_size(N)
    dpos = np.abs(out[1][0] - out[2][0]).max()
    dforce = np.abs(out[1][1] - out[2][1]).max() / np.abs(out[1][1]).max()
    assert 0 < dforce < 4e-16                               # 10x the measured 4.1e-17
    assert dpos <= 2 * np.spacing(np.abs(out[1][0]).max())  # measured 0; at most 2 ulps of a coordinate


def test_snapshot_restore_replays_bit_for_bit():
    b = _run(1, 300)
    snap = b.snapshot()
    b.step(200)
    first = [x.copy() for x in _state(b)]
    b.restore(snap)
    b.step(200)
    for x, y in zip(first, _state(b)):
        assert np.array_equal(x, y)


def _simulate(g: ThreadGovernor, cost: dict, steps: int) -> list:
    plan = []
    while steps:
        t, k = g.next_piece(steps)
        g.record(t, k, k * cost[t])
        plan.append(t)
        steps -= k
    return plan


def test_governor_drops_to_one_thread_and_says_so(caplog):
    g = ThreadGovernor(2, 10000)
    with caplog.at_level(logging.WARNING, logger="apps.dem_app.threads"):
        plan = _simulate(g, {1: 1e-3, 2: 30e-3}, 400)          # the 30x: parallel much slower
    assert g.chosen == 1 and plan[-1] == 1
    assert "slower than on 1 thread" in caplog.text and "running on 1 thread" in caplog.text
    assert g.decisions[0]["ms_per_step_parallel"] == pytest.approx(30.0)


def test_governor_keeps_threads_that_pay_and_reprobes_on_slowdown():
    g = ThreadGovernor(2, 10000)
    _simulate(g, {1: 1e-3, 2: 0.55e-3}, 1000)
    assert g.chosen == 2 and len(g.decisions) == 1
    _simulate(g, {1: 1e-3, 2: 5e-3}, 2000)                    # a competing process appears
    assert len(g.decisions) == 2 and g.chosen == 1


class _Box:
    """A synthetic machine for the governor: seconds per step by thread count (``cost``, changeable), a
    neighbour-list rebuild every ``every`` steps from step ``first`` costing ``rebuild`` s more on any count (it
    is serial), the first
    step after a switch of count ``switch`` s more, and the first ``cold`` steps on the parallel count ten times
    its cost (a fresh thread team), from ``change`` (box second, cost; or a list of them) on its new cost, and
    a transient of the host in each of ``spells`` (box second, threads, pieces, s/step): from that second the
    next ``pieces`` pieces on ``threads`` run at that s/step instead. ``call`` is one ``engine.step(steps)``; ``restore`` rewinds the step counter
    as the bench does between rounds (so the rebuilds fall on the same steps again)."""

    def __init__(self, cost: dict, every: int = 0, rebuild: float = 0.0, switch: float = 0.0, cold: int = 0,
                 first: int = 0, burst: tuple = (-1, 0.0), change: tuple = (float("inf"), None),
                 spells: tuple = ()):
        self.cost, self.every, self.rebuild, self.switch, self.cold = dict(cost), every, rebuild, switch, cold
        self.first, self.burst = first, burst          # burst: (step, seconds) another process takes then
        self.changes = [c for c in ([change] if isinstance(change, tuple) else change) if c[1] is not None]
        self.spells = [list(sp) for sp in spells]
        self.step, self.last, self.parallel_steps, self.now = 0, None, 0, 0.0
        self.pieces = []                               # (threads, steps, box second at its start) of every piece

    def clock(self) -> float:
        """The box's own seconds, for a governor made with ``clock=box.clock``."""
        return self.now

    def restore(self) -> None:
        self.step = 0

    def call(self, g: ThreadGovernor, steps: int) -> float:
        spent = 0.0
        while steps:
            t, k = g.next_piece(steps)
            while self.changes and self.now >= self.changes[0][0]:
                self.cost = dict(self.changes.pop(0)[1])
            self.pieces.append((t, k, self.now))
            first, self.step = self.step, self.step + k
            rebuilds = 0                           # steps first, first + every, ... (0-based) rebuild
            if self.every:
                rebuilds = (self.step - 1 - self.first) // self.every - (first - 1 - self.first) // self.every
            per = self.cost[t]
            spell = next((sp for sp in self.spells if sp[0] <= self.now and sp[1] == t and sp[2] > 0), None)
            if spell:
                per, spell[2] = spell[3], spell[2] - 1
            seconds = k * per + rebuilds * self.rebuild + (self.switch if self.last not in (None, t) else 0.0)
            seconds += self.burst[1] if first <= self.burst[0] < self.step else 0.0
            if t > 1:
                cold = max(0, min(k, self.cold - self.parallel_steps))
                seconds += 9 * cold * self.cost[t]
                self.parallel_steps += k
            self.last = t
            self.now += seconds
            g.record(t, k, seconds, rebuilds)
            spent += seconds
            steps -= k
        return spent


def _bench_rounds(g: ThreadGovernor, box: _Box, rounds: int = 5, steps: int = 300) -> list[float]:
    """The bench's governed rounds: from the same snapshot each time, one untimed step, then steps - 1 timed."""
    out = []
    for _ in range(rounds):
        box.restore()
        box.call(g, 1)
        out.append(box.call(g, steps - 1) / (steps - 1))
    return out


def test_a_rebuild_or_a_switch_in_the_one_thread_pieces_does_not_decide_the_probe():
    """The failing pattern of the loaded bench (10k, one busy process): 2 threads 2.1 ms/step, 1 thread 1.60,
    a serial rebuild of 12 ms at step 22 of the snapshot and every 79 steps after, and the first step after a
    switch 0.3 ms slower. The old probe (8-step pieces, 20 ms per count) had the rebuild in its 1-thread pieces
    (steps 9-24), read 2.12 against 2.37 ms (the bench: 2.122 against 2.128) and kept 2 threads, 1.28x the 1-thread
    time (the bench: 1.556x). The rebuild piece is set aside, the switch steps not timed, and 2 threads must be
    1.1x faster to win: one thread, within the bench's 1.1 of the forced 1-thread rounds. (Step 22 now falls in
    the warm-up; the same box with the rebuilds moved into the first timed 1-thread piece checks the set-aside.)"""
    for first in (22, None):
        box = _Box({1: 1.60e-3, 2: 2.1e-3}, every=79, first=22, rebuild=12e-3, switch=0.3e-3)
        if first is None:                            # the middle of the first timed 1-thread piece of the last run
            (_, k, _), at = next((p, sum(q[1] for q in pieces[:i])) for i, p in enumerate(pieces)
                                 if p[0] == 1 and pieces[i - 1][0] == 1)
            first = at + k // 2
            box.first = first
        g = ThreadGovernor(2, 10000)
        governed = _bench_rounds(g, box)
        pieces = box.pieces
        forced = _bench_rounds(ThreadGovernor(1, 10000), _Box({1: 1.60e-3}, every=79, first=first, rebuild=12e-3))
        d = g.decisions[0]
        assert g.chosen == 1 and len(g.decisions) == 1 and d["reason"] == "start"
        assert d["ms_per_step_one"] == pytest.approx(1.60) and d["ms_per_step_parallel"] == pytest.approx(2.1)
        assert sorted(governed)[2] / sorted(forced)[2] < 1.03           # median of the rounds; measured 1.000
    assert d["rebuild_pieces_not_timed"] >= 1
    assert d["ms_rebuild"] == pytest.approx(12.0, rel=0.1)       # the set-aside piece's excess over its count's step


def test_a_tie_goes_to_one_thread(caplog):
    g = ThreadGovernor(2, 10000)
    with caplog.at_level(logging.WARNING, logger="apps.dem_app.threads"):
        _Box({1: 1e-3, 2: 0.95e-3}).call(g, 2000)
    assert g.chosen == 1 and "not 1.1x faster than on 1 thread" in caplog.text


def test_idle_box_chooses_threads_quickly_despite_a_cold_team_and_rebuilds():
    """Idle 10k: 0.65 against 1.2 ms/step, rebuilds of 8 ms every 80 steps, the team's first 6 steps 10x slow.
    The warm-up keeps the cold steps out of the probe; the decision comes within 0.25 s of stepping (measured
    0.14 s: warm-up 0.05, three pieces of each count as 1.85x ends the probe early, a piece holding a rebuild),
    and the rebuilds in the long pieces after it (+0.1 ms/step) trigger no second probe."""
    g = ThreadGovernor(2, 10000)
    box = _Box({1: 1.2e-3, 2: 0.65e-3}, every=80, rebuild=8e-3, cold=6)
    spent = 0.0
    while not g.decisions:
        spent += box.call(g, 10)
    assert g.chosen == 2 and g.decisions[0]["ms_per_step_parallel"] == pytest.approx(0.65, rel=0.01)
    assert spent < 0.25
    spent += box.call(g, 20000 - box.step)
    forced = _Box({2: 0.65e-3}, every=80, rebuild=8e-3, cold=6).call(ThreadGovernor(2, 10000, adaptive=False), 20000)
    assert len(g.decisions) == 1 and spent / forced < 1.03           # measured 1.001


def test_reprobes_when_the_parallel_step_slows_by_a_third():
    """The failing bench's governed 2-thread rounds ran 1.17-1.33x their probe figure and never re-probed (the
    trigger was 1.6x). At 1.33x the step is re-probed (here 2 threads still win and the next such probe waits);
    a competing process that makes 2 threads slower than 1 thread moves the run to 1 thread."""
    g = ThreadGovernor(2, 10000)
    box = _Box({1: 1.2e-3, 2: 0.65e-3})
    box.call(g, 2000)
    box.cost = {1: 1.2e-3, 2: 1.33 * 0.65e-3}
    box.call(g, 5000)
    assert [d["reason"] for d in g.decisions] == ["start", "slowdown"] and g.chosen == 2
    g = ThreadGovernor(2, 10000)
    box = _Box({1: 1.2e-3, 2: 0.65e-3})
    box.call(g, 2000)
    box.cost = {1: 1.4e-3, 2: 1.5e-3}                  # 2.3x its first piece, and slower than 1 thread
    box.call(g, 3000)
    assert g.decisions[-1]["reason"] == "slowdown" and g.chosen == 1


def test_a_burst_in_one_probe_piece_does_not_decide():
    """Another process takes 60 ms in one of the 1-thread pieces (2 threads 1.2, 1 thread 1.0 ms/step): the
    time-weighted 1-thread figure would read ~1.5 ms and pick 2 threads; the median piece does not."""
    g = ThreadGovernor(2, 10000)
    _Box({1: 1.0e-3, 2: 1.2e-3}, burst=(70, 60e-3)).call(g, 2000)
    d = g.decisions[0]
    assert max(d["ms_pieces_one"]) > 3.0                      # the burst fell into a 1-thread piece
    assert g.chosen == 1 and d["ms_per_step_one"] == pytest.approx(1.0)


def test_rebuilds_in_most_probe_pieces_count_for_both():
    """A rebuild every 5 steps: no piece is free of one, so they are timed (they weigh on both counts alike)
    rather than set aside for ever."""
    g = ThreadGovernor(2, 10000)
    _Box({1: 1.2e-3, 2: 0.65e-3}, every=5, rebuild=2e-3).call(g, 3000)
    assert g.chosen == 2 and len(g.decisions) == 1


def _steps_on(box: _Box, threads: int, since: int = 0) -> int:
    return sum(k for t, k, _ in box.pieces[since:] if t == threads)


def test_a_retry_on_one_thread_times_only_the_parallel_pieces_and_falls_back_at_once():
    """Loaded (2 threads 2.4, 1 thread 1.6 ms/step): the retry after 10 s knows the steady 1-thread step from the
    run and times only 2-thread pieces; the first is slower, so it falls back at once. Known answer: the settle
    step and one 20 ms piece of 8 steps on 2 threads (the full probe it replaces ran >= 0.1 s, 42+ steps, on each
    count), one 1-thread piece timed afresh (a real piece of the run, which is on one thread), and the next retry
    20 s later."""
    box = _Box({1: 1.6e-3, 2: 2.4e-3})
    g = ThreadGovernor(2, 10000, clock=box.clock)
    box.call(g, 2000)
    assert g.chosen == 1 and [d["reason"] for d in g.decisions] == ["start"]
    since = len(box.pieces)
    box.call(g, int(12.0 / 1.6e-3))                            # crosses the retry at 10 s
    d = g.decisions[-1]
    assert [x["reason"] for x in g.decisions] == ["start", "retry"] and d["kind"] == "check" and g.chosen == 1
    assert d["ms_pieces_parallel"] == [pytest.approx(2.4)] and d["ms_pieces_one"] == [pytest.approx(1.6)]
    assert _steps_on(box, 2, since) == 1 + 8
    box.call(g, int(15.0 / 1.6e-3))                            # 27 s: the next retry waits 20 s
    assert len(g.decisions) == 2
    box.call(g, int(8.0 / 1.6e-3))
    assert [x["reason"] for x in g.decisions] == ["start", "retry", "retry"]


def test_a_retry_after_a_pause_times_one_thread_afresh():
    """The loaded bench at 10k (16:34 today): the governed engine ran its 1-thread rounds at 10.5 ms/step in a slow
    second of the host; 3 s of other runs later (the engine paused) one thread takes 4.5 and two 8.4. The retry
    at 10 s compared its 2-thread piece with the 1-thread run's last pieces (10.5, from before the pause), took 2
    threads, and ran the next rounds on them, 1.9x the 1-thread time. Its 1-thread figure is now timed in the
    check's first piece (4.5): it stays on one thread."""
    box = _Box({1: 10.5e-3, 2: 12.0e-3})
    g = ThreadGovernor(2, 10000, clock=box.clock)
    while box.now < 9.4:
        box.call(g, 50)
    assert [(d["reason"], d["chosen"]) for d in g.decisions] == [("start", 1)]
    box.now += 3.0                                   # the other runs of a bench round: the engine pauses
    box.cost = {1: 4.5e-3, 2: 8.4e-3}
    rounds = _bench_rounds(g, box, rounds=2)
    d = g.decisions[-1]
    assert [(x["reason"], x["chosen"]) for x in g.decisions] == [("start", 1), ("retry", 1)]
    assert d["ms_pieces_one"] == [pytest.approx(4.5)] and d["ms_pieces_parallel"] == [pytest.approx(8.4)]
    assert max(rounds) / 4.5e-3 < 1.1


def test_a_retry_takes_the_threads_back_once_the_load_has_gone():
    """The competitor leaves at 5 s (1 thread 1.6 -> 1.2, 2 threads 2.4 -> 0.65 ms/step): the retry times 1
    thread afresh (1.2, not the probe's 1.6), then 2 threads, 1.85x faster, then 1 thread again (one fast
    2-thread piece alone does not take them), and takes 2 threads, which then hold."""
    box = _Box({1: 1.6e-3, 2: 2.4e-3}, change=(5.0, {1: 1.2e-3, 2: 0.65e-3}))
    g = ThreadGovernor(2, 10000, clock=box.clock)
    box.call(g, int(12.0 / 1.2e-3))
    d = g.decisions[-1]
    assert [x["reason"] for x in g.decisions] == ["start", "retry"] and g.chosen == 2
    assert d["ms_pieces_one"] == [pytest.approx(1.2)] * 2 and d["ms_pieces_parallel"] == [pytest.approx(0.65)]
    box.call(g, int(20.0 / 0.65e-3))
    assert len(g.decisions) == 2 and g.chosen == 2


def test_a_retried_choice_its_first_run_piece_sends_back_keeps_the_retry_interval_doubling():
    """Loaded (2 threads 2.4, 1 thread 1.6 ms/step), but at 10 s and at 30 s the next two pieces on 2 threads run
    at 0.65 (the competitor descheduled for a moment): the retry at 10 s times them (after its 1-step settle piece)
    and takes 2 threads, its first run piece (0.1 s) runs at 2.4, slower than 1 thread, so a check (2.4, 1.6, 2.4)
    falls back. That 2-thread choice never held, so the next retry waits 20 s (at 30 s; the same again, then
    40 s), not 10 again."""
    box = _Box({1: 1.6e-3, 2: 2.4e-3}, spells=((10.0, 2, 2, 0.65e-3), (30.0, 2, 2, 0.65e-3)))
    g = ThreadGovernor(2, 10000, clock=box.clock, warm_s=0.0)
    box.call(g, int(12.0 / 1.6e-3))
    assert [(x["reason"], x["chosen"]) for x in g.decisions] == [("start", 1), ("retry", 2), ("slowdown", 1)]
    assert g.decisions[2]["ms_pieces_parallel"] == [pytest.approx(2.4)] * 2
    box.call(g, int(16.0 / 1.6e-3))                            # 28 s
    assert len(g.decisions) == 3
    box.call(g, int(4.0 / 1.6e-3))                             # 32 s
    assert [(x["reason"], x["chosen"]) for x in g.decisions][3:] == [("retry", 2), ("slowdown", 1)]


def test_a_slowdown_on_both_counts_is_checked_with_one_single_thread_piece():
    """Idle 10k (1.2 / 0.65 ms/step), then from 2 s another tenant slows both counts 1.4x: the 2-thread run piece
    is 1.4x its first, so a check times 1 thread against it; after 3 settle steps one piece (16 steps) says 2
    threads by 1.85x and ends it (the full re-probe it replaces timed >= 3 pieces, 0.1 s, on each count). The
    check that kept the count makes the new step the steady one: no further check."""
    box = _Box({1: 1.2e-3, 2: 0.65e-3}, change=(2.0, {1: 1.68e-3, 2: 0.91e-3}))
    g = ThreadGovernor(2, 10000, clock=box.clock)
    box.call(g, 2000)
    since = len(box.pieces)
    box.call(g, int(10.0 / 0.91e-3))
    d = g.decisions[-1]
    assert [x["reason"] for x in g.decisions] == ["start", "slowdown"] and d["kind"] == "check" and g.chosen == 2
    assert d["ms_pieces_one"] == [pytest.approx(1.68)] and _steps_on(box, 1, since) == SETTLE_ONE + 16


def test_a_one_off_burst_in_a_run_piece_does_not_send_the_run_to_one_thread():
    """2 threads 1.3x faster (0.92 against 1.2 ms/step); another process takes 70 ms inside one 0.25 s run piece,
    which then reads 1.18 ms/step, 1.28x its first: a check. Against that piece alone one thread (1.2) would
    not be 1.1x slower and the run would go to one thread for 10 s; against the median of the last three
    pieces (0.92) 2 threads stay, the known answer."""
    box = _Box({1: 1.2e-3, 2: 0.92e-3}, burst=(1500, 70e-3))
    g = ThreadGovernor(2, 10000, clock=box.clock)
    box.call(g, 5000)
    d = g.decisions[-1]
    assert [(x["reason"], x["chosen"]) for x in g.decisions] == [("start", 2), ("slowdown", 2)] and g.chosen == 2
    assert d["ms_per_step_parallel"] == pytest.approx(0.92)


def test_a_slowdown_check_after_a_pause_times_both_counts_afresh():
    """2 threads ran at 0.6 against 1 thread at 1.0 ms/step; after 3 s of other runs (the engine paused) a
    competitor makes 2 threads slower than 1 (0.85 against 0.80). The first run piece, 1.42x the steady step,
    starts a check. The rule before judged it by the median of the last three run pieces (0.6, 0.6, 0.85: two
    from before the pause), found 2 threads 1.33x faster than one and kept them for another run piece and a
    second check. The check times both counts in its own pieces (2, 1, 2) and leaves 2 threads at the first
    check; on 2 threads only the trigger piece, two 20 ms check pieces and the settle step between them."""
    box = _Box({1: 1.0e-3, 2: 0.6e-3})
    g = ThreadGovernor(2, 10000, clock=box.clock)
    box.call(g, 3000)
    assert [(d["reason"], d["chosen"]) for d in g.decisions] == [("start", 2)]
    box.now += 3.0
    box.cost = {1: 0.80e-3, 2: 0.85e-3}
    since = len(box.pieces)
    box.call(g, 3000)
    assert [(d["reason"], d["chosen"]) for d in g.decisions] == [("start", 2), ("slowdown", 1)]
    d = g.decisions[-1]
    assert d["ms_pieces_parallel"] == [pytest.approx(0.85)] * 2 and d["ms_pieces_one"] == [pytest.approx(0.80)]
    after = [k for t, k, _ in box.pieces[since:] if t == 2]
    assert after[1:] == [int(0.02 / 0.6e-3), 1, int(0.02 / 0.85e-3)]     # check piece, settle step, check piece


def test_a_transient_that_slows_the_threads_in_the_first_check_piece_does_not_decide():
    """The quiet box's failing pattern of the fresh-piece rule (2026-12-25: 2 threads 1.41 / 1.66 ms/step in the
    check against 0.79 / 1.16 forced; it left 2 threads for 10 s): idle 10k, 2 threads 0.7 against 1 thread
    1.2 ms/step, and at 2 s a transient of the host slows the next two 2-thread pieces to 1.5 (the run piece,
    which triggers the check, and the check's first piece). A rule that times the running count afresh once
    reads 1.5 against 1.2 and leaves 2 threads; the fastest piece per count (2, 1, 2, 1: 0.7 against 1.2) keeps
    them, at a cost of two 20 ms pieces on one thread and their settle steps."""
    box = _Box({1: 1.2e-3, 2: 0.7e-3}, spells=((2.0, 2, 2, 1.5e-3),))
    g = ThreadGovernor(2, 10000, clock=box.clock)
    while box.now < 1.9:
        box.call(g, 100)
    since = len(box.pieces)
    box.call(g, int(10.0 / 0.7e-3))
    assert [(x["reason"], x["chosen"]) for x in g.decisions] == [("start", 2), ("slowdown", 2)] and g.chosen == 2
    d = g.decisions[-1]
    assert d["ms_pieces_parallel"] == [pytest.approx(1.5), pytest.approx(0.7)]
    assert d["ms_pieces_one"] == [pytest.approx(1.2)] * 2
    assert _steps_on(box, 1, since) == 2 * (SETTLE_ONE + int(0.02 / 1.2e-3))


def _calls(size: int, steps: int, change: int, lucky: float = 0.0) -> ThreadGovernor:
    """A governor driven by calls of ``size`` steps: 2 threads 0.7 against 1 thread 1.2 ms/step, from step
    ``change`` on 1.3 against 1.0; a piece of at most 2 steps on 2 threads runs at ``lucky`` s/step if set (it fell
    between a competitor's time slices)."""
    now = [0.0]
    g = ThreadGovernor(2, 10000, clock=lambda: now[0])
    done = 0
    while done < steps:
        left = size
        while left:
            t, k = g.next_piece(left)
            per = (1.0e-3, 1.3e-3)[t - 1] if done >= change else (1.2e-3, 0.7e-3)[t - 1]
            now[0] += k * (lucky if lucky and t == 2 and k <= 2 else per)
            g.record(t, k, k * (lucky if lucky and t == 2 and k <= 2 else per))
            left -= k
            done += k
    return g


def test_a_check_piece_cut_short_by_the_end_of_a_call_does_not_decide():
    """The fastest piece decides a check, and a piece of one or two steps is the likeliest to miss the host's
    interruptions: here it runs 0.3 ms/step on 2 threads (steady 1.3, 1 thread 1.0). Without the rule, calls of
    21, 22, 49 or 50 steps cut a check's 2-thread piece to that at the call's end, and the check kept 2 threads
    (a second check left them). Cut pieces are not timed: for every call size from 20 to 80 the first check
    leaves. Calls shorter than a piece are timed whole, so with calls of 2 steps the retry after 10 s ends."""
    for size in range(20, 81):
        g = _calls(size, 8000, 4000, lucky=0.3e-3)
        assert [(d["reason"], d["chosen"]) for d in g.decisions][:2] == [("start", 2), ("slowdown", 1)], size
    g = _calls(2, 12000, 0)
    assert [(d["reason"], d["chosen"]) for d in g.decisions] == [("start", 1), ("retry", 1)]


def test_a_run_on_threads_leaves_them_only_when_one_thread_is_faster():
    """The 50k plain phase of a real bench (18:25): 2 threads 8.7 against 1 thread 13.8 ms/step, then the host
    slows both counts (2 threads 10.5: no check yet, 1 thread 11.3), and 2 s later 2 threads to 11.1 (1.28x its
    first run piece): a check times 2 threads (11.1), then one thread (11.3). 2 threads are still
    faster (0.98x), only not by the 1.1x a probe asks to take them: the run keeps
    them (the rule before, one margin both ways, sent it to one thread for 10 s: 1.42x the forced 2-thread
    rounds in that bench). A check where one thread is faster still leaves them (the late-competitor test)."""
    box = _Box({1: 13.8e-3, 2: 8.7e-3}, change=[(1.0, {1: 11.3e-3, 2: 10.5e-3}), (3.0, {1: 11.3e-3, 2: 11.1e-3})])
    g = ThreadGovernor(2, 50000, clock=box.clock)
    box.call(g, 600)
    assert [(x["reason"], x["kind"], x["chosen"]) for x in g.decisions] == [("start", "probe", 2),
                                                                          ("slowdown", "check", 2)]
    assert g.decisions[-1]["paired_ratio"] == pytest.approx(11.1 / 11.3) and g.chosen == 2


def test_a_probe_flattered_by_a_late_competitor_is_corrected_within_a_run_piece():
    """The 50k bench: the probe sees 2 threads at 5.7 against 1 thread at 10.6 ms/step, then (0.35 s in) the
    competitor gets its core and 2 threads take 12.4. Run pieces are 0.1 s, doubling to 0.25 s of the probe's
    step, so the slow step is seen after at most 0.25 / 5.7e-3 = 43 steps; a check of one 1-thread piece,
    faster, falls back at once. Over the bench's five 60-step rounds (one governor) the median round is then on
    1 thread: 1.00x the forced 1-thread rounds. (The old governor ran 73 steps at 12.4 here, its 1 s pieces cut
    only by the bench's 60-step calls, up to 175 in a longer call; its second round 1.17x, this one's 1.00x.)"""
    box = _Box({1: 10.6e-3, 2: 5.7e-3}, change=(0.35, {1: 10.6e-3, 2: 12.4e-3}))
    g = ThreadGovernor(2, 50000, clock=box.clock)
    governed = _bench_rounds(g, box, steps=60)
    assert [(x["reason"], x["chosen"]) for x in g.decisions] == [("start", 2), ("slowdown", 1)]
    slow = [k for t, k, at in box.pieces if t == 2 and at >= 0.35]
    assert max(slow) <= 43 and sum(slow) <= 1 + 43             # + a round's untimed first step
    assert sorted(governed)[2] / 10.6e-3 == pytest.approx(1.0)


def test_small_scenes_stay_on_one_thread():
    assert ThreadGovernor(8, 700).threads == 1 and ThreadGovernor(8, 1100).threads == 2


def both_regions(speed: np.ndarray) -> np.ndarray:
    """Thread speeds (nt, 2) of ``share_chunks``: the same in regions A and B."""
    return np.stack([speed, speed], 1)


def region_a_only(cost: np.ndarray) -> np.ndarray:
    """Chunk costs (nch, 2) of ``share_chunks`` with nothing in region B."""
    return np.stack([cost, np.zeros_like(cost)], 1)


def _span_brute_force(w: np.ndarray, rate: np.ndarray) -> float:
    """The shortest predicted step over every share of the chunks between two threads: each region ends with its
    slower thread (cost over speed), enumerated as bit masks (independent of the kernel's Gray order)."""
    nch = len(w)
    masks = (np.arange(1 << nch)[:, None] >> np.arange(nch)) & 1
    span = 0.0
    for region in (0, 1):
        loads = np.stack([(masks == t) @ w[:, region] / rate[t] for t in (0, 1)], 1)
        span = span + loads.max(1)
    return float(span.min())


def _share_span(nt: int, w: np.ndarray, rate: np.ndarray, tc: np.ndarray, tb: np.ndarray) -> float:
    return sum(max(w[tc[tb[t]:tb[t + 1]], region].sum() / rate[t] for t in range(nt)) for region in (0, 1))


def test_the_share_balances_each_region_not_only_their_sum():
    """Chunks whose region-B cost (walls) does not follow their region-A cost: a share that balances the sum leaves
    each region waiting for its slower thread. On two threads and up to 10 chunks the share is the best of all
    (against a brute force over every share); on 11-14 chunks (moves and swaps from the longest-first share)
    within 1.5 % of it (measured: 1.07 % at most, median 0.24 %, over 40 random cases), never worse than the
    longest-first share by the sum."""
    from apps.dem_app.chunk_share import share_chunks
    rng = np.random.default_rng(2)
    for case in range(60):
        nch = int(rng.integers(2, 11)) if case < 40 else int(rng.integers(11, 15))
        w = np.stack([rng.uniform(80, 150, nch), rng.uniform(20, 60, nch)], 1)
        rate = np.ones(2) if case % 2 else np.array([1.0, rng.uniform(0.7, 1.0)])
        tc, tb = np.empty(nch, np.int64), np.zeros(3, np.int64)
        share_chunks(2, w, both_regions(rate), tc, tb)
        assert sorted(tc) == list(range(nch))
        got, best = _share_span(2, w, rate, tc, tb), _span_brute_force(w, rate)
        assert got <= best * (1.0 + (1e-9 if nch <= 10 else 0.015)), (case, got / best)
    # the 10k deposition's shape: equal sums, region B's cost opposite to region A's on half of the chunks
    a = np.array([130.0, 120, 125, 118, 122, 127, 119, 124])
    b = np.array([30.0, 45, 31, 44, 29, 46, 32, 43])
    w = np.stack([a, b], 1)
    tc, tb = np.empty(8, np.int64), np.zeros(3, np.int64)
    share_chunks(2, w, both_regions(np.ones(2)), tc, tb)
    for region, cost in enumerate((a, b)):
        loads = [cost[tc[tb[t]:tb[t + 1]]].sum() for t in range(2)]
        assert max(loads) / cost.sum() < 0.51, (region, loads)


def test_share_chunks_balances_the_measured_cost():
    """Region A's cost of the 10k deposition's 8 chunks (µs, each chunk timed alone on this machine): a
    contiguous cut can only split them 4 + 4, 503 / 444 µs (53.1 % on one thread); the cost-ordered share
    gives 476 / 471 (50.3 %)."""
    from apps.dem_app.chunk_share import share_chunks
    cost = np.array([143.6, 124.4, 110.4, 124.3, 111.2, 123.1, 112.3, 97.2])
    tc, tb = np.empty(8, np.int64), np.zeros(3, np.int64)
    share_chunks(2, region_a_only(cost), both_regions(np.ones(2)), tc, tb)
    loads = [cost[tc[tb[t]:tb[t + 1]]].sum() for t in range(2)]
    assert max(loads) / cost.sum() < 0.504 and cost[:4].sum() / cost.sum() > 0.53


def test_share_chunks_runs_every_chunk_once_within_the_largest_chunk_of_balance():
    from apps.dem_app.chunk_share import share_chunks
    rng = np.random.default_rng(5)
    for nch in (1, 3, 8, 25, 100):
        w = rng.uniform(0.5, 2.0, nch)
        for nt in (2, 3, 8, 16):
            tc, tb = np.empty(nch, np.int64), np.zeros(nt + 1, np.int64)
            share_chunks(nt, region_a_only(w), both_regions(np.ones(nt)), tc, tb)
            assert tb[0] == 0 and tb[-1] == nch and np.all(np.diff(tb) >= 0)
            assert sorted(tc) == list(range(nch))
            loads = np.array([w[tc[tb[t]:tb[t + 1]]].sum() for t in range(nt)])
            assert all(np.all(np.diff(tc[tb[t]:tb[t + 1]]) > 0) for t in range(nt))
            if nch >= nt:
                assert loads.max() - loads.min() <= w.max() + 1e-12


def test_the_share_stays_while_it_is_within_the_keep_margin_of_a_fresh_one():
    """The 10k deposition's 8 chunk costs, two threads of equal speed: when the measured speeds swap order by noise
    (1.001 / 0.999), a fresh share would give every chunk to the other thread (all their data to the other core);
    the last share stays. Thread 1 at half the speed (its core shared): the kept share would end 1.5x later than a
    fresh one, which it takes (thread 1 then gets about a third of the cost)."""
    from apps.dem_app.chunk_share import SHARE_KEEP, share_chunks
    cost = np.array([143.6, 124.4, 110.4, 124.3, 111.2, 123.1, 112.3, 97.2])
    w = region_a_only(cost)
    tc, tb = np.empty(8, np.int64), np.zeros(3, np.int64)
    share_chunks(2, w, both_regions(np.array([1.001, 0.999])), tc, tb)
    first = [set(tc[tb[t]:tb[t + 1]]) for t in range(2)]
    fresh_c, fresh_b = np.empty(8, np.int64), np.zeros(3, np.int64)
    share_chunks(2, w, both_regions(np.array([0.999, 1.001])), fresh_c, fresh_b)
    assert [set(fresh_c[fresh_b[t]:fresh_b[t + 1]]) for t in range(2)] == first[::-1]     # a fresh share swaps all
    share_chunks(2, w, both_regions(np.array([0.999, 1.001])), tc, tb)
    assert [set(tc[tb[t]:tb[t + 1]]) for t in range(2)] == first                          # the kept one does not
    assert SHARE_KEEP < 0.05
    share_chunks(2, w, both_regions(np.array([1.0, 0.5])), tc, tb)
    slow = cost[tc[tb[1]:tb[2]]].sum() / cost.sum()
    assert abs(slow - 1 / 3) < 0.06 and sorted(tc) == list(range(8))


def test_a_slower_thread_gets_less_work_and_speeds_follow_the_measured_cycles():
    """Thread 1 at half the speed of thread 0 (its core shared, a host sibling busy): it gets about a third of 24
    equal chunks (8 of 24; within one chunk of the ideal 8), and the speeds measured from busy cycles move there
    in each region, a descheduled step moves them by at most 2x of the step's weight, never below a quarter of the
    fastest; a region without cost keeps its speeds."""
    from apps.dem_app.chunk_share import SPEED_GAIN, share_chunks, update_speeds
    w = np.stack([0.6 * np.ones(24), 0.4 * np.ones(24)], 1)
    tc, tb = np.empty(24, np.int64), np.zeros(3, np.int64)
    share_chunks(2, w, both_regions(np.array([1.0, 0.5])), tc, tb)
    assert abs((tb[2] - tb[1]) - 8) <= 1 and sorted(tc) == list(range(24))
    speed = np.zeros((2, 2))                  # not measured yet: an even share
    share_chunks(2, w, speed, tc, tb)
    assert tb[1] == 12
    tt = np.zeros((2, 4), np.int64)
    for _ in range(40):                       # busy cycles: 100 per unit cost on thread 0, 200 on thread 1
        for t, per in ((0, 100), (1, 200)):
            k = tb[t + 1] - tb[t]
            tt[t] = (0, 60 * per * k // 100, 0, 40 * per * k // 100)
        update_speeds(2, w, tc, tb, tt, speed)
        share_chunks(2, w, speed, tc, tb)
    assert speed[1] / speed[0] == pytest.approx([0.5, 0.5], rel=1e-3) and abs((tb[2] - tb[1]) - 8) <= 1
    tt[1] = (0, 10 ** 9, 0, 0)                # thread 1 descheduled in region A of one step: its A speed halves
    before = speed.copy()
    update_speeds(2, w, tc, tb, tt, speed)
    assert speed[1, 0] >= 0.25 * speed[0, 0] and speed[1, 0] == pytest.approx(before[1, 0] * (1 - SPEED_GAIN * 0.5))
    assert speed[1, 1] == before[1, 1]        # its region B took no time: no figure there
    idle_b = np.zeros((2, 2))
    update_speeds(2, region_a_only(np.ones(24)), tc, tb, np.array([[0, 100, 0, 50], [0, 200, 0, 50]]), idle_b)
    assert idle_b[1, 0] / idle_b[0, 0] == pytest.approx(0.5 * (tb[2] - tb[1]) / (tb[1] - tb[0])) and not idle_b[:, 1].any()


def test_pair_layout_orders_each_spheres_cross_pairs_as_one_thread_adds_them(warm_runs):
    """pbuf rows of the cross pairs (j in another chunk than i), each row once: by j, then the last chunk of i first,
    then ascending pair index (the order of sphere j's sums, the one a single thread adds them in). Known answer
    from a lexsort of the pair list, independent of the kernel."""
    from apps.dem_app.parallel_step import pair_layout
    b = warm_runs["warm"]
    cs, n = int(b.flags[7]), N
    jstart, slot, pbuf, _ = pair_layout(b.pij, n, cs)
    ci, cj, k = b.pij[:, 0] // cs, b.pij[:, 1] // cs, np.arange(len(b.pij))
    cross = ci != cj
    assert 0.05 < cross.mean() < 0.6 and len(set(ci)) == chunk_count(n, cs)
    assert np.all(slot[~cross] == -1) and pbuf.shape == (cross.sum(), 6) and not pbuf.any()
    gather = np.lexsort((k[cross], -ci[cross], b.pij[cross, 1]))
    assert np.array_equal(slot[cross][gather], np.arange(cross.sum()))
    assert np.array_equal(np.diff(jstart), np.bincount(b.pij[cross, 1], minlength=n))


@needs_two
def test_region_a_leaves_the_touching_count_of_each_chunk_for_its_cost(warm_runs):
    from apps.dem_app.chunk_share import chunk_costs
    b = _from(warm_runs["warm"], 2)
    b.step(1)
    cs, n = int(b.flags[7]), N
    nch = chunk_count(n, cs)
    sti = np.zeros((nch, 4), np.int64)
    ech = np.zeros((nch, 4))
    from apps.dem_app.parallel_step import pair_chunks
    pair_chunks(0, nch, b.pos, b.vel, b.angvel, b.rad, b.force, b.torque, b.pij, b.pf, b.start, b.pbuf, b.slot, b.idx,
                b.h, b.velgrad, b.dt, b.flags, ech, sti)
    touching = [int(b.pij[b.start[c * cs]:b.start[min(n, (c + 1) * cs)], 2].sum()) for c in range(nch)]
    assert list(sti[:, 3]) == touching and sum(touching) > 1000
    w = np.zeros((nch, 2))
    chunk_costs(n, cs, b.start, b.wstart, sti, w)
    ends = np.minimum(n, np.arange(nch + 1) * cs)
    region_a = 9.4 * np.diff(b.start[ends]) + 42.0 * np.array(touching) + 0.9 * np.diff(ends)
    region_b = 39.0 * np.diff(ends) + 33.0 * np.diff(b.wstart[ends])
    assert np.allclose(w[:, 0], region_a) and np.allclose(w[:, 1], region_b) and np.diff(b.wstart[ends]).sum() > 100


@pytest.mark.parametrize("user_env, expected", [
    ({}, ("PASSIVE", "10000")),                              # ours: sleep after a short bounded spin
    ({"OMP_WAIT_POLICY": "PASSIVE"}, ("PASSIVE", "unset")),  # the user's policy wins with libgomp's own spin for it
    ({"GOMP_SPINCOUNT": "0"}, ("PASSIVE", "0")),             # the user's spin count wins
])
def test_wait_policy_defaults_yield_to_what_the_user_set(user_env, expected):
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")} | user_env
    code = ("import os, apps.dem_app.thread_policy as t; "
            "print(os.environ.get('OMP_WAIT_POLICY', 'unset'), os.environ.get('GOMP_SPINCOUNT', 'unset'), t.SPIN_COUNT)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert tuple(out[:2]) == expected and out[2] == "10000"
