"""Files: VTU time series with a PVD index (ParaView), and HDF5 checkpoints to resume a run from disk.

A checkpoint holds a tree of plain values, arrays, Fields, Meshes, TimeSteps and Properties (the same
types the codec carries). Meshes are stored once under ``/meshes/<hash>`` and referred to by hash.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import h5py
import numpy as np

from .field import Field
from .mesh import Mesh
from .property import Property
from .timestep import TimeStep

OUTPUT_RULE = "a VTU at finishStep(tstep) when output_every == 0 or tstep.number % output_every == 0"


def output_due(step_number: int, output_every: int) -> bool:
    """The one output-interval rule of every app: with the same TimeSteps and the same ``output_every``,
    apps write at the same steps (so their PVD series are time-aligned). 0 means every finishStep.

    >>> [n for n in range(1, 8) if output_due(n, 3)], output_due(5, 0)
    ([3, 6], True)
    """
    return output_every == 0 or step_number % output_every == 0


class PvdSeries:
    """``<dir>/<name>_NNNN.vtu`` files, one per written time, indexed by ``<dir>/<name>.pvd``.

    >>> import tempfile
    >>> tmp = tempfile.TemporaryDirectory()
    >>> series = PvdSeries(tmp.name, "block")
    >>> pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> series.write(0.5, pts, [("tetra", np.array([[0, 1, 2, 3]]))], point_data={"u": pts}).name
    'block_0000.vtu'
    >>> series.write(1.0, pts, [("tetra", np.array([[0, 1, 2, 3]]))]).name
    'block_0001.vtu'
    >>> series.pvd_path.read_text().count("<DataSet")
    2
    >>> tmp.cleanup()
    """

    def __init__(self, directory: str | os.PathLike, name: str):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.entries: list[tuple[float, str]] = []

    @property
    def pvd_path(self) -> Path:
        return self.directory / f"{self.name}.pvd"

    def write(self, time: float, points: np.ndarray, cells: list[tuple[str, np.ndarray]],
              point_data: dict[str, np.ndarray] | None = None,
              cell_data: dict[str, list[np.ndarray]] | None = None) -> Path:
        import meshio
        fname = f"{self.name}_{len(self.entries):04d}.vtu"
        meshio.write(self.directory / fname, meshio.Mesh(np.asarray(points, float), cells,
                                                         point_data=point_data or {}, cell_data=cell_data or {}))
        self.entries.append((float(time), fname))
        self._write_index()
        return self.directory / fname

    def _write_index(self) -> None:
        lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
        lines += [f'    <DataSet timestep="{t!r}" part="0" file={quoteattr(f)}/>' for t, f in self.entries]
        lines += ["  </Collection>", "</VTKFile>", ""]
        tmp = self.pvd_path.with_suffix(".pvd.tmp")
        tmp.write_text("\n".join(lines))
        tmp.replace(self.pvd_path)


def entries_state(entries: list[tuple[float, str]]) -> dict[str, Any]:
    """A PVD series' (time, file) entries as two values of a state tree (not one group per entry).

    >>> entries_from_state(entries_state([(0.5, "a_0000.vtu"), (1.0, "a_0001.vtu")]))
    [(0.5, 'a_0000.vtu'), (1.0, 'a_0001.vtu')]
    """
    names = "\n".join(f for _, f in entries).encode()       # bytes as an array: HDF5 attributes stop at 64 KB
    return {"times": np.array([t for t, _ in entries], float), "files": np.frombuffer(names, np.uint8).copy()}


def entries_from_state(state: dict[str, Any]) -> list[tuple[float, str]]:
    text = np.asarray(state["files"], np.uint8).tobytes().decode()
    files = text.split("\n") if text else []
    return [(float(t), f) for t, f in zip(np.asarray(state["times"]), files)]


# --- checkpoints -------------------------------------------------------------------------------------
# format 2 keeps a group's scalars in one attribute (format 1: a group per scalar, about half the write time
# went into them); both are read, so format-1 files (older checkpoints, cached packings) stay usable
CHECKPOINT_FORMAT = "mupif-lite-checkpoint-2"
READABLE_FORMATS = ("mupif-lite-checkpoint-1", CHECKPOINT_FORMAT)
MAX_SCALARS_ATTR = 48_000     # bytes of JSON: HDF5 keeps an attribute in the object header (64 KB at most)
def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], meta: dict[str, Any] | None = None) -> None:
    """Write ``state`` atomically (a temporary file renamed over ``path``: a process killed while writing
    leaves the previous file whole); ``meta`` (JSON-able) is readable alone by :func:`read_checkpoint_meta`."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with h5py.File(tmp, "w") as h5:
        h5.attrs["format"] = CHECKPOINT_FORMAT
        h5.attrs["meta"] = json.dumps(meta or {})
        meshes = h5.create_group("meshes")
        _write_node(h5.create_group("state"), state, meshes)
    tmp.replace(path)


def _check_format(h5: h5py.File, path: str | os.PathLike) -> None:
    if h5.attrs.get("format") not in READABLE_FORMATS:
        raise ValueError(f"{path}: not a mupif-lite checkpoint (format attribute {h5.attrs.get('format')!r}, "
                         f"expected one of {', '.join(READABLE_FORMATS)})")


