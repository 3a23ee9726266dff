"""Contact analysis (issue 11): FEM bodies under explicit dynamics, contact detection in the DEM app.

Known answers: 1D impact of two identical bars (contact lasts 2L/c, velocities exchange), a bar on a
rigid wall (rebound at the impact speed), a block at rest on another (contact force = weight, penetration
bounded by the penalty's F / (k A)), conservation of force and moment (exact), energy conservation.
"""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.meshgen import box_hex8
from mupif_lite.workflow import AppSet
from workflows.contact import ContactCoupling, two_bars

E, RHO = 1e8, 1000.0
C_BAR = np.sqrt(E / RHO)


def run_bars(wall: bool, length: float = 0.5, cells: int = 20, penalty: float = 4e9, t_end: float = 0.009):
    with AppSet("inprocess") as apps:
        fem = apps.get("fem")
        wf = ContactCoupling(fem, apps.get("dem"), penalty=penalty, progress=False)
        wf.initialize(fem_problem=two_bars(length=length, cells=cells, speed=1.0, wall=wall), steps=1)
        wf.steps = int(np.ceil(t_end / wf.dt))
        summary = wf.run()
        v_left = float(np.mean(fem.getField("velocity", 0.0, "left").values[:, 0]))
        v_right = float(np.mean(fem.getField("velocity", 0.0, "right").values[:, 0]))
    return wf, summary, v_left, v_right


def contact_duration(wf, rows) -> float:
    on = [r["time"] for r in rows if r["contacts"] > 0]
    return on[-1] - on[0] + wf.dt


def test_two_bars_exchange_velocities_after_2L_over_c():
    wf, s, v_left, v_right = run_bars(wall=False)
    duration = contact_duration(wf, s["rows"])
    # measured: duration 4.3 % above 2L/c (the penalty's compliance lengthens it; the limit is 5 %),
    # velocity exchange 0.6 % (-0.9943 and -0.0057 m/s)
    assert duration == pytest.approx(2 * 0.5 / C_BAR, rel=0.05)
    assert v_left == pytest.approx(-1.0, abs=0.05)
    assert v_right == pytest.approx(0.0, abs=0.05)
    m = s["metrics"]
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12   # measured 3e-16 / 1e-17
    assert m["energy_drift_rel"] < 0.02                                           # measured 3.7e-3


def test_bar_on_rigid_wall_rebounds_at_impact_speed():
    wf, s, v_left, v_right = run_bars(wall=True)
    assert v_left == 0.0
    assert v_right == pytest.approx(1.0, rel=0.05)        # measured 0.5 % slower (energy left in the bar's modes)
    # contact duration: measured 5.6 % above 2L/c (the penalty's compliance, against a wall of stiffness 0)
    assert contact_duration(wf, s["rows"]) == pytest.approx(2 * 0.5 / C_BAR, rel=0.1)


def stacked_blocks(damping: float) -> dict:
    """A 0.16 m cube (2 x 2 x 2 hex8) resting on a 0.3 x 0.3 x 0.1 slab (3 x 3 x 1) clamped at its bottom;
    the cube's nodes fall inside the slab's faces and the slab's inside the cube's (no node on an edge)."""
    ps, cs = box_hex8((0.3, 0.3, 0.1), (3, 3, 1))
    pc, cc = box_hex8((0.16, 0.16, 0.16), (2, 2, 2), origin=(0.07, 0.07, 0.1))
    points = np.vstack([ps, pc])
    return {"mesh": {"points": points, "cells": [["hexahedron", np.vstack([cs, cc + len(ps)])]]},
            "materials": {"m": {"young": E, "poisson": 0.2, "density": RHO}},
            "sets": {"base": {"box": [[-1, -1, -1e-9], [1, 1, 1e-9]]}, "cube": {"nodes": np.arange(len(ps), len(points))}},
            "bcs": [{"set": "base", "dofs": ["x", "y", "z"]}],
            "loads": [{"type": "body", "acceleration": [0, 0, -10.0]}],
            "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0, "damping": damping}}


def test_block_resting_on_block_carries_its_weight():
    penalty = 1e8
    with AppSet("inprocess") as apps:
        wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=penalty, progress=False, energy_every=100)
        wf.initialize(fem_problem=stacked_blocks(damping=1500.0), steps=1500)
        s = wf.run()
    weight = RHO * 0.16 ** 3 * 10.0
    last = s["rows"][-1]
    # measured |1 - F/W| = 5.9e-11 after 1500 steps (0.28 s, mass damping 1500 1/s)
    assert last["contact_force"] == pytest.approx(weight, rel=1e-6)
    w_penalty = weight / (penalty * 0.16 ** 2)
    # measured 0.843 F / (k A): the slab's nodes under the cube add their own pass (non-matching meshes)
    assert 0.5 * w_penalty < last["max_penetration"] <= w_penalty
    assert last["force_balance"] < 1e-12


