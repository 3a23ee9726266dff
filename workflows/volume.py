"""Volume coupling (seed §2.4, Fig. 4a): a DEM region inside the FEM domain, master/slave ("hanging nodes").

Geometry. The DEM region is a box ``region`` inside the FEM mesh. Its faces that lie on the FEM's outer
boundary stay free surfaces; the others are shrunk by the slave layer thickness ``layer`` (default
:data:`DEFAULT_LAYER_RADII` particle radii) to a target core. The FEM elements lying wholly in that core
are the *removed* elements; ``core`` is their bounding box (a box on the structured meshes of the scenes;
it is checked). Particles whose centre is not strictly inside ``core`` are *slaves*: every DEM step they
sit at their initial position plus the FEM displacement interpolated there (``Mesh.locate`` once, its
sparse matrix ``P`` reused); the others are free.

What the FEM does in the core: its elements are removed from the equilibrium (their Gauss-point stress is
set to zero through the FEM app's external-stress input, so they carry nothing) but their elastic stiffness
stays in the matrix the FEM factorises once. Each coupling iteration is therefore one modified-Newton step
``u += K_full^-1 (f_ext + P^T F_DEM(u) - f_int,outside core(u))``: the removed elements stand in for the
DEM's tangent (their E is the packing's). Its fixed point is the coupled equilibrium of the FEM outside the
core plus the DEM. The DEM forces enter as loads relaxed by ``omega0`` (default 0.3; ``aitken=True`` adapts it):
the matrix lacks the DEM's stiffness where slaves sit in kept elements, so the unrelaxed iteration (omega 1)
diverges on the beam (it converges on the patch block, 13 iterations); with 0.3 the beam takes ~20 iterations
per load step, Arlequin's zone (E scaled down in the matrix) needs 0.05. The surface coupling's accelerators
(workflows/surface.py: Aitken, IQN-ILS) on these loads diverge on the beam (tried: both still at a load change of
1.2-2.0 after 100 iterations of step 1): the map load -> DEM response is not stationary, since the FEM's
displacement is a second state each modified-Newton step carries on, and both accelerators assume a fixed map.
Why removed rather than scaled down:
any stiffness left in the core is carried twice, by the DEM and by the FEM, so the core would be stiffer than
the material and a uniform strain would not stay uniform (this follows from the energy count; it is not a
separate test).

Energy partition (no ghost forces). The DEM's energy counts once: a contact with a free particle belongs
to the DEM wholly (its force acts on the free particle in the DEM, so it must reach the FEM wholly); a
contact between two slaves counts with the fraction of its branch inside ``core`` (1/2 for a branch lying
in a face of the core, 1/4 on an edge; 0 outside, where the FEM's own elements carry that material). The
slave forces sent to the FEM are ``F_s = sum_c w_c f_c``, summed in the DEM app (the weights of the slave
pairs set once, its ``weighted_contact_force`` field: only slave rows cross the wire); they reach the FEM
nodes through ``P^T`` (``spread``), which conserves force and moment exactly (partition of unity and exact
interpolation of x). On a simple cubic lattice whose planes lie on the core's faces and on the element
faces, this partition is exact: ``sum_c w_c (N_i(x2) - N_i(x1)) f_c = integral over the core of grad N_i . sigma``
(trapezoidal rule of a piecewise linear function with its kinks on the particle planes), so a uniform strain
is an equilibrium of the coupled model (the patch test, to round-off). Slave rotations are blocked
(``slave_spins="blocked"``; the FEM has no rotation field to give them): under a uniform strain the
continuum's rotation is zero, and free slave spins give ghost forces (1.3e-3 relative in the shear patch);
in bending the material rotates (~6e-4 rad at the box), and blocked against free spins moves the quick
beam's midspan force by 0.1 %.

Each coupling step (a load step of the FEM's own load functions, TimeStep n, time n): iterate
FEM correction -> slave displacements -> DEM relaxed until its unbalanced force ratio (YADE's
unbalancedForce: mean resultant on free particles / mean contact force) is below ``relax_tol`` -> weighted
slave forces -> FEM nodal loads, until the slave displacements change by less than ``rtol`` and the nodal
loads by less than ``ftol`` (relative to their largest entry; the loads carry the relaxation's noise).
The DEM is elastic and relaxed to equilibrium, so it needs no rollback between iterations. One round trip per
app per iteration: the FEM gets the loads, corrects and returns the coupling nodes' displacement (the reaction
field only in the last one of a step, where it is reported); the DEM gets the slave displacements and relaxes
inside one solveStep (the DEM app's ``step_relax_tol``: the ratio is checked every ``relax_chunk`` steps in the
app, so the check is DEM compute time), returning the weighted slave forces of the relaxed state. Three calls per
round trip: the loads go to the FEM's coupling-node set by name (no index rows), and what the workflow reads besides
the fields (each app's compute_time; the DEM's relaxation steps and final unbalanced-force ratio) rides in the meta
of the field it reads. The step's last FEM correction (the loads of the converged forces, the reaction read at the
prescribed nodes only) carries the next step's first correction in the same round trip when the run goes on: that
one needs only the predicted loads, nothing from the DEM (one FEM round trip fewer per step). Per step the
summary row holds the iterations, the DEM steps, the unbalanced force,
the force and moment balance of the transfer (``force_balance_rel``, ``moment_balance_rel``) and the
FEM reaction at the prescribed nodes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Location
from mupif_lite.mesh import Mesh

from .base import CouplingDiverged, Workflow

DEFAULT_LAYER_RADII = 2.5
COUPLING_SET = "volume_coupling_nodes"
REACTION_SET = "volume_reaction_nodes"   # the nodes of every set with a bc: the reaction is read there only
GEOM_TOL = 1e-9          # relative to the region size: "on a face"
OMEGA_MIN, OMEGA_MAX = 0.01, 1.0
CONTACT_MARGIN = 0.1     # slave pairs weighted in the DEM app: centres within (r_i + r_j)(1 + margin) at the start


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [lo, hi]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.lo, float), np.asarray(self.hi, float)


def branch_fraction_inside(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """For segments a->b (c, 3): the fraction of each inside the box [lo, hi], where a segment lying in a face
    plane counts 1/2 per such plane (the mean of the inside and outside limits: the share of a contact's
    cross-section inside the box for a lattice bond in that face)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    factor = np.ones(len(a))
    for k in range(3):
        d = b[:, k] - a[:, k]
        par = np.abs(d) <= tol
        x = a[:, k]
        chi = np.where((x > lo[k] + tol) & (x < hi[k] - tol), 1.0,
                       np.where((np.abs(x - lo[k]) <= tol) | (np.abs(x - hi[k]) <= tol), 0.5, 0.0))
        factor = np.where(par, factor * chi, factor)
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo[k] - x) / d, (hi[k] - x) / d
        t0 = np.where(par, t0, np.maximum(t0, np.minimum(ta, tb)))
        t1 = np.where(par, t1, np.minimum(t1, np.maximum(ta, tb)))
    return factor * np.clip(t1 - t0, 0.0, 1.0)


