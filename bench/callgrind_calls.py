"""Instructions per tiny call, counted by valgrind's callgrind: independent of the machine's load, unlike
the timings of ``mupif-lite bench transport``.

    python -m bench.callgrind_calls [--side app|caller] [--calls 1000] [--kinds zenoh api getprop]

``--side app`` runs the echo app and the bare Zenoh replier under callgrind (the caller runs natively);
``--side caller`` runs this process (the caller, which is also the router) under callgrind. For each kind
the counters are zeroed, ``--calls`` calls are made, and the counts are dumped; the first dump of a
process is discarded (it carries the set-up of the zeroing itself). Kinds: ``zenoh`` (the bench's bare
floor: a querier's get, replied from the callback), ``api`` (``getCriticalTimeStep()``), ``getprop``
(``getProperty("time_step", 0.0)``), and array-carrying calls with N float64 values (N/3 rows of a vector
field): ``set:N`` (``setField``), ``get:N`` (``getField`` of the field just set), ``batch:N`` (the contact
workflow's batch ``[setField(positions), solveStep(ts), getField(forces, t, "surface")]``, the reply a
field with indices and meta, as the DEM app sends it). Printed per call: all instructions, and those of the Python
interpreter plus its json and struct modules (the part our code adds). Zenoh's own share moves by about
±3k with the wall time per call under valgrind (its timers).
"""
from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable

import numpy as np

_PYTHON_OBJECTS = ("libpython", "_json.", "_struct.")


def self_costs(path: str) -> dict[str, int]:
    """Instructions per object file (self cost, calls not double-counted) of one callgrind dump."""
    names: dict[str, str] = {}
    current, per_object = "?", collections.Counter()
    skip_next = False
    for line in open(path):
        if skip_next:  # the line after calls= holds the inclusive cost of that call
            skip_next = False
            continue
        if line.startswith(("ob=", "cob=")):  # an object's name is given at its first use, either way
            m = re.match(r"c?ob=\((\d+)\)(?:\s+(.*))?", line.strip())
            if m:
                if m.group(2):
                    names[m.group(1)] = m.group(2)
                if line.startswith("ob="):
                    current = names.get(m.group(1), m.group(1))
        elif line.startswith("calls="):
            skip_next = True
        elif line[:1].isdigit() or line[:1] in "+-*":
            parts = line.split()
            if len(parts) >= 2:
                per_object[current] += int(parts[1])
    return per_object


def _control(flag: str, pid: int) -> None:
    subprocess.run(["callgrind_control", flag, str(pid)], check=True, stdout=subprocess.DEVNULL)


def _measure(kinds: list[str], calls: int, under_valgrind: str | None, out_dir: str) -> list[tuple[str, int]]:
    """Make the calls; return (kind, pid of the process whose counters were dumped) in dump order."""
    from mupif_lite import bench_transport
    from mupif_lite.launch import Launcher
    dumped: list[tuple[str, int]] = []
    with Launcher() as run:
        app = run.start("echo", name=f"cg-echo-{os.getpid()}", python=under_valgrind, start_timeout=600, timeout=600)
        app.initialize()
        executable = sys.executable
        sys.executable = under_valgrind or executable
        try:
            bare = bench_transport.BareZenoh(run.node, start_timeout=600)
        finally:
            sys.executable = executable
        try:
            fns = {"zenoh": bare.get, "api": app.getCriticalTimeStep, "getprop": lambda: app.getProperty("time_step", 0.0)}
            targets = {"zenoh": bare.proc.pid, "api": run.apps[0].proc.pid, "getprop": run.apps[0].proc.pid}
            prepare: dict[str, Callable[[], Any]] = {}
            for kind in kinds:
                if ":" in kind:
                    fns[kind], targets[kind] = array_call(app, kind), run.apps[0].proc.pid
                    prepare[kind] = fns[kind].prepare
            warm_up = ["api", "zenoh"] if under_valgrind else ["api"]  # the first dump of each process is discarded
            for kind in warm_up + kinds:
                fn, pid = fns[kind], (targets[kind] if under_valgrind else os.getpid())
                prepare.get(kind, lambda: None)()
                for _ in range(30):
                    fn()
                _control("-z", pid)
                for _ in range(calls):
                    fn()
                _control("-d", pid)
                dumped.append((kind, pid))
        finally:
            bare.close()
    return dumped


