"""The soil–tire scene of the seed paper (§4.1, codes 1 and 5): its ingredients as plain functions.

No apps are started here except by :func:`soil_packing`, which builds its packing through the DEM app's
Application API (in-process); everything else is numpy and :mod:`mupif_lite` objects.

The scene
- Tire (code 1): linear elastic (IsoLE E = 100 GPa, nu = 0.4), a disc of radius 0.3 and width 0.2 around
  the z axis (z in [-0.1, 0.1]), centred at the origin, meshed with tet4 (:func:`tire_mesh`).
  Its hub is pushed 0.01 in -y into the soil and back, piecewise linearly 0 -> 0.01 -> 0 over 1000 steps
  (code 1's ``PiecewiseLinFunction 2 ... t 0 500 1000 f(t) 0 0.01 0``; :func:`hub_history`). Code 1
  prescribes the displacement on the nodes of the axis; here the hub is the disc of radius 0.05
  (``HUB_RADIUS``) whose nodes move rigidly: a real tire is driven through a rim, and prescribing a line of
  nodes makes a line load, whose stress is singular and grows without bound as the mesh is refined.
  (Code 1's ``BoundaryCondition 2 ... prescribedvalue 1.0`` reads as +y as printed; the soil is below
  the tire, so the push is in -y as issue 8 says.)
  Mesher: meshgen (a structured O-grid split into tets), not gmsh: ldd finds every library of the
  libgmsh in gmsh 4.15.2's wheel here (not tried further), but it is a 90 MB dependency for a disc that
  an O-grid meshes with an exact hub circle, a conforming Kuhn split and a refinement placed where the
  contact stress is wanted.
- Soil (code 5): spheres r = 5 mm filling the box (-0.15, -0.4, -0.15)-(0.15, -0.3, 0.15) densely
  (:func:`soil_packing`); the particles within 3 r of the box sides and bottom are blocked
  (:func:`blocked_particles`).
- DEM material. Code 5 used YADE's CpmMat (concrete) through ``fakemupif.defaultMat``; a cohesionless
  soil is FrictMat (``SOIL_MATERIAL``):
  * young = 1e8 Pa: the contact modulus (kN = E r = 5e5 N/m at r = 5 mm), far below quartz's 70 GPa as
    usual in DEM: contact stresses under the tire are ~1e4-1e5 Pa, so the overlaps stay below ~1 % of r
    (force ~ sigma (2r)^2 = 10 N on kN = 5e5 N/m: 2e-5 m) while the critical step, r sqrt(rho/E) =
    2.6e-5 s, is 16x larger than with 25 GPa;
  * poisson (YADE's ks/kn) = 0.3, the common choice for granular soils (0.2-0.5);
  * friction_angle = 30 deg inter-particle (sand grains 26-35 deg);
  * density = 2650 kg/m3 (quartz): with porosity 0.38 the bulk density is ~1640 kg/m3, a sand's.
  Gravity ``GRAVITY`` = 9.81 m/s2 in -y (code 5 had no gravity engine): the packing is made and at rest
  under its own weight, which gives the cohesionless soil its confinement before the tire arrives.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput
from mupif_lite.io import load_checkpoint, save_checkpoint
from mupif_lite.mesh import Mesh
from mupif_lite.meshgen import hex_to_tet4
from mupif_lite.timestep import TimeStep

# --- tire (code 1) ---------------------------------------------------------------------------------
TIRE_YOUNG = 100e9                   # Pa, IsoLE of code 1
TIRE_POISSON = 0.4
TIRE_RADIUS = 0.3                    # m, disc around the z axis, centred at the origin
TIRE_WIDTH = 0.2                     # m, z in [-0.1, 0.1]
HUB_RADIUS = 0.05                    # m, nodes within it move rigidly with the hub
HUB_DIRECTION = (0.0, -1.0, 0.0)     # into the soil
HUB_PEAK = 0.01                      # m
HUB_STEPS = 1000
ELEMENT_SIZE = 0.04                  # m, default tire element size away from the contact
QUICK_ELEMENT_SIZE = 0.08
CONTACT_HALF_ANGLE = 0.35            # rad about -y where the rim is refined (the contact at 0.01 push: 0.26)
CONTACT_RAMP = 0.2                   # rad over which the rim size grows from contact_size to element_size
RADIAL_GROWTH = 1.25                 # ratio of neighbouring radial layers away from the rim
TRANSITION_LAYERS = 2                # inside the hub: from the core square to the hub circle

# --- soil (code 5) ---------------------------------------------------------------------------------
SOIL_LO = (-0.15, -0.4, -0.15)
SOIL_HI = (0.15, -0.3, 0.15)
SPHERE_RADIUS = 0.005
QUICK_SPHERE_RADIUS = 0.009
BLOCKED_WIDTH_FACTOR = 3.0           # code 5: bcw = 3 * rad
GRAVITY = (0.0, -9.81, 0.0)
SOIL_MATERIAL = {"type": "FrictMat", "young": 1e8, "poisson": 0.3, "friction_angle": math.radians(30.0),
                 "density": 2650.0}
SOIL_DAMPING = 0.4                   # Cundall non-viscous damping of the soil scene (YADE's usual 0.4)
REL_FUZZ = 0.1                       # radii uniform in r (1 -+ fuzz)
REST_TOL = 0.01                      # unbalanced-force ratio of the packing at rest
REST_SPEED = 1e-3                    # m/s, mean particle speed of the packing at rest

# --- how the packing is made (part of the cache key) -----------------------------------------------
# Stage 1 deposits a loose cloud frictionless under DEPOSIT_G: frictionless spheres pack near random
# close packing, and 30 g settles the pile 5x faster than 1 g while the static overlaps stay below
# ~0.2 % of r (2 rho g_dep H / E). Then, still frictionless but at 1 g, the pile is trimmed to the
# spheres below the box top and relaxed (to TRIM_TOL) so that the energy released by the drop from 30 g
# (it lifted top spheres by up to 0.3 mm) and the spheres uncovered by the trim settle into pockets;
# trim and relax again until none is above the top. Stage 2 gives the spheres their friction, blocks
# the band of :func:`blocked_particles`, removes the walls and relaxes with REST_DAMPING until the
# unbalanced-force ratio is below REST_TOL and the mean speed below REST_SPEED (a few surface spheres,
# perched on others, without rolling resistance, may still roll slowly: see the tests).
DEPOSIT_G = 294.3
DEPOSIT_FRICTION = 0.0
DEPOSIT_DAMPING = 0.5
DEPOSIT_TOL = 0.1
TRIM_TOL = 0.2                       # frictionless at 1 g after trimming (0.1: 3x the time, 1/3 of the movers)
REST_DAMPING = 0.8
DEPOSIT_FILL_FRACTION = 0.64         # solid fraction used to count the spheres (the densest one expected)
DEPOSIT_MARGIN = 3.0                 # fill this many radii above the box top, trimmed afterwards
CLOUD_PITCH = 2.1                    # lattice pitch of the initial cloud, in largest radii
CLOUD_SPEED = 0.5                    # m/s, spread of the cloud's random initial velocities
CHUNK_STEPS = 500
MAX_STEPS = 400_000
MAX_TRIMS = 6
PACKING_VERSION = 3                  # bump when the procedure changes: old cache files are then not reused


# --- tire mesh -------------------------------------------------------------------------------------
def _uniform(start: float, stop: float, n: int) -> np.ndarray:
    return start + (stop - start) * np.arange(n) / n


def _rim_angles(radius: float, element_size: float, contact_size: float,
                half_angle: float) -> tuple[np.ndarray, int, int]:
    """Node angles on the rim, counter-clockwise from -3pi/4, in four quarters (bottom, right, top, left)
    of n_bt, n_side, n_bt, n_side intervals (the core grid needs equal counts on opposite sides). The
    bottom quarter is graded: arc length ``contact_size`` within ``half_angle`` of -pi/2."""
    s = np.linspace(-0.75 * np.pi, -0.25 * np.pi, 4001)
    off = np.abs(s + 0.5 * np.pi)
    ramp = np.clip((off - half_angle) / CONTACT_RAMP, 0.0, 1.0)
    density = radius / (contact_size + (element_size - contact_size) * ramp)   # intervals per radian
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(s))])
    n_bt = max(2, math.ceil(cum[-1]))
    bottom = np.interp(np.arange(n_bt) * cum[-1] / n_bt, cum, s)
    n_side = max(2, math.ceil(radius * 0.5 * np.pi / element_size))
    theta = np.concatenate([bottom, _uniform(-0.25 * np.pi, 0.25 * np.pi, n_side),
                            _uniform(0.25 * np.pi, 0.75 * np.pi, n_bt), _uniform(0.75 * np.pi, 1.25 * np.pi, n_side)])
    return theta, n_bt, n_side


def _radial_levels(radius: float, hub_radius: float, element_size: float, contact_size: float,
                   dtheta: float) -> np.ndarray:
    """Radii from the hub circle to the rim: ``contact_size`` at the rim, growing inwards by RADIAL_GROWTH
    up to ``element_size`` and never above the local arc spacing rho * dtheta."""
    sizes, rho, h = [], radius, contact_size
    while rho > hub_radius + 1e-12:
        sizes.append(h)
        rho -= h
        h = min(h * RADIAL_GROWTH, element_size, max(rho, hub_radius) * dtheta)
    sizes = np.array(sizes[::-1]) * (radius - hub_radius) / sum(sizes)
    return hub_radius + np.concatenate([[0.0], np.cumsum(sizes)])


def _square_point(theta: np.ndarray, half_side: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return half_side * np.stack([c, s], 1) / np.maximum(np.abs(c), np.abs(s))[:, None]


def _disc_quads(radius: float, hub_radius: float, element_size: float, contact_size: float,
                half_angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An O-grid of the disc: a core square (inside the hub) and rings of quads to the rim.

    Returns (points (n, 2), quads (m, 4), hub circle node ids). Each quad's local frame (0->1, 0->3)
    orients every shared edge the same way in both quads that hold it, so the Kuhn split of the extruded
    hexahedra conforms across the core/ring seam."""
    theta, n_bt, n_side = _rim_angles(radius, element_size, contact_size, half_angle)
    n_ang = len(theta)
    a = 0.5 * hub_radius
    square = _square_point(theta, a)
    # core: rows of constant y (left and right quarters are mirror images), x blended bottom -> top
    x_bottom = square[:n_bt + 1, 0]
    x_top = square[np.arange(2 * n_bt + n_side, n_bt + n_side - 1, -1), 0]
    y_rows = square[n_bt:n_bt + n_side + 1, 1]
    eta = (y_rows + a) / (2 * a)
    core_x = x_bottom[:, None] + eta[None, :] * (x_top - x_bottom)[:, None]        # (n_bt+1, n_side+1)
    core = np.stack([core_x, np.broadcast_to(y_rows, core_x.shape)], -1).reshape(-1, 2)
    core_id = np.arange(len(core)).reshape(n_bt + 1, n_side + 1)
    i, j = (g.ravel() for g in np.meshgrid(np.arange(n_bt), np.arange(n_side), indexing="ij"))
    core_quads = np.stack([core_id[i, j], core_id[i + 1, j], core_id[i + 1, j + 1], core_id[i, j + 1]], 1)
    # the core's boundary nodes in rim order (counter-clockwise from the bottom-left corner)
    boundary = np.concatenate([core_id[:n_bt, 0], core_id[n_bt, :n_side], core_id[n_bt:0:-1, n_side],
                               core_id[0, n_side:0:-1]])
    # rings: square -> hub circle (blend), then circles hub -> rim
    direction = np.stack([np.cos(theta), np.sin(theta)], 1)
    t = np.arange(1, TRANSITION_LAYERS + 1) / TRANSITION_LAYERS
    blend = (1 - t)[:, None, None] * square[None] + t[:, None, None] * hub_radius * direction[None]
    coarsest = float(np.max(np.diff(np.append(theta, theta[0] + 2 * np.pi))))
    rho = _radial_levels(radius, hub_radius, element_size, contact_size, coarsest)
    circles = rho[1:, None, None] * direction[None]
    ring = np.concatenate([blend, circles]).reshape(-1, 2)
    ring_id = np.vstack([boundary, len(core) + np.arange(len(ring)).reshape(-1, n_ang)])   # (layers, n_ang)
    k, l = (g.ravel() for g in np.meshgrid(np.arange(n_ang), np.arange(len(ring_id) - 1), indexing="ij"))
    forward = k < n_bt + n_side            # bottom and right quarters run with k, top and left against it
    start = np.where(forward, k, (k + 1) % n_ang)
    end = np.where(forward, (k + 1) % n_ang, k)
    ring_quads = np.stack([ring_id[l, start], ring_id[l + 1, start], ring_id[l + 1, end], ring_id[l, end]], 1)
    points = np.vstack([core, ring])
    return points, np.vstack([core_quads, ring_quads]), ring_id[TRANSITION_LAYERS]


