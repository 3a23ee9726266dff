"""DemApp: DEM scenes (builtin numba engine or YADE) behind the mupif_lite Application API.

initialize(scene=DICT, objectID=0, backend="builtin"|"yade", out_dir=None, output_every=0,
           strain_steps=10, relax_tol=1e-3, relax_max_steps=100000, tangent="numerical"|"analytical",
           tangent_delta=1e-5 (periodic.TANGENT_DELTA), tangent_scheme="forward"|"central", step_relax_tol=None, step_relax_chunk=10,
           step_relax_max=1000)
  ``scene`` is :meth:`Scene.to_dict`. Call it again with another objectID to add scenes (an RVE farm), or
  pass ``scenes={objectID: DICT, ...}`` at once. The backend is chosen per scene.
  Output (``out_dir``): finishStep(tstep) writes one VTU per scene (PVD ``dem_<objectID>.pvd``) when
  ``output_every`` is 0 or divides ``tstep.number`` -- the FEM app's rule, so apps given the same TimeSteps
  and the same output_every write at the same steps and times. ``vtk_every`` is the old name of output_every.

solveStep(tstep) advances every scene: a periodic scene with a pending ``macro_strain`` is brought to it
(strain_steps steps through the cell's velocity gradient) and relaxed to unbalanced force < relax_tol; a
periodic scene that has been given a macro_strain before is strain-driven from then on and is left as it
is (an RVE of a farm keeps the state it was restored to); any other scene integrates
round((tstep.time - time) / dt) steps (at least one). With ``step_relax_tol``
(quasi-static loading), each solveStep then goes on in chunks of ``step_relax_chunk`` steps, the facets and
slaves held where the step left them, until the unbalanced-force ratio is <= step_relax_tol or
``step_relax_max`` extra steps are done (the cap: reported, not an error); those steps relax the state
and do not advance the scene's loading time (the next solveStep still integrates to its tstep.time).
Properties ``relaxation_steps`` (extra steps of the last solveStep) and ``unbalanced_force`` report it.

Fields (``objectID`` selects the scene):
- out: particle_position / particle_velocity / particle_force / particle_radius (particle rows = sphere
  ids), facet_force / facet_moment (cell rows = facet triangles; moment about the facet centroid),
  facet_node_force (node rows: facet forces spread with barycentric weights), facet_node_position,
  contact_force / contact_ids (point rows = real sphere-sphere contacts: the force on id2, and (id1, id2);
  ask both in one batch, their rows match), weighted_contact_force (particle rows of the slaves, indices =
  their ids: sum over their sphere-sphere contacts of w f, w from contact_weight, 1 for a pair not given;
  meta: compute_time, the last solveStep's relaxation_steps and the unbalanced-force ratio it ended at),
  rve_stress (global, Voigt, eq. 15), rve_tangent (global 6x6: numerical by strain perturbation, or eq. 17;
  the time a numerical tangent takes counts in compute_time like a solveStep).
- in: facet_node_position / facet_node_velocity (node rows, optional indices), prescribed_displacement
  (particle rows, indices = sphere ids: slaves, reached at the end of the next step; meta at='now': placed
  at once, builtin only), external_force (particle rows, indices = sphere ids,
  permanent until replaced), macro_strain (global Voigt, total strain relative to the initial cell),
  contact_weight (rows (id1, id2, weight), either order of the pair; replaces the previous weights).
  Arlequin penalty tie (builtin engine only, :mod:`.ties`; YADE refuses): tie_stiffness (particle rows, N/m, indices
  = sphere ids; replaces every tie; enters critical_time_step; a dt_safety step is rescaled with it),
  tie_target_position (particle rows), bond_weight (rows (id1, id2, w): the bond's stiffness and strength x w),
  mass_weight (particle rows, indices = ids: mass and rotational inertia x w, w > 0; replaces earlier ones);
  out: tie_force (rows = tied spheres, indices = their ids: k (target - x); meta as weighted_contact_force).
Element-shaped bodies (FEM boundary surfaces, builtin engine only; :mod:`.surface_contact`):
``initialize(element_surfaces=DICT, objectID=...)``, in: surface_node_position (+ surface_node_previous_position
after skipped detections), out: contact_node_force (meta: the detection's energy, gap, counts), properties contact_energy, max_penetration, contact_count, critical_time_step.
Properties in: state_action ('snapshot' | 'restore' | 'drop' the scene of objectID, in memory; see
mupif_lite.api.Application) and state (in and out: one scene's or element-surface set's whole state as a
tree of arrays, the same tree the in-memory snapshot keeps, ties and mass weights included; one per objectID). Properties out: compute_time (every app), kinetic_energy, contact_energy, dissipated_energy, critical_time_step, time_step, porosity,
coordination_number, unbalanced_force, relaxation_steps, stiffness (eq. 17, 6x6).
"""
from __future__ import annotations

