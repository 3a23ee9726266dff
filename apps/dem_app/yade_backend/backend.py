"""YadeBackend: the backend-neutral :class:`~apps.dem_app.scene.Scene` built into YADE 2023.02a objects.

Body ids: spheres first (body id == sphere index), then walls, then facets. Each instance owns one YADE
scene (``O.addScene``) and switches to it before acting, so many backends (an RVE farm) share a process.

Mapping of the scene's conventions onto YADE (measured on 2023.02a):
- Contact stiffness is YADE's (the scene's law is written from it): kN = 2 E1 r1 E2 r2 / (E1 r1 + E2 r2),
  a wall taking the sphere's radius, a facet twice the sphere's radius (``Ig2_Facet_Sphere_ScGeom``).
- Cundall damping acts on contact + gravity force (``NewtonIntegrator.dampGravity``, YADE's default).
- ``forces()`` is ``O.forces.f``: contact + permanent external forces, without gravity and damping.
- External forces use ``O.forces.setPermF`` (``addF`` between ``O.step()`` calls does not act on that step).
- Stress is ``utils.getStress`` (Love–Weber over the cell volume, tension positive like mupif_lite.voigt).
- Facets are kinematic: a facet whose three nodes share a velocity moves through ``state.vel``; any other
  gets its vertices and incentre rewritten before every step, and ``state.vel`` / ``state.angVel`` the
  rigid motion that best fits its nodes (YADE's shear increment uses it: exact for rotating facets, an
  approximation for stretching ones).
"""
from __future__ import annotations

import math

import numpy as np

from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.voigt import stress_to_voigt

from ..backend import Backend
from ..scene import Material, Scene
from ._yade import yade_modules
from .geometry import barycentric, incenter_weights, rigid_fit

_CLAIMED: set[int] = set()
_FREE: list[int] = []


def _claim_scene(O) -> int:
    if _FREE:
        return _FREE.pop()
    if 0 not in _CLAIMED and O.thisScene == 0 and len(O.bodies) == 0 and len(O.engines) == 0:
        sid = 0
    else:
        sid = O.addScene()
    _CLAIMED.add(sid)
    return sid


def _yade_material(W, m: Material):
    common = dict(young=m.young, poisson=m.poisson, frictionAngle=m.friction_angle, density=m.density)
    if m.type == "FrictMat":
        return W.FrictMat(**common)
    if m.type == "CohFrictMat":
        return W.CohFrictMat(normalCohesion=m.normal_cohesion, shearCohesion=m.shear_cohesion, isCohesive=bool(m.bond_at_start),
                             momentRotationLaw=False, **common)
    if m.type == "CpmMat":
        # the seed codes' concrete-like CPM law; Scene.Material's snake-case names of YADE's CpmMat fields
        return W.CpmMat(sigmaT=float(m.sigma_t), epsCrackOnset=float(m.eps_crack_onset),
                        relDuctility=float(m.rel_ductility), neverDamage=bool(m.never_damage), **common)
    raise InvalidInput(f"YadeBackend: material type {m.type!r} is not supported (FrictMat, CohFrictMat, CpmMat)")


