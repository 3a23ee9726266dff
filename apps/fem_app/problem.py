"""The in-memory FEM problem: mesh blocks, materials, sets, boundary conditions, loads, time functions.

Built by :mod:`.oofem_deck` from an OOFEM deck, or by :func:`problem_from_dict` from a mesh (a meshio
file, a :class:`mupif_lite.Mesh`, or ``{"points", "cells"}``) plus a small description::

    {"mesh": "beam.vtu",
     "materials": {"steel": {"young": 2.1e11, "poisson": 0.3, "density": 7850}},
     "material": "steel",                              # every element (or a list, one name per block)
     "sets": {"clamp": {"box": [[-1, -1, -1], [0, 2, 2]]}, "tip": {"nodes": [3, 7]},
              "contact": {"box": [[-1, -1, -1], [1, 0, 1]], "boundary": True}},  # only its boundary nodes
     "functions": {"ramp": {"type": "piecewise_linear", "t": [0, 1], "f": [0, 1]}},  # "constant" -> value
     "bcs": [{"set": "clamp", "dofs": ["x", "y", "z"], "values": [0, 0, 0], "function": "ramp"}],
     "loads": [{"type": "nodal", "set": "tip", "force": [0, 0, -1]},
               {"type": "surface", "set": "tip", "traction": [0, 0, 1]},   # boundary faces inside the set
               {"type": "body", "acceleration": [0, 0, -9.81]}],            # optional "set"
     "analysis": {"type": "linear_static" | "nonlinear_static" | "explicit", "nsteps": 1, "dt": 1.0,
                  "damping": 0.0, "rtol": 1e-6, "max_iter": 30, "stiffness_mode": "tangent" | "elastic"},
     "initial": {"displacement": (n, 3), "velocity": (n, 3)},
     "bbar": False,                 # hexahedron blocks as B-bar bricks (OOFEM LSpaceBB)
     "solver": "auto"}              # auto | cholmod | superlu | amg-cg (see solvers.py)

Node indices everywhere are 0-based rows of ``points``; OOFEM labels are kept only to read decks and
checks (``node_labels``, ``Block.labels``). A missing ``function`` means the constant 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput
from mupif_lite.voigt import isotropic_stiffness

from .elements import HEX8_BBAR, ElementType, element_type
from .solvers import check_solver


# ---- time functions --------------------------------------------------------------------------------
@dataclass
class ConstantFunction:
    value: float

    def __call__(self, t: float) -> float:
        return self.value


@dataclass
class PiecewiseLinearFunction:
    t: np.ndarray
    f: np.ndarray
    oofem_before_first: bool = False  # OOFEM returns the first *time* value before the first point
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.t, self.f = np.asarray(self.t, float), np.asarray(self.f, float)
        if self.t.shape != self.f.shape or self.t.ndim != 1 or len(self.t) < 1:
            raise InvalidInput(f"piecewise linear function: t and f must be 1-D of equal length, got {self.t.shape}, {self.f.shape}")
        if np.any(np.diff(self.t) <= 0):
            raise InvalidInput(f"piecewise linear function: t must increase strictly, got {self.t.tolist()}")

    def __call__(self, t: float) -> float:
        if t < self.t[0] - 1e-12 * max(1.0, abs(self.t[0])) and self.oofem_before_first:
            msg = (f"piecewise linear function evaluated before its first point t={self.t[0]}: it returns that "
                   f"time value, not f (OOFEM's behaviour)")
            if msg not in self.warnings:
                self.warnings.append(msg)
            return float(self.t[0])
        return float(np.interp(t, self.t, self.f))


@dataclass
class HeavisideFunction:
    origin: float
    value: float

    def __call__(self, t: float) -> float:
        return self.value if t > self.origin else 0.0


@dataclass
class PeakFunction:
    t: float
    value: float

    def __call__(self, t: float) -> float:
        return self.value if abs(t - self.t) < 1e-10 * max(1.0, abs(self.t)) else 0.0


# ---- problem parts ---------------------------------------------------------------------------------
@dataclass
class Material:
    young: float
    poisson: float
    density: float
    kind: str = "isole"        # "isole" | "external" (stress and tangent come through setField)
    label: Any = None

    def __post_init__(self) -> None:
        if not self.young > 0:
            raise InvalidInput(f"material {self.label}: young modulus must be > 0, got {self.young}")
        if not -1.0 < self.poisson < 0.5:
            raise InvalidInput(f"material {self.label}: poisson ratio must be in (-1, 0.5), got {self.poisson}")
        if not self.density >= 0:
            raise InvalidInput(f"material {self.label}: density must be >= 0, got {self.density}")

    def stiffness(self) -> np.ndarray:
        return isotropic_stiffness(self.young, self.poisson)


@dataclass
class Block:
    etype: ElementType
    conn: np.ndarray            # (ne, nn) 0-based node rows
    material: np.ndarray        # (ne,) keys into Problem.materials
    labels: np.ndarray          # (ne,) element labels (OOFEM ids, or 1..ne)


@dataclass
class Dirichlet:
    nodes: np.ndarray           # 0-based rows
    dof: int                    # 0, 1, 2
    value: float
    function: Any = None


@dataclass
class NodalLoad:
    nodes: np.ndarray
    force: np.ndarray           # (3,)
    function: Any = None


@dataclass
class BodyLoad:
    elements: list[tuple[int, np.ndarray]]           # (block, element indices)
    acceleration: np.ndarray                          # (3,)
    function: Any = None


@dataclass
class SurfaceLoad:
    faces: list[tuple[int, np.ndarray, np.ndarray]]  # (block, element indices, local face indices)
    traction: np.ndarray
    function: Any = None


ANALYSIS_TYPES = ("linear_static", "nonlinear_static", "explicit")


@dataclass
class Analysis:
    kind: str = "linear_static"
    nsteps: int = 1
    dt: float = 1.0
    damping: float = 0.0         # C = damping * M (explicit)
    rtol: float = 1e-6           # Newton: relative residual norm
    max_iter: int = 30
    stiffness_mode: str = "tangent"  # "tangent" | "elastic" (keep the first factor)
    oofem_record: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ANALYSIS_TYPES:
            raise InvalidInput(f"analysis type {self.kind!r} is not one of {ANALYSIS_TYPES}")
        if self.nsteps < 0 or not self.dt > 0:
            raise InvalidInput(f"analysis: nsteps must be >= 0 and dt > 0, got nsteps={self.nsteps}, dt={self.dt}")
        if self.stiffness_mode not in ("tangent", "elastic"):
            raise InvalidInput(f"analysis: stiffness_mode must be 'tangent' or 'elastic', got {self.stiffness_mode!r}")

    def step_time(self, n: int) -> float:
        return n * self.dt

    def output_time(self, n: int) -> float:
        """The time OOFEM prints for step n (2013 checkers match on it): NonLinearStatic prints (n-1) dt."""
        return (n - 1) * self.dt if self.oofem_record == "nonlinearstatic" else n * self.dt


@dataclass
class Problem:
    points: np.ndarray
    blocks: list[Block]
    materials: dict[Any, Material]
    functions: dict[Any, Any] = field(default_factory=dict)
    dirichlet: list[Dirichlet] = field(default_factory=list)
    nodal_loads: list[NodalLoad] = field(default_factory=list)
    body_loads: list[BodyLoad] = field(default_factory=list)
    surface_loads: list[SurfaceLoad] = field(default_factory=list)
    analysis: Analysis = field(default_factory=Analysis)
    node_labels: np.ndarray | None = None
    node_sets: dict[Any, np.ndarray] = field(default_factory=dict)
    initial_displacement: np.ndarray | None = None
    initial_velocity: np.ndarray | None = None
    output_every: int = 0        # write VTU every k steps (0: only when asked)
    title: str = ""
    warnings: list[str] = field(default_factory=list)
    notices: list[str] = field(default_factory=list)   # accepted records that do not change the solution
    solver: str | None = None    # linear solver (solvers.SOLVERS); None: the app's default

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=float)
        if self.node_labels is None:
            self.node_labels = np.arange(1, len(self.points) + 1)
        for b in self.blocks:
            for key in np.unique(b.material):
                if key not in self.materials:
                    raise InvalidInput(f"{b.etype.oofem_name} block: material {key!r} is not defined; defined: {list(self.materials)}")
        for name in ("initial_displacement", "initial_velocity"):
            v = getattr(self, name)
            if v is not None:
                v = np.array(v, dtype=float)
                if v.shape != self.points.shape:
                    raise InvalidInput(f"problem {name}: expected shape {self.points.shape}, got {v.shape}")
                setattr(self, name, v)

    @property
    def n_nodes(self) -> int:
        return len(self.points)

    def function_value(self, key: Any, t: float) -> float:
        if key is None:
            return 1.0
        try:
            return float(self.functions[key](t))
        except KeyError:
            raise InvalidInput(f"time function {key!r} is not defined; defined: {list(self.functions)}") from None

    def node_index(self, label: int, what: str = "node") -> int:
        idx = np.flatnonzero(self.node_labels == label)
        if len(idx) != 1:
            raise InvalidInput(f"{what}: node {label} does not exist")
        return int(idx[0])

    def element_index(self, label: int) -> tuple[int, int]:
        for bi, b in enumerate(self.blocks):
            hit = np.flatnonzero(b.labels == label)
            if len(hit):
                return bi, int(hit[0])
        raise InvalidInput(f"element {label} does not exist")


# ---- boundary surface ------------------------------------------------------------------------------
def boundary_faces(problem: Problem) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Faces that belong to exactly one element, as (block, element indices, local face indices)."""
    keys, owners = [], []
    for bi, b in enumerate(problem.blocks):
        nf = len(b.etype.faces)
        ncorner = 4 if b.etype.face_type.name.startswith("quad") else 3
        local = np.array([f[:ncorner] for f in b.etype.faces])          # (nf, ncorner)
        corners = np.sort(b.conn[:, local], axis=2).reshape(-1, ncorner)  # (ne*nf, ncorner)
        if ncorner == 3:
            corners = np.hstack([corners, np.full((len(corners), 1), -1)])
        keys.append(corners)
        e, f = np.divmod(np.arange(len(b.conn) * nf), nf)
        owners.append(np.stack([np.full(len(e), bi), e, f], axis=1))
    if not keys:
        return []
    keys, owners = np.vstack(keys), np.vstack(owners)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    once = owners[counts[inv.ravel()] == 1]
    return [(bi, once[once[:, 0] == bi, 1], once[once[:, 0] == bi, 2]) for bi in range(len(problem.blocks))
            if np.any(once[:, 0] == bi)]


