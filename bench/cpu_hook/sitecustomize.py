"""Measurement hook (bench/contact_cpu.py puts this folder first on the apps' PYTHONPATH): every Application's
solveStep adds its thread CPU (time.thread_time) into a small mmap'd file $MUPIF_CPU_HOOK_DIR/<pid> (float64 slot
0), and the cyclic garbage collector's CPU (gc.callbacks, start to stop) into slot 1, so that a bench can subtract
the apps' compute from their process CPU and see what the collector takes. Costs two clock reads and a store per
solveStep and per collection."""
import os

if os.environ.get("MUPIF_CPU_HOOK_DIR"):
    import gc
    import mmap
    import struct
    import time

    TOTAL = [0.0, 0.0]   # this process's solveStep thread CPU and gc CPU, s (read directly when the apps run in-process)

    def _install() -> None:
        from mupif_lite import api
        path = os.path.join(os.environ["MUPIF_CPU_HOOK_DIR"], str(os.getpid()))
        with open(path, "wb") as f:
            f.write(b"\0" * 16)
        fd = os.open(path, os.O_RDWR)
        buf = mmap.mmap(fd, 16)
        total = TOTAL
        inner = api.Application.solveStep

        def solveStep(self, tstep):
            if type(self).__module__.startswith("workflows"):  # a workflow (an Application too): not an app's compute
                return inner(self, tstep)
            t0 = time.thread_time()
            try:
                return inner(self, tstep)
            finally:
                total[0] += time.thread_time() - t0
                struct.pack_into("d", buf, 0, total[0])
        api.Application.solveStep = solveStep
        started = [0.0]

        def on_gc(phase, info):
            if phase == "start":
                started[0] = time.thread_time()
            else:
                total[1] += time.thread_time() - started[0]
                struct.pack_into("d", buf, 8, total[1])
        gc.callbacks.append(on_gc)

    _install()
