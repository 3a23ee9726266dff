"""The engine keeps freed heap memory for its next neighbour-list rebuild (engine.keep_freed_heap)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from apps.dem_app.engine import keep_freed_heap

ROOT = Path(__file__).resolve().parents[2]

# 60 rebuilds of 10k spheres' arrays (pij, pf and the candidates for ~35k pairs, 5.5 MB), each allocated before
# the last one is freed, as in the step loop; prints the minor page faults they caused
REBUILDS = """
import resource, sys
import numpy as np
from numba import njit
from apps.dem_app.engine import keep_freed_heap   # both modes import the same, only "keep" calls it
if sys.argv[1] == "keep":
    assert keep_freed_heap()

@njit
def rebuild(m, n):
    pij = np.empty((m, 3), np.int64)
    pf = np.empty((m, 13))
    cand = np.empty((n, 17), np.int64)
    pij[:] = 1
    pf[:] = 1.0
    cand[:] = 1
    return pij, pf, cand

sizes = (35000 * (1 + 0.05 * np.clip(np.random.default_rng(0).standard_normal(60), -2, 2))).astype(int)
old = rebuild(int(sizes.max()), 10000)
old = rebuild(int(sizes.max()), 10000)     # two sets of the largest: the loop's old and new fit in them
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for m in sizes:
    new = rebuild(int(m), 10000)
    old = new
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", REBUILDS, mode], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


def test_rebuilds_reuse_the_pages_the_last_one_freed():
    """Measured in fresh processes, three runs: glibc's defaults 7727-7729 faults over the 60 rebuilds (each ~4 us
    in this VM; the 10k bench scene's engine took ~435 a rebuild), kept 655 (the heap's holes do not always fit the
    next arrays; other seeds of the sizes: 4847 / 658, 9193 / 912). Asserted: kept under a third of the default's."""
    if not keep_freed_heap():
        pytest.skip("not glibc: malloc's settings are left as they are")
    default, kept = _faults("default"), _faults("keep")
    assert kept * 3 < default, (kept, default)