class YadeBackend(Backend):
    name = "yade"

    def __init__(self, scene: Scene):
        super().__init__(scene)
        self._time_offset, self._iter_offset = 0.0, 0
        crit = self.critical_time_step()
        if scene.engines.dt is not None and not 0 < scene.engines.dt <= crit:
            raise InstabilityError(f"YadeBackend: engines.dt={scene.engines.dt:.4g} s is not in (0, critical step "
                                   f"{crit:.4g} s] (P-wave); use at most {crit:.4g}")
        self._y = y = yade_modules()
        O, W, utils = y.O, y.W, y.utils
        self._sid = _claim_scene(O)
        self._activate()
        sp, mats = scene.spheres, scene.materials
        self.n = len(sp)
        types = {m.type for m in mats}
        self._cohesive = "CohFrictMat" in types
        if scene.cell is not None:
            O.periodic = True
            O.cell.hSize = y.Matrix3(*np.asarray(scene.cell, float).ravel())
        mat_ids = [O.materials.append(_yade_material(W, m)) for m in mats]
        self._ref = np.array(sp.center, dtype=float)
        bodies = []
        for i in range(self.n):
            b = utils.sphere(tuple(sp.center[i]), float(sp.radius[i]), material=mat_ids[int(sp.material[i])])
            b.state.vel = tuple(sp.velocity[i])
            b.state.angVel = tuple(sp.angular_velocity[i])
            if sp.blocked[i]:
                b.state.blockedDOFs = sp.blocked[i]
            bodies.append(b)
        O.bodies.append(bodies)
        self._wall_ids = np.array(O.bodies.append(
            [utils.wall(float(w.position), axis=int(w.axis), sense=int(w.sense), material=mat_ids[w.material])
             for w in scene.walls]), dtype=np.int64).reshape(-1)
        self._init_facets(mat_ids)
        self._build_engines(bool(getattr(scene.engines, "track_energy", False)))
        e = scene.engines
        O.dt = float(e.dt) if e.dt is not None else e.dt_safety * crit
        if scene.cell is not None and e.vel_grad is not None:
            self.set_vel_grad(e.vel_grad)
        self._slave_ids = np.zeros(0, np.int64)
        self._slave_target = np.zeros((0, 3))
        self._closed = False

    # --- scene bookkeeping ------------------------------------------------------------------------------
    def _activate(self) -> None:
        O = self._y.O
        if O.thisScene != self._sid:
            O.switchToScene(self._sid)

    def _init_facets(self, mat_ids: list[int]) -> None:
        f = self.scene.facets
        self._nodes = np.zeros((0, 3)) if f is None else np.array(f.nodes, dtype=float)
        self._tris = np.zeros((0, 3), np.int64) if f is None else np.array(f.triangles, dtype=np.int64)
        self._node_vel = np.zeros_like(self._nodes) if f is None else np.array(f.node_velocity, dtype=float)
        self._node_target: np.ndarray | None = None
        self._moved_since_sort = 0.0
        if f is None or not len(f):
            self._facet_ids = np.zeros(0, np.int64)
            return
        utils = self._y.utils
        if not 0 <= f.material < len(mat_ids):
            raise InvalidInput(f"Facets.material: {f.material} is not in 0..{len(mat_ids) - 1}")
        mat = mat_ids[f.material]
        self._facet_ids = np.array(self._y.O.bodies.append(
            [utils.facet([tuple(self._nodes[j]) for j in tri], material=mat) for tri in self._tris]), dtype=np.int64)
        self._facet_vel_applied: np.ndarray | None = None
        self._deforming = np.zeros(len(self._tris), bool)

    def _build_engines(self, track_energy: bool) -> None:
        y, W = self._y, self._y.W
        O = y.O
        geom6d = self._cohesive
        # CpmMat bonds pairs closer than bond_factor * (r1 + r2) in the first step, then detection returns to
        # touching pairs (the seed's aabbEnlargeFactor = distFactor = 1.5, reset to -1 after O.step())
        self._bond_factor = max([float(m.bond_factor) for m in self.scene.materials if m.type == "CpmMat"] or [1.0])
        f = self._bond_factor if self._bond_factor > 1.0 else -1.0
        self._sphere_bound = W.Bo1_Sphere_Aabb(aabbEnlargeFactor=f)
        self._ss_geom = (W.Ig2_Sphere_Sphere_ScGeom6D(interactionDetectionFactor=f) if geom6d
                         else W.Ig2_Sphere_Sphere_ScGeom(interactionDetectionFactor=f))
        bound = [self._sphere_bound, W.Bo1_Wall_Aabb(), W.Bo1_Facet_Aabb()]
        ig = [self._ss_geom,
              W.Ig2_Facet_Sphere_ScGeom6D() if geom6d else W.Ig2_Facet_Sphere_ScGeom(),
              W.Ig2_Wall_Sphere_ScGeom()]
        bond = any(m.type == "CohFrictMat" and m.bond_at_start for m in self.scene.materials)
        ip = [W.Ip2_FrictMat_FrictMat_FrictPhys(),
              W.Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(setCohesionNow=bond, setCohesionOnNewContacts=False),
              W.Ip2_CpmMat_CpmMat_CpmPhys(), W.Ip2_FrictMat_CpmMat_FrictPhys()]
        law = [W.Law2_ScGeom_FrictPhys_CundallStrack(), W.Law2_ScGeom6D_CohFrictPhys_CohesionMoment(),
               W.Law2_ScGeom_CpmPhys_Cpm()]
        e = self.scene.engines
        self._collider = W.InsertionSortCollider(bound, verletDist=-float(e.verlet_skin))
        self._newton = W.NewtonIntegrator(damping=float(e.damping), gravity=tuple(float(g) for g in e.gravity))
        O.engines = [W.ForceResetter(), self._collider, W.InteractionLoop(ig, ip, law), self._newton]
        O.trackEnergy = bool(track_energy)
        r = self.scene.spheres.radius
        self._verlet = float(e.verlet_skin) * (float(r.min()) if len(r) else 0.0)

    def close(self) -> None:
        """Empty this backend's YADE scene and give its id back for the next backend."""
        if self._closed:
            return
        self._activate()
        self._y.O.resetThisScene()
        self._closed = True
        _FREE.append(self._sid)

    # --- time -------------------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        self._activate()
        return float(self._y.O.dt)

    def set_dt(self, dt: float) -> None:
        dt = self.checked_dt(dt)
        self._activate()
        self._y.O.dt = dt

    @property
    def time(self) -> float:
        self._activate()
        return float(self._y.O.time) + self._time_offset     # O.time has no setter: a restore keeps an offset

    @property
    def iteration(self) -> int:
        self._activate()
        return int(self._y.O.iter) + self._iter_offset

    def critical_time_step(self) -> float:
        """min over spheres of r / sqrt(E / rho) (YADE's PWaveTimeStep)."""
        sp, mats = self.scene.spheres, self.scene.materials
        if not len(sp):
            return math.inf
        young = np.array([mats[i].young for i in sp.material])
        rho = np.array([mats[i].density for i in sp.material])
        return float(np.min(sp.radius * np.sqrt(rho / young)))

    def step(self, n: int = 1) -> None:
        """n O.step() calls. Prescribed facet-node positions and slave displacements are reached at the end
        of this call, moving at constant velocity over its n steps (as the builtin engine does)."""
        n = int(n)
        if n < 0:
            raise InvalidInput(f"YadeBackend.step: n must be >= 0, got {n}")
        if n == 0:
            return
        self._activate()
        O = self._y.O
        dt = float(O.dt)
        bodies = O.bodies
        for i, x in zip(self._slave_ids, self._slave_target):
            st = bodies[int(i)].state
            st.vel = tuple((x - np.array(st.pos)) / (n * dt))
        has_facets = len(self._facet_ids) > 0
        if has_facets:
            node_vel = self._node_vel if self._node_target is None else (self._node_target - self._nodes) / (n * dt)
            deforming = self._apply_facet_motion(node_vel)
            move = float(np.abs(node_vel).max(initial=0.0)) * dt
        reshape = np.flatnonzero(deforming) if has_facets else np.zeros(0, np.int64)
        for k in range(n):
            if has_facets:
                if k and len(reshape):    # YADE's facets hold the nodes at the start of this call already
                    self._set_facet_geometries(reshape)
                if move:
                    self._moved_since_sort += move
                    if self._moved_since_sort > 0.3 * self._verlet:
                        self._collider.doSort = True     # bounds of moved facets are refreshed by a full run
                        self._moved_since_sort = 0.0
            O.step()
            if self._bond_factor > 1.0:
                self._sphere_bound.aabbEnlargeFactor = self._ss_geom.interactionDetectionFactor = -1.0
                self._bond_factor = 1.0
            if has_facets:
                self._nodes += node_vel * dt
        if has_facets and self._node_target is not None:
            self._nodes[:] = self._node_target
            self._node_target = None
        if len(reshape):
            # Newton moved these by their rigid fit: give them their nodes' shape (what the next step, VTU
            # output and facet_vertices_in_yade see)
            self._set_facet_geometries(reshape)
        for i, x in zip(self._slave_ids, self._slave_target):
            st = bodies[int(i)].state
            st.pos, st.vel = tuple(x), (0.0, 0.0, 0.0)
        self._check_finite()

    def _check_finite(self) -> None:
        ek = float(self._y.utils.kineticEnergy())
        if math.isfinite(ek):
            return
        bad = next((i for i in range(self.n) if not np.isfinite(np.array(self._y.O.bodies[i].state.vel)).all()), -1)
        raise InstabilityError(f"YadeBackend: non-finite state at iteration {self.iteration} (sphere {bad}); "
                               f"dt={self.dt:.4g} s, critical {self.critical_time_step():.4g} s")

    # --- facets -----------------------------------------------------------------------------------------
    def _apply_facet_motion(self, node_vel: np.ndarray) -> np.ndarray:
        """Give each facet the rigid motion that best fits its nodes' velocities (velocity of its incentre
        and angular velocity; exact for translation and rotation) for the coming steps, which YADE uses for
        the contact's shear increment. Return which facets move non-uniformly: their vertices are rewritten
        before every step (a deforming facet's in-plane stretch is not seen by the shear increment)."""
        tv = node_vel[self._tris]                                  # (k, 3 nodes, 3)
        scale = 1.0 + float(np.abs(tv).max(initial=0.0))
        deforming = np.abs(tv - tv[:, :1]).max(axis=(1, 2)) > 1e-14 * scale
        tri = self._nodes[self._tris]
        centre = np.einsum("kn,knd->kd", incenter_weights(tri), tri)
        vel, spin = tv[:, 0].copy(), np.zeros_like(centre)
        if deforming.any():
            vel[deforming], spin[deforming] = rigid_fit(tri[deforming], tv[deforming], centre[deforming])
        # facets that deformed before but translate now: one last rewrite to their current shape
        self._set_facet_geometries(np.flatnonzero(self._deforming & ~deforming))
        self._deforming = deforming
        motion = np.hstack([vel, spin])
        stale = (np.ones(len(vel), bool) if self._facet_vel_applied is None
                 else (motion != self._facet_vel_applied).any(axis=1))
        bodies = self._y.O.bodies
        for j in np.flatnonzero(stale):
            st = bodies[int(self._facet_ids[j])].state
            st.vel, st.angVel = tuple(vel[j]), tuple(spin[j])
        self._facet_vel_applied = motion
        return deforming

    def _set_facet_geometries(self, which: np.ndarray) -> None:
        """Rewrite facets ``which`` from the node array: position = incentre, orientation = identity,
        vertices relative to the incentre (the arithmetic in numpy; only the assignments cross into YADE)."""
        if not len(which):
            return
        y = self._y
        tri = self._nodes[self._tris[which]]
        centres = np.einsum("kn,knd->kd", incenter_weights(tri), tri)
        rel = (tri - centres[:, None, :]).tolist()
        bodies, vec, identity = y.O.bodies, y.Vector3, y.Quaternion((1, 0, 0), 0)
        for fid, c, (p0, p1, p2) in zip(self._facet_ids[which].tolist(), centres.tolist(), rel):
            b = bodies[fid]
            st = b.state
            st.pos, st.ori = c, identity
            b.shape.vertices = [vec(*p0), vec(*p1), vec(*p2)]

    def set_facet_nodes(self, positions: np.ndarray | None = None, velocities: np.ndarray | None = None) -> None:
        if not len(self._facet_ids):
            raise InvalidInput("YadeBackend.set_facet_nodes: this scene has no facets")
        m = len(self._nodes)
        if velocities is not None:
            v = np.asarray(velocities, float)
            if v.shape != (m, 3):
                raise InvalidInput(f"YadeBackend.set_facet_nodes: velocities must have shape ({m}, 3), got {v.shape}")
            self._node_vel = v.copy()
        if positions is not None:
            x = np.asarray(positions, float)
            if x.shape != (m, 3):
                raise InvalidInput(f"YadeBackend.set_facet_nodes: positions must have shape ({m}, 3), got {x.shape}")
            self._node_target = x.copy()

    def facet_forces(self) -> np.ndarray:
        self._activate()
        f = self._y.O.forces.f
        return np.array([np.array(f(int(i))) for i in self._facet_ids]).reshape(-1, 3)

    def facet_node_forces(self) -> np.ndarray:
        self._activate()
        O = self._y.O
        rows, points, forces = [], [], []
        for j, fid in enumerate(self._facet_ids.tolist()):
            for i in O.bodies[fid].intrs():
                if not i.isReal:
                    continue
                f = i.phys.normalForce + i.phys.shearForce
                rows.append(j)
                points.append(tuple(i.geom.contactPoint))
                forces.append(tuple(-f if i.id1 == fid else f))
        out = np.zeros_like(self._nodes)
        if rows:
            rows_a = np.asarray(rows)
            tri_nodes = self._tris[rows_a]
            w = barycentric(self._nodes[tri_nodes], np.asarray(points))
            np.add.at(out, tri_nodes, w[:, :, None] * np.asarray(forces)[:, None, :])
        return out

    def facet_moments(self) -> np.ndarray:
        """(k, 3) moment of the sphere forces on each facet about its centroid (YADE's torque is about the
        facet's position, its incentre: M_centroid = M_p + (p - centroid) x F)."""
        self._activate()
        O = self._y.O
        out = np.zeros((len(self._facet_ids), 3))
        centroids = self._nodes[self._tris].mean(axis=1)
        for j, fid in enumerate(self._facet_ids):
            p = np.array(O.bodies[int(fid)].state.pos)
            out[j] = np.array(O.forces.t(int(fid))) + np.cross(p - centroids[j], np.array(O.forces.f(int(fid))))
        return out

    def facet_node_positions(self) -> np.ndarray:
        """(m, 3) current facet node positions; after every step() YADE's facet bodies hold exactly these
        vertices (state.pos + state.ori * shape.vertices, see :meth:`facet_vertices_in_yade`)."""
        return self._nodes.copy()

    def facet_node_velocities(self) -> np.ndarray:
        """(m, 3) the persistent facet node velocities (as last set; a positions target moves the nodes at
        its own velocity for one step() call and leaves these unchanged, as the builtin engine does)."""
        return self._node_vel.copy()

    def facet_vertices_in_yade(self) -> np.ndarray:
        """(k, 3, 3) world coordinates of each facet's vertices as YADE holds them (to check that YADE's rigid
        bodies and the node array agree)."""
        self._activate()
        bodies = self._y.O.bodies
        out = np.zeros((len(self._facet_ids), 3, 3))
        for j, fid in enumerate(self._facet_ids):
            b = bodies[int(fid)]
            pos, ori = b.state.pos, b.state.ori
            out[j] = [np.array(pos + ori * v) for v in b.shape.vertices]
        return out

    # --- state out --------------------------------------------------------------------------------------
    def _sphere_attr(self, get) -> np.ndarray:
        self._activate()
        bodies = self._y.O.bodies
        return np.array([get(bodies[i].state) for i in range(self.n)], dtype=float).reshape(self.n, 3)

    def positions(self) -> np.ndarray:
        return self._sphere_attr(lambda s: s.pos)

    def velocities(self) -> np.ndarray:
        return self._sphere_attr(lambda s: s.vel)

    def angular_velocities(self) -> np.ndarray:
        return self._sphere_attr(lambda s: s.angVel)

    def forces(self) -> np.ndarray:
        self._activate()
        f = self._y.O.forces.f
        return np.array([f(i) for i in range(self.n)], dtype=float).reshape(self.n, 3)

    def wall_forces(self) -> np.ndarray:
        """(nw, 3) force exerted by spheres on each wall (order of Scene.walls)."""
        self._activate()
        f = self._y.O.forces.f
        return np.array([f(int(i)) for i in self._wall_ids], dtype=float).reshape(-1, 3)

    def energies(self) -> dict[str, float]:
        self._activate()
        O = self._y.O
        elastic = 0.0
        for i in O.interactions:
            if not i.isReal:
                continue
            p = i.phys
            kn, ks = float(p.kn), float(p.ks)
            fn, fs = np.array(p.normalForce), np.array(p.shearForce)
            elastic += 0.5 * (fn @ fn / kn if kn > 0 else 0.0) + 0.5 * (fs @ fs / ks if ks > 0 else 0.0)
        en = dict(O.energy.items()) if O.trackEnergy else {}
        friction, damping = float(en.get("plastDissip", 0.0)), float(en.get("nonviscDamp", 0.0))
        return {"kinetic": float(self._y.utils.kineticEnergy()), "contact": elastic, "dissipated": friction + damping,
                "friction": friction, "damping": damping}

    def contact_counts(self) -> dict[str, int]:
        self._activate()
        n, nw = self.n, len(self._wall_ids)
        ss = sw = sf = 0
        for i in self._y.O.interactions:
            if not i.isReal:
                continue
            other = max(i.id1, i.id2)          # spheres have the lowest ids
            if other < n:
                ss += 1
            elif other < n + nw:
                sw += 1
            else:
                sf += 1
        return {"sphere_sphere": ss, "sphere_wall": sw, "sphere_facet": sf}

    def unbalanced_force(self) -> float:
        """YADE's utils.unbalancedForce(): mean resultant on free bodies / mean contact force."""
        self._activate()
        return float(self._y.utils.unbalancedForce())

    def contacts(self) -> dict[str, np.ndarray]:
        """Real sphere-sphere contacts (see Backend.contacts): force is the one on id2 (normal + shear)."""
        self._activate()
        O = self._y.O
        n = self.n
        h = np.array(O.cell.hSize) if O.periodic else np.zeros((3, 3))
        rows = []
        for i in O.interactions:
            if not i.isReal or i.id1 >= n or i.id2 >= n:
                continue
            g, p = i.geom, i.phys
            rows.append((i.id1, i.id2, *i.cellDist, *g.normal, float(p.kn), float(p.ks),
                         *(np.array(p.normalForce) + np.array(p.shearForce))))
        a = np.array(rows, dtype=float).reshape(-1, 13)
        id1, id2 = a[:, 0].astype(np.int64), a[:, 1].astype(np.int64)
        shift = a[:, 2:5]
        x = self.positions()
        return {"id1": id1, "id2": id2, "branch": x[id2] + shift @ h.T - x[id1], "normal": a[:, 5:8].copy(),
                "kn": a[:, 8].copy(), "ks": a[:, 9].copy(), "force": a[:, 10:13].copy(), "shift": shift.copy()}

    _WRAPPER_STATE = ("_nodes", "_node_vel", "_node_target", "_slave_ids", "_slave_target", "_facet_vel_applied",
                      "_deforming", "_moved_since_sort", "_bond_factor")

    def snapshot(self) -> dict:
        """The scene as arrays (bodies, interactions with their history, cell: :mod:`.state`) plus this
        wrapper's facet/slave state: the in-memory rollback copy and a checkpoint's state alike."""
        from . import state
        self._activate()
        keep = {}
        for k in self._WRAPPER_STATE:
            v = getattr(self, k, None)
            keep[k] = v.copy() if isinstance(v, np.ndarray) else v
        return {"yade": state.snapshot(self), "wrapper": keep}

    def restore(self, snap: dict) -> None:
        from . import state
        self._activate()
        state.restore(self, snap["yade"])
        for k in self._WRAPPER_STATE:
            v = snap["wrapper"][k]
            setattr(self, k, np.array(v) if isinstance(v, np.ndarray) else v)
        if self._bond_factor <= 1.0:     # the bonding first step is over: detection back to touching pairs
            self._sphere_bound.aabbEnlargeFactor = self._ss_geom.interactionDetectionFactor = -1.0

    # --- state in ---------------------------------------------------------------------------------------
    def _check_ids(self, ids: np.ndarray, values: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        values = np.asarray(values, dtype=float)
        if values.shape != (len(ids), 3):
            raise InvalidInput(f"YadeBackend.{what}: expected values of shape ({len(ids)}, 3), got {values.shape}")
        if len(ids) and (ids.min() < 0 or ids.max() >= self.n):
            raise InvalidInput(f"YadeBackend.{what}: sphere ids must be in 0..{self.n - 1}")
        return ids, values

    def set_external_forces(self, ids: np.ndarray, forces: np.ndarray) -> None:
        ids, forces = self._check_ids(ids, forces, "set_external_forces")
        self._activate()
        setp = self._y.O.forces.setPermF
        for i, f in zip(ids, forces):
            setp(int(i), tuple(f))

    def prescribe_displacements(self, ids: np.ndarray, displacements: np.ndarray) -> None:
        ids, d = self._check_ids(ids, displacements, "prescribe_displacements")
        self._activate()
        bodies = self._y.O.bodies
        for i in ids:
            st = bodies[int(i)].state
            if not set("xyz") <= set(st.blockedDOFs):
                st.blockedDOFs = "".join(sorted(set(st.blockedDOFs) | set("xyz"), key="xyzXYZ".index))
        target = self._ref[ids] + d
        keep = ~np.isin(self._slave_ids, ids)
        self._slave_ids = np.concatenate([self._slave_ids[keep], ids])
        self._slave_target = np.concatenate([self._slave_target[keep], target])

    # --- periodic cell ----------------------------------------------------------------------------------
    def _need_cell(self, what: str) -> None:
        if self.scene.cell is None:
            raise NotImplementedError(f"YadeBackend.{what}: this scene has no periodic cell (Scene.cell is None)")

    def set_vel_grad(self, vel_grad: np.ndarray) -> None:
        self._need_cell("set_vel_grad")
        L = np.asarray(vel_grad, float)
        if L.shape != (3, 3):
            raise InvalidInput(f"YadeBackend.set_vel_grad: expected a 3x3 matrix, got shape {L.shape}")
        self._activate()
        self._y.O.cell.velGrad = self._y.Matrix3(*L.ravel())

    def stress(self) -> np.ndarray:
        self._need_cell("stress")
        self._activate()
        return stress_to_voigt(np.array(self._y.utils.getStress()))

    def cell(self) -> np.ndarray:
        self._need_cell("cell")
        self._activate()
        return np.array(self._y.O.cell.hSize)