def test_given_dt_above_the_stable_step_is_refused_with_the_value():
    with AppSet("inprocess") as apps:
        wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=1e12, dt=1e-4, progress=False)
        with pytest.raises(InstabilityError, match=r"use dt <= [0-9.e-]+ s"):
            wf.initialize(fem_problem=two_bars(length=0.5, cells=10), steps=10)


def test_tunnelling_impact_is_refused_with_a_safe_step():
    """1000 m/s: 0.1 m per step against a 0.025 m capture depth."""
    with AppSet("inprocess") as apps:
        wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=4e9, progress=False)
        wf.initialize(fem_problem=two_bars(length=0.5, cells=20, speed=1000.0, gap=0.2), steps=50)
        with pytest.raises(Exception, match=r"tunnelling possible.*dt <= [0-9.e-]+ s"):
            wf.run()


def test_element_surfaces_refused_by_the_yade_backend():
    from apps.dem_app.app import DemApp
    dem = DemApp()
    with pytest.raises(InvalidInput, match="builtin"):
        dem.initialize(element_surfaces={"ids": [0], "positions": [[0, 0, 0]], "triangles": [[0, 0, 0]], "body": [0],
                                         "penalty": 1.0}, backend="yade")


def test_contact_loads_balance_force_and_moment_on_tilted_bodies():
    """Two rotated, interpenetrating boxes with non-matching meshes: the nodal loads sum to zero force and
    zero moment about any point."""
    from apps.dem_app.surface_contact import ElementSurfaces
    from apps.fem_app.problem import problem_from_dict, surface_triangles
    pa, ca = box_hex8((1.0, 1.0, 0.5), (4, 4, 2))
    pb, cb = box_hex8((0.6, 0.6, 0.5), (3, 3, 2), origin=(0.2, 0.2, 0.48))
    theta = 0.2
    rot = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]])
    pb = (pb - pb.mean(axis=0)) @ rot.T + pb.mean(axis=0)
    points = np.vstack([pa, pb])
    pbm = problem_from_dict({"mesh": {"points": points, "cells": [["hexahedron", np.vstack([ca, cb + len(pa)])]]},
                             "materials": {"m": {"young": 1.0, "poisson": 0.2}}})
    tris = surface_triangles(pbm)
    ids, local = np.unique(tris, return_inverse=True)
    body = (ids >= len(pa)).astype(np.int64)
    s = ElementSurfaces(ids, points[ids], local.reshape(-1, 3), body, penalty=1e9, capture=0.1)
    f = s.detect(points[ids])
    assert s.n_contacts > 5
    scale = np.abs(f).sum()
    assert np.linalg.norm(f.sum(axis=0)) / scale < 1e-13                          # measured ~1e-16
    x = points[ids] + [3.0, -2.0, 5.0]
    assert np.linalg.norm(np.cross(x, f).sum(axis=0)) / (scale * 6.0) < 1e-13     # measured ~1e-16