import time as _time
from typing import Any

import numpy as np

from mupif_lite.api import Application, QuantitySpec
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.io import OUTPUT_RULE, PvdSeries, entries_from_state, entries_state, output_due
from mupif_lite.property import Property
from mupif_lite.quantities import register_quantity
from mupif_lite.timestep import TimeStep

from . import periodic as P
from .backend import Backend
from .scene import Scene
from .surface_contact import SURFACE_FIELDS_IN, SURFACE_FIELDS_OUT, SURFACE_PROPERTIES, ElementSurfaceHost

register_quantity("facet_node_force", "vector", "N", "facet forces spread onto the facet nodes")
register_quantity("contact_force", "vector", "N", "force on the second sphere (id2) of each real sphere-sphere contact")
register_quantity("contact_ids", "array", "1", "(id1, id2) scene sphere ids of each real sphere-sphere contact")
register_quantity("relaxation_steps", "scalar", "1", "DEM steps the last solveStep added to relax to step_relax_tol")

BACKENDS = ("builtin", "yade")


def make_backend(scene: Scene, backend: str = "builtin") -> Backend:
    if backend == "builtin":
        from .engine import BuiltinBackend
        return BuiltinBackend(scene)
    if backend == "yade":
        from .yade_backend import YadeBackend  # lazy: YADE is optional
        return YadeBackend(scene)
    raise InvalidInput(f"dem.initialize: backend {backend!r} is not one of {BACKENDS}")


def _key(object_id: int | str) -> int | str:
    if isinstance(object_id, str) and object_id.lstrip("-").isdigit():
        return int(object_id)
    return object_id