def tire_mesh(element_size: float = ELEMENT_SIZE, contact_size: float | None = None,
              hub_radius: float = HUB_RADIUS, radius: float = TIRE_RADIUS, width: float = TIRE_WIDTH,
              contact_half_angle: float = CONTACT_HALF_ANGLE) -> tuple[Mesh, np.ndarray]:
    """The tire: a tet4 disc of ``radius`` and ``width`` around the z axis (z in +-width/2), and the ids of
    its hub nodes (all nodes within ``hub_radius`` of the axis, the hub circle included).

    Structured (meshgen's Kuhn split of hexahedra): an O-grid in the xy plane extruded along z. Rim arc
    and radial spacing are ``contact_size`` (default element_size / 3) within ``contact_half_angle`` of
    the bottom (where the tire meets the soil at y = -radius), ``element_size`` elsewhere; the z spacing
    is min(element_size, 2 contact_size).

    >>> mesh, hub = tire_mesh(element_size=0.1)
    >>> mesh.cells[0][0], mesh.n_points, mesh.n_cells, len(hub)
    ('tetra', 1344, 5760, 504)
    >>> bool(np.all(np.hypot(*mesh.points[hub, :2].T) <= HUB_RADIUS + 1e-12))
    True
    """
    contact_size = element_size / 3 if contact_size is None else contact_size
    for name, v in (("element_size", element_size), ("contact_size", contact_size), ("hub_radius", hub_radius),
                    ("radius", radius), ("width", width)):
        if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
            raise InvalidInput(f"tire_mesh: {name} must be a positive number, got {v!r}")
    if not hub_radius < radius:
        raise InvalidInput(f"tire_mesh: hub_radius ({hub_radius}) must be below radius ({radius})")
    if not contact_size <= element_size:
        raise InvalidInput(f"tire_mesh: contact_size ({contact_size}) must not exceed element_size ({element_size})")
    if not 0 < contact_half_angle < 0.25 * np.pi:
        raise InvalidInput(f"tire_mesh: contact_half_angle must be in (0, pi/4) rad, got {contact_half_angle}")
    plane, quads, hub_circle = _disc_quads(radius, hub_radius, element_size, contact_size, contact_half_angle)
    nz = max(2, math.ceil(width / min(element_size, 2 * contact_size)))
    z = np.linspace(-0.5 * width, 0.5 * width, nz + 1)
    n_plane = len(plane)
    points = np.hstack([np.tile(plane, (nz + 1, 1)), np.repeat(z, n_plane)[:, None]])
    layer = np.arange(nz)[:, None, None] * n_plane
    hexes = np.concatenate([quads[None] + layer, quads[None] + layer + n_plane], axis=2).reshape(-1, 8)
    tets = hex_to_tet4(points, hexes)
    n_inside = hub_circle.min()            # core and transition nodes come first, then the hub circle
    hub_plane = np.concatenate([np.arange(n_inside), hub_circle])
    hub = (hub_plane[None, :] + np.arange(nz + 1)[:, None] * n_plane).ravel()
    return Mesh(points, [("tetra", tets)]), np.sort(hub)