# --- cantilever impact: undamped energy, no pass-through, an independent reference -------------------------
def reference_tip_history(steps: int) -> np.ndarray:
    """The same scene with the contact inside one FEM app: every step, every surface node of each beam
    against every boundary triangle of the other (within the scene's contact box), in numpy: no broad phase,
    no DEM app, no wire. The same node-to-face model (penalty on the facing area, 2 % outline margin, least
    penetrated face, none of a body the node is in front of), written again independently of the kernels; and the edge-to-edge pass on every pair of sharp edges
    of the two beams, its forces by central differences of the pair's energy (not the kernel's analytic
    gradient)."""
    from apps.fem_app.app import FemApp
    from mupif_lite import Field, TimeStep
    from workflows.scenes import cantilever_impact as ci
    fem = FemApp()
    fem.initialize(problem=ci.fem_problem())
    nodes, tris_local = fem.surface
    tris = nodes[tris_local]
    tris = tris[(fem.problem.points[tris, 0] >= ci.CONTACT_BOX[0][0]).all(axis=1)]   # the scene's contact region
    n_cant = len(ci.meshes()[0]) - len(box_hex8((0.2, 0.6, 0.2), (2, 6, 2))[0])
    body_of = (np.arange(fem.model.n_nodes) >= n_cant).astype(int)
    tri_body = body_of[tris[:, 0]]
    x0 = fem.problem.points
    edge = np.linalg.norm(x0[tris] - x0[np.roll(tris, 1, axis=1)], axis=2).min()
    capture, tol, half_k = 0.5 * edge, 0.02, 0.5 * ci.PENALTY
    tip = fem.problem.node_sets["tip"]
    sel = np.unique(tris)                                           # the nodes of those triangles
    owner = np.searchsorted(sel, tris.ravel())
    count = np.bincount(owner, minlength=len(sel))
    node_tris = np.full((len(sel), count.max()), len(tris))         # each node's triangles, padded
    order = np.argsort(owner, kind="stable")
    slot = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
    node_tris[owner[order], slot] = order // 3
    other = body_of[sel][:, None] != tri_body[None, :]
    edge_a, edge_b, tri_area = sharp_edge_pairs(x0, tris, body_of)
    node_area0 = np.bincount(tris.ravel(), np.repeat(tri_area / 3.0, 3), minlength=len(x0))
    out = []
    for n in range(1, steps + 1):
        x = x0 + fem.u.reshape(-1, 3)
        out.append(fem.u.reshape(-1, 3)[tip, 2].mean())
        a, v0, v1 = x[tris[:, 0]], x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]]
        an = np.cross(v0, v1)                                       # 2 A n per triangle
        nrm = an / np.linalg.norm(an, axis=1)[:, None]
        xs = x[sel]
        # einsum, not @: BLAS threads spinning on a loaded 2-core machine made this 7x slower
        d = np.einsum("ij,tj->it", xs, nrm) - (a * nrm).sum(axis=1)  # node i behind face t if < 0
        e0 = np.einsum("ij,tj->it", xs, v0) - (a * v0).sum(axis=1)   # (p - a) . v0 = (x - a) . v0 (v0 in the plane)
        e1 = np.einsum("ij,tj->it", xs, v1) - (a * v1).sum(axis=1)
        d00, d01, d11 = (v0 * v0).sum(axis=1), (v0 * v1).sum(axis=1), (v1 * v1).sum(axis=1)
        den = d00 * d11 - d01 ** 2
        wb, wc = (d11 * e0 - d01 * e1) / den, (d00 * e1 - d01 * e0) / den
        w = np.stack([1.0 - wb - wc, wb, wc], axis=2)
        inside = w.min(axis=2) >= -tol
        pad = np.vstack([np.maximum(0.0, -np.einsum("sj,tj->st", an, nrm)) / 6.0, np.zeros((1, len(tris)))])
        facing = pad[node_tris].sum(axis=1)                          # (i, t): node i's area facing face t
        own_area = np.append(np.linalg.norm(an, axis=1) / 6.0, 0.0)[node_tris].sum(axis=1)
        behind = other & inside & (d < 0) & (d >= -capture) & (facing > 1e-3 * own_area[:, None])
        front = inside & (d > 1e-9 * capture)                       # in front of face t (inside its outline)
        force = np.zeros_like(x)
        for i in np.flatnonzero(behind.any(axis=1)):
            cand = np.flatnonzero(behind[i])
            t = cand[np.argmax(d[i, cand])]
            if np.any(front[i] & (tri_body == tri_body[t])):
                continue                                   # in front of one of that body's faces: outside it
            f = -half_k * facing[i, t] * d[i, t] * nrm[t]
            force[sel[i]] += f
            force[tris[t]] -= w[i, t][:, None] * f
        add_edge_forces(x, tris, edge_a, edge_b, node_area0, half_k, capture, force)
        loaded = np.flatnonzero(np.any(force != 0, axis=1))
        fem.setField(Field("external_force", force[loaded], indices=loaded, meta={"mode": "replace"}))
        fem.solveStep(TimeStep(n, n * ci.DT, ci.DT, steps * ci.DT))
    return np.array(out)


