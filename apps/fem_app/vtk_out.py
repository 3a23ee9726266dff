"""VTU per step (meshio) plus a ParaView PVD collection that lists them with their times."""
from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import meshio
import numpy as np


class VtkSeries:
    def __init__(self, out_dir: str, basename: str = "fem"):
        self.out_dir = out_dir
        self.basename = basename
        self.entries: list[tuple[float, str]] = []
        os.makedirs(out_dir, exist_ok=True)

    @property
    def pvd_path(self) -> str:
        return os.path.join(self.out_dir, f"{self.basename}.pvd")

    def write(self, step: int, time: float, points: np.ndarray, cells: list[tuple[str, np.ndarray]],
              point_data: dict[str, np.ndarray], cell_data: dict[str, list[np.ndarray]] | None = None) -> str:
        name = f"{self.basename}_{step:05d}.vtu"
        mesh = meshio.Mesh(points, cells, point_data={k: np.ascontiguousarray(v) for k, v in point_data.items()},
                           cell_data=cell_data or {})
        meshio.write(os.path.join(self.out_dir, name), mesh, binary=True)
        self.entries = [e for e in self.entries if e[1] != name] + [(float(time), name)]
        self._write_pvd()
        return os.path.join(self.out_dir, name)

    def _write_pvd(self) -> None:
        lines = ['<?xml version="1.0"?>',
                 '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">', "  <Collection>"]
        for t, name in self.entries:
            lines.append(f'    <DataSet timestep="{t:.17g}" group="" part="0" file={quoteattr(name)}/>')
        lines += ["  </Collection>", "</VTKFile>", ""]
        tmp = self.pvd_path + ".tmp"
        with open(tmp, "w") as fh:
            fh.write("\n".join(lines))
        os.replace(tmp, self.pvd_path)
