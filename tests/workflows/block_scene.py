"""The demo's scene for the surface-coupling tests: spheres settling on an elastic FEM block whose top face
is the coupled interface (the block's base clamped)."""
from __future__ import annotations

import numpy as np

from mupif_lite.meshgen import box_mesh
from workflows.demo import BLOCK, G, SPHERE_DENSITY, SPHERE_YOUNG, sphere_cloud
from workflows.surface import Box

TOP = Box((-1.0, -1.0, BLOCK[2] - 1e-9), (1.0, 1.0, 1.0))


def block_problem(young: float) -> dict:
    mesh = box_mesh("hex8", BLOCK, (6, 6, 2))
    return {"mesh": {"points": mesh.points, "cells": [[n, c] for n, c in mesh.cells]},
            "materials": {"block": {"young": young, "poisson": 0.3, "density": 1000.0}},
            "sets": {"base": {"box": [[-1, -1, -1e-9], [1, 1, 1e-9]]}},
            "bcs": [{"set": "base", "dofs": ["x", "y", "z"], "values": [0, 0, 0]}]}


def sphere_scene(n: int = 100, seed: int = 1) -> tuple[dict, float]:
    centres, radii = sphere_cloud(n, 0.004, 0.006, seed)
    weight = float(np.sum(SPHERE_DENSITY * 4 / 3 * np.pi * radii ** 3) * G)
    scene = {"materials": [{"type": "FrictMat", "young": SPHERE_YOUNG, "poisson": 0.3,
                            "friction_angle": float(np.radians(30)), "density": SPHERE_DENSITY}],
             "spheres": {"center": centres, "radius": radii},
             "walls": [{"axis": a, "position": p} for a in (0, 1) for p in (0.0, BLOCK[a])],
             "engines": {"gravity": (0.0, 0.0, -G), "damping": 0.4}}
    return scene, weight