def sharp_edge_pairs(x, tris, body_of):
    """Every (edge of beam 0, edge of beam 1) of sharp convex edges (normals' dot < 0.8): rows of
    (node, node, triangle, triangle); and the triangles' areas."""
    an = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    nrm = an / np.linalg.norm(an, axis=1)[:, None]
    found: dict = {}
    for t, tri in enumerate(tris):
        for j in range(3):
            found.setdefault(tuple(sorted((tri[j], tri[(j + 1) % 3]))), []).append(t)
    sharp = []
    for (p, q), ts in found.items():
        if len(ts) == 2 and nrm[ts[0]] @ nrm[ts[1]] < 0.8:
            apex = [n for n in tris[ts[1]] if n not in (p, q)][0]
            if (x[apex] - x[p]) @ nrm[ts[0]] < 0:
                sharp.append((p, q, ts[0], ts[1]))
    sharp = np.array(sharp)
    on_a = body_of[sharp[:, 0]] == 0
    ia, ib = np.meshgrid(np.flatnonzero(on_a), np.flatnonzero(~on_a), indexing="ij")
    return sharp[ia.ravel()], sharp[ib.ravel()], np.linalg.norm(an, axis=1) / 2


def edge_pair_energy(p0, p1, q0, q1, sign, k, capture):
    """0.5 k W g^2 of edge pairs (rows), the normal's orientation ``sign`` given; 0 outside contact."""
    with np.errstate(invalid="ignore", divide="ignore"):     # parallel pairs: den 0, masked below
        return _edge_pair_energy(p0, p1, q0, q1, sign, k, capture)


def _edge_pair_energy(p0, p1, q0, q1, sign, k, capture):
    u, v, w = p1 - p0, q1 - q0, p0 - q0
    uu, uv, vv = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    uw, vw = (u * w).sum(-1), (v * w).sum(-1)
    den = uu * vv - uv ** 2
    s, t = (uv * vw - vv * uw) / den, (uu * vw - uv * uw) / den
    n = sign[:, None] * np.cross(u, v) / np.sqrt(den)[:, None]
    g = ((w + s[:, None] * u - t[:, None] * v) * n).sum(-1)

    def window(z):
        e = np.clip(np.minimum(z, 1.0 - z) / 0.1, 0.0, 1.0)
        return e * e * (3.0 - 2.0 * e)
    on = (den > 0.04 * uu * vv) & (s > 0) & (s < 1) & (t > 0) & (t < 1) & (g < 0) & (g > -capture)
    return np.where(on, 0.5 * k * window(s) * window(t) * g ** 2, 0.0)


