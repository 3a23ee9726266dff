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


def settled_scene(n: int = 100, seed: int = 1, steps: int = 3000) -> tuple[dict, float]:
    """``sphere_scene`` brought to rest on a rigid floor at the block's top (the DEM alone), so that the
    coupled run starts from spheres resting on the interface (the demo's soft-block finding is at rest)."""
    from mupif_lite import TimeStep
    from mupif_lite.workflow import AppSet
    scene, weight = sphere_scene(n, seed)
    floor = dict(scene, walls=scene["walls"] + [{"axis": 2, "position": BLOCK[2], "sense": 1}])
    with AppSet("inprocess") as apps:
        dem = apps.get("dem")
        dem.initialize(scene=floor)
        dt = float(dem.getProperty("time_step", 0.0).value)
        dem.solveStep(TimeStep(1, steps * dt, steps * dt))
        centres = dem.getField("particle_position", 0.0).values
    return dict(scene, spheres=dict(scene["spheres"], center=np.array(centres))), weight
