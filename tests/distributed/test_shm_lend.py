"""Output arrays lent without a copy (``ShmArena.output_array`` / ``publish`` / ``lend``): a held view never
changes while its app produces new versions, any number of holders share one version, the memory comes back
once the app dropped it and every holder let go (also a holder that died, reaped or still a zombie), and over
real Zenoh a getField of a published output array moves no payload bytes at all."""
from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mupif_lite import TimeStep
from mupif_lite.codec import decode, encode_deferred
from mupif_lite.launch import Launcher
from mupif_lite.shm import CHUNK_ALIGN, ShmArena, ShmMaps, pid_alive

_ROOT = str(Path(__file__).resolve().parents[2])
# a holder in another process: resolves the lent reference it reads on stdin, checks the values, says so, waits
_HOLDER = """
import json, sys, numpy as np
from mupif_lite.shm import ShmMaps
ref = json.loads(sys.stdin.readline())
region = ShmMaps().resolve(ref)
print(float(region.view(np.float64)[0]), flush=True)
sys.stdin.readline()
"""


def _lent_values(maps: ShmMaps, ref: dict) -> np.ndarray:
    return maps.resolve(ref).view(np.float64)


def test_a_published_output_array_is_lent_to_many_holders_and_never_reused_while_held():
    arena, maps = ShmArena(4 << 20), ShmMaps()
    try:
        out = arena.output_array((1000, 3))
        out[:] = 1.5
        assert arena.lend(out) is None                     # writable: the app may still write it, so it is copied
        arena.publish(out)
        holders = [_lent_values(maps, arena.lend(out)) for _ in range(3)]
        part = out[10:20]                                  # a contiguous part is lent where it lies too
        view = _lent_values(maps, arena.lend(part))
        np.testing.assert_array_equal(view, part.ravel())
        assert all(h.ctypes.data == holders[0].ctypes.data for h in holders)   # one version, no copies
        assert arena.lend(out[:, 0]) is None               # not contiguous: copied instead
        del out, part                                      # the app drops its arrays; the holders keep theirs
        again = [arena.output_array((1000, 3)) for _ in range(3)]
        for a in again:
            a[:] = -1.0                                    # new versions elsewhere: the held one is untouched
        assert all((h == 1.5).all() for h in holders) and (view == 1.5).all()
        del again, a
        assert arena.output_bytes() == _chunk(24000)
        del holders, view
        assert arena.output_bytes() == 0 and arena.in_use() == 0
        assert arena.lent == 4
    finally:
        arena.close()


