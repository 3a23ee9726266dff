"""Packing generators: a loose random cloud (YADE makeCloud), regular lattices, dense packings by
gravity deposition and periodic packings compressed to a target pressure or porosity."""
from __future__ import annotations

import math

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit

from mupif_lite.errors import InvalidInput

from .scene import Engines, Material, Scene, Spheres, Wall


@njit(cache=True)
def _cloud(lo, hi, radii, seed, max_attempts, periodic):
    """Place spheres one by one at random non-overlapping positions (a hash grid of cell 2 r_max)."""
    np.random.seed(seed)
    n = radii.shape[0]
    rmax = radii.max()
    cw = 2.0 * rmax
    ext = hi - lo
    nc = np.empty(3, np.int64)
    for a in range(3):
        nc[a] = max(1, int(ext[a] / cw))
    cell_w = ext / nc
    ncell = nc[0] * nc[1] * nc[2]
    head = -np.ones(ncell, np.int64)
    nxt = -np.ones(n, np.int64)
    pos = np.zeros((n, 3))
    placed = 0
    c = np.empty(3, np.int64)
    p = np.empty(3)
    for s in range(n):
        r = radii[s]
        ok = False
        for _ in range(max_attempts):
            for a in range(3):
                if periodic:
                    p[a] = lo[a] + np.random.random() * ext[a]
                else:
                    p[a] = lo[a] + r + np.random.random() * (ext[a] - 2 * r)
                c[a] = min(int((p[a] - lo[a]) / cell_w[a]), nc[a] - 1)
            ok = True
            for ox in range(-1, 2):
                for oy in range(-1, 2):
                    for oz in range(-1, 2):
                        x, y, z = c[0] + ox, c[1] + oy, c[2] + oz
                        if periodic:
                            x %= nc[0]
                            y %= nc[1]
                            z %= nc[2]
                        elif x < 0 or y < 0 or z < 0 or x >= nc[0] or y >= nc[1] or z >= nc[2]:
                            continue
                        q = head[(x * nc[1] + y) * nc[2] + z]
                        while q >= 0 and ok:
                            d2 = 0.0
                            for a in range(3):
                                d = pos[q, a] - p[a]
                                if periodic:
                                    d -= ext[a] * np.floor(d / ext[a] + 0.5)
                                d2 += d * d
                            if d2 < (r + radii[q]) ** 2:
                                ok = False
                            q = nxt[q]
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                break
        if not ok:
            return pos[:placed], placed
        pos[s] = p
        k = (c[0] * nc[1] + c[1]) * nc[2] + c[2]
        nxt[s] = head[k]
        head[k] = s
        placed += 1
    return pos, placed


