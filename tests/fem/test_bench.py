"""`bench --quick` writes the table and the JSON the issue asks for (values checked, never timings), and the
explicit step's references compute what they stand for."""
from __future__ import annotations

import json

import numpy as np

from apps.fem_app import cli
from apps.fem_app.bench import REFERENCE_PRODUCT, REFERENCE_W, PlainCentralDifference, cantilever, reference_product
from apps.fem_app.model import FemModel
from apps.fem_app.problem import problem_from_dict
from apps.fem_app.solvers import stable_time_step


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
    m = data["metrics"]
    assert m["explicit_same_u_as_plain_step"] is True   # the plain reference step does our step's arithmetic
    assert m["explicit_reference"] == REFERENCE_PRODUCT and m["bare_kx_ms"] > 0


def _cantilever_model(n: int = 2) -> FemModel:
    return FemModel(problem_from_dict(cantilever("hexahedron", n, density=1.0)))


def test_reference_product_is_scipys_k_at_u():
    """The bench's bare product equals scipy's ``K @ u`` bit for bit (the same kernel over the same arrays,
    measured difference 0, so no tolerance: any would hide a changed order), whatever the buffer held."""
    model = _cantilever_model()
    k = model.stiffness
    u = np.random.default_rng(1).standard_normal(model.n_dofs)
    out = np.full(model.n_dofs, np.nan)
    got = reference_product(k, u, out)
    assert got is out and np.array_equal(got, k @ u)
    assert np.array_equal(reference_product(k, 2.0 * u, out), k @ (2.0 * u))   # a reused buffer: zeroed again


def test_plain_reference_step_is_the_textbook_central_difference():
    """The reference step against v += dt M^-1 (f - K u), u += dt v written with allocating numpy (v0 = 0,
    fixed DOFs held): 100 steps at 0.9 x the stable step, the tip moving; max |du| / max |u| measured
    3.1e-14 (the two orders of rounding), tolerance 3e-13."""
    model = _cantilever_model()
    k, mass, fixed, n = model.stiffness, model.lumped_mass, model.fixed_dofs, model.n_dofs
    dt = 0.9 * stable_time_step(k, mass, fixed)[0]
    f = model.load(0.0)
    plain = PlainCentralDifference(k, mass, fixed, dt, f, np.zeros(n))
    free = np.ones(n, bool)
    free[fixed] = False
    inv_mass = np.where(free, 1.0 / np.where(free, mass, 1.0), 0.0)
    u, v = np.zeros(n), np.zeros(n)
    for _ in range(100):
        plain.step()
        v = v + dt * inv_mass * (f - k @ u)
        u = u + dt * v
    assert np.abs(u).max() > 1e-3                          # it moved (4.2e-3 at the tip)
    assert np.abs(plain.u - u).max() <= 3e-13 * np.abs(u).max()
    assert np.all(plain.u[fixed] == 0.0)
