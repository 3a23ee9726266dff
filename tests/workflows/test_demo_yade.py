"""`mupif-lite run demo` as a real process on both DEM backends: the same PASS (interface force = weight
within 2 %, base reaction = interface force to 1e-9 W), and with --out a folder that holds the FEM and DEM
series (PVD + VTU) at the same times, readable by meshio (what ParaView loads)."""
from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import pytest

from apps.dem_app.yade_backend.env import yade_missing_reason

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
SPHERES, STEPS, EVERY = 100, 300, 100
N_FACETS, N_FEM_NODES = 128, 243            # the demo's 8 x 8 x 2 hex8 block: 2 triangles per top face


def _series(folder: Path, name: str) -> list[tuple[float, Path]]:
    entries = ET.parse(folder / f"{name}.pvd").getroot().findall("./Collection/DataSet")
    return [(float(e.get("timestep")), folder / e.get("file")) for e in entries]


def run_demo(tmp_path: Path, backend: str) -> str:
    res = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", "demo", "--dem-backend", backend,
                          "--spheres", str(SPHERES), "--steps", str(STEPS), "--report-every", str(EVERY),
                          "--out", str(tmp_path)], capture_output=True, text=True, env=ENV, cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "demo: PASS" in res.stdout, res.stdout
    assert f"DEM ({backend})" in res.stdout
    return res.stdout


def check_both_series(folder: Path) -> None:
    fem, dem = _series(folder, "fem"), _series(folder, "dem_0")
    # one file per output_every coupling steps in each app, at the same simulated times
    assert len(fem) == len(dem) == STEPS // EVERY
    assert [t for t, _ in fem] == [t for t, _ in dem]
    assert [p.name for _, p in fem] == [f"fem_{k * EVERY:05d}.vtu" for k in range(1, STEPS // EVERY + 1)]
    for (_, f), (_, d) in zip(fem, dem):
        mf, md = meshio.read(f), meshio.read(d)
        assert len(mf.points) == N_FEM_NODES and {"displacement", "stress", "reaction_force"} <= set(mf.point_data)
        assert len(md.get_cells_type("vertex")) == SPHERES and len(md.get_cells_type("triangle")) == N_FACETS
        assert {"radius", "velocity", "force"} <= set(md.point_data)


def test_demo_builtin_writes_fem_and_dem_series_time_aligned(tmp_path):
    run_demo(tmp_path, "builtin")
    check_both_series(tmp_path)


@pytest.mark.skipif(yade_missing_reason() is not None, reason=f"YADE not installed: {yade_missing_reason()}")
def test_demo_on_yade_passes_as_a_process(tmp_path):
    run_demo(tmp_path, "yade")
    check_both_series(tmp_path)
