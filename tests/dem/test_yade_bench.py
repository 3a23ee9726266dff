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