def face_nodes(block: Block, elems: np.ndarray, faces: np.ndarray) -> np.ndarray:
    local = np.array(block.etype.faces)                                 # (nf, k)
    return block.conn[elems[:, None], local[faces]]


def surface_triangles(problem: Problem) -> np.ndarray:
    """The boundary as outward-oriented flat triangles of FEM node rows (quads and tri6 split)."""
    tris = []
    for bi, elems, faces in boundary_faces(problem):
        b = problem.blocks[bi]
        fn = face_nodes(b, elems, faces)
        t = fn[:, b.etype.face_type.triangles].reshape(-1, 3)
        owner = np.repeat(elems, len(b.etype.face_type.triangles))
        centroid = problem.points[b.conn[owner]].mean(axis=1)
        x = problem.points[t]
        normal = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
        inward = np.einsum("ij,ij->i", normal, centroid - x.mean(axis=1)) > 0
        t[inward] = t[inward][:, [0, 2, 1]]
        tris.append(t)
    return np.vstack(tris) if tris else np.zeros((0, 3), np.int64)


# ---- from a mesh + dict ----------------------------------------------------------------------------
_DOF_NAMES = {"x": 0, "y": 1, "z": 2, "u": 0, "v": 1, "w": 2, 1: 0, 2: 1, 3: 2}


