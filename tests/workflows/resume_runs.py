"""What the killed-and-resumed runs of tests/workflows/test_checkpoint_resume*.py share: run a scene through the
CLI, SIGKILL it once its first checkpoint is on disk, resume it, and compare with the uninterrupted run.

The scenes are split over two test files (surface and contact; volume and FE²) only so that a parallel test run
(pytest-xdist, ``--dist loadfile``) gives them to two workers: each case is independent of the others.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mupif_lite import checkpoint as ckpt

ROOT = Path(__file__).resolve().parents[2]
YADE_REL = 1e-4   # YADE demo, resumed at 900 of 1000 steps: measured 5.2e-5 relative (F/W, reaction, deflection; 1.4e-5 at 500 of 600 on an earlier machine)
TIMING = ("overhead_fraction", "placement", "worker_locations")  # and every *_s (a time) and checkpoint_* (its
# cost); placement and worker_locations name the apps, whose names hold the process id


def cli(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "mupif_lite.cli", "run", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def finish(p: subprocess.Popen, timeout: float = 600) -> str:
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, f"exit {p.returncode}: {err[-2000:]}"
    return err


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except OSError:
                pass
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def kill_after_first_checkpoint(args: list[str], run_dir: Path) -> dict:
    """Start the run, SIGKILL it when its first checkpoint is on disk; returns that checkpoint's meta."""
    p = cli(*args)
    path = run_dir / ckpt.CHECKPOINT_NAME
    deadline = time.time() + 600
    while not path.exists():
        assert p.poll() is None, f"the run ended before its first checkpoint: {p.communicate()[1][-2000:]}"
        assert time.time() < deadline
        time.sleep(0.01)
    apps = children(p.pid)
    os.kill(p.pid, signal.SIGKILL)
    p.communicate()
    meta = ckpt.read_meta(path)
    assert not meta["finished"], "killed too late: the run had finished; give it more steps"
    t_end = time.time() + 15
    while any(alive(a) for a in apps) and time.time() < t_end:
        time.sleep(0.05)
    assert apps and not [a for a in apps if alive(a)], "the apps outlived their killed workflow"
    return {"meta": meta, "pids": [p.pid, *apps]}


def comparable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items()
            if k not in TIMING and not k.endswith("_s") and not k.startswith("checkpoint_")}


def final_vtu_fields(run_dir: Path, pattern: str) -> dict[str, np.ndarray]:
    import meshio
    last = sorted(run_dir.glob(pattern))[-1]
    return {f"{last.name}:{k}": v for k, v in meshio.read(last).point_data.items()}


def assert_same_run(resumed: Path, reference: Path, json_name: str, vtu_patterns: list[str]) -> None:
    a, b = json.loads((resumed / json_name).read_text()), json.loads((reference / json_name).read_text())
    a, b = a.get("metrics", a), b.get("metrics", b)
    assert comparable(a) == comparable(b)                      # exact equality of every number
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (resumed, reference))
    assert sa["rows"] == sb["rows"]
    assert comparable(sa["metrics"]) == comparable(sb["metrics"])
    for pattern in vtu_patterns:
        fa, fb = final_vtu_fields(resumed, pattern), final_vtu_fields(reference, pattern)
        assert fa.keys() == fb.keys()
        for k in fa:
            assert np.array_equal(fa[k], fb[k]), k
        pvd = pattern.rsplit("_", 1)[0] + ".pvd"
        assert (resumed / pvd).read_text() == (reference / pvd).read_text()   # every output step indexed once


def no_shm_of(pids: list[int]) -> list[str]:
    return [p for p in os.listdir("/dev/shm") if any(p.startswith(f"mupif-lite-{pid}-") for pid in pids)]


SCENES = {
    # surface (the main job): DEM spheres settling on an FEM block, staggered; no --json: summary.json
    "demo": (["--spheres", "200", "--steps", "400", "--report-every", "50"], 50, ["fem_*.vtu", "dem_0_*.vtu"]),
    # contact: explicit FEM + the DEM app's element-surface contact; the impactor (2 m/s) hits at step ~160
    "cantilever-impact": (["--quick", "--steps", "1500", "--speed", "2"], 150, ["fem_*.vtu"]),
    # volume: the beam with a DEM core, master-slave, iterated per load step (5 steps of ~2 s)
    "three-point-bending": (["--quick"], 2, []),
    # the same beam, Arlequin with a penalty tie: the DEM's ties, bond weights and its tie-shortened step
    "three-point-bending/arlequin-penalty": (["--quick", "--method", "arlequin", "--tie", "penalty"], 2, []),
    # FE²: nonlinear FEM, a periodic RVE farm on two DEM processes (the committed RVE states are checkpointed)
    "uniaxial-strain": (["--quick", "--workers", "2"], 3, ["fem/fem_*.vtu"]),
    # surface: FEM tire on a DEM soil, staggered, quasi-static relaxation inside every DEM solveStep
    "soil-tire": (["--quick", "--steps", "24"], 4, ["fem_*.vtu", "dem_0_*.vtu"]),
}

SURFACE_AND_CONTACT = ["cantilever-impact", "demo", "soil-tire"]        # test_checkpoint_resume.py
VOLUME_AND_FE2 = ["three-point-bending", "three-point-bending/arlequin-penalty", "uniaxial-strain"]  # ..._volume.py
assert sorted(SURFACE_AND_CONTACT + VOLUME_AND_FE2) == sorted(SCENES), "every scene is resumed by one test file"


def check_killed_run_resumes_bit_for_bit(case: str, tmp_path: Path) -> None:
    args, every, vtus = SCENES[case]
    scene = case.split("/")[0]       # a key "scene/variant" runs the scene with the variant's arguments
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    json_args = (lambda d: []) if scene == "demo" else (lambda d: ["--json", str(d / "out.json")])
    finish(cli(scene, *args, "--out", str(reference), *json_args(reference)))
    first = kill_after_first_checkpoint([scene, *args, "--checkpoint-every", str(every), "--out", str(killed),
                                         *json_args(killed)], killed)
    assert first["meta"]["step"] % every == 0 and first["meta"]["argv"][:len(args)] == args
    err = finish(cli(scene, "--resume", str(killed)))
    assert f"resumed from {killed / ckpt.CHECKPOINT_NAME} at coupling step" in err
    assert_same_run(killed, reference, "summary.json" if scene == "demo" else "out.json", vtus)
    assert not no_shm_of(first["pids"]), "shared-memory files of the killed processes are left in /dev/shm"
    assert ckpt.read_meta(killed)["finished"]
    done = cli(scene, "--resume", str(killed))
    _, err = done.communicate(timeout=60)
    assert done.returncode == 2 and "the run is finished" in err