# --- loading and boundary conditions ---------------------------------------------------------------
def hub_history(nsteps: int = HUB_STEPS, peak: float = HUB_PEAK) -> np.ndarray:
    """The prescribed hub displacement (nsteps, 3) at the end of steps 1..nsteps (time = step number):
    code 1's piecewise-linear function through (0, 0), (nsteps/2, peak), (nsteps, 0), along HUB_DIRECTION.

    >>> hub_history(4, 0.01)[:, 1]
    array([-0.005, -0.01 , -0.005,  0.   ])
    """
    if not (isinstance(nsteps, (int, np.integer)) and nsteps >= 2):
        raise InvalidInput(f"hub_history: nsteps must be an integer >= 2, got {nsteps!r}")
    if not (isinstance(peak, (int, float)) and math.isfinite(peak)):
        raise InvalidInput(f"hub_history: peak must be a finite number, got {peak!r}")
    t = np.arange(1, nsteps + 1, dtype=float)
    f = np.interp(t, [0.0, 0.5 * nsteps, float(nsteps)], [0.0, peak, 0.0])
    return f[:, None] * np.asarray(HUB_DIRECTION)[None, :] + 0.0     # + 0.0: no -0.0 entries


def blocked_particles(centers: np.ndarray, lo=SOIL_LO, hi=SOIL_HI, width: float | None = None) -> np.ndarray:
    """True for the particles whose centre lies within ``width`` of a side (x or z) or of the bottom (y) of
    the box ``lo``-``hi`` (the top, where the tire comes, stays free). Default width: 3 * SPHERE_RADIUS.

    This is issue 8's reading of code 5 ("within 3r of the box sides and bottom"). Code 5 as printed
    blocks less: ``if not (x near an x side): continue; if not (y near the bottom or z near a z side):
    continue`` keeps only the particles that are near an x side AND near the bottom or a z side, i.e.
    the four bottom/vertical edges of the box, and leaves the z sides and the bottom free away from them.

    >>> blocked_particles(np.array([[0.0, -0.35, 0.0], [0.0, -0.395, 0.0], [0.149, -0.35, 0.0]])).tolist()
    [False, True, True]
    """
    c = np.asarray(centers, float)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InvalidInput(f"blocked_particles: centers must have shape (n, 3), got {c.shape}")
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
        raise InvalidInput(f"blocked_particles: need lo, hi of 3 numbers with hi > lo, got {lo}, {hi}")
    width = BLOCKED_WIDTH_FACTOR * SPHERE_RADIUS if width is None else float(width)
    if not width >= 0:
        raise InvalidInput(f"blocked_particles: width must be >= 0, got {width}")
    near_x = (c[:, 0] < lo[0] + width) | (c[:, 0] > hi[0] - width)
    near_z = (c[:, 2] < lo[2] + width) | (c[:, 2] > hi[2] - width)
    return near_x | near_z | (c[:, 1] < lo[1] + width)


