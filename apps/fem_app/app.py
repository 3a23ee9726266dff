"""FemApp: small-strain linear elasticity (tet4, tet10, hex8, B-bar hex8, hex20, hex27) behind the mupif_lite Application API.

initialize(deck=TEXT | deck_path=PATH | problem=DICT, out_dir=None,
           solver=None|"auto"|"cholmod"|"superlu"|"amg-cg", output_every=None)
  ``solver`` None keeps the problem's ("solver" in the dict; "auto" for decks); the auto rule is in
  :mod:`.solvers` (CHOLMOD, else SuperLU for small or many-step problems, else AMG-CG).
  Output (``out_dir``): finishStep(tstep) writes a VTU (PVD ``fem.pvd``) when output_every is 0 or divides
  ``tstep.number`` -- the DEM app's rule. ``output_every=None`` keeps the deck's / problem's value (OOFEM
  vtkxml ``tstep_step``; 0 when none is given).
  ``problem`` is the description of :func:`.problem.problem_from_dict` (its mesh may be a file name, a
  Mesh or {"points", "cells"}). Analyses: linear_static (one factor, one back-substitution per step),
  nonlinear_static (Newton; Gauss-point stress + tangent from setField or the built-in elastic law),
  explicit (central differences, lumped mass, C = damping * M; a step above the stable one is refused;
  setProperty("step_window") makes one solveStep advance several steps with a stop rule and records what a
  coupling needs of each, getProperty("step_records"): :mod:`.step_window`).

Conventions (see also getMetadata()["extra"]):
- Node ids are 0-based rows of the mesh points (OOFEM labels are used only inside decks and checks).
  Full nodal fields carry the volume mesh (every element type here, hexahedron20 and hexahedron27 included).
- Gauss rows: blocks in mesh order, each cell-major (row = cell * n_gauss + q); Voigt order and
  engineering shear of :mod:`mupif_lite.voigt`; OOFEM's Gauss point order inside a cell.
- The boundary surface is ``getField("position", t, objectID="surface")``: a nodal Field whose mesh is
  the surface (points = current positions of the surface nodes, cells = outward triangles in local
  numbering) and whose ``indices`` are the FEM node ids of those nodes. objectID "surface" also works
  for displacement / velocity / external_force-style nodal fields (rows = the same surface nodes);
  an integer or a set name selects a node set of the problem. Such a subset (a coupling's interface, read after
  each solveStep) carries the app's compute_time in its meta, so a workflow's timers cost it no call.
- external_force (nodal, meta mode "replace" (default: rows not given become 0) or "add") stays applied
  until replaced; it adds to the problem's own loads. prescribed_displacement (nodal; NaN = leave that
  DOF alone) fixes DOFs from then on. stress / tangent at Gauss points (optionally ``indices`` = Gauss
  rows) mark those points as externally driven: solveStep then does ONE Newton correction, and
  getProperty("residual_norm") tells the caller whether to iterate again with updated stresses.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite.api import Application, QuantitySpec
from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.io import OUTPUT_RULE, entries_from_state, entries_state, output_due
from mupif_lite.mesh import Mesh
from mupif_lite.property import Property
from mupif_lite.quantities import register_quantity
from mupif_lite.timestep import TimeStep

from .model import FemModel
from .problem import Problem, problem_from_dict, surface_triangles
from . import step_window
from .solvers import CentralDifference, ConstrainedSystem, check_solver, stable_time_step

register_quantity("residual_norm", "scalar", "1", "relative norm of the out-of-balance force of the free DOFs")


def _touched(a: np.ndarray, b: np.ndarray, n_nodes: int) -> np.ndarray:
    """The node rows of ``a`` and ``b`` (repeats allowed: a concatenation, no sort), made distinct only when the
    list outgrows the mesh's node count (many "add" calls between two steps).

    >>> _touched(np.array([3, 1]), np.array([1, 5]), 10).tolist(), _touched(np.array([1, 1]), np.array([1]), 2).tolist()
    ([3, 1, 1, 5], [1])
    """
    out = np.concatenate([a, b])
    return np.unique(out) if len(out) > n_nodes else out


class FemApp(Application):
    app_name = "fem"
    description = "3D small-strain FEM (tet4, tet10, hex8, B-bar hex8, hex20, hex27): linear static, Newton, explicit central differences"
    version = "0.1"
    fields_out = [
        QuantitySpec("displacement", "node"), QuantitySpec("velocity", "node"),
        QuantitySpec("strain", "gauss"), QuantitySpec("stress", "gauss"), QuantitySpec("gauss_position", "gauss"),
        QuantitySpec("nodal_stress", "node", "element means averaged to nodes"),
        QuantitySpec("reaction_force", "node", "K u - f at prescribed DOFs (0 elsewhere)"),
        QuantitySpec("position", "node", "objectID 'surface': boundary triangles + FEM node ids (indices)"),
        QuantitySpec("lumped_mass", "node", "the explicit analysis' diagonal mass per node"),
    ]
    fields_in = [
        QuantitySpec("external_force", "node", "meta mode replace|add; indices = node ids"),
        QuantitySpec("prescribed_displacement", "node", "indices = node ids; NaN leaves a DOF free"),
        QuantitySpec("stress", "gauss", "external Gauss-point stress (nonlinear_static)"),
        QuantitySpec("tangent", "gauss", "external Gauss-point 6x6 tangent (nonlinear_static)"),
    ]
    properties_out = [QuantitySpec("kinetic_energy", "global"), QuantitySpec("strain_energy", "global"),
                      QuantitySpec("critical_time_step", "global"), QuantitySpec("residual_norm", "global"),
                      QuantitySpec("load_potential_energy", "global", "potential of constant loads (gravity)"),
                      QuantitySpec("step_records", "global", "what the last windowed solveStep recorded")]
    properties_in = [QuantitySpec("step_window", "global", "explicit: several steps per solveStep (apps/fem_app/step_window.py)")]
    default_solver = "auto"

    def __init__(self) -> None:
        super().__init__()
        self.problem: Problem | None = None
        self.model: FemModel | None = None
        self.deck = None

    # ---- setup --------------------------------------------------------------------------------------
    def _initialize(self, deck: str | None = None, deck_path: str | None = None, problem: dict | None = None,
                    out_dir: str | None = None, solver: str | None = None, deck_name: str = "<deck>",
                    output_every: int | None = None) -> None:
        from . import oofem_deck
        given = [x is not None for x in (deck, deck_path, problem)]
        if sum(given) != 1:
            raise InvalidInput("fem.initialize: give exactly one of deck (text), deck_path or problem (dict)")
        if deck is not None:
            self.deck = oofem_deck.parse_deck(deck, source=deck_name)
            pb = self.deck.problem
        elif deck_path is not None:
            self.deck = oofem_deck.read_deck(deck_path)
            pb = self.deck.problem
        else:
            pb = problem if isinstance(problem, Problem) else problem_from_dict(dict(problem))
        if output_every is not None:
            if int(output_every) < 0:
                raise InvalidInput(f"fem.initialize: output_every must be >= 0 (0: at every finishStep), got {output_every}")
            pb.output_every = int(output_every)
        self.solver = check_solver(solver or pb.solver or self.default_solver, "fem.initialize: solver")
        self.problem = pb
        self.model = FemModel(pb)
        n = self.model.n_dofs
        self.time = 0.0
        self.step = 0
        self.u = np.zeros(n) if pb.initial_displacement is None else pb.initial_displacement.ravel().copy()
        self.f_applied = np.zeros(n)           # set through setField("external_force")
        self._f_version = 0
        # node rows of f_applied that may be nonzero (None: unknown) and those changed since the integrator's
        # force was last set (None: all), so that a contact force on a few nodes updates only their rows; a row
        # may be listed twice (both are only ever assigned to: zeroed, or the integrator's force rows), see _touched
        self._f_rows: np.ndarray | None = np.zeros(0, np.int64)
        self._f_dirty: np.ndarray | None = None
        self.override = np.full(n, np.nan)      # prescribed_displacement from setField
        self._override_version = 0
        ng = self.model.n_gauss_total
        # Gauss points driven from outside: none until setField (MultiScaleSMMat starts elastic with its E, n)
        self.gp_external = np.zeros(ng, bool)
        self.gp_stress = np.zeros((ng, 6))
        self.gp_tangent: np.ndarray | None = None  # allocated by the first setField("tangent")
        self._tangent_version = 0
        self._static: ConstrainedSystem | None = None
        self._static_key: tuple | None = None
        self._explicit: CentralDifference | None = None
        self._explicit_key: tuple | None = None
        self._dt_crit: tuple | None = None
        self._last_force = np.zeros(n)
        self._increment_target: tuple[int, float] | None = None
        self._vtk = None
        self._velocity_cache: np.ndarray | None = None
        self._volume_mesh: Mesh | None = None
        self._surface: tuple[np.ndarray, np.ndarray] | None = None
        self.newton_iterations = 0
        self.window: step_window.StepWindow | None = None      # setProperty("step_window")
        self.window_records: dict[str, Any] = {}
        if out_dir is not None:
            from .vtk_out import VtkSeries
            self._vtk = VtkSeries(out_dir, "fem")

    def _require(self) -> FemModel:
        if self.model is None:
            raise InvalidInput("fem: call initialize() first")
        return self.model

    # ---- constraints and operators -------------------------------------------------------------------
    def _constraints(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """All prescribed DOFs (problem + setField) and their values at time t."""
        m = self.model
        fixed, vals = m.fixed_dofs, m.prescribed_values(t)
        over = np.flatnonzero(~np.isnan(self.override))
        if not len(over):
            return fixed, vals
        full = np.full(m.n_dofs, np.nan)
        full[fixed] = vals
        full[over] = self.override[over]
        dofs = np.flatnonzero(~np.isnan(full))
        return dofs, full[dofs]

    def _system(self, fixed: np.ndarray) -> ConstrainedSystem:
        """The constrained system of the current matrix; refactorised only when K or the fixed set changes."""
        elastic = (self.problem.analysis.kind != "nonlinear_static" or self.problem.analysis.stiffness_mode == "elastic"
                   or not self.gp_external.any())
        key = (fixed.tobytes(), 0 if elastic else self._tangent_version)
        if self._static is None or self._static_key != key:
            k = self.model.stiffness if elastic else self.model.assemble(self._current_tangent())
            an = self.problem.analysis
            solves = an.nsteps if an.kind == "linear_static" or an.stiffness_mode == "elastic" else 1
            self._static = ConstrainedSystem(k, fixed, self.solver, self.problem.points, expected_solves=solves)
            self._static_key = key
        return self._static

    def _current_tangent(self) -> np.ndarray:
        """Set tangents where given, elastic elsewhere (a stress without a tangent keeps the elastic one)."""
        return self.model.elastic_gauss_tangent if self.gp_tangent is None else self.gp_tangent

    def _current_stress(self) -> np.ndarray:
        s = self.model.elastic_stress(self.model.gauss_strain(self.u))
        s[self.gp_external] = self.gp_stress[self.gp_external]
        return s

    def _force(self, t: float) -> np.ndarray:
        return self.model.load(t) + self.f_applied

    # ---- solving ------------------------------------------------------------------------------------
    def _solve_step(self, tstep: TimeStep) -> None:
        self._require()
        kind = self.problem.analysis.kind
        if kind == "explicit":
            self._explicit_step(tstep)         # sets time and step (of the last step of a window)
            return
        if kind == "linear_static":
            self._linear_static(tstep)
        else:
            self._nonlinear_static(tstep)
        self.time, self.step = float(tstep.time), int(tstep.number)

    def _linear_static(self, tstep: TimeStep) -> None:
        fixed, up = self._constraints(tstep.time)
        f = self._force(tstep.time)
        self.u = self._system(fixed).solve(f, up)
        self._last_force = f

    def _nonlinear_static(self, tstep: TimeStep) -> None:
        fixed, up = self._constraints(tstep.time)
        f = self._force(tstep.time)
        self._last_force = f
        an = self.problem.analysis
        if self.gp_external.any():  # the caller drives the iterations with fresh stresses
            self._newton_correction(fixed, up, f)
            self.newton_iterations = self.newton_iterations + 1 if self._increment_target == (tstep.number, tstep.time) else 1
            self._increment_target = (tstep.number, tstep.time)
            return
        for it in range(1, an.max_iter + 1):
            self._newton_correction(fixed, up, f)
            self.newton_iterations = it
            if self._residual_norm(fixed, f) <= an.rtol:
                return
        raise InstabilityError(f"Newton did not converge in {an.max_iter} iterations at t={tstep.time} "
                               f"(residual norm {self._residual_norm(fixed, f):.3e} > rtol {an.rtol})")

    def _newton_correction(self, fixed: np.ndarray, up: np.ndarray, f: np.ndarray) -> None:
        r = f - self.model.internal_force(self._current_stress())
        du = self._system(fixed).solve(r, up - self.u[fixed])
        self.u += du

    def _residual_norm(self, fixed: np.ndarray | None = None, f: np.ndarray | None = None) -> float:
        if fixed is None:
            fixed, _ = self._constraints(self.time)
            f = self._last_force
        fint = self.model.internal_force(self._current_stress())
        r = f - fint
        free = np.ones(len(r), bool)
        free[fixed] = False
        ref = max(np.linalg.norm(f), np.linalg.norm(fint), 1e-300)
        return float(np.linalg.norm(r[free]) / ref)

    def _stable_step(self, fixed: np.ndarray) -> tuple[float, float, str]:
        key = fixed.tobytes()
        if self._dt_crit is None or self._dt_crit[0] != key:
            self._dt_crit = (key,) + stable_time_step(self.model.stiffness, self.model.lumped_mass, fixed)
        return self._dt_crit[1:]

    def _explicit_step(self, tstep: TimeStep) -> None:
        """One central-difference step, or a window of them (:mod:`.step_window`, after setProperty step_window)."""
        if self.window is not None:
            self.window_records = step_window.advance(self, tstep)
        else:
            self._explicit_advance(self._explicit_prepare(tstep), tstep)

    def _explicit_prepare(self, tstep: TimeStep) -> CentralDifference:
        """The integrator for a step to ``tstep``; everything is rebuilt only when something changed."""
        dt = float(tstep.dt)
        cd = self._explicit
        if cd is None or self._explicit_key != self._override_version:
            if cd is None:
                v0 = self.problem.initial_velocity
                v0 = np.zeros(self.model.n_dofs) if v0 is None else v0.ravel()
            else:
                v0 = self._velocity()
            cd = self._build_explicit(tstep.time, dt, v0)
        elif dt != cd.dt:
            self._check_dt(dt)
            cd.set_dt(dt)
            self._force_key = None
        t_now = tstep.time - dt
        force_key = (self._f_version, None if self._constant_loads else t_now, cd.dt)
        if force_key == self._force_key:
            return cd
        if self._force_key is not None and force_key[1:] == self._force_key[1:] and self._f_dirty is not None:
            # only the given force changed, at a few nodes: their rows (the same sums as _force's)
            dofs = (3 * self._f_dirty[:, None] + np.arange(3)).ravel()
            f_rows = self.model.load(t_now)[dofs] + self.f_applied[dofs]
            cd.set_force_rows(dofs, f_rows)
            self._last_force[dofs] = f_rows
        else:
            f = self._force(t_now)
            cd.set_force(f)
            self._last_force = f
        self._force_key, self._f_dirty = force_key, np.zeros(0, np.int64)
        return cd

    def _explicit_advance(self, cd: CentralDifference, tstep: TimeStep) -> None:
        cd.step(self._constraints(tstep.time)[1] if self._moving else None)
        self.u = cd.u
        self._velocity_cache = None
        self.time, self.step = float(tstep.time), int(tstep.number)

    def _build_explicit(self, time: float, dt: float, v0: np.ndarray) -> CentralDifference:
        fixed, _ = self._constraints(time)
        self._explicit_crit = self._stable_step(fixed)
        self._check_dt(dt)
        cd = CentralDifference(self.model.stiffness, self.model.lumped_mass, fixed, dt, self.problem.analysis.damping,
                               self.u, v0)
        self._explicit, self._explicit_key, self._force_key = cd, self._override_version, None
        self._moving = self.model.has_time_varying_prescribed or bool(np.any(~np.isnan(self.override)))
        self._constant_loads = all(self._is_constant(k) for k in self.model.load_vectors)
        return cd

    # ---- state (state_action snapshot / restore, getProperty / setProperty "state") ------------------------
    _STATE_ARRAYS = ("u", "f_applied", "override", "gp_external", "gp_stress", "_last_force")

    def _snapshot_state(self, objectID: int | str) -> dict[str, Any]:
        """The solution and everything given through setField, as a plain tree; the explicit integrator's
        increment (its velocity) and time step when it runs. Operators and factorisations are not state:
        they are rebuilt from the problem (the same arithmetic, so a restored run continues bit for bit)."""
        self._require()
        cd = self._explicit
        return {**{k: getattr(self, k).copy() for k in self._STATE_ARRAYS},
                "gp_tangent": None if self.gp_tangent is None else self.gp_tangent.copy(),
                "time": self.time, "step": self.step, "newton_iterations": self.newton_iterations,
                "increment_target": None if self._increment_target is None else list(self._increment_target),
                "explicit": None if cd is None else {"w": cd.w.copy(), "dt": cd.dt, "force": cd._force.copy()},
                "vtk": None if self._vtk is None else entries_state(self._vtk.entries)}

    def _restore_state(self, objectID: int | str, snap: dict[str, Any]) -> None:
        self._require()
        wrong = [f"{k} {np.shape(snap.get(k))} (this problem: {getattr(self, k).shape})" for k in self._STATE_ARRAYS
                 if np.shape(snap.get(k)) != getattr(self, k).shape]
        if wrong:
            raise InvalidInput(f"fem.setProperty(state): the state is not of this problem: {', '.join(wrong)}")
        for k in self._STATE_ARRAYS:
            setattr(self, k, np.array(snap[k], dtype=getattr(self, k).dtype))
        tangent = None if snap["gp_tangent"] is None else np.array(snap["gp_tangent"], float)
        if tangent is None or self.gp_tangent is None or not np.array_equal(tangent, self.gp_tangent):
            self._tangent_version += 1       # refactorise only for a tangent that changed
        self.gp_tangent = tangent
        self.time, self.step = float(snap["time"]), int(snap["step"])
        self.newton_iterations = int(snap["newton_iterations"])
        target = snap["increment_target"]
        self._increment_target = None if target is None else (int(target[0]), float(target[1]))
        self._f_version += 1          # the caches keyed on the given loads / constraints are stale
        self._f_rows = self._f_dirty = None
        self._override_version += 1
        self._velocity_cache, self._explicit = None, None
        ex = snap["explicit"]
        if ex is not None:
            cd = self._build_explicit(self.time, float(ex["dt"]), np.zeros(self.model.n_dofs))
            cd.w[:] = ex["w"]
            cd.set_force(ex["force"])      # the velocity (kinetic energy) before the next step uses it
            self.u = cd.u
        if snap["vtk"] is not None and self._vtk is not None:
            self._vtk.entries = entries_from_state(snap["vtk"])

    def _check_dt(self, dt: float) -> None:
        dt_crit, lam, method = self._explicit_crit
        if dt > dt_crit:
            raise InstabilityError(f"fem: deltaT {dt:.6g} exceeds the stable time step {dt_crit:.6g} "
                                   f"(2/omega_max, omega_max^2 = {lam:.6g} from {method}); use deltaT <= {dt_crit:.6g}")

    def _is_constant(self, key: Any) -> bool:
        from .problem import ConstantFunction
        return key is None or isinstance(self.problem.functions.get(key), ConstantFunction)

    def _finish_step(self, tstep: TimeStep) -> None:
        pb = self.problem
        if self._vtk is not None and output_due(tstep.number, pb.output_every):
            self.write_vtu(tstep.number, tstep.time)

    def write_vtu(self, step: int, time: float) -> str:
        from .vtk_out import VtkSeries
        if self._vtk is None:
            raise InvalidInput("fem.write_vtu: initialize(out_dir=...) first")
        assert isinstance(self._vtk, VtkSeries)
        m = self.model
        strain, stress = m.gauss_strain(self.u), self._current_stress()
        pdata = {"displacement": self.u.reshape(-1, 3), "stress": m.nodal_average(stress),
                 "strain": m.nodal_average(strain), "reaction_force": self._reactions().reshape(-1, 3)}
        if self.problem.analysis.kind == "explicit":
            pdata["velocity"] = self._velocity().reshape(-1, 3)
        return self._vtk.write(step, time, self.problem.points, [(b.etype.name, b.conn) for b in self.problem.blocks], pdata)

    # ---- results ------------------------------------------------------------------------------------
    def _velocity(self) -> np.ndarray:
        if self.problem.analysis.kind != "explicit" or self._explicit is None:
            v0 = self.problem.initial_velocity if self.problem.analysis.kind == "explicit" else None
            return np.zeros(self.model.n_dofs) if v0 is None else v0.ravel().copy()
        if self._velocity_cache is None:
            nxt = self._constraints(self.time + self._explicit.dt)[1] if self._moving else None
            self._velocity_cache = self._explicit.velocity(nxt)
        return self._velocity_cache

    def _reactions(self) -> np.ndarray:
        fixed, _ = self._constraints(self.time)
        if self.problem.analysis.kind == "nonlinear_static":   # only the elements at the prescribed DOFs
            rows = np.flatnonzero(self.gp_external)
            fint = self.model.internal_force_at(np.unique(fixed // 3), self.u, rows, self.gp_stress[rows])
        else:
            fint = self.model.stiffness @ self.u
        r = np.zeros(self.model.n_dofs)
        r[fixed] = fint[fixed] - self._last_force[fixed]
        return r

    @property
    def volume_mesh(self) -> Mesh | None:
        """The mesh attached to full nodal fields (None only if mupif_lite.Mesh lacked one of the cell types)."""
        from mupif_lite.mesh import NODES_PER_CELL
        if self._volume_mesh is None and all(b.etype.name in NODES_PER_CELL for b in self.problem.blocks):
            self._volume_mesh = Mesh(self.problem.points, [(b.etype.name, b.conn) for b in self.problem.blocks])
        return self._volume_mesh

    @property
    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        """(FEM node ids of the surface nodes, triangles in that local numbering)."""
        if self._surface is None:
            tris = surface_triangles(self.problem)
            nodes, local = np.unique(tris, return_inverse=True)
            self._surface = (nodes, local.reshape(-1, 3))
        return self._surface

    def _rows(self, objectID: int | str) -> np.ndarray | None:
        if objectID in (0, "0", None, "all", "volume"):
            return None
        if objectID == "surface":
            return self.surface[0]
        sets = self.problem.node_sets
        if objectID in sets:
            return np.asarray(sets[objectID])
        if isinstance(objectID, str) and objectID.isdigit() and int(objectID) in sets:
            return np.asarray(sets[int(objectID)])
        raise InvalidInput(f"fem: objectID {objectID!r} is not 0, 'surface' or a node set ({list(sets)})")

    def _nodal(self, qid: str, values: np.ndarray, time: float, objectID: int | str) -> Field:
        rows = self._rows(objectID)
        vals = values.reshape(self.model.n_nodes, -1)
        if rows is None:
            return Field(qid, vals.copy(), Location.NODE, time=time, mesh=self.volume_mesh)
        # a coupling reads its interface nodes after each solveStep: the compute time rides in that reply
        return Field(qid, vals[rows].copy(), Location.NODE, time=time, indices=rows,
                     meta={"compute_time": self.compute_time})

    def _get_field(self, fieldID: str, time: float, objectID: int | str) -> Field:
        m = self._require()
        if fieldID == "displacement":
            return self._nodal(fieldID, self.u, self.time, objectID)
        if fieldID == "velocity":
            return self._nodal(fieldID, self._velocity(), self.time, objectID)
        if fieldID == "lumped_mass":
            rows = self._rows(objectID)
            mass = m.lumped_mass[::3]
            return Field(fieldID, mass.copy() if rows is None else mass[rows], Location.NODE, time=self.time,
                         indices=rows)
        if fieldID == "reaction_force":
            return self._nodal(fieldID, self._reactions(), self.time, objectID)
        if fieldID == "nodal_stress":
            return self._nodal(fieldID, m.nodal_average(self._current_stress()), self.time, objectID)
        if fieldID == "position":
            current = self.problem.points + self.u.reshape(-1, 3)
            if objectID in ("surface", 0, "0", None):
                nodes, tris = self.surface
                mesh = Mesh(current[nodes], [("triangle", tris)])
                return Field("position", current[nodes], Location.NODE, time=self.time, mesh=mesh, indices=nodes,
                             meta={"surface": True})
            return self._nodal(fieldID, current, self.time, objectID)
        meta = {"n_gauss": [int(g.wdet.shape[1]) for g in m.geoms], "cell_types": [g.etype.name for g in m.geoms]}
        if fieldID == "strain":
            return Field("strain", m.gauss_strain(self.u), Location.GAUSS, time=self.time, meta=meta)
        if fieldID == "stress":
            return Field("stress", self._current_stress(), Location.GAUSS, time=self.time, meta=meta)
        if fieldID == "gauss_position":
            return Field("gauss_position", m.gauss_positions.copy(), Location.GAUSS, time=self.time, meta=meta)
        raise InvalidInput(f"fem.getField: {fieldID!r} not handled")  # pragma: no cover - guarded by the spec list

    def _set_field(self, field: Field, objectID: int | str) -> None:
        m = self._require()
        q = field.quantity
        if q in ("external_force", "prescribed_displacement"):
            values = np.asarray(field.values, float)  # only read (added or copied into our arrays): no copy
            values = values.reshape(len(values), -1) if values.size else values.reshape(0, 3)  # 0 rows: no load
            if values.shape[1] != 3:
                raise InvalidInput(f"fem.setField({q!r}): values must be (rows, 3), got {field.values.shape}")
            set_rows = self._rows(objectID) if field.indices is None else None
            if set_rows is not None:  # objectID names a node set (or "surface"): one row per node of it
                if len(set_rows) != len(values):
                    raise InvalidInput(f"fem.setField({q!r}): objectID {objectID!r} has {len(set_rows)} nodes, "
                                       f"the field {len(values)} rows")
                rows = set_rows
            else:
                rows = self._field_rows(field, m.n_nodes, "node")
            if q == "external_force":
                mode = field.meta.get("mode", "replace")
                if mode not in ("replace", "add"):
                    raise InvalidInput(f"fem.setField('external_force'): meta mode {mode!r} is not 'replace' or 'add'")
                if not np.all(np.isfinite(values)):
                    raise InvalidInput("fem.setField('external_force'): values must be finite")
                f = self.f_applied.reshape(-1, 3)
                rows = np.asarray(rows, np.int64)
                old = self._f_rows
                if mode == "replace":
                    f[slice(None) if old is None else old] = 0.0     # the other rows hold 0 already
                if len(rows) < 2 or (rows[1:] > rows[:-1]).all():    # distinct rows (a contact's, sorted): one
                    f[rows] += values                                # addition each, as np.add.at, without its slow path
                else:
                    np.add.at(f, rows, values)
                self._f_version += 1
                changed = rows if mode == "add" or old is None else _touched(old, rows, m.n_nodes)
                self._f_rows = None if old is None and mode == "add" else (
                    rows if mode == "replace" else _touched(old, rows, m.n_nodes))
                self._f_dirty = (None if old is None or self._f_dirty is None or self._explicit is None
                                 else _touched(self._f_dirty, changed, m.n_nodes))
            else:
                ov = self.override.reshape(-1, 3)
                ov[rows] = values
                self._override_version += 1
            return
        if self.problem.analysis.kind != "nonlinear_static":
            raise InvalidInput(f"fem.setField({q!r}): Gauss-point {q} is accepted by a nonlinear_static analysis only "
                               f"(this one is {self.problem.analysis.kind})")
        rows = self._field_rows(field, m.n_gauss_total, "Gauss point")
        values = np.array(field.values, float)
        if q == "stress":
            self.gp_stress[rows] = values
        else:
            if self.gp_tangent is None:
                self.gp_tangent = m.elastic_gauss_tangent.copy()
            if not np.array_equal(self.gp_tangent[rows], values) or not self.gp_external[rows].all():
                self._tangent_version += 1
            self.gp_tangent[rows] = values
        self.gp_external[rows] = True

    def _field_rows(self, field: Field, n: int, what: str) -> np.ndarray:
        if field.indices is not None:
            rows = np.asarray(field.indices, np.int64)
            if rows.size and (rows.min() < 0 or rows.max() >= n):
                raise InvalidInput(f"fem.setField({field.quantity!r}): {what} indices must be in 0..{n - 1}")
            return rows
        if len(field.values) != n:
            raise InvalidInput(f"fem.setField({field.quantity!r}): without indices the field needs {n} rows "
                               f"(one per {what}), got {len(field.values)}")
        return np.arange(n)

    def _get_property(self, propID: str, time: float, objectID: int | str) -> Property:
        m = self._require()
        if propID == "kinetic_energy":
            v = self._velocity()
            return Property(propID, float(0.5 * v @ (m.lumped_mass * v)), time=self.time)
        if propID == "strain_energy":
            if self.problem.analysis.kind == "nonlinear_static":
                val = 0.5 * np.einsum("gi,gi,g->", self._current_stress(), m.gauss_strain(self.u), m.gauss_weights)
            else:
                val = 0.5 * self.u @ (m.stiffness @ self.u)
            return Property(propID, float(val), time=self.time)
        if propID == "critical_time_step":
            return Property(propID, self._critical_time_step(), time=self.time)
        if propID == "load_potential_energy":
            return Property(propID, float(-m.load(self.time) @ self.u), time=self.time)
        if propID == "step_records":
            return Property(propID, {**self.window_records, "compute_time": self.compute_time, **self.busy_report()},
                            time=self.time)
        return Property(propID, self._residual_norm(), time=self.time)

    def _set_property(self, prop: Property, objectID: int | str) -> None:
        self._require()
        if self.problem.analysis.kind != "explicit":
            raise InvalidInput(f"fem.setProperty(step_window): windows of steps are for the explicit analysis "
                               f"(this one is {self.problem.analysis.kind})")
        self.window = (self.window or step_window.StepWindow()).update(prop.value, self.model.n_nodes,
                                                                        self.problem.node_sets)

    def _work_ahead(self) -> bool:
        return step_window.work_ahead(self)

    def _critical_time_step(self) -> float:
        m = self._require()
        if not np.all(m.lumped_mass > 0):
            return float("inf")
        return float(self._stable_step(self._constraints(self.time)[0])[0])

    def _extra_metadata(self) -> dict[str, Any]:
        if self.model is None:
            return {}
        m, pb = self.model, self.problem
        return {
            "analysis": pb.analysis.kind, "n_nodes": m.n_nodes, "n_dofs": m.n_dofs,
            "n_gauss": m.n_gauss_total, "cell_types": [g.etype.name for g in m.geoms],
            "gauss_per_cell": [int(g.wdet.shape[1]) for g in m.geoms],
            "solver": self.solver if self._static is None else self._static.method,
            "linear_solve": {} if self._static is None else self._static.info(),
            "warnings": list(pb.warnings),
            "node_ids": "0-based rows of the mesh points",
            "surface": "getField('position', t, objectID='surface'): mesh = surface triangles, indices = FEM node ids",
            "gauss_rows": "blocks in order, cell-major: row = cell * n_gauss + q",
            "node_sets": [str(k) for k in pb.node_sets], "newton_iterations": self.newton_iterations,
            "output": OUTPUT_RULE,
            "output_every": pb.output_every,
        }
