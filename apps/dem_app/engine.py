"""BuiltinBackend: the numba DEM engine behind the backend-neutral interface."""
from __future__ import annotations

import ctypes
import ctypes.util
import time

import numba
import numpy as np

from mupif_lite.errors import InstabilityError, InvalidInput

from . import kernels as K
from .backend import Backend
from .bond_kernels import initial_bonds
from .diagnostics import unbalanced_ratio
from .scene import DOF_LETTERS, Scene, check_supported
from .parallel_step import PB_W, chunk_size, pair_layout
from .steploop import ST_THREAD, run_steps
from .ties import TieHost
from .thread_policy import ThreadGovernor, resolve_threads


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3      # glibc's mallopt parameters (malloc.h)
HEAP_MMAP_THRESHOLD = 32 << 20                     # the largest glibc accepts on 64-bit
HEAP_TRIM_THRESHOLD = 128 << 20
_heap_kept: bool | None = None


def keep_freed_heap() -> bool:
    """Ask glibc's malloc, once per process, to serve blocks up to 32 MB from its heap and to keep up to 128 MB
    freed at its top instead of handing it back to the kernel.

    Every neighbour-list rebuild allocates its pair arrays anew (about 7 MB at 10k spheres, 35 MB at 50k) and
    frees the old ones. With glibc's default (blocks over a moving threshold are mmap'ed, the heap's top is
    trimmed) the 10k bench scene touched 1718-2880 fresh pages per 300 steps (4 rebuilds; ``ru_minflt``), each
    fault ~4 µs in this VM (~8 ms of system time a run); kept, none: the same pages serve the next rebuild
    (README, "Memory of a rebuild"). Returns whether both settings took (False without glibc, e.g. musl or
    macOS, where nothing is changed)."""
    global _heap_kept
    if _heap_kept is None:
        _heap_kept = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _heap_kept = bool(libc.mallopt(M_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD)
                              and libc.mallopt(M_TRIM_THRESHOLD, HEAP_TRIM_THRESHOLD))
        except (OSError, AttributeError):
            pass
    return _heap_kept


def blocked_mask(letters: str) -> int:
    return sum(1 << DOF_LETTERS.index(c) for c in set(letters))


def spatial_order(pos: np.ndarray, cell_size: float) -> np.ndarray:
    """A Morton (Z-order) permutation of points on a grid of ``cell_size``: neighbours end up close in
    memory, so the contact loop hits the cache (YADE keeps the creation order)."""
    if len(pos) == 0:
        return np.zeros(0, np.int64)
    c = np.floor((pos - pos.min(0)) / cell_size).astype(np.int64)
    c = np.clip(c, 0, (1 << 20) - 1)
    code = np.zeros(len(pos), np.int64)
    for bit in range(20):
        for a in range(3):
            code |= ((c[:, a] >> bit) & 1) << (3 * bit + a)
    return np.argsort(code, kind="stable")


def pwave_time_step(radius: np.ndarray, density: np.ndarray, young: np.ndarray) -> float:
    """YADE's PWaveTimeStep: min over spheres of r * sqrt(density / young)."""
    if len(radius) == 0:
        return float("inf")
    return float(np.min(radius * np.sqrt(density / young)))