def array_call(app, kind: str) -> Callable[[], Any]:
    """The call of an array kind (``set:N``, ``get:N``, ``batch:N``) on the echo ``app``; its ``prepare()``
    stores what the call reads, before the call's turn."""
    from mupif_lite.field import Field
    from mupif_lite.timestep import TimeStep
    what, n = kind.split(":")
    values = np.random.default_rng(int(n)).random((int(n) // 3, 3))
    field = Field("displacement", values, time=0.5)
    rows = len(values) // 10   # batch: the loaded rows' forces come back, a tenth of the surface
    forces = Field("external_force", values[:rows], indices=np.arange(rows), meta={"gap": 0.1, "compute_time": 1e-4})
    ts = TimeStep(3, 0.3, 0.1)
    calls = {"set": (lambda: app.setField(field), lambda: None),
             "get": (lambda: app.getField("displacement", 0.5), lambda: app.setField(field)),
             "batch": (lambda: app.batch([("setField", field), ("solveStep", ts), ("getField", "external_force", 0.2, "surface")]),
                       lambda: app.setField(forces))}
    if what not in calls:
        raise ValueError(f"unknown array kind {kind!r} (set:N, get:N, batch:N)")
    fn, prepare = calls[what]
    fn.prepare = prepare  # type: ignore[attr-defined]
    return fn


def _kind(text: str) -> str:
    if text in ("zenoh", "api", "getprop") or re.fullmatch(r"(set|get|batch):\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: expected zenoh, api, getprop, set:N, get:N or batch:N")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.callgrind_calls", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--side", choices=("app", "caller"), default="app")
    p.add_argument("--calls", type=int, default=1000)
    p.add_argument("--kinds", nargs="+", type=_kind, default=["zenoh", "api", "getprop"])
    p.add_argument("--inner", help=argparse.SUPPRESS)  # the re-run of this script under valgrind (--side caller)
    a = p.parse_args(argv)
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        print("valgrind (with callgrind_control) is not installed", file=sys.stderr)
        return 2
    out_dir = a.inner or tempfile.mkdtemp(prefix="mupif-callgrind-")
    valgrind = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_dir}/cg.%p.out", "-q"]
    if a.side == "caller" and not a.inner:
        cmd = valgrind + [sys.executable, "-m", "bench.callgrind_calls", "--side", "caller", "--calls", str(a.calls),
                          "--kinds", *a.kinds, "--inner", out_dir]
        return subprocess.run(cmd).returncode
    wrapper = None
    if a.side == "app":
        wrapper = os.path.join(out_dir, "python-under-callgrind")
        with open(wrapper, "w") as f:
            f.write("#!/bin/sh\nexec " + " ".join(valgrind) + f" {sys.executable} \"$@\"\n")
        os.chmod(wrapper, 0o755)
    dumped = _measure(a.kinds, a.calls, wrapper, out_dir)
    time.sleep(0.5)
    seen: collections.Counter = collections.Counter()
    print(f"instructions per call ({a.side} side, {a.calls} calls each): total / Python interpreter + json + struct")
    for kind, pid in dumped:
        seen[pid] += 1
        if seen[pid] == 1:
            continue
        path = f"{out_dir}/cg.{pid}.out.{seen[pid]}"
        if not glob.glob(path):
            print(f"  {kind}: no dump {path}", file=sys.stderr)
            continue
        costs = self_costs(path)
        python = sum(c for ob, c in costs.items() if any(k in ob for k in _PYTHON_OBJECTS))
        print(f"  {kind:12s} {sum(costs.values()) / a.calls:10,.0f} / {python / a.calls:8,.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
