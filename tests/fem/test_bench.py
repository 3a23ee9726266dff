"""`bench --quick` writes the table and the JSON the issue asks for (values checked, never timings)."""
from __future__ import annotations

import json

from apps.fem_app import cli
from apps.fem_app.bench import REFERENCE_W


def test_quick_bench_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--quick", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "hex8_assembly_speedup" in text and "explicit_step_ratio" in text
    data = json.loads(out.read_text())
    assert {"hex8_assembly_speedup", "resolve_ratio", "explicit_step_ratio"} <= set(data["metrics"])
    rows = {(r["element"], tuple(r["divisions"])): r for r in data["rows"]}
    assert {"hexahedron", "tetra", "tetra10", "hexahedron20", "hexahedron27"} == {e for e, _ in rows}
    for r in data["rows"]:
        assert r["error_pct"] == 100 * (r["w"] - REFERENCE_W) / REFERENCE_W
    # discretisation errors of the coarse meshes (anchors/fem.md trend): hex8 and tet4 too stiff, tet10 close
    assert -15 < rows[("hexahedron", (20, 2, 2))]["error_pct"] < 0
    assert -1.0 < rows[("tetra10", (20, 2, 2))]["error_pct"] < 0

    # solver rows: every solver's tip deflection equals the direct one
    solvers = {r["solver"] for r in data["solver_rows"]}
    assert {"superlu", "amg-cg"} <= solvers
    for r in data["solver_rows"]:
        assert r["w_rel_diff_direct"] < 1e-6    # measured 8e-13 (CG to relative residual 1e-8)
        if r["solver"] == "amg-cg":
            assert r["iterations"] >= 1 and r["rtol"] == 1e-8
    assert data["metrics"]["amg_over_superlu"] > 0 and data["metrics"]["amg_w_rel_diff_direct"] < 1e-6
