"""The YADE bench rows run (small sizes; no timing assertions: the numbers are for `mupif-lite bench dem`)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from apps.dem_app.yade_backend import bench
from apps.dem_app.yade_backend.env import yade_missing_reason

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")

KEYS = {"engine", "N", "threads", "steps", "ms_per_step", "ms_median", "particle_steps_per_s", "contacts_per_particle"}


@pytest.mark.skipif(shutil.which("yade") is None, reason="the yade launcher is not on PATH")
def test_yade_bench_rows_backend_and_raw_share_the_scene():
    rows = bench.yade_rows(300, warmup=3000, steps=200)
    assert [r["engine"] for r in rows] == ["yade via YadeBackend", "yade raw bench_deposit.py"]
    for r in rows:
        assert KEYS <= set(r) and r["N"] == 300 and r["steps"] == 200 and r["ms_per_step"] > 0
    # the same makeCloud, dt and physics: the same time step to the last digit
    assert rows[0]["dt"] == pytest.approx(rows[1]["dt"], rel=1e-12)
    assert "YadeBackend / raw" in bench.format_rows(rows)


def test_yade_bench_cloud_is_makecloud(tmp_path):
    path = bench.save_cloud(200, tmp_path / "c.npz")
    d = np.load(path)
    c, r, L = d["centers"], d["radii"], float(d["L"])
    assert len(r) == 200 and (r >= 0.008 - 1e-12).all() and (r <= 0.012 + 1e-12).all()
    assert (c[:, :2] >= 0).all() and (c[:, :2] <= L).all()
    dist = np.linalg.norm(c[:, None] - c[None], axis=2) + np.eye(len(r))
    assert (dist >= (r[:, None] + r[None]) * (1 - 1e-9)).all()       # a cloud: no overlaps


# --- `mupif-lite bench dem`: the three rows per N, made by the project in one run ------------------------
@pytest.mark.skipif(bench.raw_missing_reason() is not None, reason=f"{bench.raw_missing_reason()}")
def test_dem_bench_runs_builtin_raw_yade_and_yade_backend_side_by_side():
    import sys

    from apps.dem_app.bench import bench as dem_bench
    lines: list[str] = []
    out = dem_bench([300], "builtin", warmup=400, steps=100, log=lines.append)
    rows, m = out["rows"], out["metrics"]
    assert [r["engine"] for r in rows] == ["builtin", "yade-raw", "yade-backend"]
    assert all(r["N"] == 300 and r["steps"] == 100 and r["particle_steps_per_s"] > 0 for r in rows)
    # builtin and YadeBackend time the same scene (packing.deposition_scene): the same dt to the last digits;
    # the raw script's own makeCloud differs in the radii drawn, so its dt (min radius) agrees to ~1e-2
    assert rows[2]["dt"] == pytest.approx(rows[0]["dt"], rel=1e-12)
    assert rows[1]["dt"] == pytest.approx(rows[0]["dt"], rel=2e-2)
    assert m["builtin_over_yade_backend_300"] == pytest.approx(
        rows[0]["particle_steps_per_s"] / rows[2]["particle_steps_per_s"], rel=1e-12)
    assert m["yade_ratio_300"] == pytest.approx(rows[0]["particle_steps_per_s"] / rows[1]["particle_steps_per_s"],
                                                rel=1e-12)
    assert m["yade_backend_particle_steps_per_s_300"] == rows[2]["particle_steps_per_s"]
    text = "\n".join(lines)
    assert "builtin / yade-raw" in text and "builtin / yade-backend" in text and "yade-backend / yade-raw" in text
    assert "apps.dem_app.yade_backend.backend" not in sys.modules       # YADE ran in its own python only


def test_dem_bench_backend_yade_is_timed_in_the_yade_python_and_no_yade_skips():
    import sys

    from apps.dem_app.bench import bench as dem_bench
    out = dem_bench([200], "yade", warmup=300, steps=50, with_yade=False, log=lambda s: None)
    assert [r["engine"] for r in out["rows"]] == ["yade-backend"]
    assert out["metrics"]["yade_backend_particle_steps_per_s_200"] == out["rows"][0]["particle_steps_per_s"]
    assert not any(k.startswith(("yade_ratio", "builtin_over")) for k in out["metrics"])
    assert "apps.dem_app.yade_backend.backend" not in sys.modules
