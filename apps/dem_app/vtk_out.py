"""VTU output of a DEM scene (meshio): spheres as vertices with radius / velocity / force / displacement
(from the scene's initial centres; facet nodes from their initial positions), facets as
triangles with their force; one file per output step, indexed by a PVD series."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .backend import Backend


def write_step(series, backend: Backend, time: float) -> Path:
    """Append one VTU to ``series`` (a mupif_lite.io.PvdSeries)."""
    x = backend.positions()
    n = len(x)
    points = [x]
    cells = [("vertex", np.arange(n, dtype=np.int64).reshape(-1, 1))] if n else []
    radius = [backend.radii()]
    displacement = [x - np.asarray(backend.scene.spheres.center, float)]
    vel = [backend.velocities()]
    force = [backend.forces()]
    facets = backend.scene.facets
    cell_data: dict[str, list[np.ndarray]] = {}
    if facets is not None and len(facets):
        nodes = np.asarray(backend.facet_node_positions(), float)
        points.append(nodes)
        cells.append(("triangle", np.asarray(facets.triangles, np.int64) + n))
        radius.append(np.zeros(len(nodes)))
        displacement.append(nodes - np.asarray(facets.nodes, float))
        vel.append(np.zeros((len(nodes), 3)))
        force.append(backend.facet_node_forces())
        cell_data["facet_force"] = [np.zeros((n, 3)), backend.facet_forces()] if n else [backend.facet_forces()]
    point_data = {"radius": np.concatenate(radius), "velocity": np.concatenate(vel), "force": np.concatenate(force),
                  "displacement": np.concatenate(displacement)}
    return series.write(time, np.concatenate(points), cells, point_data=point_data,
                        cell_data=cell_data or None)