def add_edge_forces(x, tris, edge_a, edge_b, node_area0, half_k, capture, force):
    """The edge-to-edge forces: -dE/dx of every pair by central differences (h = 1e-8 m)."""
    an = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    nrm = an / np.linalg.norm(an, axis=1)[:, None]
    nodes = np.hstack([edge_a[:, :2], edge_b[:, :2]])                  # p0, p1, q0, q1
    xs = x[nodes]
    cross = np.cross(xs[:, 1] - xs[:, 0], xs[:, 3] - xs[:, 2])
    cross[np.linalg.norm(cross, axis=1) == 0] = 1.0              # parallel: any normal (no contact)
    sign = np.where((cross * (nrm[edge_b[:, 2]] + nrm[edge_b[:, 3]])).sum(-1) < 0, -1.0, 1.0)
    n = sign[:, None] * cross / np.linalg.norm(cross, axis=1)[:, None]
    cb = (nrm[edge_b[:, 2]] * nrm[edge_b[:, 3]]).sum(-1)
    ca = (nrm[edge_a[:, 2]] * nrm[edge_a[:, 3]]).sum(-1)
    cone = np.ones(len(n), bool)                                         # n inside both normal cones (0.1 slack)
    for col in (2, 3):
        cone &= ((n * nrm[edge_b[:, col]]).sum(-1) >= cb - 0.1) & (-(n * nrm[edge_a[:, col]]).sum(-1) >= ca - 0.1)
    k = half_k * node_area0[nodes].min(axis=1)
    live = cone & (edge_pair_energy(*xs.transpose(1, 0, 2), sign, k, capture) > 0)
    if not live.any():
        return
    xs, sign, k, nodes = xs[live], sign[live], k[live], nodes[live]
    h = 1e-8
    for j in range(4):
        for a in range(3):
            plus, minus = xs.copy(), xs.copy()
            plus[:, j, a] += h
            minus[:, j, a] -= h
            de = edge_pair_energy(*plus.transpose(1, 0, 2), sign, k, capture) - \
                edge_pair_energy(*minus.transpose(1, 0, 2), sign, k, capture)
            np.add.at(force[:, a], nodes[:, j], -de / (2 * h))


STEPS_IMPACT = 2000     # 0.2 s: the fall, the impact (t = 0.1 s) and the first swing


@pytest.fixture(scope="module")
def cantilever_quick():
    from workflows.scenes import cantilever_impact as ci
    with AppSet("inprocess") as apps:
        wf = ci.build(apps, steps=STEPS_IMPACT, progress=False, stages=False)
        summary = wf.run()
        x = wf.apps["fem"].getField("position", 0.0).values
    return wf, summary, x


def test_cantilever_impact_undamped_conserves_energy_and_never_passes_through(cantilever_quick):
    wf, s, x = cantilever_quick
    m = s["metrics"]
    assert m["contact_force_peak"] > 1e3                   # it hit: measured 6.2 kN
    assert m["energy_drift_rel"] < 0.01                    # measured 1.07e-3 (2000 steps; the 1 %)
    assert m["max_penetration"] < 0.1 * wf.capture_depth   # measured 1.1 mm against a 50 mm capture depth
    n_cant = 17 * 9
    cant, imp = x[:n_cant], x[n_cant:]
    top_line = cant[(np.abs(cant[:, 1] - 0.1) < 0.02) & (cant[:, 2] > 0.1)]     # the cantilever's top, y = 0.1
    top_line = top_line[np.argsort(top_line[:, 0])]
    over = imp[(imp[:, 1] > 0.0) & (imp[:, 1] < 0.2) & (imp[:, 0] < top_line[-1, 0])]
    assert len(over)                                        # the impactor still lies on the cantilever's end
    gap = over[:, 2] - np.interp(over[:, 0], top_line[:, 0], top_line[:, 2])
    assert gap.min() > -0.002      # measured -0.23 mm: on it, within the penetration (max 1.1 mm in the run)
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12


def test_cantilever_tip_history_matches_an_in_process_node_to_surface_reference(cantilever_quick):
    wf, s, _ = cantilever_quick
    ours = np.array([r["tip_deflection"] for r in s["rows"]])
    ref = reference_tip_history(STEPS_IMPACT)
    err = np.abs(ours - ref).max() / np.abs(ref).max()
    print(f"tip deflection history: max difference {err:.2e} of the largest deflection")
    # the 2 %; measured 8.1e-11 (the same model; the reference's edge forces by finite differences)
    assert err < 0.02


