"""`mupif-lite bench farm`: the RVE farm's throughput with 1 and 2 worker processes, dedup off and on.

    mupif-lite bench farm [--cell 0.012] [--steps 8] [--json FILE]
    mupif-lite bench farm --hosts [--json FILE]      (as root: 2 workers across network namespaces too)

Every row is the uniaxial-strain scene (seed layout: 16 Gauss points, every DOF prescribed, analytic
tangent: one RVE solve per Gauss point per load step) run in a fresh process with its apps as processes.
RVE-steps/s = RVE solves (restore, strain, relax, stress, eq. 17) in the load steps / wall time of the
load steps. Parallel efficiency = (rate with 2 workers) / (2 x rate with 1 worker), dedup off (16 RVEs).
Timings are only comparable inside one run of the bench (the machine may be shared).

``--hosts``: dedup off, 1 and 2 local workers, then 2 DEM apps placed by Dask on two network-namespace
hosts (router, scheduler and workflow on a third, joined by veth pairs on a bridge: the test hosts of
tests/distributed/netns.py), and the cost of a tiny remote call: p50 of ``ping`` on an echo app placed
by Dask on the workflow's own host (loopback) and on another host (across the veth), same router.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

PING_CALLS, PING_ROUNDS = 400, 3


def run_row(workers: int, dedup: bool, cell: float, steps: int,
            runner: Callable[[list[str]], subprocess.CompletedProcess] | None = None) -> dict[str, Any]:
    runner = runner or (lambda cmd: subprocess.run(cmd, capture_output=True, text=True))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, "-m", "workflows.scenes.uniaxial_strain", "--tangent", "analytic", "--layout", "seed",
               "--cell", str(cell), "--steps", str(steps), "--strain", str(-5e-4 * steps), "--workers", str(workers),
               "--out", tmp, "--json", str(out), "--no-output"] + ([] if dedup else ["--no-dedup"])
        done = runner(cmd)
        if done.returncode != 0:
            raise RuntimeError(f"bench farm: {' '.join(cmd[2:])} failed: {done.stderr.strip().splitlines()[-3:]}")
        m = json.loads(out.read_text())["metrics"]
    return {"workers": workers, "dedup": dedup, "rve_runs": m["rve_runs"], "spheres": m["rve_spheres"]["soft"],
            "rve_solves": m["rve_evaluations_run"], "wall_s": m["wall_s"], "overhead_fraction": m["overhead_fraction"],
            "rve_steps_per_s": m["rve_evaluations_run"] / m["wall_s"], "placement": m.get("placement")}


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench farm", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cell", type=float, default=0.012, help="RVE cell size (0.012: ~260 spheres of r = 1 mm)")
    p.add_argument("--steps", type=int, default=8, help="load steps of every row")
    p.add_argument("--json", help="write {rows, metrics} here")
    p.add_argument("--hosts", action="store_true", help="dedup off: 1, 2 local workers and 2 across network "
                   "namespaces placed by Dask (root), and the tiny-call p50 across a veth against loopback")
    a = p.parse_args(argv)
    if a.hosts:
        return bench_hosts(a)
    plan = [(1, False), (2, False), (1, True), (2, True)]
    rows = []
    for workers, dedup in plan:
        rows.append(run_row(workers, dedup, a.cell, a.steps))
        r = rows[-1]
        print(f"  done: {workers} worker(s), dedup {'on' if dedup else 'off'}: {r['wall_s']:.2f} s", flush=True)
    one = rows[0]["rve_steps_per_s"]
    print(f"\n{'workers':>7} {'dedup':>5} {'rve runs':>8} {'spheres':>7} {'solves':>6} {'wall s':>7} {'RVE-steps/s':>11} "
          f"{'speedup':>7} {'overhead':>8}")
    for r in rows:
        r["speedup_vs_1_no_dedup"] = (rows[0]["wall_s"] / r["wall_s"])
        print(f"{r['workers']:7d} {'on' if r['dedup'] else 'off':>5} {r['rve_runs']:8d} {r['spheres']:7d} {r['rve_solves']:6d} "
              f"{r['wall_s']:7.2f} {r['rve_steps_per_s']:11.1f} {r['speedup_vs_1_no_dedup']:7.2f} {r['overhead_fraction']:8.3f}")
    metrics = {"rve_steps_per_s_1": one, "rve_steps_per_s_2": rows[1]["rve_steps_per_s"],
               "parallel_efficiency_2": rows[1]["rve_steps_per_s"] / (2 * one),
               "dedup_wall_speedup_1": rows[0]["wall_s"] / rows[2]["wall_s"]}
    print(f"\nparallel efficiency with 2 workers (dedup off, 16 RVEs): {metrics['parallel_efficiency_2']:.3f}; "
          f"dedup (16 -> 2 RVE runs) makes 1 worker {metrics['dedup_wall_speedup_1']:.2f}x faster")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "metrics": metrics}, indent=1))
    return 0


PING_SCRIPT = """
import json, sys, time
import numpy as np
from mupif_lite.workflow import AppSet
calls, rounds, hosts = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4:]
with AppSet("dask", scheduler=sys.argv[1]) as apps:
    echo = {h: apps.get("echo", host=h) for h in hosts}
    times = {h: [] for h in hosts}
    for _ in range(rounds):                     # interleaved: both paths see the same load
        for h, app in echo.items():
            for _ in range(50):
                app.ping()
            for _ in range(calls):
                t0 = time.perf_counter(); app.ping(); times[h].append(time.perf_counter() - t0)
