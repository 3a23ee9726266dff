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

import math

import numpy as np

from mupif_lite.errors import InvalidInput
from mupif_lite.mesh import Mesh
from mupif_lite.meshgen import hex_to_tet4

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
