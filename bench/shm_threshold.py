"""Where shared memory starts to pay: setField and getField of N float64 values, inline in the Zenoh payload
against through the shared-memory arena, interleaved in one run (inline and shm alternate call by call, so
load swings hit both alike).

    python -m bench.shm_threshold [--sizes-kb 8 16 32 64 128 256 512 1024] [--calls 200] [--rounds 3]

Two echo apps serve: one replies inline (``MUPIF_LITE_SHM_REPLY_MIN`` huge), one through shared memory
(``MUPIF_LITE_SHM_REPLY_MIN=1``); this process switches its request threshold (``Node.shm_payload_min``)
the same way call by call.
Printed per size and path: p50 wall-clock µs per call, and the CPU µs per call of the caller (this process)
and of the app (from /proc/PID/stat), so both sides' work is seen apart from the waiting.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import numpy as np

from mupif_lite.field import Field
from mupif_lite.launch import Launcher

_TICK = os.sysconf("SC_CLK_TCK")


def app_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK   # utime + stime


def own_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.shm_threshold", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes-kb", type=int, nargs="+", default=[8, 16, 32, 64, 128, 256, 512, 1024])
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args(argv)
    with Launcher() as run:
        never, always = str(1 << 62), "1"
        apps = {"inline": run.start("echo", name=f"thr-inline-{os.getpid()}",
                                    env={"MUPIF_LITE_SHM_MIN": never, "MUPIF_LITE_SHM_REPLY_MIN": never}),
                "shm": run.start("echo", name=f"thr-shm-{os.getpid()}",
                                 env={"MUPIF_LITE_SHM_MIN": always, "MUPIF_LITE_SHM_REPLY_MIN": always})}
        pids = {k: run.apps[i].proc.pid for i, k in enumerate(apps)}
        caller_min = {"inline": 1 << 62, "shm": 1}
        print(f"{'size':>8s} {'call':8s} {'path':6s} {'p50 us':>8s} {'caller cpu us':>14s} {'app cpu us':>11s}")
        for kb in a.sizes_kb:
            field = Field("displacement", np.random.default_rng(kb).random((kb * 1024 // 24, 3)))
            for app in apps.values():
                app.setField(field)
            for call in ("setField", "getField"):
                fn = {"setField": lambda app: app.setField(field), "getField": lambda app: app.getField("displacement", 0.0)}[call]
                wall = {k: [] for k in apps}
                cpu = {k: [0.0, 0.0] for k in apps}
                for _ in range(a.rounds):
                    for _ in range(a.calls):
                        for path, app in apps.items():   # alternate call by call
                            run.node.shm_payload_min = caller_min[path]
                            c0, a0, t0 = own_cpu_s(), app_cpu_s(pids[path]), time.perf_counter()
                            fn(app)
                            wall[path].append(time.perf_counter() - t0)
                            cpu[path][0] += own_cpu_s() - c0
                            cpu[path][1] += app_cpu_s(pids[path]) - a0
                n = a.rounds * a.calls
                for path in apps:
                    print(f"{kb:6d}KB {call:8s} {path:6s} {statistics.median(wall[path]) * 1e6:8.0f} "
                          f"{cpu[path][0] / n * 1e6:14.0f} {cpu[path][1] / n * 1e6:11.0f}", flush=True)
        run.node.shm_payload_min = caller_min["inline"]
    print(f"load: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