# --- soil packing ----------------------------------------------------------------------------------
def dem_scene(centers: np.ndarray, radii: np.ndarray, blocked: np.ndarray | None = None,
              material: dict | None = None, gravity=GRAVITY, damping: float = SOIL_DAMPING,
              walls: list[dict] | None = None, facets: dict | None = None,
              velocities: np.ndarray | None = None) -> dict[str, Any]:
    """The DEM app's scene dict (``initialize(scene=...)``) of the soil: one material (default
    SOIL_MATERIAL), spheres, ``blocked`` (bool mask: all six DOFs fixed), optional walls and facets
    (``{"nodes": (m, 3), "triangles": (k, 3)}``, made of the same material).

    >>> scene = dem_scene(np.zeros((1, 3)), [0.005], blocked=[True])
    >>> scene["spheres"]["blocked"], scene["materials"][0]["type"], scene["engines"]["gravity"]
    (['xyzXYZ'], 'FrictMat', (0.0, -9.81, 0.0))
    """
    centers = np.asarray(centers, float)
    n = len(centers)
    spheres: dict[str, Any] = {"center": centers, "radius": np.asarray(radii, float)}
    if blocked is not None:
        spheres["blocked"] = ["xyzXYZ" if b else "" for b in np.asarray(blocked, bool).reshape(n)]
    if velocities is not None:
        spheres["velocity"] = np.asarray(velocities, float)
    scene: dict[str, Any] = {"materials": [dict(material or SOIL_MATERIAL)], "spheres": spheres,
                             "walls": list(walls or []),
                             "engines": {"gravity": tuple(float(g) for g in gravity), "damping": float(damping)}}
    if facets is not None:
        scene["facets"] = facets
    return scene