print(json.dumps({h: {"p50_us": 1e6 * float(np.median(t)), "p99_us": 1e6 * float(np.percentile(t, 99))}
                  for h, t in times.items()}))
"""


def bench_hosts(a: argparse.Namespace) -> int:
    rows = [run_row(w, False, a.cell, a.steps) for w in (1, 2)]
    for r in rows:
        r["where"] = "local"
    metrics: dict[str, Any] = {}
    remote = _across_namespaces(a)
    if isinstance(remote, str):
        print(f"bench farm --hosts: the rows across namespaces are skipped: {remote}")
    else:
        rows.append(remote["row"])
        metrics.update(remote["ping"])
    one = rows[0]["rve_steps_per_s"]
    print(f"\n{'where':>18} {'workers':>7} {'rve runs':>8} {'solves':>6} {'wall s':>7} {'RVE-steps/s':>11} {'efficiency':>10}")
    for r in rows:
        r["efficiency"] = r["rve_steps_per_s"] / (r["workers"] * one)
        print(f"{r['where']:>18} {r['workers']:7d} {r['rve_runs']:8d} {r['rve_solves']:6d} {r['wall_s']:7.2f} "
              f"{r['rve_steps_per_s']:11.1f} {r['efficiency']:10.3f}")
    metrics.update({f"efficiency_{r['where']}_{r['workers']}": r["efficiency"] for r in rows})
    if "ping_veth_p50_us" in metrics:
        print(f"\ntiny call (ping through the router, p50 / p99 of {PING_ROUNDS} x {PING_CALLS}): loopback "
              f"{metrics['ping_loopback_p50_us']:.0f} / {metrics['ping_loopback_p99_us']:.0f} us, across a veth "
              f"{metrics['ping_veth_p50_us']:.0f} / {metrics['ping_veth_p99_us']:.0f} us; remote / local p50 = "
              f"{metrics['ping_remote_over_local']:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "metrics": metrics}, indent=1))
    return 0


def _across_namespaces(a: argparse.Namespace) -> dict[str, Any] | str:
    """The cluster row and the ping costs, or why they cannot be measured here."""
    tests = Path(__file__).resolve().parent.parent / "tests" / "distributed"
    sys.path.insert(0, str(tests))                   # the test hosts live with the tests that use them
    try:
        from dask_cluster import DaskCluster
        from netns import Hosts, netns_unavailable_reason
    except ImportError as exc:
        return f"cannot import the test hosts ({exc}; is dask[distributed] installed?)"
    reason = netns_unavailable_reason()
    if reason is not None:
        return reason
    with tempfile.TemporaryDirectory() as tmp, Hosts(["head", "w1", "w2"]) as hosts:
        cluster = DaskCluster(lambda host, argv, log, **kw: hosts.popen(host, argv, log=log, **kw), "head",
                              hosts.addr("head"), Path(tmp), run_on_head=lambda argv, timeout: hosts.run("head", argv, timeout=timeout))
        cluster.start({"head": ("echo", hosts.addr("head"), 0), "w1": ("fem,dem,echo", hosts.addr("w1"), 1),
                       "w2": ("dem", hosts.addr("w2"), 1)})
        env = {"MUPIF_LITE_CLUSTER": cluster.scheduler, "MUPIF_LITE_CONNECT": cluster.router, "MUPIF_LITE_LEASE_MS": "2000"}
        row = run_row(2, False, a.cell, a.steps, runner=lambda cmd: hosts.run("head", cmd, timeout=900, env=env))
        row["where"] = "2 netns hosts"
        done = hosts.run("head", [sys.executable, "-c", PING_SCRIPT, cluster.scheduler, str(PING_CALLS), str(PING_ROUNDS),
                                  hosts.addr("head"), hosts.addr("w1")], timeout=300,
                         env={"MUPIF_LITE_CONNECT": cluster.router})
        if done.returncode != 0:
            raise RuntimeError(f"bench farm --hosts: the ping run failed: {done.stderr[-1500:]}")
        ping = json.loads(done.stdout.strip().splitlines()[-1])
        local, veth = ping[hosts.addr("head")], ping[hosts.addr("w1")]
        cluster.close()
    return {"row": row, "ping": {"ping_loopback_p50_us": local["p50_us"], "ping_loopback_p99_us": local["p99_us"],
                                 "ping_veth_p50_us": veth["p50_us"], "ping_veth_p99_us": veth["p99_us"],
                                 "ping_remote_over_local": veth["p50_us"] / local["p50_us"]}}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] != "bench":
        print("usage: mupif-lite bench farm [options]  (see --help)", file=sys.stderr)
        return 2
    return bench(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
