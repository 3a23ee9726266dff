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

Per step n (state u_n): the DEM gets the current positions of the contact surfaces' nodes (in its own
order: no indices; only the rows its Verlet list reads, with the FEM's motion of all nodes, and all rows when
the list is due to be rebuilt: see below), detects and returns the contact forces (only loaded rows) with the
detection's energy, counts, its compute time and the gap between the bodies in the reply's meta; the FEM
gets them as ``external_force`` (replace; not sent again while it stays empty), steps to u_{n+1} and
returns, in one property, the new surface positions, the energies of state n when due, the scene's
recorded node-set means and its compute time: one round trip per app per step. The FEM batch goes out as soon as
it is built (it needs only the forces and the window); the workflow's own work on the detection (the force and
moment balance, the row's detection part) runs while the FEM steps (:meth:`Workflow.exchange_start`): the same
calls in the same order, so the same numbers, with less of the workflow's Python between the two apps' computes.

While the bodies are apart (no contact force, gap g > 0), no contact can start until the surface nodes
have moved, relative to each other, by g: the FEM then advances up to ``window_limit`` steps in ONE
solveStep and stops after the first state where the sum over the two bodies of their largest surface-node
displacement since the detection reaches g minus a margin (:mod:`apps.fem_app.step_window`; exact, the
Verlet-skin argument: points on triangles move by convex combinations of their nodes' displacements). The
steps before that state had no contact force whether detected or not, so the run is the same, bit for bit,
as one detection per step (``windows=False``); the DEM detects at the state the window stopped at, given the
positions one step before it (its one-step motion check and the friction's slip).

Only the Verlet list's rows (``node_rows``, default on): between two rebuilds the DEM's narrow phase reads
only the nodes of its candidate pairs (``surface_node_rows``); its other uses of the positions are maxima
over all nodes (the one-step move, the move since the list was built, per body), which the FEM's step window
computes on the same positions by the same sums (``motion``), so the FEM returns only those rows until the
move since the build passes half the skin, then all rows (the DEM rebuilds there; its reply carries the new
rows, which go to the FEM in the next batch). The previous positions cross only with friction. The run is
the same, bit for bit, as with all positions every step (``node_rows=False``).

Time step: ``dt = safety * 2 / sqrt(omega_fem^2 + omega_contact^2)`` (<= min of the two critical steps),
or a given ``dt`` above that is refused with the stable value. Tunnelling (a node crossing a face in
one step) stops the run with the step that would catch it (the DEM app's swept check).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite import Field, Property, TimeStep
from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.quantities import register_quantity

from . import checkpointing
from .base import Workflow

for _name, _unit, _desc in (("detect_time", "s", "cumulative time inside the contact detection"),
                            ("broad_phase_time", "s", "cumulative time in the broad phase's list rebuilds"),
                            ("broad_phase_rebuilds", "1", "broad phase (Verlet list) rebuilds so far")):
    register_quantity(_name, "scalar", _unit, _desc)     # the DEM app's detection timers (decoded here)
register_quantity("step_window", "array", "1", "several explicit steps per solveStep (apps/fem_app/step_window.py)")
register_quantity("step_records", "array", "1", "what the last windowed solveStep recorded")
register_quantity("surface_node_rows", "array", "1", "the node rows the detection reads until the next rebuild")

CONTACT_SET = "contact_surface"
SAFETY = 0.9
CRITICAL_STEP_TIMEOUT_S = 900.0
SURFACE_OBJECT = "element-surfaces"
MAX_WINDOW = 2000            # steps of one FEM call while no contact can start (bounds its records' size)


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
    busy_intervals = True    # the FEM forms its next product while the DEM detects: overhead from the busy union
    # the surface positions of the last step (all, or the DEM's rows) and the one before it when sent, the
    # motion of all nodes, the DEM's rows and the positions its list was built at (forces live in the apps)
    state_attrs = ("x", "x_previous", "dem_calls_saved", "motion", "x_built", "dem_rows", "dem_rows_version")

    def __init__(self, fem: Any, dem: Any, *, penalty: float, dt: float | None = None, safety: float = SAFETY,
                 contact_box: tuple | None = None, capture: float | None = None, friction: float = 0.0,
                 energy_every: int = 1, spacing: float | None = None, windows: bool = True,
                 max_window: int = MAX_WINDOW, node_rows: bool = True, ahead: bool = True, output_every: int = 0,
                 out_dir: Any = None, progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, out_dir=out_dir, progress=progress)
        if not penalty > 0:
            raise InvalidInput(f"ContactCoupling: penalty (N/m^3) must be > 0, got {penalty}")
        if not 0 < safety <= 1:
            raise InvalidInput(f"ContactCoupling: safety must be in (0, 1], got {safety}")
        self.penalty, self.dt_given, self.safety = float(penalty), dt, float(safety)
        self.contact_box, self.capture, self.friction = contact_box, capture, float(friction)
        self.energy_every, self.output_every = max(1, int(energy_every)), int(output_every)
        self.spacing = spacing
        self.windows, self.max_window = bool(windows), max(1, int(max_window))
        self.node_rows = bool(node_rows)       # send the DEM only its Verlet list's rows (False: all, every step)
        self.ahead = bool(ahead)               # the FEM forms its next product after replying (step_window ahead)
        self.x_previous: np.ndarray | None = None
        self.motion: dict[str, Any] | None = None     # the FEM's motion of all surface nodes at x (None: x is all)
        self.dem_calls_saved = 0          # steps advanced without a detection (inside windows)
        self.pending_finish: TimeStep | None = None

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
        self.n_bodies = int(self.body.max()) + 1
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
        # the window stops this much before the gap: far above the round-off of distances of O(extent)
        self.gap_margin = 1e-9 * max(self.extent, 1e-3)
        self.window_sent: dict[str, Any] = {"steps": 1, "gap": None}
        self.force_sent_empty = False
        rows = dem.getProperty("surface_node_rows", 0.0, SURFACE_OBJECT).value
        self.dem_rows, self.dem_rows_version = np.asarray(rows["rows"], np.int64), int(rows["rows_version"])
        self.x_built = np.asarray(rows["built"], float)
        fem.setProperty(Property("step_window", {**self.window_sent, "watch": self.ids, "watch_body": self.body,
                                                 "record_sets": list(self.record_sets),
                                                 "energy_every": self.energy_every,
                                                 **(self._rows_spec() if self.node_rows else {}),
                                                 "rebuild_moved": float(rows["rebuild_moved"]),
                                                 "previous": bool(rows["previous"]) or not self.node_rows}))

    def _rows_spec(self) -> dict[str, Any]:
        """The FEM's step window: return only the DEM's rows (and all nodes' motion) until its next rebuild."""
        return {"rows": self.dem_rows, "rows_version": self.dem_rows_version, "built": self.x_built}

    def restore_extra(self, tree: dict[str, Any], source: str) -> None:
        """After a resume: the FEM's step window gets the restored rows and build positions back."""
        if self.node_rows:
            self.apps["fem"].setProperty(Property("step_window", self._rows_spec()))

    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, n * self.dt, self.dt, self.steps * self.dt)

    # --- hooks for scenes ----------------------------------------------------------------------------
    record_sets: tuple[str, ...] = ()   # FEM node sets whose mean displacement every step records (record_row)
    probe_every = 0                     # fem_probes(n) is due at the steps n with (n - 1) % probe_every == 0

    def fem_probes(self, n: int) -> list[tuple]:
        """Extra FEM calls on state n-1 (before the step) in the step's FEM batch; see record_probes."""
        return []

    def record_probes(self, row: dict[str, Any], results: list[Any]) -> None:
        pass

    def record_row(self, row: dict[str, Any], records: dict[str, Any], j: int) -> None:
        """Fill the row of the window's j-th step from the FEM's step records (record_sets' mean displacements)."""

    # --- one step, or a window of steps while no contact can start ----------------------------------
    def _last_step(self) -> int:
        """The step this run stops at: the run's end, or the one run() stops at (``stop_at``)."""
        return min(self.steps, self.stop_at or self.steps)

    def window_limit(self, n: int) -> int:
        """The most steps a window from step n may take: it ends at the run's end, at output and checkpoint
        steps (their state is written) and before a probe step (its probe reads the state before it)."""
        k = min(self.max_window, self._last_step() - n + 1)
        ends = [self.output_every if self.out_dir is not None else 0, checkpointing.run_options(self).checkpoint_every or 0]
        for every in ends:
            if every:
                k = min(k, -(-n // every) * every - n + 1)
        if self.probe_every:
            k = min(k, self.probe_every - (n - 1) % self.probe_every)
        return max(1, k)

    def dem_calls(self, n: int) -> list[tuple]:
        """The detection of step n: the positions of state n-1 (and the previous ones when sent), solveStep, the forces."""
        t_state = (n - 1) * self.dt
        rows_meta = {} if self.motion is None else {"rows_version": self.motion["rows_version"]}
        calls = [("setField", Field("surface_node_position", self.x, time=t_state,
                                    meta=rows_meta and {**rows_meta, "motion": self.motion}), SURFACE_OBJECT)]
        if self.x_previous is not None:       # the last detection was more than one step ago, or a rebuild is due
            calls.append(("setField", Field("surface_node_previous_position", self.x_previous, time=t_state,
                                            meta=rows_meta), SURFACE_OBJECT))
        return calls + [("solveStep", self.time_step(n)), ("getField", "contact_node_force", t_state, SURFACE_OBJECT)]

    def coupling_step(self, n: int) -> list[dict[str, Any]]:
        t = self.time_step(n)
        t_state = (n - 1) * self.dt
        started, self.in_flight = self.in_flight, None     # the detection the last step started, or none
        dem_out = self.exchange_result("dem", started if started is not None
                                       else self.exchange_start("dem", self.dem_calls(n)))[-1]
        state = dem_out.meta
        self.timers.record("dem", float(state["compute_time"]), state.get("busy"), state.get("busy_dropped", 0))
        loaded = np.asarray(dem_out.indices, np.int64)
        f_loaded = np.asarray(dem_out.values, float).reshape(-1, 3)
        # the positions the forces were found at (x: all, or the DEM's rows before a rebuild changes them)
        found_at = (self.x, None if self.motion is None or self.motion["full"] else self.dem_rows)
        window_rows: dict[str, Any] = {}
        if int(state["rows_version"]) != self.dem_rows_version:    # the DEM rebuilt its list: its new rows
            new_rows = state.get("rows")
            if new_rows is None:
                new_rows = self.apps["dem"].getProperty("surface_node_rows", 0.0, SURFACE_OBJECT).value["rows"]
            self.dem_rows, self.dem_rows_version = np.asarray(new_rows, np.int64), int(state["rows_version"])
            window_rows = {"rows": self.dem_rows, "rows_version": self.dem_rows_version} if self.node_rows else {}
        calls: list[tuple] = []
        if self.pending_finish is not None:   # the output of the last window's end state
            calls.append(("finishStep", self.pending_finish))
            self.pending_finish = None
        if len(loaded) or not self.force_sent_empty:
            calls.append(("setField", Field("external_force", f_loaded, indices=loaded, meta={"mode": "replace"},
                                            time=t_state)))
            self.force_sent_empty = not len(loaded)
        steps = self.window_limit(n) if self.windows and not len(loaded) and state["gap"] > self.gap_margin else 1
        planned = n + steps - 1      # a window may stop sooner; after a rest step nothing may be left computing
        rests = planned >= self._last_step() or checkpointing.run_options(self).due(planned)
        spec = {"steps": steps, "gap": state["gap"] - self.gap_margin if steps > 1 else None, "energy_last": self.steps,
                "ahead": self.ahead, "rest_step": planned if rests else None}
        changed = {key: v for key, v in spec.items() if self.window_sent.get(key, "unset") != v}
        if changed or window_rows:
            calls.append(("setProperty", Property("step_window", {**changed, **window_rows})))
            self.window_sent.update(changed)
        probes = self.fem_probes(n)
        calls += probes
        calls += [("solveStep", t), ("getProperty", "step_records", t_state)]
        started = self.exchange_start("fem", calls)
        try:              # while the FEM steps: what the rows take from the detection
            first = {"step": n, "time": t_state, "contact_energy": float(state["contact_energy"]),
                     "max_penetration": float(state["max_penetration"]), "contacts": int(state["contact_count"]),
                     "dissipated": float(state["dissipated_energy"]), "gap": float(state["gap"]),
                     **self._balance(*found_at, loaded, f_loaded)}
        finally:          # no call left in flight, whatever happened meanwhile
            fem_out = self.exchange_result("fem", started)
        rec = fem_out[-1].value
        self.timers.record("fem", float(rec["compute_time"]), rec.get("busy"), rec.get("busy_dropped", 0))
        k = int(rec["steps"])
        self.x = np.asarray(rec["position"], float)           # all surface nodes, or the DEM's rows
        self.motion = rec.get("motion")      # None: all rows (node_rows off)
        if self.motion is not None and self.motion["full"]:               # the DEM rebuilds its list at these positions
            self.x_built = self.x
        previous = rec.get("previous_position")    # after a window (k > 1) with friction, or a rebuild's
        self.x_previous = None if previous is None else np.asarray(previous, float)
        self.dem_calls_saved += k - 1
        end = n + k - 1
        # the run's last step or a checkpoint's (windows end there): both apps are left at rest after it
        at_rest = end >= self._last_step() or checkpointing.run_options(self).due(end)
        if self.out_dir is not None and self.output_every and (end % self.output_every == 0 or end == self.steps):
            self.pending_finish = self.time_step(end)
            if at_rest:
                self.exchange("fem", [("finishStep", self.pending_finish)], timed=False)
                self.pending_finish = None
        if self.in_run and not at_rest:
            # the next detection needs only the positions: it runs while this step's rows are made
            self.in_flight = self.exchange_start("dem", self.dem_calls(end + 1))
        energy = rec.get("energy")
        quiet = {**first, "gap": float("nan")}    # the window's later steps: no contact could start (no detection)
        rows = []
        for j in range(k):
            row = first if j == 0 else {**quiet, "step": n + j, "time": (n + j - 1) * self.dt}
            if energy is not None and not np.isnan(energy[j, 0]):
                kin, strain, pot = (float(e) for e in energy[j])
                row.update(kinetic=kin, strain=strain, potential=pot,
                           total_energy=kin + strain + pot + row["contact_energy"] + row["dissipated"])
            self.record_row(row, rec, j)
            rows.append(row)
        self.record_probes(rows[0], fem_out[len(calls) - 2 - len(probes):len(calls) - 2])
        return rows

    def _balance(self, x: np.ndarray, x_rows: np.ndarray | None, loaded: np.ndarray, force: np.ndarray
                 ) -> dict[str, float]:
        """Contact force per body, and the force / moment the contact loads sum to (zero if conservative),
        from the ``loaded`` nodes (FEM ids) and their ``force`` only (the other nodes carry none), at the positions
        ``x`` of all surface nodes (``x_rows`` None) or of the surface rows ``x_rows``."""
        if not len(loaded):
            return {"contact_force": 0.0, "force_balance": 0.0, "moment_balance": 0.0}
        rows = np.searchsorted(self.ids, loaded)
        r = x.take(rows if x_rows is None else np.searchsorted(x_rows, rows), axis=0)
        # the sums of np.add.at, in the same order (row by row within each body and component), in one pass
        per_body = np.bincount((3 * self.body[rows, None] + np.arange(3)).ravel(), force.ravel(),
                               minlength=3 * self.n_bodies).reshape(self.n_bodies, 3)
        scale = max(float(np.abs(force).sum()), 1e-300)
        fx, fy, fz = force[:, 0], force[:, 1], force[:, 2]
        moment = np.empty_like(force)          # r x f, component by component as np.cross forms it
        np.multiply(r[:, 1], fz, out=moment[:, 0])
        moment[:, 0] -= r[:, 2] * fy
        np.multiply(r[:, 2], fx, out=moment[:, 1])
        moment[:, 1] -= r[:, 0] * fz
        np.multiply(r[:, 0], fy, out=moment[:, 2])
        moment[:, 2] -= r[:, 1] * fx
        m, f = moment.sum(axis=0), force.sum(axis=0)
        return {"contact_force": float(np.sqrt((per_body * per_body).sum(axis=1)).max()),
                "force_balance": float(np.sqrt(f @ f)) / scale,
                "moment_balance": float(np.sqrt(m @ m)) / (scale * max(self.extent, 1e-300))}

    # --- summary -------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        rows = self.rows
        out.update(dt=getattr(self, "dt", None), dt_stable=getattr(self, "dt_stable", None),
                   dt_fem_critical=getattr(self, "dt_fem", None), dt_contact_critical=getattr(self, "dt_contact", None),
                   penalty=self.penalty, surface_nodes=len(getattr(self, "ids", [])),
                   detections=self.n - self.dem_calls_saved, detections_saved=self.dem_calls_saved)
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

    def plot_panels(self) -> list:
        """One drawing function per panel of figure.png, ``draw(ax, rows)`` (scenes add theirs in front)."""
        def force(ax, rows):
            ax.plot([r["time"] for r in rows], [r["contact_force"] for r in rows])
            ax.set(xlabel="time [s]", ylabel="contact force [N]", title="contact force (largest body total)")

        def energy(ax, rows):
            e = [r for r in rows if "total_energy" in r]
            for key in ("kinetic", "strain", "potential", "contact_energy", "total_energy"):
                ax.plot([r["time"] for r in e], [r[key] for r in e], label=key)
            ax.set(xlabel="time [s]", ylabel="energy [J]", title="energy (undamped, frictionless: total constant)")
            ax.legend(fontsize=8)
        return [force, energy]

    def plot(self, plt):
        panels = self.plot_panels()
        fig, ax = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4))
        for a, draw in zip(np.atleast_1d(ax), panels):
            draw(a, self.rows)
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