class BuiltinBackend(TieHost, Backend):
    name = "builtin"
    threads: int | None = None     # threads of the step (None: every available core); the CLI / app entry set it
    adaptive_threads = True        # let a ThreadGovernor drop to 1 thread while that is faster

    def __init__(self, scene: Scene):
        super().__init__(scene)
        keep_freed_heap()
        sp = scene.spheres
        n = len(sp)
        mats = scene.materials
        self.young = np.array([m.young for m in mats])
        self.pois = np.array([m.poisson for m in mats])
        self.tanphi = np.tan(np.array([m.friction_angle for m in mats]))
        self.density = np.array([m.density for m in mats])
        check_supported(scene, "builtin")
        # internal sphere k is the scene's sphere perm[k]; every array in/out is mapped at the API
        self.perm = spatial_order(sp.center, 2.0 * float(sp.radius.max()) if n else 1.0)
        self.inv = np.argsort(self.perm)
        self.mat = np.ascontiguousarray(sp.material[self.perm], np.int64)
        self.rad = sp.radius[self.perm].copy()
        self.pos = sp.center[self.perm].copy()
        self.vel = sp.velocity[self.perm].copy()
        self.angvel = sp.angular_velocity[self.perm].copy()
        rho = self.density[self.mat]
        self.mass = rho * 4.0 / 3.0 * np.pi * self.rad ** 3
        self.inv_mass = 1.0 / self.mass
        self.inv_inertia = 1.0 / (0.4 * self.mass * self.rad ** 2)
        self.blocked = np.array([blocked_mask(sp.blocked[e]) for e in self.perm], np.int64).reshape(n)
        self.force = np.zeros((n, 3))
        self.torque = np.zeros((n, 3))
        self.ext_force = np.zeros((n, 3))
        self.pos_ref = self.pos.copy()
        # pair lists start empty: the first step builds them
        self.pij = np.zeros((0, 3), np.int64)
        self.pf = np.zeros((0, K.PF_W))
        self.start = np.zeros(0, np.int64)
        self.pbuf = np.zeros((0, PB_W))
        self.idx = np.zeros(0, np.int64)
        self.jstart = np.zeros(0, np.int64)
        self.slot = np.zeros(0, np.int64)
        self.governor = ThreadGovernor(resolve_threads(self.threads), n, adaptive=self.adaptive_threads)
        self.speeds = np.zeros((max(1, numba.config.NUMBA_NUM_THREADS), 2))   # of the chunk share, per region (run_steps)
        self._speeds_for = 0
        self._setup_walls(scene)
        self._setup_facets(scene)
        periodic = scene.cell is not None
        self.h = np.array(scene.cell, float) if periodic else np.eye(3)
        self.h_ref = self.h.copy()
        self.h0 = self.h.copy()
        vg = scene.engines.vel_grad
        self.velgrad = np.zeros((3, 3)) if vg is None else np.array(vg, float).reshape(3, 3)
        if not periodic and np.any(self.velgrad != 0):
            raise InvalidInput("Engines.vel_grad: a velocity gradient needs a periodic Scene.cell")
        eng = scene.engines
        self.params = np.zeros(6)
        self.params[K.P_DAMP] = eng.damping
        self.params[K.P_GX:K.P_GZ + 1] = eng.gravity
        rmin = self.rad.min() if n else 1.0
        self.params[K.P_SKIN] = eng.verlet_skin * rmin
        self.flags = np.zeros(K.N_FLAGS, np.int64)
        self.flags[K.F_WALLS] = len(scene.walls) > 0
        self.flags[K.F_FACETS] = self.tris.shape[0] > 0
        self.flags[K.F_ROT] = bool(np.any((self.blocked & 56) != 56))
        self.flags[K.F_PERIODIC] = periodic
        self.flags[K.F_ENERGY] = bool(getattr(eng, "track_energy", False))
        self.flags[K.F_DAMP] = eng.damping != 0
        self.energy = np.zeros(4)
        self.status = np.zeros(4)
        self.stamps = np.zeros((0, ST_THREAD), np.int64)     # cycle stamps per step when rows > 0 (steploop)
        self.counters = np.zeros(3, np.int64)      # steps, neighbour-list rebuilds, bonds broken since
        self._setup_bonds(scene)
        self._setup_ties(auto_dt=eng.dt is None)
        self._time = 0.0
        self._slaves: tuple[np.ndarray, np.ndarray] | None = None
        self._node_target: np.ndarray | None = None
        self.set_dt(eng.dt if eng.dt is not None else eng.dt_safety * self.pwave_time_step())

    # --- setup ---------------------------------------------------------------------------------------
    def _setup_walls(self, scene: Scene) -> None:
        nw, n = len(scene.walls), len(self.rad)
        self.waxis = np.array([w.axis for w in scene.walls], np.int64)
        self.wpos = np.array([w.position for w in scene.walls], float)
        self.wsense = np.array([w.sense for w in scene.walls], np.int64)
        self.wkn = np.zeros((n, nw))
        self.wks = np.zeros((n, nw))
        self.wmu = np.zeros((n, nw))
        for w, wall in enumerate(scene.walls):
            ew, nuw, tw = self.young[wall.material], self.pois[wall.material], self.tanphi[wall.material]
            es, nus = self.young[self.mat], self.pois[self.mat]
            # YADE's wall ScGeom takes the sphere radius for both sides
            self.wkn[:, w] = 2 * ew * self.rad * es * self.rad / (ew * self.rad + es * self.rad)
            a, b = ew * self.rad * nuw, es * self.rad * nus
            with np.errstate(invalid="ignore", divide="ignore"):
                self.wks[:, w] = np.where(a + b > 0, 2 * a * b / np.where(a + b > 0, a + b, 1), 0.0)
            self.wmu[:, w] = np.minimum(tw, self.tanphi[self.mat])
        self.wfs = np.zeros((n, nw, 4))
        self.wcand = np.zeros((0, 2), np.int64)
        self.wstart = np.zeros(n + 1, np.int64)
        self.won = np.zeros((n, nw), np.int64)

    def _setup_bonds(self, scene: Scene) -> None:
        """CohFrictMat bonds between the spheres touching now (YADE setCohesionNow at the first step)."""
        n = len(self.rad)
        mats = scene.materials
        bonding = np.array([m.type == "CohFrictMat" and m.bond_at_start for m in mats])
        self.bij = np.zeros((0, 3), np.int64)
        self.bf = np.zeros((0, K.BF_W))
        self.bstart = np.zeros(n + 1, np.int64)
        if n == 0 or not bonding.any():
            return
        if self.flags[K.F_PERIODIC]:
            raise InvalidInput("builtin backend: CohFrictMat bonds (bond_at_start) in a periodic Scene.cell are not "
                               "implemented; use FrictMat or bond_at_start=False")
        tiny = 1e-9 * float(self.rad.min())       # candidates a hair beyond touching; initial_bonds tests <=
        pij, pf, _ = K.build_sphere_pairs(self.pos, self.rad, self.young, self.pois, self.tanphi, self.mat, tiny, self.h,
                                          False, self.pij, self.pf, self.start, self.bij, self.bf, self.bstart)
        self.bij, self.bf, self.bstart = initial_bonds(
            pij, pf, self.pos, self.rad, self.mat, bonding, np.array([m.normal_cohesion for m in mats], float),
            np.array([m.shear_cohesion for m in mats], float))

    def bond_count(self) -> int:
        """Intact cohesive bonds now."""
        return int(np.count_nonzero(self.bij[:, 2] == K.BOND_ON))

    def _sphere_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, pf-layout rows) of the real sphere-sphere contacts: touching pairs and live bonds."""
        on = self.pij[:, 2] != 0
        if not self.bij.shape[0]:
            return self.pij[on, 0], self.pij[on, 1], self.pf[on]
        b = self.bij[:, 2] != K.BOND_GONE
        return (np.concatenate([self.pij[on, 0], self.bij[b, 0]]), np.concatenate([self.pij[on, 1], self.bij[b, 1]]),
                np.concatenate([self.pf[on], self.bf[b, :K.PF_W]]))

    def _setup_facets(self, scene: Scene) -> None:
        fc = scene.facets
        if fc is None or len(fc) == 0:
            self.nodes = np.zeros((0, 3))
            self.node_vel = np.zeros((0, 3))
            self.tris = np.zeros((0, 3), np.int64)
            self.fmat = 0
        else:
            self.nodes = fc.nodes.copy()
            self.node_vel = fc.node_velocity.copy()
            self.tris = fc.triangles.copy()
            self.fmat = int(fc.material)
            if not 0 <= self.fmat < len(self.young):
                raise InvalidInput(f"Facets.material: {self.fmat} is not in 0..{len(self.young) - 1}")
        self.nodes_ref = self.nodes.copy()
        self.fij = np.zeros((0, 3), np.int64)
        self.ff = np.zeros((0, K.FF_W))
        k = self.tris.shape[0]
        self.facet_f = np.zeros((k, 3))
        self.facet_m = np.zeros((k, 3))
        self.node_f = np.zeros_like(self.nodes)

    # --- time ----------------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return float(self.params[K.P_DT])

    def set_dt(self, dt: float) -> None:
        self.params[K.P_DT] = self.checked_dt(dt)

    def set_damping(self, damping: float) -> None:
        """Cundall damping coefficient from now on (YADE NewtonIntegrator.damping)."""
        if not 0 <= damping < 1:
            raise InvalidInput(f"damping: must be in [0, 1), got {damping}")
        self.params[K.P_DAMP] = damping
        self.flags[K.F_DAMP] = damping != 0

    def track_energy(self, on: bool = True) -> None:
        """Accumulate kinetic energy at the step and the friction / damping dissipation from now on."""
        self.flags[K.F_ENERGY] = bool(on)

    @property
    def time(self) -> float:
        return self._time

    @property
    def iteration(self) -> int:
        return int(self.counters[0])

    def pwave_time_step(self) -> float:
        return pwave_time_step(self.rad, self.density[self.mat], self.young[self.mat])

    def stiffness_time_step(self) -> float:
        """min over bodies of sqrt(m / K) with K the summed contact stiffness along each axis
        (YADE's GlobalStiffnessTimeStepper), rotations included; inf without contacts."""
        n = len(self.rad)
        kt = np.zeros((n, 3))
        kr = np.zeros((n, 3))
        i, j, rows = self._sphere_rows()
        if len(i):
            nrm = rows[:, 3:6]
            kn, ks = rows[:, 6:7], rows[:, 7:8]
            kk = kn * nrm ** 2 + ks * (1 - nrm ** 2)
            np.add.at(kt, i, kk)
            np.add.at(kt, j, kk)
            np.add.at(kr, i, ks * (1 - nrm ** 2) * self.rad[i, None] ** 2)
            np.add.at(kr, j, ks * (1 - nrm ** 2) * self.rad[j, None] ** 2)
        won = self.won != 0
        if won.any():
            ii, ww = np.nonzero(won)
            e = np.zeros((len(ii), 3))
            e[np.arange(len(ii)), self.waxis[ww]] = 1.0
            kk = self.wkn[ii, ww, None] * e + self.wks[ii, ww, None] * (1 - e)
            np.add.at(kt, ii, kk)
            np.add.at(kr, ii, self.wks[ii, ww, None] * (1 - e) * self.rad[ii, None] ** 2)
        kt += self.tie_stiffness_per_axis()
        with np.errstate(divide="ignore"):
            dt_t = np.sqrt(self.mass[:, None] / kt)
            dt_r = np.sqrt((1.0 / self.inv_inertia)[:, None] / kr)
        free = (self.blocked & 7) != 7
        vals = [float(dt_t[free].min()) if free.any() else np.inf]
        free_rot = (self.blocked & 56) != 56
        if self.flags[K.F_ROT] and free_rot.any():
            vals.append(float(dt_r[free_rot].min()))
        return min(vals)

    def critical_time_step(self) -> float:
        return min(self.pwave_time_step(), self.stiffness_time_step())

    def step(self, n: int = 1) -> None:
        n = int(n)
        if n <= 0:
            return
        dt = self.dt
        if self._slaves is not None:
            ids, target = self._slaves
            self.vel[ids] = (target - self.pos[ids]) / (n * dt)
        keep_vel = None
        if self._node_target is not None:
            keep_vel = self.node_vel.copy()
            self.node_vel[:] = (self._node_target - self.nodes) / (n * dt)
        steps0 = int(self.counters[0])
        self.status[:] = 0
        self._use_chunks()
        left = n
        while left > 0 and self.status[0] == K.OK:
            threads, k = self.governor.next_piece(left)
            rebuilds = int(self.counters[1])
            t0 = time.perf_counter()
            self._run(k, threads)
            self.governor.record(threads, k, time.perf_counter() - t0, int(self.counters[1]) - rebuilds)
            left -= k
        self._time += (int(self.counters[0]) - steps0) * dt
        if self.status[0] != K.OK:
            self._raise_instability()
        if self._slaves is not None:
            ids, target = self._slaves
            self.pos[ids] = target
            self.vel[ids] = 0.0
        if self._node_target is not None:
            self.nodes[:] = self._node_target
            self.node_vel[:] = keep_vel
            self._node_target = None

    def _use_chunks(self) -> None:
        """One chunk when configured for one thread (today's single loop, the fastest there), else chunks of
        ``chunk_size`` (parallel_step.py): results are bit-identical for any number of threads running a
        chunked engine (so the governor may fall back to 1 thread), and agree with the one-chunk engine to
        round-off."""
        n = len(self.rad)
        cs = chunk_size(n) if self.governor.threads > 1 else max(1, n)
        if self.flags[K.F_CHUNK] != cs:
            self.flags[K.F_CHUNK] = cs
            self._layout()

    def _layout(self) -> None:
        # derives from the pair / candidate lists; pbuf must be zero off contact (parallel_step.py)
        n = len(self.rad)
        self.jstart, self.slot, self.pbuf, self.idx = pair_layout(self.pij, n, max(1, int(self.flags[K.F_CHUNK])))
        self.wstart = np.searchsorted(self.wcand[:, 0], np.arange(n + 1)).astype(np.int64)

    def _run(self, nsteps: int, threads: int) -> None:
        if threads != self._speeds_for:
            # the share's thread speeds go on across calls on one count (run pieces of 0.1-0.25 s), not across a
            # change of count: a figure from before a fall-back to one thread may be seconds old
            self.speeds[:] = 0.0
            self._speeds_for = threads
        numba.set_num_threads(threads)
        self.flags[K.F_THREADS] = threads
        (self.pij, self.pf, self.start, self.pbuf, self.idx, self.jstart, self.slot, self.wcand, self.wstart,
         self.fij, self.ff, self.bij, self.bf, self.bstart) = run_steps(
            nsteps, self.pos, self.vel, self.angvel, self.force, self.torque, self.ext_force, self.mass,
            self.inv_mass, self.inv_inertia, self.rad, self.blocked, self.mat, self.young, self.pois, self.tanphi,
            self.params, self.flags, self.h, self.velgrad, self.energy, self.pos_ref, self.h_ref, self.pij, self.pf,
            self.start, self.pbuf, self.idx, self.jstart, self.slot, self.wcand, self.wstart, self.waxis, self.wpos,
            self.wsense, self.wkn, self.wks, self.wmu, self.wfs, self.won, self.nodes, self.node_vel, self.nodes_ref,
            self.tris, self.fmat, self.fij, self.ff, self.facet_f, self.facet_m, self.node_f, self.bij, self.bf,
            self.bstart, self.status, self.counters, self.tie_k, self.tie_target, self.stamps, self.speeds)

    def _raise_instability(self) -> None:
        code, stp, body, value = int(self.status[0]), int(self.status[1]), int(self.status[2]), self.status[3]
        rad = self.rad[body]
        body = int(self.perm[body])
        if code == K.COINCIDENT:
            cause = f"spheres {body} and {int(self.perm[int(value)])} have coincident centres (contact normal undefined, NaN)"
        elif code == K.NONFINITE:
            cause = f"non-finite force or torque ({value}) on sphere {body}"
        else:
            cause = (f"velocity blow-up: sphere {body} moves {value * self.dt:.3g} m per step (> half its radius "
                     f"{rad:.3g} m); dt {self.dt:.3g} s vs critical {self.critical_time_step():.3g} s")
        raise InstabilityError(f"builtin DEM stopped at step {stp}: {cause}")

    # --- state out -----------------------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.pos[self.inv]

    def velocities(self) -> np.ndarray:
        v = self.vel + self.pos @ self.velgrad.T if self.flags[K.F_PERIODIC] else self.vel
        return v[self.inv]

    def angular_velocities(self) -> np.ndarray:
        return self.angvel[self.inv]

    def forces(self) -> np.ndarray:
        return (self.force + self.ext_force)[self.inv]

    def radii(self) -> np.ndarray:
        return self.rad[self.inv]

    def facet_forces(self) -> np.ndarray:
        return self.facet_f.copy()

    def facet_moments(self) -> np.ndarray:
        return self.facet_m.copy()

    def facet_node_positions(self) -> np.ndarray:
        return self.nodes.copy()

    def facet_node_velocities(self) -> np.ndarray:
        return self.node_vel.copy()

    def facet_node_forces(self) -> np.ndarray:
        return self.node_f.copy()

    def energies(self) -> dict[str, float]:
        _, _, rows = self._sphere_rows()
        fn, fs, ks = rows[:, 12], rows[:, 0:3], rows[:, 7]
        kn = rows[:, 6]     # a bond weighted 0 has kN = 0 and no force
        ec = 0.5 * np.sum(np.where(kn > 0, fn ** 2 / np.where(kn > 0, kn, 1), 0)) + 0.5 * np.sum(np.where(ks > 0, (fs ** 2).sum(1) / np.where(ks > 0, ks, 1), 0))
        w = self.won != 0
        if w.any():
            fnw, fsw, ksw = self.wfs[w][:, 3], self.wfs[w][:, :3], self.wks[w]
            ec += 0.5 * np.sum(fnw ** 2 / self.wkn[w]) + 0.5 * np.sum(np.where(ksw > 0, (fsw ** 2).sum(1) / np.where(ksw > 0, ksw, 1), 0))
        f = self.fij[:, 2] != 0
        if f.any():
            ksf = self.ff[f, 7]
            ec += 0.5 * np.sum(self.ff[f, 9] ** 2 / self.ff[f, 6]) + 0.5 * np.sum(
                np.where(ksf > 0, (self.ff[f, 0:3] ** 2).sum(1) / np.where(ksf > 0, ksf, 1), 0))
        if self.flags[K.F_ENERGY] and self.iteration > 0:
            ek = float(self.energy[K.E_KIN])      # at the step (mean of the two half-step velocities)
        else:
            ek = 0.5 * float(np.sum(self.mass[:, None] * self.vel ** 2)
                             + np.sum(self.angvel ** 2 / self.inv_inertia[:, None]))
        return {"kinetic": ek, "contact": float(ec), "tie": self.tie_energy(),
                "dissipated": float(self.energy[K.E_FRICTION] + self.energy[K.E_DAMPING]),
                "friction": float(self.energy[K.E_FRICTION]), "damping": float(self.energy[K.E_DAMPING])}

    def contact_counts(self) -> dict[str, int]:
        return {"sphere_sphere": int(np.count_nonzero(self.pij[:, 2]) + np.count_nonzero(self.bij[:, 2])),
                "sphere_wall": int(np.count_nonzero(self.won)),
                "sphere_facet": int(np.count_nonzero(self.fij[:, 2]))}

    def contacts(self) -> dict[str, np.ndarray]:
        i, j, rows = self._sphere_rows()
        branch = self.pos[j] - self.pos[i] + rows[:, 9:12] @ self.h.T
        nrm = rows[:, 3:6]
        # force on sphere 2 (j): Fn n + Fs
        f2 = rows[:, 12:13] * nrm + rows[:, 0:3]
        return {"id1": self.perm[i], "id2": self.perm[j], "branch": branch, "normal": nrm, "kn": rows[:, 6].copy(),
                "ks": rows[:, 7].copy(), "force": f2, "shift": rows[:, 9:12].copy()}

    def contact_forces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(id1, id2, force on id2) of :meth:`contacts`, computed as there (the same products and sums of the same
        numbers, so the same bits), without the other columns: only the force columns of the pair and bond rows are
        read, and rows are selected only when some are not contacts (every row of a bonded lattice is one)."""
        ii, jj, ff = [], [], []
        for ij, rows, live in ((self.pij, self.pf, self.pij[:, 2] != 0), (self.bij, self.bf, self.bij[:, 2] != K.BOND_GONE)):
            if not live.all():
                ij, rows = ij[live], rows[live]
            ii.append(ij[:, 0])
            jj.append(ij[:, 1])
            ff.append(rows[:, 12:13] * rows[:, 3:6] + rows[:, 0:3])
        return self.perm[np.concatenate(ii)], self.perm[np.concatenate(jj)], np.concatenate(ff)

    def unbalanced_force(self) -> float:
        return float(unbalanced_ratio(self.force, self.ext_force, self.mass, self.params[K.P_GX:K.P_GZ + 1],
                                      self.blocked, self.pij, self.pf, self.bij, self.bf, K.BOND_GONE, self.won,
                                      self.wfs, self.fij, self.ff))

    # --- state in ------------------------------------------------------------------------------------
    def set_facet_nodes(self, positions: np.ndarray | None = None, velocities: np.ndarray | None = None) -> None:
        m = len(self.nodes)
        if velocities is not None:
            self.node_vel[:] = np.asarray(velocities, float).reshape(m, 3)
        if positions is not None:
            self._node_target = np.array(positions, float).reshape(m, 3)

    def set_external_forces(self, ids: np.ndarray, forces: np.ndarray) -> None:
        ids = self._check_ids(ids, "set_external_forces")
        self.ext_force[self.inv[ids]] = np.asarray(forces, float).reshape(len(ids), 3)

    def prescribe_displacements(self, ids: np.ndarray, displacements: np.ndarray) -> None:
        ids = self._check_ids(ids, "prescribe_displacements")
        target = self.scene.spheres.center[ids] + np.asarray(displacements, float).reshape(len(ids), 3)
        ids = self.inv[ids]
        self.blocked[ids] |= 7
        if self._slaves is not None and np.array_equal(self._slaves[0], ids):
            self._slaves = (self._slaves[0], target)    # the same slaves again (a coupling iteration)
            return
        if self._slaves is not None:
            old_ids, old_t = self._slaves
            keep = ~np.isin(old_ids, ids)
            ids, target = np.concatenate([old_ids[keep], ids]), np.concatenate([old_t[keep], target])
        self._slaves = (ids, target)

    def place_slaves(self, ids: np.ndarray, displacements: np.ndarray) -> None:
        """Slaves put at ref + displacement NOW (the next step's forces see them there) and held there."""
        self.prescribe_displacements(ids, displacements)
        slave_ids, target = self._slaves
        self.pos[slave_ids] = target
        self.vel[slave_ids] = 0.0

    def _check_ids(self, ids: np.ndarray, where: str) -> np.ndarray:
        ids = np.asarray(ids, np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= len(self.rad)):
            raise InvalidInput(f"{where}: sphere ids must be in 0..{len(self.rad) - 1}")
        return ids

    # --- periodic cell -------------------------------------------------------------------------------
    def _need_cell(self, what: str) -> None:
        if not self.flags[K.F_PERIODIC]:
            raise NotImplementedError(f"{self.name}.{what}: this scene has no periodic cell")

    def set_vel_grad(self, vel_grad: np.ndarray) -> None:
        self._need_cell("set_vel_grad")
        self.velgrad[:] = np.asarray(vel_grad, float).reshape(3, 3)

    def cell(self) -> np.ndarray:
        self._need_cell("cell")
        return self.h.copy()

    def stress(self) -> np.ndarray:
        self._need_cell("stress")
        from .periodic import love_weber_stress
        return love_weber_stress(self.contacts(), float(np.linalg.det(self.h)))

    # the dynamic state: arrays whose shape the scene fixes, then those that grow (pair lists, contact
    # history), then the rest; snapshot() is the in-memory rollback copy and the checkpointed state alike
    _FIXED = ("pos", "vel", "angvel", "force", "torque", "ext_force", "blocked", "pos_ref", "wfs", "won", "nodes",
              "node_vel", "nodes_ref", "facet_f", "facet_m", "node_f", "h", "h_ref", "velgrad", "energy", "counters", "params",
              "flags")
    _GROWING = ("pij", "pf", "start", "wcand", "fij", "ff", "bij", "bf", "bstart")

    def snapshot(self) -> dict:
        """A copy of the dynamic state as a plain tree of arrays and scalars (internal sphere order)."""
        snap: dict = {k: getattr(self, k).copy() for k in (*self._FIXED, *self._GROWING)}
        snap["_time"] = self._time
        snap["slaves"] = None if self._slaves is None else [a.copy() for a in self._slaves]
        snap["node_target"] = None if self._node_target is None else self._node_target.copy()
        snap.update(self._arlequin_state())
        return snap

    def restore(self, snap: dict) -> None:
        """Back to ``snap`` (from :meth:`snapshot` of this scene, in this process or another): bit for bit."""
        missing = [k for k in (*self._FIXED, *self._GROWING, "_time", "slaves", "node_target") if k not in snap]
        if missing:
            raise InvalidInput(f"builtin DEM restore: the state lacks {missing}")
        wrong = [f"{k} {np.shape(snap[k])} (this scene: {getattr(self, k).shape})" for k in self._FIXED
                 if np.shape(snap[k]) != getattr(self, k).shape]
        if wrong:
            raise InvalidInput(f"builtin DEM restore: the state is not of this scene: {', '.join(wrong)}")
        self._check_arlequin_state(snap)
        for k in self._FIXED:
            getattr(self, k)[...] = snap[k]
        self._restore_arlequin(snap)
        for k in self._GROWING:
            setattr(self, k, np.array(snap[k], dtype=getattr(self, k).dtype))
        self._time = float(snap["_time"])
        self._slaves = None if snap["slaves"] is None else tuple(np.array(a) for a in snap["slaves"])
        self._node_target = None if snap["node_target"] is None else np.array(snap["node_target"], float)
        self._layout()