def read_checkpoint_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The ``meta`` given to :func:`save_checkpoint`, without reading the state."""
    with h5py.File(path, "r") as h5:
        _check_format(h5, path)
        return json.loads(h5.attrs.get("meta", "{}"))


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    with h5py.File(path, "r") as h5:
        _check_format(h5, path)
        cache: dict[str, Mesh] = {}
        return _read_node(h5["state"], h5["meshes"], cache)


def _write_mesh(mesh: Mesh, meshes: h5py.Group) -> str:
    h = mesh.content_hash
    if h not in meshes:
        g = meshes.create_group(h)
        g.create_dataset("points", data=mesh.points)
        g.attrs["cell_types"] = json.dumps([name for name, _ in mesh.cells])
        for i, (_, conn) in enumerate(mesh.cells):
            g.create_dataset(f"cells_{i}", data=conn)
    return h


def _write_children(g: h5py.Group, items: list[tuple[str, Any]], meshes: h5py.Group) -> None:
    """Arrays as datasets, trees as groups; the scalars and Nones together as ONE JSON attribute (``scalars``)
    when it fits an HDF5 attribute, else each as a group of its own (format 1's way, still read)."""
    scalars = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in items if _is_scalar(v)}
    text = json.dumps(scalars) if scalars else ""
    if len(text) > MAX_SCALARS_ATTR:
        scalars = {}
    elif scalars:
        g.attrs["scalars"] = text
    for k, v in items:
        if k not in scalars:
            _write_child(g, k, v, meshes)


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, (bool, np.bool_, int, np.integer, float, np.floating, str))


def _write_node(g: h5py.Group, obj: Any, meshes: h5py.Group) -> None:
    if isinstance(obj, dict):
        g.attrs["type"] = "dict"
        for k in obj:
            if not isinstance(k, str) or "/" in k:
                raise ValueError(f"checkpoint keys must be str without '/', got {k!r}")
        _write_children(g, list(obj.items()), meshes)
    elif isinstance(obj, (list, tuple)):
        g.attrs["type"] = "list" if isinstance(obj, list) else "tuple"
        g.attrs["length"] = len(obj)
        _write_children(g, [(str(i), v) for i, v in enumerate(obj)], meshes)
    elif isinstance(obj, Field):
        g.attrs.update(type="field", quantity=obj.quantity, location=obj.location.value, unit=obj.unit,
                       time=obj.time, meta=json.dumps(obj.meta))
        g.create_dataset("values", data=obj.values)
        if obj.indices is not None:
            g.create_dataset("indices", data=obj.indices)
        if obj.mesh is not None:
            g.attrs["mesh"] = _write_mesh(obj.mesh, meshes)
    elif isinstance(obj, Mesh):
        g.attrs.update(type="mesh", mesh=_write_mesh(obj, meshes))
    elif isinstance(obj, TimeStep):
        g.attrs.update(type="timestep", number=obj.number, time=obj.time, dt=obj.dt, targetTime=obj.targetTime)
    elif isinstance(obj, Property):
        g.attrs.update(type="property", quantity=obj.quantity, unit=obj.unit, time=obj.time)
        _write_children(g, [("value", obj.value)], meshes)
    else:
        raise TypeError(f"cannot checkpoint a {type(obj).__name__}")


def _write_child(g: h5py.Group, key: str, v: Any, meshes: h5py.Group) -> None:
    if isinstance(v, np.ndarray):
        g.create_dataset(key, data=v)
    elif v is None:
        g.create_group(key).attrs["type"] = "none"
    elif isinstance(v, (bool, np.bool_, int, np.integer, float, np.floating, str)):
        sub = g.create_group(key)
        sub.attrs["type"] = "scalar"
        sub.attrs["json"] = json.dumps(v.item() if isinstance(v, np.generic) else v)
    else:
        _write_node(g.create_group(key), v, meshes)


def _read_mesh(h: str, meshes: h5py.Group, cache: dict[str, Mesh]) -> Mesh:
    if h not in cache:
        g = meshes[h]
        names = json.loads(g.attrs["cell_types"])
        cache[h] = Mesh(g["points"][()], [(n, g[f"cells_{i}"][()]) for i, n in enumerate(names)])
    return cache[h]


def _read_children(node: h5py.Group, meshes: h5py.Group, cache: dict[str, Mesh]) -> dict[str, Any]:
    out = json.loads(node.attrs["scalars"]) if "scalars" in node.attrs else {}
    out.update((k, _read_node(node[k], meshes, cache)) for k in node)
    return out


def _read_node(node: h5py.Group | h5py.Dataset, meshes: h5py.Group, cache: dict[str, Mesh]) -> Any:
    if isinstance(node, h5py.Dataset):
        return node[()]
    kind = node.attrs["type"]
    if kind == "dict":
        children = _read_children(node, meshes, cache)
        return {k: children[k] for k in sorted(children)}     # h5py's name order, as format 1 gave it
    if kind in ("list", "tuple"):
        children = _read_children(node, meshes, cache)
        items = [children[str(i)] for i in range(int(node.attrs["length"]))]
        return items if kind == "list" else tuple(items)
    if kind == "none":
        return None
    if kind == "scalar":
        return json.loads(node.attrs["json"])
    if kind == "field":
        mesh = _read_mesh(node.attrs["mesh"], meshes, cache) if "mesh" in node.attrs else None
        return Field(str(node.attrs["quantity"]), node["values"][()], str(node.attrs["location"]),
                     str(node.attrs["unit"]), float(node.attrs["time"]), mesh,
                     node["indices"][()] if "indices" in node else None, json.loads(node.attrs["meta"]))
    if kind == "mesh":
        return _read_mesh(node.attrs["mesh"], meshes, cache)
    if kind == "timestep":
        a = node.attrs
        return TimeStep(int(a["number"]), float(a["time"]), float(a["dt"]), float(a["targetTime"]))
    if kind == "property":
        return Property(str(node.attrs["quantity"]), _read_children(node, meshes, cache)["value"],
                        str(node.attrs["unit"]), float(node.attrs["time"]))
    raise ValueError(f"checkpoint node {node.name}: unknown type {kind!r}")