def _chunk(nbytes: int) -> int:
    return -(-(nbytes + 64) // CHUNK_ALIGN) * CHUNK_ALIGN


def test_a_lent_array_travels_in_a_message_without_a_copy_and_alongside_copied_ones():
    arena, maps = ShmArena(4 << 20), ShmMaps()
    try:
        out = arena.publish(_filled(arena.output_array(50_000), 2.0))
        message, fill = encode_deferred({"lent": out, "copied": np.arange(40_000.0)}, shm=lambda n: arena.alloc(n),
                                        lend=arena.lend)
        assert fill is not None and len(message) < 1000    # neither buffer inline; one chunk for the copied one
        fill()
        got = decode(message, shm=maps.resolve)
        assert (got["lent"] == 2.0).all() and not got["lent"].flags.writeable
        np.testing.assert_array_equal(got["copied"], np.arange(40_000.0))
        offset = got["lent"].ctypes.data - ctypes.addressof(ctypes.c_char.from_buffer(maps._maps[arena.name]))
        assert offset == out.ctypes.data - arena._base     # the receiver reads the very bytes the app wrote
        del got
        assert arena.in_use() == 0
    finally:
        arena.close()


def _filled(a: np.ndarray, value: float) -> np.ndarray:
    a[:] = value
    return a


def test_a_lent_array_nobody_picks_up_comes_back_at_its_deadline():
    arena = ShmArena(4 << 20)
    try:
        out = arena.publish(_filled(arena.output_array(100_000), 1.0))
        kept = arena.lend(out, expires_s=3600.0)
        arena.lend(out, expires_s=0.05)                  # a reply whose caller stopped waiting
        del out
        time.sleep(0.1)
        assert arena.output_bytes() == _chunk(800_000)   # the other ticket is not due yet
        ShmMaps().resolve(kept)                          # picked up and dropped at once
        assert arena.output_bytes() == 0 and arena.in_use() == 0
    finally:
        arena.close()


@pytest.mark.parametrize("reap", [True, False], ids=["reaped", "zombie"])
def test_a_holder_that_dies_gives_its_hold_back(reap):
    arena = ShmArena(4 << 20)
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=_ROOT))
    try:
        out = arena.publish(_filled(arena.output_array(100_000), 4.0))
        proc.stdin.write(json.dumps(arena.lend(out)) + "\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "4.0"     # the holder has it
        other = arena.publish(_filled(arena.output_array(50_000), 5.0))
        maps = ShmMaps()
        mine = [maps.resolve(arena.lend(other)) for _ in range(3)]   # held by this live process
        del out, other
        assert arena.output_bytes() == _chunk(800_000) + _chunk(400_000)   # the app let go, the holders have not
        os.kill(proc.pid, signal.SIGKILL)
        if reap:
            proc.wait(10)
        else:  # unreaped: a zombie holds nothing, so it must not keep the chunk
            deadline = time.monotonic() + 10
            while pid_alive(proc.pid) and time.monotonic() < deadline:
                time.sleep(0.01)
            with open(f"/proc/{proc.pid}/stat") as f:
                assert f.read().rpartition(")")[2].split()[0] == "Z"
        assert arena.output_bytes() == _chunk(400_000)     # the dead holder's is back, ours is not
        del mine
        assert arena.output_bytes() == 0 and arena.in_use() == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        arena.close()


def test_pid_alive_takes_a_zombie_for_dead():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while pid_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    with open(f"/proc/{proc.pid}/stat") as f:          # still there, unreaped
        assert f.read().rpartition(")")[2].split()[0] == "Z"
    assert not pid_alive(proc.pid)
    proc.wait(5)


def _segment_offset(node, values: np.ndarray) -> tuple[str, int]:
    """Where a received array lies: (segment, offset) in the app's arena as this process maps it."""
    for name, mm in node.shm_maps._maps.items():
        base = ctypes.addressof(ctypes.c_char.from_buffer(mm))
        if base <= values.ctypes.data < base + len(mm):
            return name, values.ctypes.data - base
    raise AssertionError("the array is not in a mapped segment: it was copied")


def test_held_getfield_results_keep_their_values_while_the_app_produces_new_versions(tmp_path):
    """Real processes over real Zenoh: the echo app writes each displacement version into a new output array
    (``advance``); the caller holds the results of several getFields across solveSteps: every held one keeps
    its own values, each lies where the app wrote it (no copy on either side), the same version fetched twice
    is the same memory, and once the caller lets go the app reuses the memory (a bounded arena)."""
    rows, dt = 8 * 2 ** 20 // 24, 0.25
    base = np.arange(rows * 3, dtype=float).reshape(rows, 3)
    with Launcher(tmp_path / "run") as run:
        app = run.start("echo", name=f"echo-lend-{os.getpid()}")
        node = run.node
        app.initialize(rows=rows, advance=True)
        received, fallbacks = node.shm_received, node.shm_fallbacks
        held, places = [], []
        for k in range(5):
            if k:
                app.solveStep(TimeStep(k, k * dt, dt))
            field = app.getField("displacement", k * dt)
            twice = app.getField("displacement", k * dt)
            assert _segment_offset(node, twice.values) == _segment_offset(node, field.values)
            held.append(field)
            places.append(_segment_offset(node, field.values))
        del field, twice
        assert node.shm_received - received == 10 and node.shm_fallbacks == fallbacks
        assert len(set(places)) == 5                      # a version someone holds is never overwritten
        for k, field in enumerate(held):
            assert not field.values.flags.writeable
            np.testing.assert_array_equal(field.values, base + k * dt)   # exact: k * dt is a sum of 0.25s
        del held, field
        later = set()
        for k in range(5, 25):  # 20 new 8 MB versions, each dropped at once: the memory comes back
            app.solveStep(TimeStep(k, k * dt, dt))
            got = app.getField("displacement", k * dt)
            assert got.values[0, 0] == k * dt
            later.add(_segment_offset(node, got.values))
            del got
        assert len(later) <= 3 and node.shm_fallbacks == fallbacks
