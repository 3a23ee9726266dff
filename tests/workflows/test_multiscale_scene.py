"""`mupif-lite run uniaxial-strain --quick` end to end (in-process apps): the JSON metrics the issue
names, the PNG, the macro and RVE PVD/VTU series, and a bad option refused by name."""
from __future__ import annotations

import json

import pytest

from workflows.scenes import uniaxial_strain


def test_quick_run_writes_metrics_png_and_pvd(tmp_path):
    out, js = tmp_path / "run", tmp_path / "m.json"
    code = uniaxial_strain.main(["--quick", "--steps", "3", "--tangent", "analytic", "--inprocess", "--workers", "1",
                                 "--out", str(out), "--json", str(js), "--cache", str(tmp_path / "cache")])
    assert code == 0
    m = json.loads(js.read_text())["metrics"]
    for key in ("gauss_points", "rve_runs", "modulus_ratio_materials", "newton_iterations_mean", "wall_s",
                "overhead_fraction"):
        assert key in m
    assert (m["gauss_points"], m["rve_runs"], m["newton_iterations_mean"]) == (16, 2, 1.0)
    assert m["modulus_ratio_materials"] == pytest.approx(2.0, rel=0.02)      # measured 1.99998
    assert (out / "uniaxial_strain.png").stat().st_size > 10_000
    assert len(list((out / "fem").glob("fem_*.vtu"))) == 3 and (out / "fem" / "fem.pvd").is_file()
    assert len(list((out / "rve").glob("dem_rve*.pvd"))) == 2                # one series per RVE run
    assert len(list((out / "rve").glob("dem_rve*.vtu"))) == 6


def test_bad_layout_is_refused_by_name():
    from mupif_lite.errors import InvalidInput
    with pytest.raises(InvalidInput, match="layout 'diagonal'"):
        uniaxial_strain.oedometer_problem(layout="diagonal")