def _dof(d: Any, where: str) -> int:
    key = d.lower() if isinstance(d, str) else int(d)
    if key not in _DOF_NAMES:
        raise InvalidInput(f"{where}: dof {d!r} is not one of x, y, z (or 1, 2, 3)")
    return _DOF_NAMES[key]


def _read_mesh(spec: Any) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    from mupif_lite.mesh import Mesh
    if isinstance(spec, str):
        import meshio
        try:
            m = meshio.read(spec)
        except Exception as exc:  # meshio raises many types
            raise InvalidInput(f"problem mesh: cannot read {spec!r}: {exc}") from exc
        return np.array(m.points, float), [(c.type, np.array(c.data)) for c in m.cells]
    if isinstance(spec, Mesh):
        return np.array(spec.points), [(t, np.array(c)) for t, c in spec.cells]
    if isinstance(spec, dict) and "points" in spec and "cells" in spec:  # arrays may be read-only wire views
        return np.array(spec["points"], float), [(str(t), np.array(c)) for t, c in spec["cells"]]
    if hasattr(spec, "points") and hasattr(spec, "cells"):  # meshio.Mesh
        return np.array(spec.points, float), [(c.type, np.array(c.data)) for c in spec.cells]
    raise InvalidInput("problem 'mesh': expected a file name, a Mesh, a meshio.Mesh or {'points', 'cells'}")