def _contact_forces(b: Backend) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(id1, id2, force on id2) of the real sphere-sphere contacts: the backend's ``contact_forces`` when it has
    one (the builtin engine: without the branch vectors and copies of ``contacts``), else from ``contacts``."""
    fast = getattr(b, "contact_forces", None)
    if fast is not None:
        return fast()
    c = b.contacts()
    return np.asarray(c["id1"], np.int64), np.asarray(c["id2"], np.int64), np.asarray(c["force"], float)


class _Slot:
    """One scene and its options."""

    def __init__(self, backend: Backend, opts: dict[str, Any]):
        self.backend = backend
        self.opts = opts
        self.pending_strain: np.ndarray | None = None
        self.strain_driven = False            # once given a macro_strain, never time-stepped
        self.series = None
        self.slave_ids = np.zeros(0, np.int64)      # spheres given a prescribed displacement, in order
        self.weight_keys = np.zeros(0, np.int64)    # sorted min(id) * n + max(id) of the weighted pairs
        self.weight_values = np.zeros(0)
        self.weight_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None   # (id1, id2, w) of the last sum
        self.relax_time = 0.0          # time of the relaxation steps, not loading time
        self.relaxation_steps = 0      # of the last solveStep
        self.relaxed_ratio: float | None = None   # unbalanced-force ratio the last solveStep's relaxation ended at


# fields that are one Backend method's array as it is: id -> (method, location)
BACKEND_FIELDS = {
    "particle_position": ("positions", Location.PARTICLE), "particle_velocity": ("velocities", Location.PARTICLE),
    "particle_force": ("forces", Location.PARTICLE), "particle_radius": ("radii", Location.PARTICLE),
    "facet_force": ("facet_forces", Location.CELL), "facet_moment": ("facet_moments", Location.CELL),
    "facet_node_force": ("facet_node_forces", Location.NODE),
}


class DemApp(ElementSurfaceHost, Application):
    app_name = "dem"
    description = "DEM spheres, facets, walls and periodic RVEs (builtin numba engine or YADE)"
    version = "0.1"
    fields_out = [
        QuantitySpec("particle_position", "particle"), QuantitySpec("particle_velocity", "particle"),
        QuantitySpec("particle_force", "particle", "contact + external force of the last step"),
        QuantitySpec("particle_radius", "particle"),
        QuantitySpec("facet_force", "cell", "force of the spheres on each facet"),
        QuantitySpec("facet_moment", "cell", "moment about each facet's centroid"),
        QuantitySpec("facet_node_force", "node", "facet forces on the facet nodes (barycentric)"),
        QuantitySpec("facet_node_position", "node"),
        QuantitySpec("contact_force", "point", "force on id2 of each real sphere-sphere contact (rows as contact_ids)"),
        QuantitySpec("contact_ids", "point", "(id1, id2) of each real sphere-sphere contact, same rows as contact_force"),
        QuantitySpec("weighted_contact_force", "particle", "sum of w f over each slave's contacts (rows = slaves)"),
        QuantitySpec("tie_force", "particle", "spring force on each tied particle (rows = tied, indices = ids)"),
        QuantitySpec("rve_stress", "global", "Love-Weber stress of a periodic cell (eq. 15)"),
        QuantitySpec("rve_tangent", "global", "numerical (strain perturbation) or analytical (eq. 17) tangent"),
        QuantitySpec("contact_node_force", "node", "element surfaces: indices = FEM node ids with a force"),
    ]
    fields_in = [
        QuantitySpec("facet_node_position", "node", "reached at the end of the next solveStep"),
        QuantitySpec("facet_node_velocity", "node", "kept until changed"),
        QuantitySpec("prescribed_displacement", "particle", "indices = sphere ids (slaves)"),
        QuantitySpec("external_force", "particle", "indices = sphere ids; permanent until replaced"),
        QuantitySpec("macro_strain", "global", "total RVE strain (Voigt, engineering shear)"),
        QuantitySpec("contact_weight", "point", "(id1, id2, weight) rows; pairs not given weigh 1"),
        QuantitySpec("tie_stiffness", "particle", "N/m per sphere (indices = ids); replaces every tie, builtin only"),
        QuantitySpec("tie_target_position", "particle", "targets of tied spheres (indices = ids), builtin only"),
        QuantitySpec("mass_weight", "particle", "mass and inertia x w per sphere (indices = ids), builtin only"),
        QuantitySpec("bond_weight", "point", "(id1, id2, w): bond stiffness and strength x w (energy weight), builtin only"),
        QuantitySpec("surface_node_position", "node", "element surfaces: indices = FEM node ids (none: all, in order)"),
        QuantitySpec("surface_node_previous_position", "node", "element surfaces: one step before the next "
                     "surface_node_position, after skipped detections (its motion check and friction slip)"),
    ]
    properties_out = [QuantitySpec(q, "global") for q in (
        "kinetic_energy", "contact_energy", "dissipated_energy", "critical_time_step", "time_step", "porosity",
        "coordination_number", "unbalanced_force", "relaxation_steps", "stiffness", *SURFACE_PROPERTIES)]
    properties_in: list[QuantitySpec] = []

    def __init__(self, default_backend: str = "builtin") -> None:
        super().__init__()
        self.default_backend = default_backend
        self.slots: dict[int | str, _Slot] = {}
        self.surfaces: dict = {}

    # --- setup ---------------------------------------------------------------------------------------
    def _initialize(self, scene: dict | None = None, scenes: dict | None = None, objectID: int | str = 0,
                    backend: str | None = None, out_dir: str | None = None, output_every: int = 0,
                    vtk_every: int | None = None,
                    strain_steps: int = 10, relax_tol: float = 1e-3, relax_max_steps: int = 100_000,
                    tangent: str = "numerical", tangent_delta: float = P.TANGENT_DELTA, tangent_scheme: str = "forward",
                    step_relax_tol: float | None = None, step_relax_chunk: int = 10, step_relax_max: int = 1000,
                    element_surfaces: dict | None = None) -> None:
        if element_surfaces is not None:
            if scene is not None or scenes is not None:
                raise InvalidInput("dem.initialize: give element_surfaces or scene(s), one per call (other objectIDs)")
            self._surfaces_initialize(element_surfaces, _key(objectID), backend or self.default_backend)
            return
        if (scene is None) == (scenes is None):
            raise InvalidInput("dem.initialize: give exactly one of scene (a Scene.to_dict()) or scenes {objectID: dict}")
        if tangent_scheme not in ("forward", "central"):
            raise InvalidInput(f"dem.initialize: tangent_scheme {tangent_scheme!r} is not 'forward' or 'central'")
        if tangent not in ("numerical", "analytical"):
            raise InvalidInput(f"dem.initialize: tangent {tangent!r} is not 'numerical' or 'analytical'")
        output_every = int(output_every if vtk_every is None else vtk_every)
        if output_every < 0:
            raise InvalidInput(f"dem.initialize: output_every must be >= 0 (0: at every finishStep), got {output_every}")
        if step_relax_tol is not None and not (float(step_relax_tol) > 0 and int(step_relax_chunk) >= 1
                                               and int(step_relax_max) >= 0):
            raise InvalidInput(f"dem.initialize: step_relax_tol must be > 0 (got {step_relax_tol}), step_relax_chunk "
                               f">= 1 (got {step_relax_chunk}) and step_relax_max >= 0 (got {step_relax_max})")
        opts = dict(step_relax_tol=None if step_relax_tol is None else float(step_relax_tol),
                    step_relax_chunk=int(step_relax_chunk), step_relax_max=int(step_relax_max), out_dir=out_dir, output_every=output_every, strain_steps=int(strain_steps),
                    relax_tol=float(relax_tol), relax_max_steps=int(relax_max_steps), tangent=tangent,
                    tangent_delta=float(tangent_delta), tangent_scheme=tangent_scheme)
        todo = {objectID: scene} if scene is not None else dict(scenes)
        for oid, sd in todo.items():
            if not isinstance(sd, dict):
                raise InvalidInput(f"dem.initialize: scene for objectID {oid!r} must be a dict (Scene.to_dict())")
            sc = Scene.from_dict(sd)
            self.slots[_key(oid)] = _Slot(make_backend(sc, backend or self.default_backend), dict(opts, name=oid))

    def slot(self, object_id: int | str) -> _Slot:
        try:
            return self.slots[_key(object_id)]
        except KeyError:
            raise InvalidInput(f"dem: no scene with objectID {object_id!r}; scenes: {sorted(map(str, self.slots))}") from None

    def _objects(self) -> list[Any]:
        return list(self.slots) + list(self.surfaces)

    def _extra_metadata(self) -> dict[str, Any]:
        return {"backends": {str(k): s.backend.name for k, s in self.slots.items()},
                "output": OUTPUT_RULE, "output_every": {str(k): s.opts["output_every"] for k, s in self.slots.items()},
                "conventions": "YADE FrictMat/FrictPhys/CundallStrack; Voigt xx,yy,zz,yz,zx,xy, tension positive"}

    # --- stepping ------------------------------------------------------------------------------------
    def _solve_step(self, tstep: TimeStep) -> None:
        if not self.slots and not self.surfaces:
            raise InvalidInput("dem.solveStep: no scene; call initialize(scene=...) first")
        self._surfaces_step(float(tstep.dt))
        for slot in self.slots.values():
            b = slot.backend
            if slot.pending_strain is not None:
                P.apply_macro_strain(b, slot.pending_strain, slot.opts["strain_steps"])
                slot.pending_strain = None
                P.relax_or_raise(b, slot.opts["relax_tol"], slot.opts["relax_max_steps"])
            elif not slot.strain_driven:
                n = max(1, int(round((tstep.time + slot.relax_time - b.time) / b.dt)))
                b.step(n)
                if slot.opts["step_relax_tol"] is not None:
                    self._relax(slot)

    @staticmethod
    def _relax(slot: _Slot) -> None:
        """Steps in chunks until the unbalanced-force ratio is <= step_relax_tol or the cap is reached."""
        b, tol, chunk, cap = slot.backend, slot.opts["step_relax_tol"], slot.opts["step_relax_chunk"], slot.opts["step_relax_max"]
        done = 0
        ratio = b.unbalanced_force()
        while done < cap and ratio > tol:
            m = min(chunk, cap - done)
            b.step(m)
            done += m
            ratio = b.unbalanced_force()
        slot.relaxation_steps, slot.relaxed_ratio = done, ratio
        slot.relax_time += done * b.dt

    def _finish_step(self, tstep: TimeStep) -> None:
        for oid, slot in self.slots.items():
            every = slot.opts["output_every"]
            if slot.opts["out_dir"] and output_due(tstep.number, every):
                from .vtk_out import write_step
                if slot.series is None:
                    slot.series = PvdSeries(slot.opts["out_dir"], f"dem_{oid}")
                write_step(slot.series, slot.backend, tstep.time)

    def _critical_time_step(self) -> float:
        return min((s.backend.critical_time_step() for s in self.slots.values()), default=float("inf"))

    def _snapshot_state(self, objectID: int | str) -> dict[str, Any]:
        """ONE scene's (or element-surface set's) state as a plain tree: the backend's snapshot plus what
        this app keeps per scene. state_action 'snapshot' keeps it in memory; getProperty('state') returns it
        (a checkpoint gathers one per objectID of getMetadata().objects)."""
        key = _key(objectID)
        if key in self.surfaces:
            return {"kind": "element_surfaces", "surfaces": self.surfaces[key].snapshot()}
        slot = self.slot(objectID)
        return {"kind": "scene", "backend": slot.backend.name, "engine": slot.backend.snapshot(),
                "pending_strain": None if slot.pending_strain is None else slot.pending_strain.copy(),
                "strain_driven": slot.strain_driven, "relax_time": slot.relax_time,
                "relaxation_steps": slot.relaxation_steps, "slave_ids": slot.slave_ids.copy(),
                "weight_keys": slot.weight_keys.copy(), "weight_values": slot.weight_values.copy(),
                "series": None if slot.series is None else entries_state(slot.series.entries)}

    def _restore_state(self, objectID: int | str, snapshot: dict[str, Any]) -> None:
        key = _key(objectID)
        kind = snapshot.get("kind")
        if key in self.surfaces:
            if kind != "element_surfaces":
                raise InvalidInput(f"dem.setProperty(state): objectID {objectID!r} holds element surfaces, the state "
                                   f"is of a {kind!r}")
            self.surfaces[key].restore(snapshot["surfaces"])
            return
        slot = self.slot(objectID)
        if kind != "scene" or snapshot.get("backend") != slot.backend.name:
            raise InvalidInput(f"dem.setProperty(state): objectID {objectID!r} is a {slot.backend.name} scene, the state "
                               f"is of a {snapshot.get('backend', kind)!r} one")
        slot.backend.restore(snapshot["engine"])
        pending = snapshot["pending_strain"]
        slot.pending_strain = None if pending is None else np.array(pending, float)
        slot.strain_driven, slot.relax_time = bool(snapshot["strain_driven"]), float(snapshot["relax_time"])
        slot.relaxation_steps, slot.relaxed_ratio = int(snapshot["relaxation_steps"]), None
        slot.slave_ids = np.array(snapshot["slave_ids"], np.int64)
        slot.weight_keys = np.array(snapshot["weight_keys"], np.int64)
        slot.weight_values = np.array(snapshot["weight_values"], float)
        slot.weight_cache = None
        if snapshot["series"] is not None and slot.opts["out_dir"]:
            # files already written stay written: a rollback inside a run (an FE2 trial restoring the committed
            # state after finishStep wrote a file) keeps the longer list; a resumed app starts with a shorter one
            if slot.series is None:
                slot.series = PvdSeries(slot.opts["out_dir"], f"dem_{slot.opts['name']}")
            entries = entries_from_state(snapshot["series"])
            if len(entries) > len(slot.series.entries):
                slot.series.entries = entries

    # --- fields --------------------------------------------------------------------------------------
    def _get_field(self, fieldID: str, time: float, objectID: int | str) -> Field:
        if fieldID in SURFACE_FIELDS_OUT:
            return self._surfaces_get_field(fieldID, time, _key(objectID))
        b = self.slot(objectID).backend
        if fieldID in BACKEND_FIELDS:
            method, location = BACKEND_FIELDS[fieldID]
            return Field(fieldID, getattr(b, method)(), location, time=time)
        if fieldID == "facet_node_position":
            return Field(fieldID, self._facet_nodes(b), Location.NODE, time=time)
        if fieldID in ("contact_force", "contact_ids"):
            c = b.contacts()
            values = c["force"] if fieldID == "contact_force" else np.stack([c["id1"], c["id2"]], axis=1).astype(np.int64)
            return Field(fieldID, values, Location.POINT, time=time)
        if fieldID == "weighted_contact_force":
            return self._weighted_contact_force(self.slot(objectID), time, self._step_meta(objectID))
        if fieldID == "tie_force":
            ids = b.tied_ids()
            return Field(fieldID, b.tie_forces()[ids], Location.PARTICLE, time=time, indices=ids,
                         meta=self._step_meta(objectID))
        if fieldID == "rve_stress":
            return Field(fieldID, b.stress().reshape(1, 6), Location.GLOBAL, time=time)
        if fieldID == "rve_tangent":
            start = _time.perf_counter()     # a numerical tangent steps the RVE: count it as compute
            try:
                d = self._tangent(self.slot(objectID))
            finally:
                self.count_compute(start)
            return Field(fieldID, d.reshape(1, 6, 6), Location.GLOBAL, time=time)
        raise InvalidInput(f"dem.getField: {fieldID!r} not handled")  # unreachable: checked by the API

    def _step_meta(self, objectID: int | str) -> dict[str, Any]:
        """What a quasi-static coupling reads after each solveStep, riding in the reply of the field it reads
        (weighted_contact_force, tie_force), so it costs no call of its own: the app's compute_time, the last
        solveStep's relaxation_steps and the unbalanced-force ratio its relaxation ended at (None when the scene
        does not relax in its steps; the property unbalanced_force computes the same ratio of the state now)."""
        slot = self.slot(objectID)
        return {"compute_time": self.compute_time, "relaxation_steps": slot.relaxation_steps,
                "unbalanced_force": slot.relaxed_ratio}

    @staticmethod
    def _weighted_contact_force(slot: _Slot, time: float, meta: dict[str, Any]) -> Field:
        """sum_c w_c f_c on each slave (the force on id2, minus it on id1), every coupling iteration: the pair
        weights are looked up again only when the contact list changed, and the sums are one bincount (the same
        additions in the same order as adding contact by contact, so the same bits)."""
        b = slot.backend
        i, j, force = _contact_forces(b)
        n = len(b.scene.spheres)
        cached = slot.weight_cache
        if cached is not None and np.array_equal(cached[0], i) and np.array_equal(cached[1], j):
            w = cached[2]
        else:
            w = np.ones(len(i))
            if len(slot.weight_keys):
                key = np.minimum(i, j) * n + np.maximum(i, j)
                pos = np.minimum(np.searchsorted(slot.weight_keys, key), len(slot.weight_keys) - 1)
                hit = slot.weight_keys[pos] == key
                w[hit] = slot.weight_values[pos[hit]]
            slot.weight_cache = (i, j, w)
        wf = w[:, None] * force
        rows = np.concatenate([j, i])
        signed = np.concatenate([wf, -wf])
        ids = slot.slave_ids
        total = np.empty((len(ids), 3))
        for k in range(3):
            total[:, k] = np.bincount(rows, weights=signed[:, k], minlength=n)[ids]
        return Field("weighted_contact_force", total, Location.PARTICLE, time=time, indices=ids, meta=meta)

    @staticmethod
    def _facet_nodes(b: Backend) -> np.ndarray:
        if b.scene.facets is None:
            raise InvalidInput("dem: this scene has no facets")
        return np.asarray(b.facet_node_positions(), float)

    def _tangent(self, slot: _Slot) -> np.ndarray:
        b = slot.backend
        if slot.opts["tangent"] == "analytical":
            return P.analytical_stiffness(b.contacts(), abs(float(np.linalg.det(b.cell()))))
        return P.numerical_tangent(b, slot.opts["tangent_delta"], slot.opts["strain_steps"], slot.opts["relax_tol"],
                                   slot.opts["relax_max_steps"], scheme=slot.opts["tangent_scheme"])

    def _set_field(self, field: Field, objectID: int | str) -> None:
        if field.quantity in SURFACE_FIELDS_IN:
            return self._surfaces_set_field(field, _key(objectID))
        slot = self.slot(objectID)
        b = slot.backend
        q = field.quantity
        vals = np.array(field.values, float)
        if q in ("facet_node_position", "facet_node_velocity"):
            nodes = self._facet_nodes(b)
            full = nodes if q == "facet_node_position" else np.asarray(b.facet_node_velocities(), float)
            if field.indices is not None:
                full = full.copy()
                full[field.indices] = vals
            elif vals.shape != full.shape:
                raise InvalidInput(f"dem.setField({q}): expected {full.shape} values (all facet nodes) or indices")
            else:
                full = vals
            b.set_facet_nodes(**({"positions": full} if q == "facet_node_position" else {"velocities": full}))
        elif q in ("prescribed_displacement", "external_force"):
            n = len(b.scene.spheres)
            ids = np.arange(n) if field.indices is None else field.indices
            if len(ids) != len(vals):
                raise InvalidInput(f"dem.setField({q}): {len(vals)} rows for {len(ids)} sphere ids")
            if q == "external_force":
                if field.meta.get("mode", "replace") == "replace":
                    b.set_external_forces(np.arange(n), np.zeros((n, 3)))
                b.set_external_forces(ids, vals)
            elif field.meta.get("at") == "now":          # explicit coupling: there before the next step's forces
                b.place_slaves(ids, vals)
                slot.slave_ids = np.union1d(slot.slave_ids, np.asarray(ids, np.int64))
            else:
                b.prescribe_displacements(ids, vals)
                if not np.array_equal(slot.slave_ids, ids):   # a coupling iteration sends the same slaves again
                    slot.slave_ids = np.union1d(slot.slave_ids, np.asarray(ids, np.int64))
        elif q == "contact_weight":
            self._set_contact_weights(slot, vals)
        elif q in ("tie_stiffness", "tie_target_position", "mass_weight"):
            ids = np.arange(len(b.scene.spheres)) if field.indices is None else np.asarray(field.indices, np.int64)
            if len(ids) != len(vals):
                raise InvalidInput(f"dem.setField({q}): {len(vals)} rows for {len(ids)} sphere ids")
            {"tie_stiffness": b.set_ties, "tie_target_position": b.set_tie_targets,
             "mass_weight": b.set_mass_weights}[q](ids, vals)
        elif q == "bond_weight":
            if vals.ndim != 2 or vals.shape[1] != 3 or np.any(vals[:, :2] != np.round(vals[:, :2])):
                raise InvalidInput(f"dem.setField(bond_weight): expected rows (id1, id2, weight) with integer ids, "
                                   f"got shape {vals.shape}")
            b.set_bond_weights(vals[:, 0].astype(np.int64), vals[:, 1].astype(np.int64), vals[:, 2])
        elif q == "macro_strain":
            if b.scene.cell is None:
                raise InvalidInput(f"dem.setField(macro_strain): scene {objectID!r} has no periodic cell")
            slot.pending_strain = vals.reshape(6)
            slot.strain_driven = True

    @staticmethod
    def _set_contact_weights(slot: _Slot, rows: np.ndarray) -> None:
        n = len(slot.backend.scene.spheres)
        if rows.ndim != 2 or rows.shape[1] != 3:
            raise InvalidInput(f"dem.setField(contact_weight): expected rows (id1, id2, weight), got shape {rows.shape}")
        pair = rows[:, :2]
        if np.any(pair != np.round(pair)) or np.any(pair < 0) or np.any(pair >= n):
            raise InvalidInput(f"dem.setField(contact_weight): the ids (columns 0, 1) must be sphere ids in 0..{n - 1}")
        if not np.all(np.isfinite(rows[:, 2])):
            raise InvalidInput("dem.setField(contact_weight): the weights (column 2) must be finite")
        i, j = pair[:, 0].astype(np.int64), pair[:, 1].astype(np.int64)
        key = np.minimum(i, j) * n + np.maximum(i, j)
        order = np.argsort(key, kind="stable")
        slot.weight_keys, slot.weight_values = key[order], rows[order, 2].copy()
        slot.weight_cache = None

    # --- properties ----------------------------------------------------------------------------------
    def _get_property(self, propID: str, time: float, objectID: int | str) -> Property:
        if _key(objectID) in self.surfaces and (propID in SURFACE_PROPERTIES or propID in (
                "contact_energy", "critical_time_step", "dissipated_energy")):
            return Property(propID, self._surfaces_property(propID, _key(objectID)), time=time)
        b = self.slot(objectID).backend
        if propID in ("kinetic_energy", "contact_energy", "dissipated_energy"):
            return Property(propID, b.energies()[propID.split("_")[0]], time=time)
        value: Any
        if propID == "critical_time_step":
            value = b.critical_time_step()
        elif propID == "time_step":
            value = b.dt
        elif propID == "porosity":
            value = b.porosity()
        elif propID == "coordination_number":
            value = b.coordination_number()
        elif propID == "unbalanced_force":
            value = b.unbalanced_force()
        elif propID == "relaxation_steps":
            value = self.slot(objectID).relaxation_steps
        else:  # stiffness
            value = P.analytical_stiffness(b.contacts(), abs(float(np.linalg.det(b.cell()))))
        return Property(propID, value, time=time)

    def _terminate(self) -> None:
        for slot in self.slots.values():
            close = getattr(slot.backend, "close", None)
            if close is not None:
                close()
        self.slots.clear()
