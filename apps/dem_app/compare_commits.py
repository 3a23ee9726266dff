"""The builtin engine of another commit against this tree's, interleaved in one process (before/after):

    python3 -m apps.dem_app.compare_commits COMMIT [--n 10000] [--warmup 6000] [--steps 30] [--rounds 15]

COMMIT's ``apps/dem_app`` is unpacked (git archive) as the package ``old_dem_app`` in a temporary folder; both
engines deposit the same scene, then alternate ``--steps`` on one thread (``old 1``, ``new 1``) and this tree's
on two (``new 2``), ``--rounds`` times. Prints the median ms/step of each and the ratios.

``--clock cpu`` times by the process's CPU time instead of the wall clock: on a loaded box a one-thread
figure then leaves out the time the process waited for a core (the ``new 2`` row then sums both threads'
CPU time: the work the parallel step does, not its wall time).
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _unpack(commit: str, dest: Path) -> None:
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True).stdout
    tar = subprocess.run(["git", "-C", root.strip(), "archive", commit, "apps/dem_app"], capture_output=True,
                         check=True).stdout
    subprocess.run(["tar", "x", "-C", str(dest)], input=tar, check=True)
    (dest / "apps" / "dem_app").rename(dest / "old_dem_app")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("commit")
    p.add_argument("--n", type=int, default=10000)
    p.add_argument("--warmup", type=int, default=6000)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    a = p.parse_args(argv)
    clock = time.perf_counter if a.clock == "wall" else time.process_time
    import numba
    from .engine import BuiltinBackend as New
    from .packing import deposition_scene
    from .thread_policy import ThreadGovernor
    with tempfile.TemporaryDirectory() as tmp:
        _unpack(a.commit, Path(tmp))
        sys.path.insert(0, tmp)
        from old_dem_app.engine import BuiltinBackend as Old
        scene, _ = deposition_scene(a.n, seed=1)
        old, new = Old(scene), New(scene)
        numba.set_num_threads(1)
        old.threads = 1
        old.step(a.warmup)
        new.governor = ThreadGovernor(numba.config.NUMBA_NUM_THREADS, a.n, adaptive=False)
        new.step(a.warmup)

        def timed(backend, threads: int) -> float:
            if backend is new:
                new.governor = ThreadGovernor(threads, a.n, adaptive=False)
                new.step(1)
            else:
                numba.set_num_threads(1)
            t0 = clock()
            backend.step(a.steps)
            return (clock() - t0) / a.steps

        runs = {"old 1": (old, 1), "new 1": (new, 1), "new 2": (new, 2)}
        times: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(a.rounds):
            for k, (backend, threads) in runs.items():
                times[k].append(timed(backend, threads))
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    print(f"N {a.n}, {a.rounds} rounds of {a.steps} steps, interleaved, {a.clock} clock; median ms/step "
          + ", ".join(f"{k} {v:.3f}" for k, v in med.items()))
    print(f"new 1 / old 1 = {med['new 1'] / med['old 1']:.3f}; new 2 speedup over new 1 = "
          f"{med['new 1'] / med['new 2']:.3f}; sphere contacts old {old.contact_counts()['sphere_sphere']}, "
          f"new {new.contact_counts()['sphere_sphere']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