def _function(spec: Any, key: Any) -> Any:
    if isinstance(spec, (int, float)):
        return ConstantFunction(float(spec))
    kind = spec.get("type", "constant")
    if kind == "constant":
        return ConstantFunction(float(spec.get("value", 1.0)))
    if kind == "piecewise_linear":
        return PiecewiseLinearFunction(spec["t"], spec["f"])
    raise InvalidInput(f"function {key!r}: type {kind!r} is not one of constant, piecewise_linear")


def _node_set(spec: Any, points: np.ndarray, name: Any) -> np.ndarray:
    if isinstance(spec, (list, tuple, np.ndarray)):
        spec = {"nodes": spec}
    if "nodes" in spec:
        nodes = np.asarray(spec["nodes"], dtype=np.int64).ravel()
        if nodes.size and (nodes.min() < 0 or nodes.max() >= len(points)):
            raise InvalidInput(f"set {name!r}: node indices must be in 0..{len(points) - 1}")
        return nodes
    if "box" in spec:
        lo, hi = (np.asarray(v, float) for v in spec["box"])
        tol = 1e-9 * max(1.0, float(np.ptp(points, axis=0).max()))
        return np.flatnonzero(np.all((points >= lo - tol) & (points <= hi + tol), axis=1))
    raise InvalidInput(f"set {name!r}: expected 'nodes' or 'box', got {sorted(spec)}")


