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
from workflows.contact import SURFACE_OBJECT, ContactCoupling, two_bars

E, RHO = 1e8, 1000.0
C_BAR = np.sqrt(E / RHO)


def run_bars(wall: bool, length: float = 0.5, cells: int = 20, penalty: float = 1.6e10, t_end: float = 0.009):
    """penalty 1.6e10 N/m^3 (4 x E / h, h = 25 mm): the contact's own compliance lengthens the impact by
    ~1/sqrt(penalty) (measured +6.9 % at 4e9, +3.7 % at 1.6e10); the issue asks for 2L/c within 5 %."""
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
    # measured: duration 3.7 % above 2L/c (the penalty's compliance; the limit is the 5 %), velocity
    # exchange 1.5 % (-0.9848 and -0.0152 m/s: the rest of the energy is in the bars' vibration)
    assert duration == pytest.approx(2 * 0.5 / C_BAR, rel=0.05)
    assert v_left == pytest.approx(-1.0, abs=0.05)
    assert v_right == pytest.approx(0.0, abs=0.05)
    m = s["metrics"]
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12   # measured 7e-16 / 5e-17
    # measured 8.8e-3: central differences' dt^2 error in a 130-step impact at 0.9 x the stable step
    # (3.5e-3 at 0.45 x), not the contact model's (its forces are an energy's gradient, tests/dem)
    assert m["energy_drift_rel"] < 0.02