def test_ten_times_the_impact_speed_is_stable_and_the_halved_step_conserves_energy():
    """10 m/s at impact. The stable step does not depend on the speed (linear penalty), and the tunnelling
    guard (a node may move half the capture depth per step) allows 250 m/s at dt = 1e-4: the run at the
    scene's step is stable, but its energy error grows as dt^2 (measured 1.5 %, 0.39 %, 0.097 % at
    dt = 1e-4, 5e-5, 2.5e-5): the halved step brings it under 1 %."""
    from workflows.scenes import cantilever_impact as ci
    results = {}
    for dt, steps in ((1e-4, 400), (5e-5, 800)):
        with AppSet("inprocess") as apps:
            wf = ci.build(apps, steps=steps, speed=10.0, dt=dt, progress=False, stages=False)
            results[dt] = wf.run()["metrics"]
    for m in results.values():
        assert m["contact_force_peak"] > 1e4                   # measured 1.1e5 N
        assert m["max_penetration"] < 0.2 * wf.capture_depth   # measured 3.1 mm against 50 mm
    assert results[1e-4]["energy_drift_rel"] < 0.05            # measured 1.5e-2
    assert results[5e-5]["energy_drift_rel"] < 0.01            # measured 3.9e-3


def test_run_cantilever_impact_through_processes_writes_its_outputs(tmp_path):
    """`mupif-lite run cantilever-impact` as a user runs it (apps as processes), shortened to the impact."""
    import json
    import subprocess
    import sys
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", "cantilever-impact", "--steps", "2000",
                           "--out", str(out), "--json", str(tmp_path / "m.json")],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    m = json.loads((tmp_path / "m.json").read_text())
    for key in ("energy_drift_rel", "max_penetration", "contact_force_peak", "wall_s", "overhead_fraction"):
        assert key in m, key
    assert m["contact_force_peak"] > 1e3 and m["energy_drift_rel"] < 0.01
    for name in ("fem.pvd", "figure.png", "stages.png", "summary.json"):
        assert (out / name).exists(), name
    assert len(list(out.glob("fem*.vtu"))) >= 60       # every 30 steps


