"""CPU per step of the three processes of the cantilever-impact contact phase, outside the apps' solveStep
(less load-dependent than the overhead bench's wall clock, though the host's speed per core still moves it: the
``*_outside_per_solve`` ratios divide it by the apps' own solveStep CPU), and optionally a cProfile of the workflow.

    python3 -m bench.contact_cpu --refine 8 --steps 300 [--rounds 2] [--inprocess] [--profile FILE] [--pin]

The overhead bench's contact phase (`workflows/scenes/cantilever_bench.timed_phase`: the impactor at 2 m/s,
energy monitor off, from the first step in contact on), apps as processes. Per step: the workflow process's CPU
(time.process_time: its main thread and Zenoh's), each app process's CPU (/proc utime+stime) minus the thread CPU
of its solveStep calls (``bench/cpu_hook``, put on the apps' PYTHONPATH), the wall clock's rest (wall − FEM − DEM
solveStep) and overhead_fraction. ``--pin`` puts every thread of the workflow on the first core and those of the
FEM and the DEM (which never compute at the same time) on the second (os.sched_setaffinity) before the timed steps:
the workflow's own work between calls then keeps its caches and never waits behind an app. Only meaningful idle
(compare a run with and one without, alternating:
``for i in 1 2; do python3 -m bench.contact_cpu; python3 -m bench.contact_cpu --pin; done``).
``--inprocess``: the apps in this process (LocalProxy); the CPU outside both apps' solveStep is then the process's
CPU minus the thread CPU of the solveStep calls (the same hook, installed here). ``*_gc_ms``: the cyclic garbage
collector's CPU per step in each process (gc.callbacks, the same hook).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import struct
import sys
import tempfile
import time
from pathlib import Path


def _hook_s(hook_dir: str, pid: int, slot: int = 0) -> float:
    """The hook's CPU seconds of process ``pid``: slot 0 its apps' solveStep, 1 its garbage collector."""
    if pid == os.getpid():
        return sys.modules["sitecustomize_hook"].TOTAL[slot]
    try:
        return struct.unpack_from("d", Path(hook_dir, str(pid)).read_bytes(), 8 * slot)[0]
    except (OSError, struct.error):
        return float("nan")


def _pin(process_core: dict[int, int]) -> None:
    """Every thread of each process onto one core (the i-th of those this process may use, modulo their count)."""
    cores = sorted(os.sched_getaffinity(0))
    for pid, i in process_core.items():
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                os.sched_setaffinity(int(tid), {cores[i % len(cores)]})
            except OSError:  # a thread that ended meanwhile
                pass


def one_round(refine: int, steps: int, profile: str | None, pin: bool, mode: str = "process") -> dict:
    hook_dir = tempfile.mkdtemp(prefix="mupif-cpu-hook-")
    os.environ["MUPIF_CPU_HOOK_DIR"] = hook_dir
    os.environ["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent / "cpu_hook"),
                                                os.environ.get("PYTHONPATH", "")])
    if "sitecustomize_hook" not in sys.modules:
        spec = importlib.util.spec_from_file_location("sitecustomize_hook", Path(__file__).parent / "cpu_hook" / "sitecustomize.py")
        hook = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = hook
        spec.loader.exec_module(hook)          # this process's solveStep calls add into hook_dir/<pid>
    from mupif_lite.launch import process_cpu_seconds
    from mupif_lite.workflow import AppSet
    from workflows.scenes import cantilever_impact as ci
    from workflows.scenes.cantilever_bench import CONTACT_PHASE_SPEED

    with AppSet(mode) as apps:
        wf = ci.build(apps, steps=1, refine=refine, penalty=1e9, dt=None, progress=False, stages=False,
                      layout="fine", energy_every=10 ** 9, speed=CONTACT_PHASE_SPEED)
        pids = {k: apps.launcher.process(wf.apps[k]).proc.pid for k in ("fem", "dem")} if mode == "process" else {}
        if pin:
            _pin({os.getpid(): 0, **{p: 1 for p in pids.values()}})
        wf.steps = 10 ** 6
        wf.run(20)
        while not any(r["contacts"] for r in wf.rows):
            wf.run(wf.n + 25)
        start = wf.n
        wf.steps = start + steps
        cpu0 = {k: (process_cpu_seconds(p), _hook_s(hook_dir, p), _hook_s(hook_dir, p, 1)) for k, p in pids.items()}
        solve0, gc0 = _hook_s(hook_dir, os.getpid()), _hook_s(hook_dir, os.getpid(), 1)
        w0, th0 = time.process_time(), time.thread_time()
        wall, fem, dem, saved = wf.timers.wall, wf.timers.compute("fem"), wf.timers.compute("dem"), wf.dem_calls_saved
        if profile:
            import cProfile
            prof = cProfile.Profile()
            prof.runcall(wf.run)
            prof.dump_stats(profile)
        else:
            wf.run()
        wcpu, wth = time.process_time() - w0, time.thread_time() - th0
        wall, fem, dem = wf.timers.wall - wall, wf.timers.compute("fem") - fem, wf.timers.compute("dem") - dem
        out = {"mode": mode, "steps": steps, "detections": steps - (wf.dem_calls_saved - saved),
               "workflow_cpu_ms": 1e3 * wcpu / steps, "workflow_main_thread_ms": 1e3 * wth / steps}
        if mode == "inprocess":
            solve = _hook_s(hook_dir, os.getpid()) - solve0
            out.update(apps_solve_cpu_ms=1e3 * solve / steps, outside_cpu_ms=1e3 * (wcpu - solve) / steps)
        out["workflow_gc_ms"] = 1e3 * (_hook_s(hook_dir, os.getpid(), 1) - gc0) / steps
        for k, p in pids.items():
            proc, solve = process_cpu_seconds(p) - cpu0[k][0], _hook_s(hook_dir, p) - cpu0[k][1]
            out[f"{k}_gc_ms"] = 1e3 * (_hook_s(hook_dir, p, 1) - cpu0[k][2]) / steps
            out[f"{k}_cpu_ms"] = 1e3 * proc / steps
            out[f"{k}_solve_cpu_ms"] = 1e3 * solve / steps
            out[f"{k}_outside_cpu_ms"] = 1e3 * (proc - solve) / steps
            out[f"{k}_outside_per_solve"] = (proc - solve) / solve if solve > 0 else float("nan")
        if pids:
            out["workflow_per_solve"] = out["workflow_cpu_ms"] / max(out["fem_solve_cpu_ms"] + out["dem_solve_cpu_ms"], 1e-12)
        out.update(wall_ms=1e3 * wall / steps, fem_ms=1e3 * fem / steps, dem_ms=1e3 * dem / steps,
                   rest_ms=1e3 * (wall - fem - dem) / steps, overhead_fraction=1.0 - (fem + dem) / wall,
                   load1=os.getloadavg()[0])
    for f in Path(hook_dir).iterdir():
        f.unlink()
    os.rmdir(hook_dir)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--refine", type=int, default=8)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--profile", help="cProfile the workflow's timed run into this file")
    ap.add_argument("--pin", action="store_true", help="pin the three processes to cores (idle box only)")
    ap.add_argument("--inprocess", action="store_true", help="the apps in this process (LocalProxy)")
    a = ap.parse_args(argv)
    for _ in range(a.rounds):
        row = one_round(a.refine, a.steps, a.profile, a.pin, "inprocess" if a.inprocess else "process")
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)


if __name__ == "__main__":
    main()