def test_bar_on_rigid_wall_rebounds_at_impact_speed():
    wf, s, v_left, v_right = run_bars(wall=True)
    assert v_left == 0.0
    # measured 2.1 % slower (energy left in the bar's axial modes; 4.1 % at 0.45 x the stable step: the
    # split depends on where the separation falls in the waves, the 5 % is the for the two bars)
    assert v_right == pytest.approx(1.0, rel=0.05)
    # contact duration: measured 3.7 % above 2L/c (the penalty's compliance, against a wall of stiffness 0)
    assert contact_duration(wf, s["rows"]) == pytest.approx(2 * 0.5 / C_BAR, rel=0.05)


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
    """Sample spacing 0.01 m: the cube's footprint (x, y in [0.07, 0.23]) falls on the lattice lines of both
    meshes' sample sub-triangles, so the sampled contact area is the footprint; at the default spacing
    (0.04 m) it is 6.1 % short (the outline resolved to the spacing; the force = weight all the same)."""
    penalty = 1e8
    with AppSet("inprocess") as apps:
        wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=penalty, progress=False, energy_every=100,
                             spacing=0.01)
        wf.initialize(fem_problem=stacked_blocks(damping=1500.0), steps=1500)
        s = wf.run()
        area = wf.apps["dem"]._app.surfaces[SURFACE_OBJECT].contact_stiffness / penalty   # both passes, half each
    weight = RHO * 0.16 ** 3 * 10.0
    last = s["rows"][-1]
    # measured |1 - F/W| = 2.9e-14 after 1500 steps (0.28 s, mass damping 1500 1/s)
    assert last["contact_force"] == pytest.approx(weight, rel=1e-6)
    assert area == pytest.approx(0.16 ** 2, rel=1e-9)                      # measured 5e-14
    w_penalty = weight / (penalty * 0.16 ** 2)   # the mean penetration of the weight spread evenly
    # measured max 1.072 w: the pressure under an elastic block on an elastic slab peaks at its edges
    assert w_penalty < last["max_penetration"] < 1.2 * w_penalty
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
    """The same scene with the contact inside one FEM app, by a direct search in plain numpy: no broad phase,
    no numba, no DEM app, no wire. The same contact model (sample points inside every contact triangle,
    penalty/2 x their area, energy k |p - c|^2 / 2 against the closest point c on the other beam), written
    again on another algorithm path: every sample point near the other beam against ALL its contact
    triangles; the closest point by the plane projection, else the nearest of the three clamped edge
    projections (not Voronoi regions); inside / outside by the winding number of the other beam's whole
    closed boundary (not pseudo-normals of the contact patch)."""
    from apps.fem_app.app import FemApp
    from mupif_lite import Field, TimeStep
    from workflows.scenes import cantilever_impact as ci
    fem = FemApp()
    fem.initialize(problem=ci.fem_problem())
    nodes, tris_local = fem.surface
    all_tris = nodes[tris_local]
    x0 = fem.problem.points
    tris = all_tris[(x0[all_tris, 0] >= ci.CONTACT_BOX[0][0]).all(axis=1)]   # the scene's contact region
    n_cant = len(ci.meshes()[0]) - len(box_hex8((0.2, 0.6, 0.2), (2, 6, 2))[0])
    body_of = (np.arange(len(x0)) >= n_cant).astype(int)
    tri_body, closed_body = body_of[tris[:, 0]], body_of[all_tris[:, 0]]
    edge = np.linalg.norm(x0[tris] - x0[np.roll(tris, 1, axis=1)], axis=2)
    capture = spacing = 0.5 * edge.min()
    # sample points: each triangle cut into m x m similar ones (m = ceil(longest edge / spacing)), one point
    # at each one's centroid: the mean of its three lattice corners
    pt_tri, pt_w, pt_area = [], [], []
    for t, tri in enumerate(tris):
        m = int(np.ceil(edge[t].max() / spacing - 1e-9))
        area = 0.5 * np.linalg.norm(np.cross(x0[tri[1]] - x0[tri[0]], x0[tri[2]] - x0[tri[0]]))
        for i in range(m):
            for j in range(m - i):
                corners = [[(i, j), (i + 1, j), (i, j + 1)]] + ([[(i + 1, j), (i, j + 1), (i + 1, j + 1)]] if i + j < m - 1 else [])
                for c in corners:
                    s_, t_ = np.mean(c, axis=0) / m
                    pt_tri.append(t)
                    pt_w.append((1 - s_ - t_, s_, t_))
                    pt_area.append(area / m ** 2)
    pt_tri, pt_w, pt_k = np.array(pt_tri), np.array(pt_w), 0.5 * ci.PENALTY * np.array(pt_area)
    pt_body = tri_body[pt_tri]
    tip = fem.problem.node_sets["tip"]
    out = []
    for n in range(1, steps + 1):
        x = x0 + fem.u.reshape(-1, 3)
        out.append(fem.u.reshape(-1, 3)[tip, 2].mean())
        pts = np.einsum("pj,pja->pa", pt_w, x[tris[pt_tri]])
        force = np.zeros_like(x)
        for b in (0, 1):
            faces = np.flatnonzero(tri_body != b)
            lo, hi = x[tris[faces]].reshape(-1, 3).min(axis=0) - capture, x[tris[faces]].reshape(-1, 3).max(axis=0) + capture
            near = np.flatnonzero((pt_body == b) & np.all((pts >= lo) & (pts <= hi), axis=1))
            if not len(near):
                continue
            plo, phi = pts[near].min(axis=0) - capture, pts[near].max(axis=0) + capture
            faces = faces[np.all((x[tris[faces]].max(axis=1) >= plo) & (x[tris[faces]].min(axis=1) <= phi), axis=1)]
            if not len(faces):
                continue
            c, w = closest_points(pts[near], x[tris[faces]])            # (points, faces, 3), (points, faces, 3)
            d2 = ((pts[near][:, None, :] - c) ** 2).sum(axis=2)
            best = np.argmin(d2, axis=1)
            rows = np.arange(len(near))
            depth = np.sqrt(d2[rows, best])
            close = np.flatnonzero((depth < capture) & (depth > 0))
            close = close[winding_number(pts[near[close]], x[all_tris[closed_body != b]]) > 0.5]   # inside
            p, f_best = near[close], faces[best[close]]
            f = pt_k[p][:, None] * (c[close, best[close]] - pts[p])
            np.add.at(force, tris[pt_tri[p]], pt_w[p][:, :, None] * f[:, None, :])
            np.add.at(force, tris[f_best], -w[close, best[close]][:, :, None] * f[:, None, :])
        loaded = np.flatnonzero(np.any(force != 0, axis=1))
        fem.setField(Field("external_force", force[loaded], indices=loaded, meta={"mode": "replace"}))
        fem.solveStep(TimeStep(n, n * ci.DT, ci.DT, steps * ci.DT))
    return np.array(out)