def test_block_sliding_with_coulomb_friction_stops_after_v2_over_2_mu_g():
    """A 0.1 m cube launched at 1 m/s along a clamped slab, mu = 0.3: it stops after v^2 / (2 mu g) and the
    friction dissipates its kinetic energy (the total with the dissipated work stays constant)."""
    ps, cs = box_hex8((1.0, 0.3, 0.1), (10, 3, 1))
    pc, cc = box_hex8((0.1, 0.1, 0.1), (1, 1, 1), origin=(0.105, 0.105, 0.1))   # no node on the other's edges
    points = np.vstack([ps, pc])
    v0 = np.zeros_like(points)
    v0[len(ps):, 0] = 1.0
    desc = {"mesh": {"points": points, "cells": [["hexahedron", np.vstack([cs, cc + len(ps)])]]},
            "materials": {"m": {"young": E, "poisson": 0.2, "density": RHO}},
            "sets": {"base": {"box": [[-1, -1, -1e-9], [2, 1, 1e-9]]}, "cube": {"nodes": np.arange(len(ps), len(points))}},
            "bcs": [{"set": "base", "dofs": ["x", "y", "z"]}],
            "loads": [{"type": "body", "acceleration": [0, 0, -10.0]}],
            "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0}, "initial": {"velocity": v0}}
    with AppSet("inprocess") as apps:
        fem = apps.get("fem")
        wf = ContactCoupling(fem, apps.get("dem"), penalty=1e9, friction=0.3, progress=False)
        wf.initialize(fem_problem=desc, steps=1)
        wf.steps = int(0.45 / wf.dt)            # it stops at v / (mu g) = 0.33 s
        s = wf.run()
        u = fem.getField("displacement", 0.0, "cube").values[:, 0].mean()
        v = fem.getField("velocity", 0.0, "cube").values[:, 0].mean()
    assert u == pytest.approx(1.0 / (2 * 0.3 * 10.0), rel=0.01)     # measured 2.8e-4 (0.16662 m)
    assert abs(v) < 0.01                                            # measured 2.3e-4 m/s
    assert s["rows"][-1]["dissipated"] == pytest.approx(0.5, rel=0.01)   # the 0.5 J launched: measured 9e-5
    assert s["metrics"]["energy_drift_rel"] < 0.01                  # measured 8.0e-4
    assert s["metrics"]["force_balance_max"] < 1e-12                # forces balance with friction too


# --- edge-to-edge: crossing edges with no node inside the other's faces ------------------------------------
def crossing_bars(speed: float = 1.0, gap: float = 0.01, angle: float = 0.5) -> dict:
    """Two free 1 x 0.2 x 0.2 bars of ONE hex8 element each, B across A at ``angle`` (rad) about z, falling
    onto it: their nodes lie far outside the crossing, only their sharp edges meet (4 crossings)."""
    pa, ca = box_hex8((1.0, 0.2, 0.2), (1, 1, 1), origin=(-0.5, -0.1, -0.2))
    pb, cb = box_hex8((0.2, 1.0, 0.2), (1, 1, 1), origin=(-0.1, -0.5, gap))
    c, s = np.cos(angle), np.sin(angle)
    pb = pb @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    points = np.vstack([pa, pb])
    v0 = np.zeros_like(points)
    v0[len(pa):, 2] = -speed
    return {"mesh": {"points": points, "cells": [["hexahedron", np.vstack([ca, cb + len(pa)])]]},
            "materials": {"m": {"young": E, "poisson": 0.2, "density": RHO}},
            "sets": {"a": {"nodes": np.arange(len(pa))}, "b": {"nodes": np.arange(len(pa), len(points))}},
            "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0}, "initial": {"velocity": v0}}


def run_crossing(edge_contact: bool):
    """safety 0.1: the four crossings (k = 5.5e7 N/m each on 40 kg bars) make a 1 ms impact, 10 steps at the
    stable step x 0.9, where central differences lose 5.7 % of the energy in it; the error falls as dt^2
    (1.5 % at 0.3, 0.16 % at 0.1), the sign of a conservative contact force."""
    with AppSet("inprocess") as apps:
        fem = apps.get("fem")
        wf = ContactCoupling(fem, apps.get("dem"), penalty=1e9, progress=False, edge_contact=edge_contact, safety=0.1)
        wf.initialize(fem_problem=crossing_bars(), steps=1)
        wf.steps = int(0.04 / wf.dt)           # contact at 0.01 s, over by ~0.016 s
        s = wf.run()
        za = fem.getField("position", 0.0, "a").values[:, 2].mean()
        zb = fem.getField("position", 0.0, "b").values[:, 2].mean()
        va = fem.getField("velocity", 0.0, "a").values[:, 2].mean()
        vb = fem.getField("velocity", 0.0, "b").values[:, 2].mean()
    return s, za, zb, va, vb


def test_crossing_edges_of_coarse_bars_bounce_by_the_edge_to_edge_pass():
    s, za, zb, va, vb = run_crossing(edge_contact=True)
    m = s["metrics"]
    assert m["contact_force_peak"] > 1e3                      # measured 4.7e4 N
    assert zb - za > 0.2 - 0.002        # centres 0.2 apart at the touch: bounced (measured 0.224 m after)
    assert va + vb == pytest.approx(-1.0, abs=1e-9)          # momentum of free bodies: measured 1.7e-13 off
    # equal masses: the velocities exchange, but for the part left in the bars' vibration (measured
    # -0.919 / -0.081 m/s)
    assert va < -0.8 and vb > -0.2
    assert m["energy_drift_rel"] < 0.01                       # measured 1.6e-3
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12   # measured 1.3e-16 / 1.9e-16
    assert m["max_penetration"] < 2e-3                        # measured 2.2e-4 m (capture depth 0.1 m)


def test_crossing_edges_sink_through_without_the_edge_pass():
    s, za, zb, va, vb = run_crossing(edge_contact=False)
    assert s["metrics"]["contact_force_peak"] == 0.0
    assert zb - za < 0.2 - 0.025 and vb == pytest.approx(-1.0)   # measured 0.03 m into A, still at 1 m/s

