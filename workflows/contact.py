"""Contact analysis (seed §2.6, Fig. 6; §4.4): FEM bodies under explicit dynamics, the contact detection
borrowed from the DEM app.

One FEM app holds all the bodies (disjoint parts of one mesh, told apart as connected components of its
boundary surface): under explicit central differences with a lumped mass the bodies only interact
through the contact loads, which are plain nodal loads, so one app steps them all in one solveStep and
one round trip, with one stable step for the lot; an app per body would add a round trip per body and
step for nothing. The DEM app holds the bodies' boundary surfaces as element-shaped particles
(:mod:`apps.dem_app.surface_contact`: cell grid + Verlet skin broad phase, point-to-surface narrow
phase in both directions: sample points inside every triangle against the other bodies' closest face,
edge or vertex; penalty per unit area, optional Coulomb friction). The total energy counts the
friction's dissipated work, so it stays constant with friction too.

Per step n (state u_n): the DEM gets the current positions of the contact surfaces' nodes (only those
rows), detects and returns the contact forces (only loaded rows); the FEM gets them as
``external_force`` (replace), reports the energies of state n when due, steps to u_{n+1} and returns the
new surface positions: one round trip per app per step.

Time step: ``dt = safety * 2 / sqrt(omega_fem^2 + omega_contact^2)`` (<= min of the two critical steps),
or a given ``dt`` above that is refused with the stable value. Tunnelling (a node crossing a face in
one step) stops the run with the step that would catch it (the DEM app's swept check).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.quantities import register_quantity

from .base import Workflow

for _name, _unit, _desc in (("detect_time", "s", "cumulative time inside the contact detection"),
                            ("broad_phase_time", "s", "cumulative time in the broad phase's list rebuilds"),
                            ("broad_phase_rebuilds", "1", "broad phase (Verlet list) rebuilds so far")):
    register_quantity(_name, "scalar", _unit, _desc)     # the DEM app's detection timers (decoded here)

CONTACT_SET = "contact_surface"
SAFETY = 0.9
CRITICAL_STEP_TIMEOUT_S = 900.0
SURFACE_OBJECT = "element-surfaces"


def combined_critical_step(dt_fem: float, dt_contact: float) -> float:
    """2 / sqrt(omega_fem^2 + omega_c^2): the bound of the summed operators (<= min(dt_fem, dt_contact)).

    >>> round(combined_critical_step(2e-4, 2e-4) / 2e-4, 6)
    0.707107
    """
    return float(2.0 / np.sqrt((2.0 / dt_fem) ** 2 + (2.0 / dt_contact) ** 2))


def surface_bodies(tris: np.ndarray) -> np.ndarray:
    """Body id of every local surface node: connected components of the triangles."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    n = int(tris.max()) + 1
    e = np.vstack([tris[:, [0, 1]], tris[:, [1, 2]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[1].astype(np.int64)


class ContactCoupling(Workflow):
    """FEM bodies in contact: explicit FEM, DEM-side contact detection, one round trip per app per step.

    Two bars, the right one moving at 1 m/s onto the left one at rest, in-process:

    >>> from mupif_lite.workflow import AppSet
    >>> from workflows.contact import ContactCoupling, two_bars
    >>> with AppSet("inprocess") as apps:
    ...     wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=4e9, progress=False)
    ...     wf.initialize(fem_problem=two_bars(length=0.5, cells=20, speed=1.0), steps=200)
    ...     s = wf.run()
    >>> m = s["metrics"]
    >>> m["contact_force_peak"] > 0, m["force_balance_max"] < 1e-12, m["energy_drift_rel"] < 0.01
    (True, True, True)
    """

    app_name = "contact"
    state_attrs = ("x",)                  # the surface positions of the last step (its forces live in the apps)

    def __init__(self, fem: Any, dem: Any, *, penalty: float, dt: float | None = None, safety: float = SAFETY,
                 contact_box: tuple | None = None, capture: float | None = None, friction: float = 0.0,
                 energy_every: int = 1, spacing: float | None = None,
                 output_every: int = 0, out_dir: Any = None, progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, out_dir=out_dir, progress=progress)
        if not penalty > 0:
            raise InvalidInput(f"ContactCoupling: penalty (N/m^3) must be > 0, got {penalty}")
        if not 0 < safety <= 1:
            raise InvalidInput(f"ContactCoupling: safety must be in (0, 1], got {safety}")
        self.penalty, self.dt_given, self.safety = float(penalty), dt, float(safety)
        self.contact_box, self.capture, self.friction = contact_box, capture, float(friction)
        self.energy_every, self.output_every = max(1, int(energy_every)), int(output_every)
        self.spacing = spacing

    # --- setup ---------------------------------------------------------------------------------------
    def _setup(self, fem_problem: dict[str, Any]) -> None:
        fem, dem = self.apps["fem"], self.apps["dem"]
        problem = dict(fem_problem)
        if problem.get("analysis", {}).get("type") != "explicit":
            raise InvalidInput("ContactCoupling: the FEM problem's analysis must be 'explicit' (central differences)")
        sets = dict(problem.get("sets", {}))
        box = self.contact_box or ((-np.inf,) * 3, (np.inf,) * 3)
        sets[CONTACT_SET] = {"box": [list(box[0]), list(box[1])], "boundary": True}
        problem["sets"] = sets
        out = str(self.out_dir) if self.out_dir is not None else None
        fem.initialize(problem=problem, out_dir=out)
        surface = fem.getField("position", 0.0, objectID="surface")
        tris = np.asarray(surface.indices)[np.asarray(surface.mesh.cells[0][1])]
        wire = fem.getField("position", 0.0, objectID=CONTACT_SET)
        on = np.zeros(int(tris.max()) + 1, bool)
        on[np.asarray(wire.indices, np.int64)] = True
        tris = tris[on[tris].all(axis=1)]
        if not len(tris):
            raise InvalidInput(f"ContactCoupling.contact_box: {self.contact_box} holds no boundary triangle")
        self.ids, local = np.unique(tris, return_inverse=True)
        self.tris = local.reshape(-1, 3)
        self.body = surface_bodies(self.tris)
        rows = np.searchsorted(np.asarray(wire.indices, np.int64), self.ids)
        self.wire_rows = rows
        self.x = np.asarray(wire.values, float)[rows]
        mass = np.asarray(fem.getField("lumped_mass", 0.0, objectID=CONTACT_SET).values, float).ravel()[rows]
        edges = np.linalg.norm(self.x[self.tris] - self.x[np.roll(self.tris, 1, axis=1)], axis=2)
        self.capture_depth = float(self.capture) if self.capture is not None else 0.5 * float(edges.min())
        spec = {"ids": self.ids, "positions": self.x, "triangles": self.tris, "body": self.body,
                "penalty": self.penalty, "node_mass": mass, "capture": self.capture_depth, "friction": self.friction,
                **({} if self.spacing is None else {"spacing": float(self.spacing)})}
        dem.initialize(element_surfaces=spec, objectID=SURFACE_OBJECT)
        # a Lanczos estimate: minutes on a 1e5-element mesh on a loaded machine, beyond a call's default timeout
        lanczos = fem.with_timeout(CRITICAL_STEP_TIMEOUT_S) if hasattr(fem, "with_timeout") else fem
        self.dt_fem = float(lanczos.getCriticalTimeStep())
        self.dt_contact = float(dem.getProperty("critical_time_step", 0.0, SURFACE_OBJECT).value)
        self.dt_stable = self.safety * combined_critical_step(self.dt_fem, self.dt_contact)
        if self.dt_given is not None:
            if not float(self.dt_given) > 0:
                raise InvalidInput(f"ContactCoupling: dt must be > 0, got {self.dt_given}")
            if float(self.dt_given) > self.dt_stable:
                raise InstabilityError(
                    f"ContactCoupling: dt {float(self.dt_given):.6g} s is above the stable step {self.dt_stable:.6g} s "
                    f"(= {self.safety} x 2/sqrt(omega_fem^2 + omega_contact^2); FEM critical {self.dt_fem:.6g} s, "
                    f"contact critical {self.dt_contact:.6g} s at penalty {self.penalty:.3g} N/m^3); use dt <= "
                    f"{self.dt_stable:.6g} s")
        self.dt = float(self.dt_given) if self.dt_given is not None else self.dt_stable
        self.extent = float(np.ptp(self.x, axis=0).max())

    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, n * self.dt, self.dt, self.steps * self.dt)

    # --- hooks for scenes ----------------------------------------------------------------------------
    def fem_probes(self, n: int) -> list[tuple]:
        """Extra FEM calls on state n-1 (before the step) in the step's FEM batch; see record_probes."""
        return []

    def record_probes(self, row: dict[str, Any], results: list[Any]) -> None:
        pass

    # --- one step ------------------------------------------------------------------------------------
    def coupling_step(self, n: int) -> dict[str, Any]:
        t = self.time_step(n)
        t_state = (n - 1) * self.dt
        dem_out = self.exchange("dem", [
            ("setField", Field("surface_node_position", self.x, indices=self.ids, time=t_state), SURFACE_OBJECT),
            ("solveStep", t), ("getField", "contact_node_force", t_state, SURFACE_OBJECT)])[2]
        loaded = np.asarray(dem_out.indices, np.int64)
        f_loaded = np.asarray(dem_out.values, float).reshape(-1, 3)
        energy_due = (n - 1) % self.energy_every == 0 or n == self.steps
        calls: list[tuple] = [("setField", Field("external_force", f_loaded, indices=loaded, meta={"mode": "replace"},
                                                 time=t_state))]
        if energy_due:
            calls += [("getProperty", q, t_state) for q in ("kinetic_energy", "strain_energy", "load_potential_energy")]
        probes = self.fem_probes(n)
        calls += probes
        calls += [("solveStep", t), ("getField", "position", t.time, CONTACT_SET)]
        if self.out_dir is not None and self.output_every and (n % self.output_every == 0 or n == self.steps):
            calls.append(("finishStep", t))
        fem_out = self.exchange("fem", calls)
        x_eval = self.x                      # the positions the step's contact forces were found at
        self.x = np.asarray(fem_out[len(calls) - 1 - (calls[-1][0] == "finishStep")].values, float)[self.wire_rows]
        state = dem_out.meta
        row: dict[str, Any] = {"step": n, "time": t_state, "contact_energy": float(state["contact_energy"]),
                               "max_penetration": float(state["max_penetration"]),
                               "contacts": int(state["contact_count"]), "dissipated": float(state["dissipated_energy"])}
        row.update(self._balance(x_eval, np.searchsorted(self.ids, loaded), f_loaded))
        if energy_due:
            kin, strain, pot = (float(o.value) for o in fem_out[1:4])
            row.update(kinetic=kin, strain=strain, potential=pot,
                       total_energy=kin + strain + pot + row["contact_energy"] + row["dissipated"])
        first = 1 + (3 if energy_due else 0)
        self.record_probes(row, fem_out[first:first + len(probes)])
        return row

    def _balance(self, x_eval: np.ndarray, rows: np.ndarray, force: np.ndarray) -> dict[str, float]:
        """Contact force per body, and the force / moment the contact loads sum to (zero if conservative),
        from the loaded ``rows`` and their ``force`` only (the other rows carry none)."""
        body = self.body[rows]
        per_body = np.zeros((int(self.body.max()) + 1, 3))
        np.add.at(per_body, body, force)
        scale = max(np.abs(force).sum(), 1e-300)
        moment = np.cross(x_eval[rows], force).sum(axis=0)
        return {"contact_force": float(np.linalg.norm(per_body, axis=1).max()),
                "force_balance": float(np.linalg.norm(force.sum(axis=0)) / scale),
                "moment_balance": float(np.linalg.norm(moment) / (scale * max(self.extent, 1e-300)))}

    # --- summary -------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        rows = self.rows
        out.update(dt=getattr(self, "dt", None), dt_stable=getattr(self, "dt_stable", None),
                   dt_fem_critical=getattr(self, "dt_fem", None), dt_contact_critical=getattr(self, "dt_contact", None),
                   penalty=self.penalty, surface_nodes=len(getattr(self, "ids", [])))
        if not rows:
            return out
        e = [r for r in rows if "total_energy" in r]
        if e:
            # scale: the largest kinetic + strain + contact energy up to the last contact (a body that leaves
            # and falls freely afterwards would make it as large as it likes); the drift: over the whole run
            last = max((r["step"] for r in rows if r["contacts"]), default=rows[-1]["step"])
            scale = max(max(r["kinetic"] + r["strain"] + r["contact_energy"] for r in e if r["step"] <= last), 1e-300)
            out["energy_drift_rel"] = max(abs(r["total_energy"] - e[0]["total_energy"]) for r in e) / scale
            out["energy_drift_J"] = out["energy_drift_rel"] * scale
            out["energy_scale_J"] = scale
        out["max_penetration"] = max(r["max_penetration"] for r in rows)
        out["contact_force_peak"] = max(r["contact_force"] for r in rows)
        out["force_balance_max"] = max(r["force_balance"] for r in rows)
        out["moment_balance_max"] = max(r["moment_balance"] for r in rows)
        return out

    def progress_text(self, row: dict[str, Any]) -> str:
        return f"F {row['contact_force']:.3g} N, pen {row['max_penetration']:.2e} m"

    def plot(self, plt):
        rows = self.rows
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        t = [r["time"] for r in rows]
        ax[0].plot(t, [r["contact_force"] for r in rows])
        ax[0].set(xlabel="time [s]", ylabel="contact force [N]", title="contact force (largest body total)")
        e = [r for r in rows if "total_energy" in r]
        for key in ("kinetic", "strain", "potential", "contact_energy", "total_energy"):
            ax[1].plot([r["time"] for r in e], [r[key] for r in e], label=key)
        ax[1].set(xlabel="time [s]", ylabel="energy [J]", title="energy")
        ax[1].legend()
        fig.tight_layout()
        return fig


def bar_mesh(x0: float, length: float, cells: int, width: float) -> tuple[np.ndarray, np.ndarray]:
    """A hex8 bar along x: ``cells`` x 1 x 1 elements, cross-section width x width."""
    from mupif_lite.meshgen import box_hex8
    return box_hex8((length, width, width), (cells, 1, 1), origin=(x0, 0.0, 0.0))


def two_bars(length: float = 1.0, cells: int = 20, speed: float = 1.0, gap: float = 1e-3, young: float = 1e8,
             density: float = 1000.0, width: float = 0.1, wall: bool = False) -> dict[str, Any]:
    """Two identical hex8 bars on the x axis (nu = 0: 1D waves at c = sqrt(E/rho)), the right one moving at
    ``-speed`` onto the left one at rest; ``wall``: the left one clamped (the rigid-wall analogue)."""
    pa, ca = bar_mesh(0.0, length, cells, width)
    pb, cb = bar_mesh(length + gap, length, cells, width)
    points = np.vstack([pa, pb])
    cells_all = np.vstack([ca, cb + len(pa)])
    v0 = np.zeros_like(points)
    v0[len(pa):, 0] = -speed
    desc: dict[str, Any] = {
        "mesh": {"points": points, "cells": [["hexahedron", cells_all]]},
        "materials": {"bar": {"young": young, "poisson": 0.0, "density": density}},
        "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0},
        "sets": {"left": {"nodes": np.arange(len(pa))}, "right": {"nodes": np.arange(len(pa), len(points))}},
        "initial": {"velocity": v0}}
    if wall:
        desc["bcs"] = [{"set": "left", "dofs": ["x", "y", "z"]}]
    return desc
