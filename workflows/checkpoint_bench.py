"""`mupif-lite bench checkpoint`: what a checkpoint costs in each scene, against its coupling step.

    mupif-lite bench checkpoint [--scenes demo cantilever-impact ...] [--json FILE]

Each scene runs once as `mupif-lite run SCENE ARGS --checkpoint-every K --out TMP` (apps as processes, K =
a tenth of its steps); its summary.json has the checkpoint count, the last one's size and the mean time
to gather the apps' states (call_async, all apps at once) and to write the HDF5 file. The step time is
the scene's own wall_s / coupling_steps in the same run.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

RUNS = {  # scene -> (arguments, coupling steps)
    "demo": (["--spheres", "400", "--steps", "1200"], 1200),
    "cantilever-impact": (["--quick"], 2500),
    "soil-tire": (["--quick"], 60),
    "three-point-bending": (["--quick"], 5),
    "uniaxial-strain": (["--quick", "--workers", "2"], 10),
}


def measure(scene: str) -> dict:
    args, steps = RUNS[scene]
    every = max(1, steps // 10)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "mupif_lite.cli", "run", scene, *args, "--checkpoint-every", str(every), "--out", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"bench checkpoint: {' '.join(cmd[3:])} failed: {done.stderr.strip().splitlines()[-1:]}")
        m = json.loads((Path(tmp) / "summary.json").read_text())["metrics"]
    step = m["wall_s"] / m["coupling_steps"]
    cost = m["checkpoint_gather_s"] + m["checkpoint_write_s"]
    return {"scene": scene, "args": " ".join(args), "steps": m["coupling_steps"], "every": every, "step_ms": 1e3 * step,
            "writes": m["checkpoint_writes"], "mbytes": m["checkpoint_bytes"] / 1e6,
            "gather_ms": 1e3 * m["checkpoint_gather_s"], "write_ms": 1e3 * m["checkpoint_write_s"],
            "cost_in_steps": cost / step, "overhead_at_every": cost / (every * step)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench checkpoint", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="*", default=list(RUNS), choices=list(RUNS))
    p.add_argument("--json", help="write {rows} here")
    argv = sys.argv[1:] if argv is None else argv
    a = p.parse_args(argv[1:] if argv[:1] == ["bench"] else argv)    # `mupif-lite bench checkpoint` forwards "bench"
    rows = []
    print(f"{'scene':>20} {'steps':>6} {'every':>6} {'step ms':>9} {'MB':>7} {'gather ms':>9} {'write ms':>9} "
          f"{'cost/step':>9} {'overhead':>8}")
    for scene in a.scenes:
        r = measure(scene)
        rows.append(r)
        print(f"{r['scene']:>20} {r['steps']:6d} {r['every']:6d} {r['step_ms']:9.2f} {r['mbytes']:7.2f} "
              f"{r['gather_ms']:9.1f} {r['write_ms']:9.1f} {r['cost_in_steps']:9.2f} {r['overhead_at_every']:8.2%}",
              flush=True)
    print("cost/step: one checkpoint (gather + write) in coupling steps; overhead: that cost over K steps")
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
