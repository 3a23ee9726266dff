"""Cycle stamps inside the step loop (loop_account.py) and the thread bench's ceiling reference (pair_ceiling.py)."""
from pathlib import Path

import numpy as np
import pytest

from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.loop_account import account
from apps.dem_app.packing import deposition_scene
from apps.dem_app.pair_ceiling import IndependentEngines, load_snapshot, save_snapshot, state_hash
from apps.dem_app.steploop import ST_A0, ST_A1, ST_B0, ST_B1, ST_END, ST_REBUILT, ST_STEP, ST_THREAD
from apps.dem_app.thread_policy import ThreadGovernor

N = 2000


def _engine(threads: int) -> BuiltinBackend:
    b = BuiltinBackend(deposition_scene(N, seed=1)[0])
    b.governor = ThreadGovernor(threads, N, adaptive=False)
    return b


@pytest.mark.parametrize("threads", [1, 2])
def test_stamps_follow_the_step_and_change_no_number(threads):
    stamped = _engine(threads)
    stamped.step(1000)       # falling: rebuilds every ~75 steps (4 in the 300 below)
    snap = stamped.snapshot()
    steps = 300
    stamped.step(steps)      # the same steps without stamps (a restored run replays bit for bit)
    plain = {k: getattr(stamped, k).copy() for k in ("pos", "vel", "angvel")}
    stamped.restore(snap)
    stamped.stamps = np.zeros((steps, ST_THREAD + 4 * threads), np.int64)
    r0 = int(stamped.counters[1])
    stamped.step(steps)
    for k in ("pos", "vel", "angvel"):
        assert np.array_equal(plain[k], getattr(stamped, k))
    st = stamped.stamps
    assert st[:, ST_REBUILT].sum() == int(stamped.counters[1]) - r0 > 0     # each rebuild once, in its step
    order = st[:, [ST_STEP, ST_A0, ST_A1, ST_B0, ST_B1, ST_END]]
    assert np.all(np.diff(order, axis=1) >= 0) and np.all(st[1:, ST_STEP] >= st[:-1, ST_END])
    for t in range(threads):
        a0, a1, b0, b1 = (st[:, ST_THREAD + 4 * t + c] for c in range(4))
        assert np.all(st[:, ST_A0] <= a0) and np.all(a0 <= a1) and np.all(a1 <= st[:, ST_A1])
        assert np.all(st[:, ST_B0] <= b0) and np.all(b0 <= b1) and np.all(b1 <= st[:, ST_B1])


def test_account_reads_known_stamps():
    # two threads, every step alike: A forks at 10, thread 0 busy 11..51, thread 1 12..62, master back at 63;
    # B from 64: thread 0 65..85, thread 1 66..80, master back at 81 + 5; step 0..90; step 1 rebuilds (+400)
    row = [0, 0, 10, 63, 64, 86, 90, 11, 51, 65, 85, 12, 62, 66, 80]
    st = np.array([row, row, row], float)
    st[1, ST_REBUILT] = 1
    st[1, ST_A0:] += 400
    acc = account(st, 2, 0.0)
    assert (acc["step"], acc["before_A"], acc["between"], acc["after_B"]) == (90, 10, 1, 4)
    assert (acc["A_fork"], acc["A_busy_t0"], acc["A_busy_t1"], acc["A_wait_slower"], acc["A_join"]) == (2, 40, 50, 11, 1)
    assert (acc["B_fork"], acc["B_busy_sum"], acc["B_wait_slower"], acc["B_join"]) == (2, 34, 5, 1)
    assert acc["A_slower_share"] == pytest.approx(50 / 45) and acc["rebuilds"] == 1
    assert acc["rebuild"] == 410 and acc["rebuild_per_step"] == pytest.approx(410 / 3)
    assert acc["critical"] == 10 + 50 + 1 + 20 + 4           # serial parts and the slower thread of each region


def test_snapshot_files_round_trip_and_refuse_what_is_not_an_array_or_scalar(tmp_path):
    b = _engine(1)
    b.step(5)
    snap = b.snapshot()
    save_snapshot(snap, tmp_path / "s")
    back = load_snapshot(tmp_path / "s")
    assert set(back) == set(snap)
    assert all(np.array_equal(back[k], v) if isinstance(v, np.ndarray) else back[k] == v for k, v in snap.items())
    with pytest.raises(ValueError, match="slaves"):
        save_snapshot({**snap, "slaves": [np.zeros(2)]}, tmp_path / "t")


def test_independent_engines_replay_the_one_thread_run_bit_for_bit_and_end(tmp_path):
    b = _engine(1)
    b.step(100)
    snap = b.snapshot()
    with IndependentEngines(2, N, snap, Path(tmp_path)) as pair:
        times, hashes = pair.run(40)
        procs = pair.procs
    b.restore(snap)
    b.step(40)
    assert hashes == [state_hash(b.pos, b.vel, b.angvel)] * 2
    assert all(t > 0 for t in times) and all(p.poll() is not None for p in procs)