def closest_points(p, tri):
    """Closest points of triangles ``tri`` (f, 3, 3) to points ``p`` (n, 3) and their barycentric weights:
    the projection on the plane where it falls inside, else the nearest clamped projection on an edge."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    u, v = b - a, c - a
    d = p[:, None, :] - a[None]
    uu, uv, vv = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    du, dv = (d * u).sum(-1), (d * v).sum(-1)
    den = uu * vv - uv ** 2
    s, t = (vv * du - uv * dv) / den, (uu * dv - uv * du) / den
    w = np.stack([1 - s - t, s, t], axis=-1)
    best_w = w.copy()
    best_d2 = np.where(w.min(axis=-1) >= 0, 0.0, np.inf)          # inside: the projection (its d2 is the plane's)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e = tri[:, j] - tri[:, i]
        lam = np.clip(((p[:, None, :] - tri[None, :, i]) * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
        q = tri[None, :, i] + lam[..., None] * e
        d2 = ((p[:, None, :] - q) ** 2).sum(-1)
        better = (best_d2 > 0) & (d2 < best_d2)
        we = np.zeros_like(w)
        we[..., i], we[..., j] = 1 - lam, lam
        best_w[better], best_d2[better] = we[better], d2[better]
    return np.einsum("nfk,fka->nfa", best_w, tri), best_w


def winding_number(p, tri):
    """Generalised winding number of the closed, outward-oriented triangle surface ``tri`` at points ``p``:
    1 inside, 0 outside (van Oosterom and Strackee's solid angles)."""
    a, b, c = (tri[None, :, k] - p[:, None, :] for k in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = (a * np.cross(b, c)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
    return (2 * np.arctan2(num, den)).sum(axis=1) / (4 * np.pi)


STEPS_REFERENCE = 2000     # 0.2 s: the fall, the impact (t = 0.13 s) and the first swing (the reference is slow)


def run_cantilever(layout: str, steps: int = 12000):
    """The scene as `mupif-lite run cantilever-impact` runs it (12000 undamped steps of 1e-4 s), in-process,
    with the full displacement every 60 steps (the stages) to check for passing through."""
    from workflows.scenes import cantilever_impact as ci
    with AppSet("inprocess") as apps:
        wf = ci.build(apps, steps=steps, progress=False, layout=layout)
        summary = wf.run()
    return wf, summary, ci.meshes(layout=layout)


def lowest_impactor_gap(wf, meshes) -> float:
    """The smallest height of an impactor node over the cantilever's top (its deformed centre line, y = 0.1),
    over the nodes above the cantilever's footprint, over every stage of the run: below -0.2 m it passed
    through, near minus the penetration it lies on it."""
    points, _, n_cant = meshes
    top = np.flatnonzero((np.abs(points[:n_cant, 1] - 0.1) < 1e-9) & (np.abs(points[:n_cant, 2] - 0.2) < 1e-9))
    top = top[np.argsort(points[top, 0])]
    lowest = np.inf
    for _, u in wf.stages:
        x = points + u
        line, imp = x[top], x[n_cant:]
        over = imp[(imp[:, 1] > x[top, 1].mean() - 0.1) & (imp[:, 1] < x[top, 1].mean() + 0.1) & (imp[:, 0] < line[-1, 0])]
        if len(over):
            lowest = min(lowest, float((over[:, 2] - np.interp(over[:, 0], line[:, 0], line[:, 2])).min()))
    return lowest


@pytest.fixture(scope="module")
def cantilever_fine():
    return run_cantilever("fine")


def test_cantilever_impact_undamped_conserves_energy_and_never_passes_through(cantilever_fine):
    wf, s, meshes = cantilever_fine
    m = s["metrics"]
    assert m["contact_force_peak"] > 1e3                   # it hit: measured 7.5 kN
    assert m["energy_drift_rel"] < 0.01                    # the 1 % over 12000 steps: measured 1.2e-3 (2.2e-3 with the kinetic energy of the previous step's load)
    assert m["max_penetration"] < 0.2 * wf.capture_depth   # measured 3.8 mm against a 50 mm capture depth
    gap = lowest_impactor_gap(wf, meshes)
    print(f"fine layout: lowest impactor node {gap:.3e} m over the cantilever's top centre line")
    # measured -4.8 mm (max penetration 3.8 mm): on it, within the penetration and the top's own tilt
    # across the section; through it would be below -0.2 m
    assert gap > -0.01
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12   # measured 2e-16 / 6e-16


def test_seed_coarse_layout_with_every_crossing_at_a_node_holds_the_impactor():
    """Code 4's 32 elements, the impactor NOT shifted: its touching nodes lie on the cantilever's top edge
    lines and corners, the cantilever's tip nodes on the impactor's bottom edge (node-on-edge, vertex-on-
    vertex). Node-to-face let it sink through here; the sample points do not lie on those lines."""
    wf, s, meshes = run_cantilever("seed")
    m = s["metrics"]
    assert m["contact_force_peak"] > 1e3                   # measured 11.2 kN
    assert m["energy_drift_rel"] < 0.01                    # over the 12000 steps: measured 1.0e-3 (1.2e-3 before)
    assert m["max_penetration"] < 0.2 * wf.capture_depth   # measured 1.7 mm (capture 50 mm)
    gap = lowest_impactor_gap(wf, meshes)
    print(f"seed layout: lowest impactor node {gap:.3e} m over the cantilever's top centre line")
    assert gap > -0.01                                     # measured -2.9 mm (see the fine layout's test)
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12


def test_cantilever_tip_history_matches_an_in_process_node_to_surface_reference(cantilever_fine):
    wf, s, _ = cantilever_fine
    ours = np.array([r["tip_deflection"] for r in s["rows"]])[:STEPS_REFERENCE]
    ref = reference_tip_history(STEPS_REFERENCE)
    err = np.abs(ours - ref).max() / np.abs(ref).max()
    print(f"tip deflection history: max difference {err:.2e} of the largest deflection")
    # the issue asks 2 %; the same model on another algorithm path agrees to round-off: measured 1.3e-14 over
    # the 2000 steps (README: 1.2e-10 over the whole 12000-step run, one run), so 1e-12 (~80 x the measured)
    # shows a disagreement of detection, closest point or inside test anywhere
    assert err < 1e-12


def test_ten_times_the_impact_speed_is_stable_and_the_halved_step_conserves_energy():
    """10 m/s at impact. The stable step does not depend on the speed (linear penalty), and the tunnelling
    guard (a node may move half the capture depth per step) allows 250 m/s at dt = 1e-4: the run at the
    scene's step is stable, but its energy error grows as dt^2 (measured 1.6 % and 0.41 % at dt = 1e-4
    and 5e-5): the halved step brings it under the issue's 1 %."""
    from workflows.scenes import cantilever_impact as ci
    results = {}
    for dt, steps in ((1e-4, 400), (5e-5, 800)):
        with AppSet("inprocess") as apps:
            wf = ci.build(apps, steps=steps, speed=10.0, dt=dt, progress=False, stages=False)
            results[dt] = wf.run()["metrics"]
    for m in results.values():
        assert m["contact_force_peak"] > 1e4                   # measured 1.1e5 N
        # measured 4.1 mm against the 50 mm capture depth: a sanity bound (the detection stops a run at
        # the capture depth), not an accuracy check
        assert m["max_penetration"] < 0.2 * wf.capture_depth
    assert results[1e-4]["energy_drift_rel"] < 0.05            # measured 1.6e-2 (dt^2: the limit is 4 x 1 %)
    assert results[5e-5]["energy_drift_rel"] < 0.01            # measured 4.1e-3 (the 1 %)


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
    assert u == pytest.approx(1.0 / (2 * 0.3 * 10.0), rel=1e-3)     # measured 2.5e-4 (0.16662 m)
    assert abs(v) < 1e-3                                            # measured 3.0e-4 m/s
    assert s["rows"][-1]["dissipated"] == pytest.approx(0.5, rel=1e-3)   # the 0.5 J launched: measured 1.2e-4
    assert s["metrics"]["energy_drift_rel"] < 5e-3                  # measured 9.5e-4
    assert s["metrics"]["force_balance_max"] < 1e-12                # forces balance with friction too


# --- crossing bars: no node of either inside the overlap of their faces -------------------------------------
def crossing_bars(speed: float = 1.0, gap: float = 0.01, angle: float = 0.5) -> dict:
    """Two free 1 x 0.2 x 0.2 bars of ONE hex8 element each, B across A at ``angle`` (rad) about z, falling
    onto it: their nodes lie far outside the crossing, only their faces overlap (node-to-face found none)."""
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


def run_crossing():
    """safety 0.1: the faces' overlap (a 0.083 m^2 rhombus, k = 8.3e7 N/m on 40 kg bars) makes a short,
    stiff impact, a few steps long at 0.9 x the stable step; at 0.1 x the central differences' dt^2 energy
    error stays small (measured drift 5.4e-4)."""
    with AppSet("inprocess") as apps:
        fem = apps.get("fem")
        wf = ContactCoupling(fem, apps.get("dem"), penalty=1e9, progress=False, safety=0.1)
        wf.initialize(fem_problem=crossing_bars(), steps=1)
        wf.steps = int(0.04 / wf.dt)           # contact at 0.01 s, over by ~0.016 s
        s = wf.run()
        za = fem.getField("position", 0.0, "a").values[:, 2].mean()
        zb = fem.getField("position", 0.0, "b").values[:, 2].mean()
        va = fem.getField("velocity", 0.0, "a").values[:, 2].mean()
        vb = fem.getField("velocity", 0.0, "b").values[:, 2].mean()
    return s, za, zb, va, vb


def test_crossing_bars_of_one_element_each_bounce_with_no_node_in_the_overlap():
    s, za, zb, va, vb = run_crossing()
    m = s["metrics"]
    assert m["contact_force_peak"] > 1e3                      # measured 2.0e4 N
    assert zb - za > 0.2 - 0.002        # centres 0.2 apart at the touch: bounced (measured 0.216 m after)
    assert va + vb == pytest.approx(-1.0, abs=1e-9)          # momentum of free bodies: measured 8.6e-14 off
    # equal masses separating: measured -0.800 / -0.200 m/s (a restitution of 0.60 of the centroids' motion,
    # the rest in the bars' bending, which the energy shows); without contact vb would stay at -1
    assert vb - va > 0.3
    assert m["energy_drift_rel"] < 3e-3                       # measured 5.4e-4
    assert m["force_balance_max"] < 1e-12 and m["moment_balance_max"] < 1e-12   # measured 2.5e-16 / 1.5e-16
    assert m["max_penetration"] < 2e-3                        # measured 5.8e-4 m (capture depth 0.1 m)


# --- windows: several FEM steps per detection while no contact can start ------------------------------------
def run_windowed(windows: bool, steps: int, **options):
    from workflows.scenes import cantilever_impact as ci
    with AppSet("inprocess") as apps:
        wf = ci.build(apps, steps=steps, progress=False, **options)
        wf.windows = windows
        summary = wf.run()
    return wf, summary


@pytest.mark.parametrize("layout, friction", [("fine", 0.0), ("seed", 0.3)])
def test_windows_while_apart_give_the_run_of_one_detection_per_step_bit_for_bit(layout, friction):
    """The fall (1300 steps without contact force), the impact and the bounces of the first 0.2 s: the
    windowed run skips detections only where no contact could start, so every row is the same number.
    With friction the detection after a window gets the positions one step before (its slip)."""
    steps = 2000
    wf, windowed = run_windowed(True, steps, layout=layout, friction=friction)
    ref_wf, every_step = run_windowed(False, steps, layout=layout, friction=friction)
    assert ref_wf.dem_calls_saved == 0 and wf.dem_calls_saved > steps // 2     # measured 1154 (fine) of 2000
    assert any(r["contacts"] for r in windowed["rows"])                         # it hit (first at step 1303)
    for key in ("tip_deflection", "kinetic", "strain", "potential", "total_energy", "contact_force", "contacts",
                "max_penetration", "dissipated"):
        ours = np.array([r.get(key, np.nan) for r in windowed["rows"]])
        ref = np.array([r.get(key, np.nan) for r in every_step["rows"]])
        assert np.array_equal(ours, ref, equal_nan=True), key                   # bitwise
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(wf.stages, ref_wf.stages, strict=True))


def run_counting_rows(node_rows: bool, steps: int, **options):
    """A cantilever run in-process that counts the rows the workflow sends the DEM per detection: (positions,
    positions and previous positions)."""
    from workflows.scenes import cantilever_impact as ci
    with AppSet("inprocess") as apps:
        wf = ci.build(apps, steps=steps, progress=False, node_rows=node_rows, **options)
        sent = []
        exchange_start = wf.exchange_start      # every detection's batch is started (and taken a step later)

        def counting(role, calls):
            if role == "dem":
                rows = {c[1].quantity: len(c[1].values) for c in calls if c[0] == "setField"}
                sent.append((rows["surface_node_position"], sum(rows.values())))
            return exchange_start(role, calls)
        wf.exchange_start = counting
        summary = wf.run()
        rebuilds = int(wf.apps["dem"].getProperty("broad_phase_rebuilds", 0.0, SURFACE_OBJECT).value)
    return wf, summary, np.array(sent), rebuilds


@pytest.mark.parametrize("layout, refine, friction, speed, rows_ratio", [
    ("fine", 1, 0.0, 0.0, 0.7),      # measured 0.654 (93 of 115 rows; the windows' previous positions go)
    ("seed", 1, 0.3, 0.0, 1.0),      # measured 0.945: the seed's few nodes are nearly all near the contact
    ("fine", 2, 0.3, 2.0, 0.4)])     # measured 0.355 (443 nodes; friction: a rebuild sends the previous ones too)
def test_the_dem_gets_only_its_verlet_lists_rows_and_the_run_is_the_same_bit_for_bit(layout, refine, friction, speed,
                                                                                    rows_ratio):
    """The FEM returns only the node rows the DEM's Verlet list reads, with the motion of all nodes (the
    one-step and since-the-build moves, by the detection's own arithmetic), and all rows when the list is
    rebuilt: every row of the run is the same number as with all positions every step, fewer rows cross."""
    steps = 2000 if speed == 0 else 600
    wf, ours, sent, rebuilds = run_counting_rows(True, steps, layout=layout, refine=refine, friction=friction,
                                                 speed=speed, dt=None)
    _, ref, sent_all, rebuilds_all = run_counting_rows(False, steps, layout=layout, refine=refine, friction=friction,
                                                       speed=speed, dt=None)
    assert any(r["contacts"] for r in ours["rows"]) and rebuilds == rebuilds_all
    for key in ("tip_deflection", "kinetic", "strain", "potential", "total_energy", "contact_force", "contacts",
                "max_penetration", "dissipated", "gap", "force_balance", "moment_balance"):
        a = np.array([r.get(key, np.nan) for r in ours["rows"]])
        b = np.array([r.get(key, np.nan) for r in ref["rows"]])
        assert np.array_equal(a, b, equal_nan=True), key                         # bitwise
    n = len(wf.ids)
    full = np.count_nonzero(sent[:, 0] == n)     # the first detection's and the rebuilds'
    assert 0 < full <= rebuilds and sent[sent[:, 0] < n, 0].max() < n
    ratio = sent[:, 1].sum() / sent_all[:, 1].sum()
    print(f"{layout} refine {refine}: {n} surface nodes, rows sent {sent[:, 1].sum()} against {sent_all[:, 1].sum()} "
          f"({ratio:.3f}; {len(sent)} detections, {full} with all rows, {rebuilds} rebuilds)")
    assert ratio < rows_ratio


def test_a_window_stops_at_the_first_state_the_gap_may_have_closed_and_the_contact_starts_there():
    """Bar B moves at 1 m/s onto bar A at rest, 1 mm apart: the first detection measures the 1 mm gap, the
    window runs until B's ends have moved 1 mm (A's none: the sum of the two bodies' largest moves) and
    stops there; the contact starts at the same step as with a detection every step, not later."""
    def run(windows: bool):
        with AppSet("inprocess") as apps:
            wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=1.6e10, progress=False, windows=windows)
            wf.initialize(fem_problem=two_bars(length=0.5, cells=20, speed=1.0, gap=1e-3), steps=60)
            return wf, wf.run()["rows"]
    wf, rows = run(True)
    _, ref = run(False)
    assert rows[0]["gap"] == pytest.approx(1e-3, abs=1e-12)           # the bars' end faces: measured 1e-3 + 2e-16
    detected = [r["step"] for r in rows if not np.isnan(r["gap"])]
    window = detected[1] - detected[0]
    # the first state where B moved by the gap: ceil(gap / (v dt)) steps (B moves rigidly at 1 m/s until it touches)
    assert window == int(np.ceil((1e-3 - wf.gap_margin) / (1.0 * wf.dt)))
    first = next(r["step"] for r in rows if r["contacts"])
    assert first == next(r["step"] for r in ref if r["contacts"])      # not missed, not late
    assert first in detected and first >= detected[1]
    assert [r["contact_force"] for r in rows] == [r["contact_force"] for r in ref]


def test_the_next_detection_started_before_the_rows_gives_the_rows_of_steps_taken_one_by_one():
    """run() starts the next step's detection as soon as the FEM's positions are back (its rows are made while the DEM
    detects); a caller's step() finds the apps at rest. Both give the same rows bit for bit, and run() leaves no
    detection in flight: as many detections started as taken, none past the run's last step."""
    def bars(one_by_one: bool):
        with AppSet("inprocess") as apps:
            wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=4e9, progress=False)
            wf.initialize(fem_problem=two_bars(length=0.5, cells=10, speed=1.0), steps=80)
            starts, early = [], []
            exchange_start = wf.exchange_start

            def counting(role, calls):
                if role == "dem":
                    starts.append(wf.n)
                return exchange_start(role, calls)
            wf.exchange_start = counting
            if one_by_one:
                while wf.n < 60:
                    wf.step()
                    early.append(wf.in_flight is not None)
            else:
                wf.run(60, on_row=lambda row: early.append(wf.in_flight is not None))
            assert wf.in_flight is None and wf.timers._started is None
            assert len(starts) == wf.n - wf.dem_calls_saved       # every detection started was taken
            return wf.rows, any(early)
    ours, started_early = bars(False)
    ref, none_early = bars(True)
    assert started_early and not none_early
    assert any(r["contacts"] for r in ours) and len(ours) == len(ref) == 60
    for key in ("contact_force", "contacts", "max_penetration", "gap", "total_energy", "force_balance"):
        assert np.array_equal([r.get(key, np.nan) for r in ours], [r.get(key, np.nan) for r in ref], equal_nan=True), key