def problem_from_dict(desc: dict[str, Any]) -> Problem:
    if "mesh" not in desc:
        raise InvalidInput("problem description: 'mesh' is required")
    points, cells = _read_mesh(desc["mesh"])
    known = {k for k in ("mesh", "materials", "material", "sets", "functions", "bcs", "loads", "analysis",
                         "initial", "output_every", "title", "bbar", "solver")}
    unknown = set(desc) - known
    if unknown:
        raise InvalidInput(f"problem description: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    materials = {k: Material(v["young"], v["poisson"], v.get("density", 0.0), v.get("kind", "isole"), k)
                 for k, v in desc.get("materials", {}).items()}
    if not materials:
        raise InvalidInput("problem description: 'materials' must define at least one material")
    mat_spec = desc.get("material", next(iter(materials)))
    blocks = []
    solid_types = ("tetra", "tetra10", "hexahedron", "hexahedron20", "hexahedron27")
    solid = [(t, c) for t, c in cells if t in solid_types]
    if not solid:
        raise InvalidInput(f"problem mesh: no {', '.join(solid_types)} cells (found {[t for t, _ in cells]})")
    bbar = desc.get("bbar", False)
    if not isinstance(bbar, bool):
        raise InvalidInput(f"problem 'bbar': expected true or false (B-bar hexahedron blocks, OOFEM LSpaceBB), got {bbar!r}")
    first = 1
    for i, (t, c) in enumerate(solid):
        mat = mat_spec[i] if isinstance(mat_spec, (list, tuple)) else mat_spec
        c = np.asarray(c, np.int64)
        et = HEX8_BBAR if bbar and t == "hexahedron" else element_type(t)
        blocks.append(Block(et, c, np.full(len(c), mat, dtype=object), np.arange(first, first + len(c))))
        first += len(c)
    functions = {k: _function(v, k) for k, v in desc.get("functions", {}).items()}
    sets = {k: _node_set(v, points, k) for k, v in desc.get("sets", {}).items()}
    an = dict(desc.get("analysis", {}))
    kind = an.pop("type", "linear_static")
    analysis = Analysis(kind=kind, **an)
    problem = Problem(points, blocks, materials, functions, analysis=analysis, node_sets=sets,
                      initial_displacement=desc.get("initial", {}).get("displacement"),
                      initial_velocity=desc.get("initial", {}).get("velocity"),
                      output_every=int(desc.get("output_every", 0)), title=desc.get("title", ""),
                      solver=check_solver(desc["solver"], "problem 'solver'") if "solver" in desc else None)
    on_boundary = [k for k, v in desc.get("sets", {}).items() if isinstance(v, dict) and v.get("boundary")]
    if on_boundary:  # e.g. the part of the surface a coupling exchanges (no interior rows on the wire)
        boundary_nodes = np.unique(surface_triangles(problem))
        for k in on_boundary:
            sets[k] = np.intersect1d(sets[k], boundary_nodes)

    def set_nodes(item: dict, where: str) -> np.ndarray:
        if item.get("set") not in sets:
            raise InvalidInput(f"{where}: set {item.get('set')!r} is not defined; defined: {list(sets)}")
        return sets[item["set"]]

    for i, bc in enumerate(desc.get("bcs", [])):
        where = f"bcs[{i}]"
        nodes = set_nodes(bc, where)
        dofs = bc.get("dofs", ["x", "y", "z"])
        values = bc.get("values", [0.0] * len(dofs))
        if len(values) != len(dofs):
            raise InvalidInput(f"{where}: 'values' must have one entry per dof ({len(dofs)}), got {len(values)}")
        for d, v in zip(dofs, values):
            problem.dirichlet.append(Dirichlet(nodes, _dof(d, where), float(v), bc.get("function")))
    for i, ld in enumerate(desc.get("loads", [])):
        where = f"loads[{i}]"
        kind = ld.get("type")
        if kind == "nodal":
            problem.nodal_loads.append(NodalLoad(set_nodes(ld, where), np.asarray(ld["force"], float), ld.get("function")))
        elif kind == "surface":
            inside = np.zeros(len(points), bool)
            inside[set_nodes(ld, where)] = True
            faces = []
            for bi, elems, fcs in boundary_faces(problem):
                keep = inside[face_nodes(blocks[bi], elems, fcs)].all(axis=1)
                faces.append((bi, elems[keep], fcs[keep]))
            if not any(len(e) for _, e, _ in faces):
                raise InvalidInput(f"{where}: set {ld['set']!r} contains no boundary face")
            problem.surface_loads.append(SurfaceLoad(faces, np.asarray(ld["traction"], float), ld.get("function")))
        elif kind == "body":
            if "set" in ld:
                inside = np.zeros(len(points), bool)
                inside[set_nodes(ld, where)] = True
                elems = [(bi, np.flatnonzero(inside[b.conn].all(axis=1))) for bi, b in enumerate(blocks)]
            else:
                elems = [(bi, np.arange(len(b.conn))) for bi, b in enumerate(blocks)]
            problem.body_loads.append(BodyLoad(elems, np.asarray(ld["acceleration"], float), ld.get("function")))
        else:
            raise InvalidInput(f"{where}: type {kind!r} is not one of nodal, surface, body")
    return problem
