"""The volume-coupling patch-test block (tests/workflows/test_volume_*.py, `bench scene arlequin-penalty`): an FEM
hex8 block, a bonded simple cubic lattice whose planes lie on the removed core's faces and on the element faces."""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite.meshgen import box_mesh
from workflows.volume import Box, lattice_scene

L, N_EL = 0.4, 8                      # block side, elements per side (h = 0.05)
R = 0.0125                            # sphere radius, lattice spacing d = 0.025 = h / 2
E = 1e9
REGION = Box((0.1125,) * 3, (0.2875,) * 3)   # planes at 0.125 ... 0.275; core = [0.15, 0.25]^3 (2^3 elements)


def _face(axis: int, value: float) -> dict[str, Any]:
    lo, hi = [-1.0] * 3, [2.0] * 3
    lo[axis], hi[axis] = value - 1e-9, value + 1e-9
    return {"box": [lo, hi]}


def patch_problem(mode: str, strain: float) -> dict[str, Any]:
    """The block under a uniform strain imposed on its faces: "tension" u = (e x, 0, 0), "shear"
    u = (g/2 y, g/2 x, 0) (engineering shear g); each face holds only the components the uniform field fixes
    there, so the exact solution is that field (nu = 0)."""
    mesh = box_mesh("hex8", (L, L, L), (N_EL, N_EL, N_EL))
    sets = {f"{'xyz'[a]}{s}": _face(a, s * L) for a in range(3) for s in (0, 1)}
    if mode == "tension":
        bcs = [("x0", "x", 0.0), ("x1", "x", strain * L), ("y0", "y", 0.0), ("y1", "y", 0.0),
               ("z0", "z", 0.0), ("z1", "z", 0.0)]
    elif mode == "shear":
        bcs = [("x0", "y", 0.0), ("x1", "y", strain * L / 2), ("y0", "x", 0.0), ("y1", "x", strain * L / 2),
               ("z0", "z", 0.0), ("z1", "z", 0.0)]
    else:
        raise ValueError(mode)
    return {"mesh": mesh, "materials": {"m": {"young": E, "poisson": 0.0}}, "sets": sets,
            "functions": {"ramp": {"type": "piecewise_linear", "t": [0, 1], "f": [0, 1]}},
            "bcs": [{"set": s, "dofs": [d], "values": [v], "function": "ramp"} for s, d, v in bcs]}


def exact(mode: str, strain: float, x: np.ndarray) -> np.ndarray:
    u = np.zeros_like(x)
    if mode == "tension":
        u[:, 0] = strain * x[:, 0]
    else:
        u[:, 0], u[:, 1] = strain / 2 * x[:, 1], strain / 2 * x[:, 0]
    return u


def patch_scene() -> dict[str, Any]:
    return lattice_scene(REGION.lo, REGION.hi, radius=R, young_modulus=E, shear_ratio=1.0)


# Arlequin: a region two elements wider on each side: planes 0.075 ... 0.325 (11^3 spheres); elements inside
# it: [0.1, 0.3]^3; with a zone of 0.1 the centroid ramp gives alpha_DEM = 0.625 to the outer element layer
# [0.1, 0.15] (0.39 on its edges, 0.24 at its corners) and 1 to the core [0.15, 0.25]^3.
ARLEQUIN_REGION = Box((0.0625,) * 3, (0.3375,) * 3)
ARLEQUIN_ZONE = 0.1


def arlequin_scene() -> dict[str, Any]:
    return lattice_scene(ARLEQUIN_REGION.lo, ARLEQUIN_REGION.hi, radius=R, young_modulus=E, shear_ratio=1.0)