def _mesh_of(problem: dict[str, Any]) -> Mesh:
    spec = problem.get("mesh")
    if isinstance(spec, Mesh):
        return spec
    if isinstance(spec, dict) and "points" in spec and "cells" in spec:
        return Mesh(np.asarray(spec["points"], float), [(str(t), np.asarray(c)) for t, c in spec["cells"]])
    raise InvalidInput("MasterSlaveCoupling: fem_problem['mesh'] must be a Mesh or {'points', 'cells'} "
                       "(the workflow locates the particles in it)")


class MasterSlaveCoupling(Workflow):
    """FEM everywhere, DEM in a box; the DEM's boundary layer is slaved to the FEM (quasi-static).

    A small in-process example: an 8 x 8 x 8 hex8 block stretched by 1e-4, an 8 x 8 x 8 bonded simple cubic
    lattice (E = kN/d) in the middle, slave layer of 1.5 particles:

    >>> import numpy as np
    >>> from mupif_lite.meshgen import box_mesh
    >>> from mupif_lite.workflow import AppSet
    >>> from workflows.volume import MasterSlaveCoupling, Box, lattice_scene
    >>> mesh = box_mesh("hex8", (0.4, 0.4, 0.4), (8, 8, 8))
    >>> problem = {"mesh": mesh, "materials": {"m": {"young": 1e9, "poisson": 0.0}},
    ...            "sets": {"x0": {"box": [[-1, -1, -1], [1e-9, 1, 1]]}, "x1": {"box": [[0.4 - 1e-9, -1, -1], [1, 1, 1]]}},
    ...            "bcs": [{"set": "x0", "dofs": ["x", "y", "z"], "values": [0, 0, 0]},
    ...                    {"set": "x1", "dofs": ["x"], "values": [4e-5], "function": "ramp"}],
    ...            "functions": {"ramp": {"type": "piecewise_linear", "t": [0, 1], "f": [0, 1]}}}
    >>> scene = lattice_scene((0.1, 0.1, 0.1), (0.3, 0.3, 0.3), radius=0.0125, young_modulus=1e9)
    >>> with AppSet("inprocess") as apps:
    ...     wf = MasterSlaveCoupling(apps.get("fem"), apps.get("dem"), region=Box((0.1,) * 3, (0.3,) * 3), progress=False)
    ...     wf.initialize(fem_problem=problem, dem_scene=scene, steps=1)
    ...     s = wf.run()
    >>> force = s["rows"][-1]["reaction"]["x1"][0]      # E A e = 1e9 * 0.16 * 1e-4 = 16 kN for the FEM alone
    >>> s["metrics"]["force_balance_rel_max"] < 1e-10, abs(force / 16e3 - 1) < 0.01
    (True, True)
    """

    app_name = "volume-master-slave"
    state_attrs = ("t_dem", "f_nodes", "load_history", "u_slaves", "f_slaves", "_last_weighted", "contact_forces",
                   "round_trips", "u_next")
    # contact_forces: fetched for the final stresses only (after the last step); u_next: absent from checkpoints
    # written before the next step's first correction rode with the last one (None: that step sends its own)
    optional_state_attrs = ("contact_forces", "u_next")
    u_next: np.ndarray | None = None    # the coupling nodes' displacement of the next step's first FEM correction
    round_trips = 0          # exchanges with the apps (one batch = one round trip), for the overhead account
    description = "FEM with a DEM region whose boundary layer is slaved to the FEM (master/slave, quasi-static)"

    def __init__(self, fem: Any, dem: Any, *, region: Box, layer: float | None = None, rtol: float = 1e-6,
                 ftol: float = 1e-4, relax_tol: float = 1e-5, relax_chunk: int = 200, relax_max_steps: int = 400_000,
                 max_iter: int = 100, omega0: float = 0.3, aitken: bool = False, slave_spins: str = "blocked",
                 out_dir: Any = None, progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, out_dir=out_dir, progress=progress)
        if not isinstance(region, Box):
            raise InvalidInput(f"MasterSlaveCoupling.region: expected a Box, got {type(region).__name__}")
        lo, hi = region.arrays()
        if not np.all(hi > lo):
            raise InvalidInput(f"MasterSlaveCoupling.region: hi must exceed lo on every axis, got {region}")
        if not (rtol > 0 and relax_tol > 0 and int(relax_chunk) >= 1 and int(max_iter) >= 1):
            raise InvalidInput("MasterSlaveCoupling: needs rtol > 0, relax_tol > 0, relax_chunk >= 1, max_iter >= 1")
        if layer is not None and not layer >= 0:
            raise InvalidInput(f"MasterSlaveCoupling.layer: the slave layer thickness must be >= 0, got {layer}")
        if slave_spins not in ("free", "blocked"):
            raise InvalidInput(f"MasterSlaveCoupling.slave_spins: {slave_spins!r} is not 'free' or 'blocked'")
        if not 0 < omega0 <= OMEGA_MAX:
            raise InvalidInput(f"MasterSlaveCoupling.omega0: the relaxation factor must be in (0, {OMEGA_MAX}], got {omega0}")
        self.region, self.layer, self.omega0, self.slave_spins = region, layer, float(omega0), slave_spins
        self.aitken = bool(aitken)
        self.rtol, self.ftol, self.relax_tol = float(rtol), float(ftol), float(relax_tol)
        self.relax_chunk, self.relax_max_steps, self.max_iter = int(relax_chunk), int(relax_max_steps), int(max_iter)

    # --- setup ---------------------------------------------------------------------------------------
    def _setup(self, fem_problem: dict[str, Any], dem_scene: dict[str, Any]) -> None:
        fem, dem = self.apps["fem"], self.apps["dem"]
        mesh = _mesh_of(fem_problem)
        if len(mesh.cells) != 1 or mesh.cells[0][0] not in ("hexahedron", "tetra"):
            raise InvalidInput("MasterSlaveCoupling: the FEM mesh must be one block of hexahedron or tetra cells")
        spheres = dem_scene.get("spheres") or {}
        x0 = np.asarray(spheres.get("center"), float).reshape(-1, 3)
        rad = np.asarray(spheres.get("radius"), float).reshape(-1)
        if not len(x0):
            raise InvalidInput("MasterSlaveCoupling: dem_scene has no spheres")
        lo, hi = self.region.arrays()
        size = float(np.max(hi - lo))
        tol = GEOM_TOL * size
        if np.any(x0 < lo - tol) or np.any(x0 > hi + tol):
            raise InvalidInput(f"MasterSlaveCoupling: sphere centres lie outside region {self.region}; "
                               f"the DEM spheres must fill the region box")
        r_max = float(rad.max())
        layer = DEFAULT_LAYER_RADII * r_max if self.layer is None else float(self.layer)
        pts = np.asarray(mesh.points, float)
        m_lo, m_hi = pts.min(0), pts.max(0)
        outer_lo = np.abs(lo - m_lo) <= tol          # region faces on the FEM's outer boundary stay free surfaces
        outer_hi = np.abs(hi - m_hi) <= tol
        if np.any(lo < m_lo - tol) or np.any(hi > m_hi + tol):
            raise InvalidInput(f"MasterSlaveCoupling.region {self.region} reaches outside the FEM mesh "
                               f"[{m_lo.tolist()}, {m_hi.tolist()}]")
        if layer < 2 * r_max and self.layer is not None:
            raise InvalidInput(f"MasterSlaveCoupling.layer: the slave layer ({layer:.4g}) is thinner than one particle "
                               f"(diameter {2 * r_max:.4g}): free particles would touch the FEM-only material through no "
                               f"slave; use layer >= {2 * r_max:.4g} (default {DEFAULT_LAYER_RADII} radii)")
        t_lo = np.where(outer_lo, lo, lo + layer)
        t_hi = np.where(outer_hi, hi, hi - layer)
        conn = np.asarray(mesh.cells[0][1], np.int64)
        self.alpha = self._element_alpha(pts, conn, t_lo, t_hi, (lo, hi, outer_lo, outer_hi), tol)
        core_cells = np.flatnonzero(self.alpha >= 1.0 - 1e-12)
        self.zone_cells = np.flatnonzero((self.alpha > 1e-12) & (self.alpha < 1.0 - 1e-12))
        if not len(core_cells):
            raise InvalidInput(f"{type(self).__name__}: no whole FEM element lies in the DEM core {t_lo.tolist()}-"
                               f"{t_hi.tolist()} (region shrunk by the slave layer {layer:.4g}): use a thinner layer, a "
                               f"larger region or a finer FEM mesh")
        c_lo, c_hi = pts[conn[core_cells]].reshape(-1, 3).min(0), pts[conn[core_cells]].reshape(-1, 3).max(0)
        centroid = pts[conn].mean(axis=1)
        in_box = np.all((centroid > c_lo) & (centroid < c_hi), axis=1)
        if in_box.sum() != len(core_cells):
            raise InvalidInput("MasterSlaveCoupling: the removed FEM elements do not fill a box (the energy partition "
                               "needs a box-shaped core): use a structured mesh in the DEM region")
        self.core = Box(tuple(c_lo), tuple(c_hi))
        free = np.all((x0 > c_lo + tol) | (outer_lo & (np.abs(x0 - c_lo) <= tol)), axis=1) & \
            np.all((x0 < c_hi - tol) | (outer_hi & (np.abs(x0 - c_hi) <= tol)), axis=1)
        self.slaves = np.flatnonzero(~free)
        self.free = np.flatnonzero(free)
        if not len(self.free):
            raise InvalidInput("MasterSlaveCoupling: no free particle (every centre is in the slave layer): use a thinner "
                               "layer or a larger region")
        kept = np.ones(len(conn), bool)
        kept[core_cells] = False
        kept_nodes = np.zeros(len(pts), bool)
        kept_nodes[conn[kept]] = True
        self.ghost_nodes = np.flatnonzero(~kept_nodes)        # nodes of removed elements only
        self._check_supports(fem_problem, pts)
        kept_mesh = Mesh(pts, [(mesh.cells[0][0], conn[kept])])   # slaves live in the kept elements
        loc = kept_mesh.locate(x0[self.slaves])
        if not loc.found.all():
            raise InvalidInput(f"MasterSlaveCoupling: {int((~loc.found).sum())} slave particles are outside the kept FEM "
                               f"elements (outside the mesh, or inside the removed core)")
        p = loc.matrix().tocsc()
        self.nodes = np.flatnonzero(np.asarray(abs(p).sum(axis=0)).ravel() > 0)
        self.P = p[:, self.nodes].tocsr()                    # slave rows x coupling-node columns
        self.PT = self.P.T.tocsr()                           # its transpose, built once (spread every iteration)
        self.x_nodes = pts[self.nodes]
        self.x0, self.rad, self.mesh, self.core_cells = x0, rad, mesh, core_cells
        self.layer_used = layer
        scene = self._slaved_scene(dem_scene)
        self.prescribed = self._prescribed_nodes(fem_problem, pts)
        self.reaction_nodes = np.unique(np.concatenate([np.zeros(0, np.int64), *self.prescribed.values()]))
        # each set's rows in REACTION_SET, in the set's own order (the same sums as over the full reaction field)
        self.reaction_rows = {name: np.searchsorted(self.reaction_nodes, nodes) for name, nodes in self.prescribed.items()}
        problem = self._weighted_problem(fem_problem, pts, mesh.cells[0][0], conn)
        out = str(self.out_dir) if self.out_dir is not None else None
        fem.initialize(problem=problem, out_dir=out)
        gp = fem.getField("gauss_position", 0.0)
        ng = len(gp.values) // len(conn)
        position = np.empty(len(conn), np.int64)
        position[self.cell_order] = np.arange(len(conn))     # my cell -> its row in the FEM's block order
        rows = (position[core_cells][:, None] * ng + np.arange(ng)).ravel()
        fem.setField(Field("stress", np.zeros((len(rows), 6)), Location.GAUSS, indices=rows))
        self.gauss_position = np.asarray(gp.values)
        # every solveStep relaxes: after its relax_chunk loading steps, chunks until the unbalanced force ratio is
        # below relax_tol (checked in the DEM app, compiled: DEM compute time), at most relax_max_steps
        dem.initialize(scene=scene, out_dir=out, step_relax_tol=self.relax_tol, step_relax_chunk=self.relax_chunk,
                       step_relax_max=self.relax_max_steps)
        self.dt_dem = float(dem.getProperty("time_step", 0.0).value)
        self.t_dem = 0.0
        self.f_nodes = np.zeros((len(self.nodes), 3))
        self.load_history: list[np.ndarray] = [self.f_nodes.copy()]
        self.u_slaves = np.zeros((len(self.slaves), 3))
        self.is_slave = np.zeros(len(x0), bool)
        self.is_slave[self.slaves] = True
        self.slave_row = np.full(len(x0), -1)
        self.slave_row[self.slaves] = np.arange(len(self.slaves))
        self._send_contact_weights()

    def _element_alpha(self, pts: np.ndarray, conn: np.ndarray, t_lo: np.ndarray, t_hi: np.ndarray,
                       region: tuple, tol: float) -> np.ndarray:
        """alpha_DEM of each element: 1 for the removed core (every node inside the target core), else 0."""
        inside = np.all((pts >= t_lo - tol) & (pts <= t_hi + tol), axis=1)
        return inside[conn].all(axis=1).astype(float)

    def _weighted_problem(self, fem_problem: dict[str, Any], pts: np.ndarray, kind: str, conn: np.ndarray) -> dict:
        """The FEM problem: the coupling-node set, nonlinear_static with the elastic factor kept, and the elements
        of a bridging zone (0 < alpha_DEM < 1) in blocks of their own whose E is scaled by alpha_FEM = 1 - alpha_DEM.
        ``cell_order`` lists my cells in the FEM's block order."""
        materials = dict(fem_problem.get("materials", {}))
        base = fem_problem.get("material", next(iter(materials)))
        if isinstance(base, (list, tuple)):
            raise InvalidInput(f"{type(self).__name__}: the FEM problem must have one material for its one block")
        levels = np.unique(np.round(self.alpha[self.zone_cells], 12))
        plain = np.setdiff1d(np.arange(len(conn)), self.zone_cells)
        blocks, names, order = [[kind, conn[plain]]], [base], [plain]
        for k, a in enumerate(levels):
            cells = self.zone_cells[np.abs(self.alpha[self.zone_cells] - a) < 1e-12]
            name = f"{base}__alpha_fem_{k}"
            materials[name] = dict(materials[base], young=materials[base]["young"] * (1.0 - a))
            blocks.append([kind, conn[cells]])
            names.append(name)
            order.append(cells)
        self.cell_order = np.concatenate(order)
        return dict(fem_problem, mesh={"points": pts, "cells": blocks}, materials=materials, material=names,
                    sets=dict(fem_problem.get("sets", {}), **{COUPLING_SET: {"nodes": self.nodes},
                                                              REACTION_SET: {"nodes": self.reaction_nodes}}),
                    analysis={"type": "nonlinear_static", "stiffness_mode": "elastic", "nsteps": self.steps})

    def _contact_weights(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Weight of slave-slave contacts a->b: sum over weighted elements of alpha_DEM x the branch's share in it
        (the core counted as one box of weight 1)."""
        lo, hi = self.core.arrays()
        tol = GEOM_TOL * float(np.max(hi - lo))
        w = branch_fraction_inside(a, b, lo, hi, tol)
        pts, conn = np.asarray(self.mesh.points), np.asarray(self.mesh.cells[0][1])
        for e in self.zone_cells:
            x = pts[conn[e]]
            w += self.alpha[e] * branch_fraction_inside(a, b, x.min(0), x.max(0), tol)
        return w

    def _check_supports(self, problem: dict[str, Any], pts: np.ndarray) -> None:
        ghost = np.zeros(len(pts), bool)
        ghost[self.ghost_nodes] = True
        for name, nodes in self._prescribed_nodes(problem, pts).items():
            if ghost[nodes].any():
                raise InvalidInput(f"MasterSlaveCoupling: {int(ghost[nodes].sum())} nodes of the prescribed set {name!r} "
                                   f"(a support or an imposed displacement) lie in the DEM core {self.core.lo}-{self.core.hi}, "
                                   f"where the FEM elements are removed, so they would hold nothing: move the DEM region "
                                   f"away from them (or shrink it), or keep the set outside the region")

    @staticmethod
    def _prescribed_nodes(problem: dict[str, Any], pts: np.ndarray) -> dict[str, np.ndarray]:
        """Node rows of every set that carries a bc (the reaction sums of the summary rows)."""
        sets = problem.get("sets", {})
        out: dict[str, np.ndarray] = {}
        for bc in problem.get("bcs", []):
            name = bc.get("set")
            spec = sets.get(name)
            if spec is None or name in out:
                continue
            if isinstance(spec, dict) and "box" in spec:
                blo, bhi = (np.asarray(v, float) for v in spec["box"])
                t = 1e-9 * max(1.0, float(np.ptp(pts, axis=0).max()))
                out[name] = np.flatnonzero(np.all((pts >= blo - t) & (pts <= bhi + t), axis=1))
            else:
                out[name] = np.asarray(spec["nodes"] if isinstance(spec, dict) else spec, np.int64).ravel()
        return out

    def _slaved_scene(self, scene: dict[str, Any]) -> dict[str, Any]:
        """Slave rotations blocked when ``slave_spins`` is "blocked" (else free: they settle where their moments
        balance); translations are prescribed from the first step."""
        if self.slave_spins == "free":
            return scene
        sp = dict(scene["spheres"])
        blocked = list(sp.get("blocked") or [""] * len(self.x0))
        for i in self.slaves:
            blocked[i] = "".join(c for c in "xyzXYZ" if c in set(blocked[i]) | set("XYZ"))
        sp["blocked"] = blocked
        return dict(scene, spheres=sp)

    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, float(n), 1.0, float(self.steps))

    # --- one coupling step ---------------------------------------------------------------------------
    def coupling_step(self, n: int) -> dict[str, Any]:
        ts = self.time_step(n)
        dem_steps, unb = 0, 0.0
        self.f_nodes = self._predicted_load()
        omega, r_prev = self.omega0, None
        for it in range(1, self.max_iter + 1):
            if it == 1 and self.u_next is not None:    # done with the last step's final correction
                u_nodes, self.u_next = self.u_next, None
            else:
                u_nodes = self._fem_correction(ts)
            u_s = self.P @ u_nodes
            steps, unb = self._relax_dem(u_s)
            dem_steps += steps
            f_s = self._slave_forces()
            f_dem = self.PT @ f_s
            r = f_dem - self.f_nodes                   # DEM response minus the load the FEM last had
            if self.aitken and r_prev is not None:     # Aitken: the relaxation factor from the last two residuals
                dr = r - r_prev
                denom = float(np.sum(dr * dr))
                if denom > 0:
                    omega = float(np.clip(-omega * np.sum(r_prev * dr) / denom, OMEGA_MIN, OMEGA_MAX))
            du = np.abs(u_s - self.u_slaves).max() / max(np.abs(u_s).max(), 1e-300)
            df = np.abs(r).max() / max(np.abs(f_dem).max(), 1e-300)
            self.u_slaves, self.f_slaves, r_prev = u_s, f_s, r
            if du <= self.rtol and df <= self.ftol:
                self.f_nodes = f_dem
                break
            self.f_nodes = self.f_nodes + omega * r
        else:
            raise CouplingDiverged(f"{self.app_name}: step {n}: no convergence in {self.max_iter} iterations "
                                   f"(last change: displacement {du:.3g} (rtol {self.rtol:g}), force {df:.3g} "
                                   f"(ftol {self.ftol:g})); raise "
                                   f"max_iter, or check that the packing's modulus matches the FEM's")
        self.load_history = [*self.load_history[-1:], self.f_nodes.copy()]
        reaction = self._final_correction(ts, n)
        sums = {name: reaction[rows].sum(axis=0).tolist() for name, rows in self.reaction_rows.items()}
        return dict(step=n, iterations=it, dem_steps=dem_steps, unbalanced_force=unb, change_u=du, change_f=df,
                    reaction=sums, omega=omega, **self._balance(f_s, f_dem))

    def exchange(self, role: str, calls: list[tuple], timed: bool = True) -> list[Any]:
        self.round_trips += 1
        return super().exchange(role, calls, timed)

    def _predicted_load(self) -> np.ndarray:
        """The first loads of a step: linear in the load history (exact for a ramp); zero before the first step."""
        h = self.load_history
        return 2 * h[-1] - h[-2] if len(h) >= 2 else self.f_nodes

    @staticmethod
    def _correction_calls(ts: TimeStep, load: np.ndarray) -> list[tuple]:
        """The loads on the coupling nodes (the set by name: no index rows), one FEM correction."""
        return [("setField", Field("external_force", load, Location.NODE, meta={"mode": "replace"}), COUPLING_SET),
                ("solveStep", ts)]

    def _fem_correction(self, ts: TimeStep) -> np.ndarray:
        """One FEM round trip: the loads in, one correction, the coupling nodes' displacement out (its meta carries
        the FEM's compute_time)."""
        out = self.exchange("fem", [*self._correction_calls(ts, self.f_nodes),
                                    ("getField", "displacement", ts.time, COUPLING_SET)], timed=False)
        self.timers.record("fem", float(out[2].meta["compute_time"]))
        return np.asarray(out[2].values, float)

    def _final_correction(self, ts: TimeStep, n: int) -> np.ndarray:
        """The step's last FEM correction, with the loads of its converged forces (FEM equilibrium with them), and
        the reaction at the prescribed nodes (reported once per step). When this run goes on to step n + 1, that
        step's first correction (with its predicted loads: nothing it needs comes from the DEM) rides in the same
        round trip; its displacement is kept in ``u_next``. Returns the reaction rows of REACTION_SET."""
        calls = [*self._correction_calls(ts, self.f_nodes), ("getField", "reaction_force", ts.time, REACTION_SET)]
        goes_on = n < min(self.steps, self.stop_at or self.steps)
        if goes_on:
            t_next = self.time_step(n + 1)
            calls += [*self._correction_calls(t_next, self._predicted_load()),
                      ("getField", "displacement", t_next.time, COUPLING_SET)]
        out = self.exchange("fem", calls, timed=False)
        self.timers.record("fem", float(out[-1].meta["compute_time"]))
        self.u_next = np.asarray(out[5].values, float) if goes_on else None
        return np.asarray(out[2].values, float)

    def _relax_dem(self, u_s: np.ndarray) -> tuple[int, float]:
        """Slaves to x0 + u_s over relax_chunk DEM steps, then the DEM relaxes until its unbalanced force ratio is
        below relax_tol: ONE round trip (the DEM app's step relaxation: checks every relax_chunk steps inside
        solveStep, at most relax_max_steps more);
        the weighted slave forces of the relaxed state come back in the same batch (slave rows only)."""
        self.t_dem += self.relax_chunk * self.dt_dem       # loading time: the relaxation steps do not advance it
        ts = TimeStep(self.n, self.t_dem, self.relax_chunk * self.dt_dem)
        out = self.exchange("dem", [("setField", self._slave_motion(u_s)), ("solveStep", ts),
                                    ("getField", self.slave_force_field, self.t_dem)], timed=False)
        self._last_weighted = out[2]
        step = out[2].meta           # the step's relaxation and the app's compute_time ride in the forces' reply
        self.timers.record("dem", float(step["compute_time"]))
        steps, unb = self.relax_chunk + int(step["relaxation_steps"]), float(step["unbalanced_force"])
        if unb > self.relax_tol:
            raise CouplingDiverged(f"{self.app_name}: step {self.n}: the DEM did not relax below unbalanced force "
                                   f"{self.relax_tol:g} in {steps} steps (now {unb:.3g}); {self.relax_hint}")
        return steps, unb

    # what the slaves are given and what comes back (a tie by penalty overrides these three)
    slave_force_field = "weighted_contact_force"
    relax_hint = "raise relax_max_steps or the DEM damping"

    def _slave_motion(self, u_s: np.ndarray) -> Field:
        return Field("prescribed_displacement", u_s, Location.PARTICLE, indices=self.slaves)

    def _slave_forces(self) -> np.ndarray:
        """F_s = sum_c w_c f_c on each slave, summed by the DEM app with the weights of :meth:`_send_contact_weights`."""
        field = self._last_weighted
        out = np.zeros((len(self.slaves), 3))
        out[self.slave_row[np.asarray(field.indices, np.int64)]] = np.asarray(field.values, float)
        return out

    def _send_contact_weights(self) -> None:
        """The weight of every slave pair that can touch (centres closer than (r_i + r_j)(1 + CONTACT_MARGIN) at
        the start: slaves follow the FEM field, whose strains are far below the margin), set once in the DEM app:
        sum over weighted elements of alpha_DEM x the pair's branch share in it (the core one box of weight 1).
        Any other contact weighs 1: it has a free particle, whose DEM forces must reach the FEM wholly."""
        from scipy.spatial import cKDTree
        xs, rs = self.x0[self.slaves], self.rad[self.slaves]
        pairs = cKDTree(xs).query_pairs(2 * float(rs.max()) * (1 + CONTACT_MARGIN), output_type="ndarray")
        near = np.linalg.norm(xs[pairs[:, 1]] - xs[pairs[:, 0]], axis=1) <= \
            (rs[pairs[:, 0]] + rs[pairs[:, 1]]) * (1 + CONTACT_MARGIN)
        a, b = self.slaves[pairs[near, 0]], self.slaves[pairs[near, 1]]
        w = self._contact_weights(self.x0[a], self.x0[b])
        self.apps["dem"].setField(Field("contact_weight", np.column_stack([a, b, w]).astype(float), Location.POINT))

    def fetch_contacts(self, time: float) -> None:
        """The DEM's contact list now (for :meth:`particle_stress`; not needed by the coupling iterations)."""
        force, ids = self.exchange("dem", [("getField", "contact_force", time), ("getField", "contact_ids", time)])
        self.contact_forces = (np.asarray(ids.values, np.int64).reshape(-1, 2), np.asarray(force.values, float))

    def _balance(self, f_s: np.ndarray, f_nodes: np.ndarray) -> dict[str, float]:
        """Force and moment (about the origin, reference positions) the DEM puts on the slaves against what the
        FEM nodes receive."""
        ref = max(np.abs(f_s).sum(axis=0).max(), 1e-300)
        df = np.abs(f_s.sum(0) - f_nodes.sum(0)).max() / ref
        m_s = np.cross(self.x0[self.slaves], f_s).sum(0)
        m_n = np.cross(self.x_nodes, f_nodes).sum(0)
        mref = max(np.abs(np.cross(self.x0[self.slaves], f_s)).sum(axis=0).max(), 1e-300)
        return {"force_balance_rel": float(df), "moment_balance_rel": float(np.abs(m_s - m_n).max() / mref),
                "slave_force_sum": np.abs(f_s).sum(axis=0).max()}

    # --- results -------------------------------------------------------------------------------------
    def particle_stress(self, volume_per_particle: float) -> np.ndarray:
        """Love-Weber stress of each particle (Voigt, 6) from the DEM's contact forces now: each contact gives half
        of -f (x) l to each of its particles, over ``volume_per_particle``."""
        from mupif_lite.voigt import stress_to_voigt
        self.fetch_contacts(self.t_dem)
        ids, f = self.contact_forces
        branch = self.x0[ids[:, 1]] - self.x0[ids[:, 0]]
        s = -0.5 * np.einsum("ci,cj->cij", f, branch) / volume_per_particle
        out = np.zeros((len(self.x0), 3, 3))
        np.add.at(out, ids[:, 0], s)
        np.add.at(out, ids[:, 1], s)
        return np.array([stress_to_voigt(0.5 * (t + t.T)) for t in out])

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        if self.rows:
            out["force_balance_rel_max"] = max(r["force_balance_rel"] for r in self.rows)
            out["moment_balance_rel_max"] = max(r["moment_balance_rel"] for r in self.rows)
            out["iterations_mean"] = float(np.mean([r["iterations"] for r in self.rows]))
            out["dem_steps"] = int(sum(r["dem_steps"] for r in self.rows))
            out["round_trips"] = self.round_trips
        out.update(slaves=len(getattr(self, "slaves", [])), free=len(getattr(self, "free", [])),
                   removed_elements=len(getattr(self, "core_cells", [])))
        return out


def lattice_scene(lo: tuple[float, float, float], hi: tuple[float, float, float], radius: float, young_modulus: float,
                  shear_ratio: float = 1.0, damping: float = 0.7, density: float = 2500.0,
                  offset: tuple[float, float, float] | None = None) -> dict[str, Any]:
    """A bonded simple cubic lattice of touching spheres (spacing d = 2 r) filling the box [lo, hi] with its
    centre planes at lo + offset + k d (default offset r: the spheres touch the box faces), as a DEM scene dict.
    The contact stiffness is calibrated to the continuum: kN = young_modulus * d (E_lattice = kN / d; YADE's
    kN = E_mat r for equal spheres, so E_mat = 2 young_modulus), kT = shear_ratio * kN (G_lattice = kT / (2 d),
    so shear_ratio = 1 matches nu = 0 and 1 / (1 + nu) matches a continuum's G); Poisson's ratio is 0.
    Bonds (CohFrictMat) never break (cohesion 1e30); Cundall damping ``damping`` for the relaxation; the time step
    0.3 x the P-wave step (0.5 x is above the stiffness-critical step of this bonded lattice with kT = kN)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = 2.0 * radius
    off = np.full(3, radius) if offset is None else np.asarray(offset, float)
    axes = [np.arange(lo[k] + off[k], hi[k] - radius * (1 - 1e-9) + 1e-12 * d, d) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # half the largest neighbour distance as it comes out in floating point: every lattice pair bonds and the
    # initial overlaps are rounding (~1e-16 d), not a prestress
    gaps = [np.diff(a).max() for a in axes if len(a) > 1]
    r_touch = 0.5 * max(gaps) if gaps else radius
    mat = {"type": "CohFrictMat", "young": 2.0 * young_modulus, "poisson": float(shear_ratio), "density": density,
           "friction_angle": 0.5, "normal_cohesion": 1e30, "shear_cohesion": 1e30}
    return {"materials": [mat], "spheres": {"center": grid, "radius": np.full(len(grid), r_touch)},
            "engines": {"damping": damping, "dt_safety": 0.3}}