def make_cloud(lo, hi, r_mean: float, r_rel_fuzz: float, num: int, seed: int = 1, periodic: bool = False,
               max_attempts: int = 1000) -> Spheres:
    """Non-overlapping random spheres with radii uniform in r_mean*(1 -+ fuzz) (YADE makeCloud's psd).

    Raises InvalidInput when ``num`` spheres do not fit after ``max_attempts`` tries each."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if not (hi > lo).all() or r_mean <= 0 or not 0 <= r_rel_fuzz < 1 or num < 0:
        raise InvalidInput("make_cloud: need hi > lo, r_mean > 0, 0 <= r_rel_fuzz < 1, num >= 0")
    rng = np.random.default_rng(seed)
    radii = r_mean * (1 + r_rel_fuzz * (2 * rng.random(num) - 1))
    radii = np.sort(radii)[::-1].copy()      # big first: fewer failed attempts
    pos, placed = _cloud(lo, hi, radii, seed, max_attempts, periodic)
    if placed < num:
        raise InvalidInput(f"make_cloud: only {placed} of {num} spheres fit in the box (solid fraction too high)")
    order = rng.permutation(num)              # body ids in random spatial order, as YADE's
    return Spheres(pos[order], radii[order])


def mean_sphere_volume(r_mean: float, fuzz: float) -> float:
    """Mean volume of spheres with radii uniform in r_mean*(1 -+ fuzz) (fuzz 0: one size)."""
    if fuzz == 0:
        return 4 * math.pi / 3 * r_mean ** 3
    a, b = r_mean * (1 - fuzz), r_mean * (1 + fuzz)
    return 4 * math.pi / 3 * (b ** 4 - a ** 4) / (4 * (b - a))


def simple_cubic(n_per_side: int, radius: float, gap: float = 0.0) -> tuple[Spheres, np.ndarray]:
    """n^3 spheres on a simple cubic lattice of spacing d = 2 r + gap, and the periodic cell (3, 3)."""
    d = 2 * radius + gap
    idx = np.arange(n_per_side)
    grid = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    centers = (grid + 0.5) * d
    return Spheres(centers, np.full(len(centers), radius)), np.eye(3) * d * n_per_side


def deposition_scene(n: int, seed: int = 1, r_mean: float = 0.01, fuzz: float = 0.2, height: float = 0.3,
                     solid_fraction: float = 0.30, material: Material | None = None,
                     damping: float = 0.4, dt_safety: float = 0.5) -> tuple[Scene, float]:
    """The YADE anchor's gravity deposition (bench_deposit.py): cloud in [0,L]^2 x [0,H], 5 walls."""
    vmean = mean_sphere_volume(r_mean, fuzz)
    side = math.sqrt(n * vmean / (solid_fraction * height))
    mat = material or Material(young=1e7, poisson=0.3, density=2600, friction_angle=math.radians(30))
    spheres = make_cloud((0, 0, 0), (side, side, height), r_mean, fuzz, n, seed=seed)
    walls = [Wall(0, 0.0), Wall(0, side), Wall(1, 0.0), Wall(1, side), Wall(2, 0.0)]
    eng = Engines(gravity=(0.0, 0.0, -9.81), damping=damping, dt=None, dt_safety=dt_safety, verlet_skin=0.5)
    return Scene(materials=[mat], spheres=spheres, walls=walls, engines=eng), side


def periodic_packing(n: int, r_mean: float, fuzz: float, material: Material, pressure: float | None = None,
                     porosity: float | None = None, seed: int = 1, start_fraction: float = 0.3,
                     tol: float = 1e-3, damping: float = 0.4, max_steps: int = 200_000):
    """A periodic cubic RVE compressed isotropically (servo on the cell's velocity gradient) to a target
    ``pressure`` [Pa] or ``porosity``, then relaxed to unbalanced force < ``tol``. Returns the backend."""
    from .engine import BuiltinBackend
    from .periodic import compress_isotropic
    if (pressure is None) == (porosity is None):
        raise InvalidInput("periodic_packing: give exactly one of pressure, porosity")
    vmean = mean_sphere_volume(r_mean, fuzz)
    side = (n * vmean / start_fraction) ** (1 / 3)
    sp = make_cloud((0, 0, 0), (side, side, side), r_mean, fuzz, n, seed=seed, periodic=True)
    scene = Scene(materials=[material], spheres=sp, cell=np.eye(3) * side,
                  engines=Engines(damping=damping, dt_safety=0.5))
    backend = BuiltinBackend(scene)
    compress_isotropic(backend, pressure=pressure, porosity=porosity, tol=tol, max_steps=max_steps)
    return backend


def gravity_deposition(n: int, seed: int = 1, tol: float = 0.05, max_steps: int = 200_000, chunk: int = 1000,
                       **scene_options) -> tuple[Spheres, float]:
    """A dense packing by gravity deposition of the anchor's cloud in its wall box, stepped until the
    unbalanced force is below ``tol`` and the spheres are at rest. Returns (spheres at rest, box side)."""
    from .engine import BuiltinBackend
    scene, side = deposition_scene(n, seed=seed, **scene_options)
    backend = BuiltinBackend(scene)
    steps = 0
    while steps < max_steps:
        backend.step(chunk)
        steps += chunk
        if backend.unbalanced_force() < tol:
            return Spheres(backend.positions(), backend.radii()), side
    raise InvalidInput(f"gravity_deposition: unbalanced force {backend.unbalanced_force():.3g} still above "
                       f"{tol} after {max_steps} steps")