def test_the_fem_product_formed_ahead_by_processes_gives_the_rows_of_the_serial_run_bit_for_bit():
    """Apps as processes: the FEM forms its next product with K after replying the positions (while the DEM
    detects, step_window ``ahead``); the rows are those of the run without it, bit for bit, and the overhead
    is the wall time in which neither app computed (the union of their busy intervals)."""
    def bars(ahead: bool):
        with AppSet("process") as apps:
            wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=4e9, progress=False, ahead=ahead)
            wf.initialize(fem_problem=two_bars(length=0.5, cells=20, speed=1.0), steps=300)
            summary = wf.run()
            used = wf.apps["fem"].getProperty("step_records", 0.0).value["increments_ahead"]
        return wf, summary, used
    wf, ours, used = bars(True)
    _, ref, none = bars(False)
    detections = wf.n - wf.dem_calls_saved
    assert none == 0 and used == detections - 1        # every FEM call but the first (nothing was formed before it)
    assert any(r["contacts"] for r in ours["rows"])
    for key in ("contact_force", "contacts", "max_penetration", "gap", "total_energy", "kinetic", "strain"):
        assert np.array_equal([r.get(key, np.nan) for r in ours["rows"]], [r.get(key, np.nan) for r in ref["rows"]],
                              equal_nan=True), key
    m = ours["metrics"]
    assert m["overhead_basis"] == "union of busy intervals"
    # the union lies between the busier app's time and the sum (up to the clock's resolution)
    assert max(m["fem_s"], m["dem_s"]) - 1e-6 <= m["busy_s"] <= min(m["wall_s"], m["fem_s"] + m["dem_s"]) + 1e-6
    assert m["overhead_fraction"] == pytest.approx(1.0 - m["busy_s"] / m["wall_s"])