def _box_walls(lo: np.ndarray, hi: np.ndarray) -> list[dict]:
    """Walls on the x and z sides and the bottom (y = lo); the top stays open."""
    return ([{"axis": a, "position": float(v)} for a in (0, 2) for v in (lo[a], hi[a])]
            + [{"axis": 1, "position": float(lo[1])}])


def _loose_cloud(lo: np.ndarray, hi: np.ndarray, radius: float, rel_fuzz: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Enough spheres to fill the box DEPOSIT_MARGIN radii above its top at DEPOSIT_FILL_FRACTION, on a
    jittered lattice of pitch CLOUD_PITCH r_max above the bottom (each sphere stays inside its lattice
    cell, so none overlap and none cross a wall), in random order."""
    r_max = radius * (1 + rel_fuzz)
    ext = hi - lo
    mean_volume = 4 / 3 * np.pi * radius ** 3 * (1 + rel_fuzz ** 2)          # E[r^3] of the uniform psd
    n = int(math.ceil(DEPOSIT_FILL_FRACTION * ext[0] * ext[2] * (ext[1] + DEPOSIT_MARGIN * radius) / mean_volume))
    pitch = CLOUD_PITCH * r_max
    nx, nz = (int((ext[a] - 2 * r_max) // pitch) + 1 for a in (0, 2))
    if min(nx, nz) < 1:
        raise InvalidInput(f"soil_packing: the box {ext.tolist()} is narrower than one sphere of radius {r_max}")
    layers = -(-n // (nx * nz))
    site = np.stack(np.meshgrid(np.arange(nx), np.arange(layers), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    site = site[np.lexsort((rng.random(len(site)), site[:, 1]))][:n]     # lowest layers, random in the last
    jitter = rng.uniform(-1, 1, (n, 3)) * (0.5 * pitch - r_max)
    centers = lo + r_max + site * pitch + jitter
    radii = radius * (1 + rel_fuzz * (2 * rng.random(n) - 1))
    order = rng.permutation(n)
    return centers[order], radii[order]


def _relax(dem, tol: float, stage: str, speed_tol: float = math.inf) -> dict[str, float]:
    """Step ``dem`` in chunks until its unbalanced-force ratio is below ``tol`` and its mean particle speed
    below ``speed_tol``; InvalidInput if not by MAX_STEPS."""
    dt = float(dem.getProperty("time_step", 0.0).value)
    steps, t = 0, 0.0
    while True:
        t += CHUNK_STEPS * dt
        steps += CHUNK_STEPS
        dem.solveStep(TimeStep(steps // CHUNK_STEPS, t, CHUNK_STEPS * dt))
        ub = float(dem.getProperty("unbalanced_force", t).value)
        speed = float(np.linalg.norm(dem.getField("particle_velocity", t).values, axis=1).mean())
        if ub < tol and speed < speed_tol:
            return {"steps": steps, "unbalanced_force": ub, "mean_speed": speed, "time_step": dt}
        if steps >= MAX_STEPS:
            raise InvalidInput(f"soil_packing ({stage}): unbalanced force {ub:.3g} (limit {tol}) and mean speed "
                               f"{speed:.3g} m/s (limit {speed_tol}) after {steps} steps of {dt:.3g} s")


def packing_porosity(centers: np.ndarray, radii: np.ndarray, lo, hi, margin: float = 0.0,
                     samples: int = 200_000, seed: int = 0) -> float:
    """Porosity of the region ``lo + margin`` .. ``hi - margin`` by Monte Carlo (``samples`` points:
    standard error ~ 0.5 / sqrt(samples) = 1e-3).

    >>> round(packing_porosity(np.zeros((1, 3)), np.array([0.5]), (-0.5,) * 3, (0.5,) * 3), 2)   # 1 - pi/6
    0.48
    """
    from scipy.spatial import cKDTree
    lo, hi = np.asarray(lo, float) + margin, np.asarray(hi, float) - margin
    if not (hi > lo).all():
        raise InvalidInput(f"packing_porosity: the margin {margin} leaves no region inside the box")
    points = np.random.default_rng(seed).uniform(lo, hi, (samples, 3))
    k = min(8, len(centers))
    dist, idx = cKDTree(centers).query(points, k=k)
    dist, idx = dist.reshape(samples, k), idx.reshape(samples, k)
    return float(1.0 - np.any(dist < radii[idx], axis=1).mean())


def _cache_key(**inputs: Any) -> str:
    text = json.dumps({**inputs, "version": PACKING_VERSION, "material": SOIL_MATERIAL, "gravity": GRAVITY,
                       "deposit": [DEPOSIT_G, DEPOSIT_FRICTION, DEPOSIT_DAMPING, DEPOSIT_TOL, TRIM_TOL, DEPOSIT_FILL_FRACTION,
                                   DEPOSIT_MARGIN, CLOUD_PITCH, CLOUD_SPEED, REST_DAMPING, REST_TOL, REST_SPEED]}, sort_keys=True)
    return hashlib.blake2b(text.encode(), digest_size=10).hexdigest()


def default_cache_dir() -> Path:
    return Path(os.environ.get("MUPIF_LITE_CACHE", Path.home() / ".cache" / "mupif-lite")) / "soil_packings"


def soil_packing(lo=SOIL_LO, hi=SOIL_HI, radius: float = SPHERE_RADIUS, seed: int = 1,
                 rel_fuzz: float = REL_FUZZ, cache_dir: str | os.PathLike | None = None, mode: str = "inprocess",
                 return_info: bool = False):
    """A dense random packing of spheres (radii uniform in radius (1 -+ rel_fuzz)) filling the box
    ``lo``-``hi``, at rest under GRAVITY with the band of :func:`blocked_particles` blocked and its top
    free surface at hi[1]. Returns (centers (n, 3), radii (n,)), or with ``return_info`` also a dict
    (porosity of the box and of its bulk 2 r_max inside the walls, unbalanced force, steps, build time).

    Made through the DEM app's Application API (``mode`` "inprocess" or "process"): a loose jittered
    lattice with random velocities is deposited frictionless under DEPOSIT_G in a box of walls, trimmed
    to the spheres that lie inside the box, then relaxed as the soil scene (SOIL_MATERIAL, GRAVITY, the
    band blocked, no walls) to REST_TOL. Cached as HDF5 in ``cache_dir`` (default
    :func:`default_cache_dir`) under a hash of the inputs and the procedure's constants, so a rerun and
    the YADE comparison use the same packing. Measured (2 shared cores): r = 9 mm (--quick) 1593
    spheres, bulk porosity 0.369, 8 s; r = 5 mm 9870 spheres, bulk porosity 0.373, 74 s.

    >>> import tempfile
    >>> centers, radii, info = soil_packing((0, 0, 0), (0.08, 0.07, 0.08), radius=0.008, cache_dir=tempfile.mkdtemp(),
    ...                                     return_info=True)
    >>> bool(np.all(centers[:, 1] + radii <= 0.07)), 0.33 < info["porosity_bulk"] < 0.43   # a sand-like bulk, 0.384 here
    (True, True)

    The deposition is chaotic and the DEM kernels' fastmath code differs by CPU, so the exact count does
    too (95 spheres on one machine, 97 on another here).
    """
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    if lo_a.shape != (3,) or hi_a.shape != (3,) or not (hi_a > lo_a).all():
        raise InvalidInput(f"soil_packing: need lo, hi of 3 numbers with hi > lo, got {lo}, {hi}")
    if not (isinstance(radius, (int, float)) and 0 < radius and 8 * radius < (hi_a - lo_a).min()):
        raise InvalidInput(f"soil_packing: radius must be > 0 and below 1/8 of the smallest box side, got {radius!r}")
    if not 0 <= rel_fuzz < 0.5:
        raise InvalidInput(f"soil_packing: rel_fuzz must be in [0, 0.5), got {rel_fuzz!r}")
    key = _cache_key(lo=lo_a.tolist(), hi=hi_a.tolist(), radius=float(radius), seed=int(seed),
                     rel_fuzz=float(rel_fuzz))
    path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / f"soil_packing_{key}.h5"
    if path.exists():
        state = load_checkpoint(path)
        info = dict(state["info"], cache=str(path), cached=True)
        return (state["centers"], state["radii"], info) if return_info else (state["centers"], state["radii"])
    centers, radii, info = _build_packing(lo_a, hi_a, float(radius), int(seed), float(rel_fuzz), mode)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, {"centers": centers, "radii": radii, "info": info})
    info = dict(info, cache=str(path), cached=False)
    return (centers, radii, info) if return_info else (centers, radii)


def _settle_below_top(dem, centers: np.ndarray, radii: np.ndarray, top: float, make_scene, tol: float,
                      speed_tol: float, stage: str) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Drop the spheres that reach above ``top``, build ``make_scene(centers, radii)`` afresh from the rest
    (zero velocities, no contact history) and relax it; repeat until a relaxation leaves none above."""
    steps, trimmed = 0, 0
    for _ in range(MAX_TRIMS):
        below = centers[:, 1] + radii <= top
        if steps and below.all():
            return centers, radii, dict(last, steps=steps, trimmed=trimmed)
        trimmed += int((~below).sum())
        centers, radii = centers[below], radii[below]
        dem.initialize(scene=make_scene(centers, radii), objectID=0)    # replaces the previous scene
        last = _relax(dem, tol, stage, speed_tol)
        steps += last["steps"]
        centers = dem.getField("particle_position", 0.0).values
    raise InvalidInput(f"soil_packing ({stage}): spheres still rise above y = {top} after {MAX_TRIMS} trims")


def _build_packing(lo: np.ndarray, hi: np.ndarray, radius: float, seed: int, rel_fuzz: float,
                   mode: str) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    from mupif_lite.workflow import AppSet
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    centers, radii = _loose_cloud(lo, hi, radius, rel_fuzz, rng)
    frictionless = dict(SOIL_MATERIAL, friction_angle=DEPOSIT_FRICTION)
    walls = _box_walls(lo, hi)

    def pile(c: np.ndarray, r: np.ndarray, g: float = -GRAVITY[1], v: np.ndarray | None = None) -> dict[str, Any]:
        return dem_scene(c, r, material=frictionless, gravity=(0.0, -g, 0.0), damping=DEPOSIT_DAMPING,
                         walls=walls, velocities=v)

    def soil(c: np.ndarray, r: np.ndarray) -> dict[str, Any]:
        return dem_scene(c, r, blocked_particles(c, lo, hi, BLOCKED_WIDTH_FACTOR * radius), damping=REST_DAMPING)

    with AppSet(mode) as apps:
        dem = apps.get("dem", name="soil-packing")
        dem.initialize(scene=pile(centers, radii, DEPOSIT_G, rng.normal(0.0, CLOUD_SPEED, centers.shape)))
        stage1 = _relax(dem, DEPOSIT_TOL, "deposition")
        centers = dem.getField("particle_position", 0.0).values
        # still frictionless, at 1 g: trim to the box top and let the top spheres find their pockets
        centers, radii, stage1b = _settle_below_top(dem, centers, radii, hi[1], pile, TRIM_TOL, math.inf, "trim")
        # the soil: friction, the band blocked, no walls; nothing should move
        centers, radii, stage2 = _settle_below_top(dem, centers, radii, hi[1], soil, REST_TOL, REST_SPEED, "rest")
    blocked = blocked_particles(centers, lo, hi, BLOCKED_WIDTH_FACTOR * radius)
    build_s = time.perf_counter() - t0
    top = centers[:, 1] + radii
    column = np.floor((centers[:, [0, 2]] - lo[[0, 2]]) / (4 * radius)).astype(np.int64)
    _, col_id = np.unique(column, axis=0, return_inverse=True)
    column_top = np.full(col_id.max() + 1, -np.inf)
    np.maximum.at(column_top, col_id.ravel(), top)
    info = {"particles": len(centers), "blocked": int(blocked.sum()), "radius": radius, "rel_fuzz": rel_fuzz,
            "seed": seed, "porosity_box": packing_porosity(centers, radii, lo, hi),
            "porosity_bulk": packing_porosity(centers, radii, lo, hi, margin=2 * radius * (1 + rel_fuzz)),
            "unbalanced_force": stage2["unbalanced_force"], "mean_speed": stage2["mean_speed"],
            "deposit_steps": stage1["steps"], "trim_steps": stage1b["steps"], "trimmed": stage1b["trimmed"],
            "rest_steps": stage2["steps"], "trimmed_at_rest": stage2["trimmed"], "time_step": stage2["time_step"], "build_s": build_s,
            "top_max": float(top.max()), "top_column_min": float(column_top.min()),
            "top_column_mean": float(column_top.mean()),
            "wall_gap_min": float(min((centers - radii[:, None] - lo).min(),
                                      (hi - centers - radii[:, None])[:, [0, 2]].min()))}
    return centers, radii, info


def main(argv: list[str] | None = None) -> int:
    """``python -m workflows.scenes.soil_tire_setup [--radius R ...] [--element-size H ...]``: the tire mesh
    sizes and the soil packings (built or read from the cache) with their porosity and build time."""
    import argparse
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--element-size", type=float, nargs="+", default=[QUICK_ELEMENT_SIZE, ELEMENT_SIZE])
    parser.add_argument("--radius", type=float, nargs="+", default=[QUICK_SPHERE_RADIUS, SPHERE_RADIUS])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cache-dir", default=None)
    args = parser.parse_args(argv)
    print(f"{'element_size':>12} {'nodes':>7} {'tets':>7} {'hub nodes':>9} {'build s':>8}")
    for h in args.element_size:
        t0 = time.perf_counter()
        mesh, hub = tire_mesh(h)
        print(f"{h:12.4g} {mesh.n_points:7d} {mesh.n_cells:7d} {len(hub):9d} {time.perf_counter() - t0:8.3f}")
    print(f"{'radius':>8} {'spheres':>7} {'blocked':>7} {'porosity bulk':>13} {'box':>6} {'unbalanced':>10} "
          f"{'steps':>6} {'build s':>8} cached")
    for r in args.radius:
        _, _, info = soil_packing(radius=r, seed=args.seed, cache_dir=args.cache_dir, return_info=True)
        steps = info["deposit_steps"] + info["trim_steps"] + info["rest_steps"]
        print(f"{r:8.4g} {info['particles']:7d} {info['blocked']:7d} {info['porosity_bulk']:13.4f} "
              f"{info['porosity_box']:6.3f} {info['unbalanced_force']:10.2e} {steps:6d} {info['build_s']:8.1f} "
              f"{info['cached']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
