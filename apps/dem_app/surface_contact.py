"""Element-shaped bodies: the boundary surfaces of FEM bodies as DEM particles (seed §2.6, Fig. 6).

The DEM app holds them as a body type of its own, beside its spheres and facets: each FEM body's
boundary triangles (the FEM's outward surface triangles, in FEM node ids) with the body each node
belongs to. Every step the workflow sends the current node positions; :meth:`ElementSurfaces.detect`
finds the contacts between different bodies (cell grid + Verlet skin broad phase; narrow phase
point-to-surface: sample points inside every triangle against the other bodies' surfaces by their closest
point on a face, edge or vertex, two passes since every body is both "slave" and "master"; see
:mod:`.surface_contact_kernels`) and returns penalty forces on the nodes (optional Coulomb friction: an
elastic-slip tangential spring per sample point; its force acts at the point and at its closest point, a
distance ``depth`` apart, so the moments of friction balance only to ``depth x friction force``).

Penalty: ``penalty`` is a stiffness per unit area [N/m^3]; a sample point in contact gets
``k = penalty * a_p / 2``, a_p its reference area, halved because both bodies' points are checked against
the other's surface, so two surfaces pressed together by w carry ``penalty * area * w`` in total.
Stable step: with the surface nodes' lumped masses, the contact operator's largest eigenvalue is bounded
(Gershgorin) by ``omega_c^2 = 4 max_i k_i / m_i``, k_i = penalty / 2 x the node's tributary area: a node's
row carries its own points (weights summing to its area) and the other body's points whose closest
points fall on its faces (at most the same area again), each with a factor 2 from the row sums of the rank-1
pair stiffness; combined with the FEM's by ``dt = 2 / sqrt(omega_fem^2 + omega_c^2)`` (lambda_max(A + B)
<= lambda_max(A) + lambda_max(B)).
Tunnelling is never silent: a node that moves more than half the capture depth in one step (two bodies
closing at twice that) stops the step with the largest step that would be safe, and the narrow phase stops
when a sample point is inside another body deeper than the capture depth.
Gap: every detection also bounds the distance between different bodies' surfaces from below,
``gap = min(closest candidate distance of any sample point, reach - delta_A - delta_B)`` (a point-face pair
not in the Verlet list was farther than the reach when the list was built, and since then each side moved
at most its body's largest node displacement delta: points on triangles are convex combinations of
nodes). While the surface nodes move, relative to those positions, by less than the gap summed over the
two bodies, no contact can start (the Verlet-skin argument): a caller may skip detections until then.
Only the builtin numba engine has this body type; the YADE backend refuses it (:func:`refuse_backend`).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from mupif_lite.errors import InstabilityError, InvalidInput
from mupif_lite.quantities import register_quantity


def register_detection_quantities() -> None:
    """The detection's timers and counts (also registered by the contact workflow, which decodes them)."""
    register_quantity("detect_time", "scalar", "s", "cumulative time inside the contact detection")
    register_quantity("broad_phase_time", "scalar", "s", "cumulative time in the broad phase's list rebuilds")
    register_quantity("broad_phase_rebuilds", "scalar", "1", "broad phase (Verlet list) rebuilds so far")
    register_quantity("surface_node_rows", "array", "1", "the node rows the detection reads until the next rebuild")


def refuse_backend(backend: str) -> None:
    if backend != "builtin":
        raise InvalidInput(f"dem.initialize(element_surfaces=...): element-shaped bodies (FEM surfaces) exist only in "
                           f"the builtin numba engine, not in backend {backend!r}; use backend='builtin'")


class ElementSurfaces:
    """Contact detection between the boundary surfaces of several FEM bodies.

    Two unit cubes, the upper one 1 mm into the lower one:

    >>> import numpy as np
    >>> cube = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float)
    >>> quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    >>> tris = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads])
    >>> x = np.vstack([cube, cube + [0, 0, 0.999]])
    >>> s = ElementSurfaces(ids=np.arange(16), positions=x, triangles=np.vstack([tris, tris + 8]),
    ...                     body=np.repeat([0, 1], 8), penalty=1e6)
    >>> f = s.detect(x)
    >>> round(float(f[8:, 2].sum()), 6), round(float(f.sum()), 12)   # 1e6 * 1 m^2 * 1e-3 m
    (1000.0, 0.0)
    """

    def __init__(self, ids: np.ndarray, positions: np.ndarray, triangles: np.ndarray, body: np.ndarray,
                 penalty: float, capture: float | None = None, skin: float | None = None,
                 node_mass: np.ndarray | None = None, friction: float = 0.0, shear_ratio: float = 0.5,
                 spacing: float | None = None):
        self.ids = np.asarray(ids, np.int64).ravel()
        x = np.ascontiguousarray(positions, float).reshape(-1, 3)
        tris = np.ascontiguousarray(triangles, np.int64).reshape(-1, 3)
        body = np.ascontiguousarray(body, np.int64).ravel()
        n = len(self.ids)
        if len(x) != n or len(body) != n:
            raise InvalidInput(f"element_surfaces: ids ({n}), positions ({len(x)}) and body ({len(body)}) need one row per node")
        if np.any(np.diff(self.ids) <= 0):
            raise InvalidInput("element_surfaces: ids (FEM node ids) must increase strictly")
        if not len(tris) or tris.min() < 0 or tris.max() >= n:
            raise InvalidInput(f"element_surfaces: triangles must be rows of local node numbers in 0..{n - 1}")
        if not np.all(body[tris] == body[tris[:, :1]]):
            raise InvalidInput("element_surfaces: a triangle joins nodes of different bodies")
        if len(np.unique(body)) < 2:
            raise InvalidInput("element_surfaces: contact needs at least two bodies (body ids)")
        if not penalty > 0:
            raise InvalidInput(f"element_surfaces: penalty (N/m^3) must be > 0, got {penalty}")
        self.tris, self.body, self.tri_body = tris, body, np.ascontiguousarray(body[tris[:, 0]])
        e = x[tris] - x[np.roll(tris, 1, axis=1)]
        edge_min = float(np.sqrt((e ** 2).sum(axis=2)).min())
        self.capture = float(capture) if capture is not None else 0.5 * edge_min
        self.skin = float(skin) if skin is not None else 0.5 * self.capture
        if not (self.capture > 0 and self.skin > 0):
            raise InvalidInput(f"element_surfaces: capture and skin must be > 0, got {self.capture}, {self.skin}")
        area = 0.5 * np.linalg.norm(np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]]), axis=1)
        self.node_area = np.bincount(tris.ravel(), np.repeat(area / 3.0, 3), minlength=n)
        self.penalty = float(penalty)
        if not (friction >= 0 and shear_ratio > 0):
            raise InvalidInput(f"element_surfaces: friction (Coulomb coefficient) must be >= 0 and shear_ratio "
                               f"(tangential / normal penalty) > 0, got {friction}, {shear_ratio}")
        self.friction, self.shear_ratio = float(friction), float(shear_ratio)
        from .surface_contact_kernels import sample_points, triangle_neighbours
        self.spacing = float(spacing) if spacing is not None else 0.5 * edge_min
        if not self.spacing > 0:
            raise InvalidInput(f"element_surfaces: spacing (of the sample points, m) must be > 0, got {spacing}")
        self.pt_tri, self.pt_bary, pt_area = sample_points(x, tris, self.spacing)
        self.pt_body = np.ascontiguousarray(self.tri_body[self.pt_tri])
        self.pt_k = 0.5 * self.penalty * pt_area
        self.tri_adj = triangle_neighbours(tris)
        self.pts = np.zeros((len(self.pt_tri), 3))
        self.pts_prev = np.zeros_like(self.pts)
        self.shear = np.zeros((len(self.pt_tri), 3))
        self.dissipated = 0.0
        self.node_k = 0.5 * self.penalty * self.node_area        # see the module docstring (stable step)
        owner = np.argsort(tris.ravel(), kind="stable")
        self.node_tri = np.ascontiguousarray(owner // 3)         # each node's triangles (vertex pseudo-normals)
        self.node_tri_ptr = np.concatenate([[0], np.cumsum(np.bincount(tris.ravel(), minlength=n))]).astype(np.int64)
        self.node_mass = None if node_mass is None else np.asarray(node_mass, float).ravel()
        if self.node_mass is not None and (len(self.node_mass) != n or np.any(self.node_mass <= 0)):
            raise InvalidInput(f"element_surfaces: node_mass needs {n} positive values (lumped mass of each node)")
        self.x = x.copy()
        self.x_prev = x.copy()
        self.x_built = x.copy()
        self.force = np.zeros((n, 3))
        self._moved = np.zeros(n)        # each node's move since the Verlet list was built (scratch of detect)
        self.n_contacts = 0
        self.contact_stiffness = 0.0   # N/m: the sum of k_p over the points in contact
        self.energy = 0.0
        self.max_depth = 0.0
        self.rebuilds = 0
        self.detect_time = 0.0        # s inside detect (broad phase rebuilds included) and in the rebuilds alone
        self.broad_phase_time = 0.0
        self.pending = x.copy()     # positions set for the next detection (the DEM app's setField)
        self.pending_previous: np.ndarray | None = None   # the positions one step before pending, when given
        self.pending_motion: dict[str, Any] | None = None  # the sender's motion numbers and the rows given, if
        self.pending_rows: np.ndarray | None = None        # only the Verlet list's rows were (surface_node_rows)
        self.gap = 0.0
        order = np.argsort(body, kind="stable")               # per-body maxima by one reduceat
        self._body_order = order
        self._body_starts = np.flatnonzero(np.r_[True, np.diff(body[order]) != 0])
        self.rebuilt = False          # the last detection rebuilt the Verlet list (its node rows changed)
        self.pairs = self._build()

    # --- geometry in ---------------------------------------------------------------------------------
    def rows_of(self, fem_ids: np.ndarray) -> np.ndarray:
        fem_ids = np.asarray(fem_ids, np.int64).ravel()
        rows = np.searchsorted(self.ids, fem_ids)
        bad = (rows >= len(self.ids)) | (self.ids[np.minimum(rows, len(self.ids) - 1)] != fem_ids)
        if bad.any():
            raise InvalidInput(f"element_surfaces: FEM node ids {fem_ids[bad][:5].tolist()} are not surface nodes here")
        return rows

    def _build(self) -> np.ndarray:
        started = time.perf_counter()
        try:
            pairs = self._build_pairs()
            self.rows = self._rows_of_pairs(pairs)
            return pairs
        finally:
            self.broad_phase_time += time.perf_counter() - started

    def _rows_of_pairs(self, pairs: np.ndarray) -> np.ndarray:
        from .surface_contact_kernels import pair_nodes
        return pair_nodes(pairs, self.pt_tri, self.tris, self.node_tri_ptr, self.node_tri, len(self.ids))

    @property
    def rows_version(self) -> int:
        """Which Verlet list :attr:`rows` (the node rows the detection reads until the next rebuild) belong to."""
        return self.rebuilds

    def _build_pairs(self) -> np.ndarray:
        from .surface_contact_kernels import build_point_face_pairs, sample_positions
        self.x_built[:] = self.x
        self.rebuilds += 1
        sample_positions(self.x, self.tris, self.pt_tri, self.pt_bary, self.pts)
        return build_point_face_pairs(self.pts, self.pt_body, self.x, self.tris, self.tri_body,
                                      self.capture + self.skin)

    # --- one detection -------------------------------------------------------------------------------
    def detect(self, positions: np.ndarray, dt: float | None = None, previous: np.ndarray | None = None,
               motion: dict[str, Any] | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """Contact forces (n, 3) at ``positions`` (all surface nodes); raises InstabilityError on tunnelling.
        ``previous``: the positions one step before (default: those of the last detection; a caller that
        skipped detections while no contact could start gives them, for the one-step motion check and the
        friction's slip).

        ``motion`` (:func:`check_motion`): the node-motion numbers of ALL nodes, measured by the sender (the
        FEM's step window, on the same positions by the same arithmetic): then only ``rows`` (:attr:`rows`)
        of ``positions`` / ``previous`` are read, the rows the narrow phase of the current Verlet list reads,
        and a rebuild (all positions, ``rows`` None) is due only when motion says so."""
        started = time.perf_counter()
        try:
            return self._detect(positions, dt, previous, motion, rows)
        finally:
            self.detect_time += time.perf_counter() - started

    def _detect(self, positions: np.ndarray, dt: float | None, previous: np.ndarray | None = None,
                motion: dict[str, Any] | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        from .surface_contact_kernels import CONTACT_TUNNEL, node_motion, point_face_forces
        if rows is None:
            if motion is not None and previous is None and self.friction > 0:
                raise InvalidInput("element_surfaces: a detection on all positions with the sender's motion needs "
                                   "the previous positions of all nodes too (surface_node_previous_position: the "
                                   "friction's slip on the rows the rebuilt Verlet list reads)")
            self.x_prev[:] = self.x if previous is None else previous
            self.x[:] = positions
        else:
            self.x_prev[rows] = self.x[rows] if previous is None else previous[rows]
            self.x[rows] = positions[rows]
        moved = self._moved
        if motion is None:
            finite, worst, step, moved_max = node_motion(self.x, self.x_prev, self.x_built, moved)
            moved_body = None
        else:
            finite, worst, step, moved_max, moved_body = (motion[k] for k in ("finite", "worst", "step", "moved",
                                                                              "moved_body"))
        if not finite:
            raise InstabilityError("element_surfaces: non-finite surface node positions (the FEM run blew up?)")
        if 2.0 * step > self.capture:
            dt_text = (f"; the step that keeps it below is dt <= {dt * self.capture / (2.0 * step):.6g} s "
                       f"(this one {dt:.6g} s)") if dt else ""
            raise InstabilityError(f"element_surfaces: tunnelling possible: surface node {int(self.ids[worst])} moved "
                                   f"{step:.4g} m in one step, two bodies closing that fast pass more than the "
                                   f"capture depth {self.capture:.4g} m{dt_text}")
        self.rebuilt = moved_max > 0.5 * self.skin
        if self.rebuilt:
            if rows is not None:
                raise InvalidInput(f"element_surfaces: a node moved {moved_max:.4g} m since the Verlet list was "
                                   f"built, beyond half the skin ({0.5 * self.skin:.4g} m): the rebuild needs all "
                                   f"node positions, got only the list's {len(rows)} rows")
            self.pairs = self._build()
            moved[:] = 0.0
            moved_body = None
        nc, energy, depth, self.contact_stiffness, dissipated, status, point, face, min_d2 = point_face_forces(
            self.x, self.x_prev, self.tris, self.tri_adj, self.node_tri_ptr, self.node_tri, self.pt_tri,
            self.pt_bary, self.pt_k, self.pairs, self.capture, self.capture + self.skin, self.friction,
            self.shear_ratio, self.shear, self.force, self.pts, self.pts_prev)
        self.dissipated += float(dissipated)
        if status == CONTACT_TUNNEL:
            t = int(self.pt_tri[point])
            raise InstabilityError(f"element_surfaces: a point of face {t} (body {int(self.tri_body[t])}, nodes "
                                   f"{self.ids[self.tris[t]].tolist()}) is inside body {int(self.tri_body[face])} "
                                   f"deeper than the capture depth {self.capture:.4g} m (it passed through in one "
                                   f"step, or the bodies overlap); use a smaller time step or a larger capture")
        self.n_contacts = int(nc)
        self.energy, self.max_depth = float(energy), float(depth)
        if moved_body is None:
            moved_body = np.maximum.reduceat(moved[self._body_order], self._body_starts)
        per_body = np.sort(moved_body)
        unlisted = self.capture + self.skin - per_body[-2:].sum()      # pairs the Verlet list does not hold
        self.gap = 0.0 if nc else max(0.0, min(float(np.sqrt(min_d2)), unlisted))
        return self.force

    def check_motion(self, motion: Any) -> dict[str, Any]:
        """The sender's node-motion numbers of all nodes, validated: ``finite`` (every position finite),
        ``worst`` (the row that moved most in the step, the first of equals) and ``step`` (by how much),
        ``moved`` (the largest move since the Verlet list was built, :attr:`x_built`), ``moved_body`` (each
        body's largest, bodies in increasing id). The same sums as :func:`.surface_contact_kernels.node_motion`."""
        try:
            out = {"finite": bool(motion["finite"]), "worst": int(motion["worst"]), "step": float(motion["step"]),
                   "moved": float(motion["moved"]), "moved_body": np.asarray(motion["moved_body"], float).ravel()}
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInput(f"element_surfaces: motion must be a dict with finite, worst, step, moved and "
                               f"moved_body ({exc!r})") from None
        if not 0 <= out["worst"] < len(self.ids) or len(out["moved_body"]) != len(self._body_starts):
            raise InvalidInput(f"element_surfaces: motion's worst must be a row in 0..{len(self.ids) - 1} and "
                               f"moved_body one value per body ({len(self._body_starts)}), got {out['worst']} and "
                               f"{len(out['moved_body'])} values")
        return out

    # --- answers -------------------------------------------------------------------------------------
    def omega_squared(self) -> float:
        """The contact operator's estimated largest eigenvalue (see the module docstring)."""
        if self.node_mass is None:
            raise InvalidInput("element_surfaces: the contact stable step needs node_mass (lumped masses)")
        tangential = self.shear_ratio if self.friction > 0 else 0.0
        return float(4.0 * (1.0 + tangential) * np.max(self.node_k / self.node_mass))

    def critical_time_step(self) -> float:
        return 2.0 / np.sqrt(self.omega_squared())

    def loaded_rows(self) -> np.ndarray:
        """Rows carrying a contact force (only those cross the wire)."""
        from .surface_contact_kernels import nonzero_rows
        return nonzero_rows(self.force)

    def node_rows(self) -> dict[str, Any]:
        """What a sender of the positions needs to send fewer of them (surface_node_rows): the rows the
        detection reads until the next rebuild and their version, the move since the build beyond which a
        detection rebuilds (then it needs all positions), whether it needs the previous positions (friction)
        and the positions the list was built at."""
        return {"rows_version": self.rows_version, "rows": self.rows, "rebuild_moved": 0.5 * self.skin,
                "previous": self.friction > 0, "built": self.x_built.copy()}

    _STATE = ("x", "x_prev", "x_built", "force", "pending", "pairs", "shear", "pts", "pts_prev")
    _SCALARS = ("n_contacts", "contact_stiffness", "energy", "max_depth", "rebuilds", "dissipated", "detect_time",
                "broad_phase_time", "gap")

    def snapshot(self) -> dict[str, Any]:
        """The detection's state (positions, candidate lists, friction springs, counters) as a plain tree."""
        return {**{k: getattr(self, k).copy() for k in self._STATE}, **{k: getattr(self, k) for k in self._SCALARS}}

    def restore(self, snap: dict[str, Any]) -> None:
        for k in ("x", "x_prev", "x_built", "force", "pending", "shear", "pts", "pts_prev"):
            if np.shape(snap[k]) != getattr(self, k).shape:
                raise InvalidInput(f"element_surfaces restore: {k} has shape {np.shape(snap[k])}, these surfaces "
                                   f"{getattr(self, k).shape}")
        for k in self._STATE:
            setattr(self, k, np.array(snap[k], dtype=getattr(self, k).dtype))
        for k in self._SCALARS:
            setattr(self, k, type(getattr(self, k))(snap[k]))
        self.rows = self._rows_of_pairs(self.pairs)
        self.rebuilt = False

    def state(self) -> dict[str, Any]:
        return {"contacts": self.n_contacts, "energy": self.energy, "max_penetration": self.max_depth,
                "rebuilds": self.rebuilds, "candidates": len(self.pairs), "sample_points": len(self.pt_tri),
                "contact_stiffness": self.contact_stiffness, "gap": self.gap}


register_detection_quantities()
SURFACE_FIELDS_IN = ("surface_node_position", "surface_node_previous_position")
SURFACE_FIELDS_OUT = ("contact_node_force",)
SURFACE_PROPERTIES = ("max_penetration", "contact_count", "detect_time", "broad_phase_time",
                      "broad_phase_rebuilds", "surface_node_rows")


class ElementSurfaceHost:
    """The DemApp's side of element-shaped bodies: one :class:`ElementSurfaces` per objectID.

    initialize(element_surfaces={"ids", "positions", "triangles", "body", "penalty", optional "capture",
    "skin", "node_mass"}, objectID=...); setField("surface_node_position", indices = FEM node ids, one
    row each; all surface nodes once before the first step); solveStep detects at those positions;
    getField("contact_node_force") -> node rows with indices = the FEM node ids that carry a force, and in its
    ``meta`` the detection's contact_energy, max_penetration, contact_count and dissipated_energy;
    properties contact_energy (normal + tangential springs), dissipated_energy (friction, cumulative),
    max_penetration, contact_count (sample points in contact), critical_time_step
    (with node_mass), detect_time / broad_phase_time (cumulative s inside the detection / its broad-phase
    rebuilds) and broad_phase_rebuilds.
    Optional "friction" (Coulomb coefficient, default 0), "shear_ratio" (tangential / normal penalty,
    default 0.5) and "spacing" (of the sample points, default half the shortest surface edge).

    >>> import numpy as np
    >>> from apps.dem_app.app import DemApp
    >>> from mupif_lite import Field, TimeStep
    >>> sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    >>> x = np.vstack([sq, sq + [0, 0, -0.001]])     # a lower body's top (+z) and an upper one's bottom (-z),
    >>> tris = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])            # 1 mm too low
    >>> dem = DemApp()
    >>> dem.initialize(element_surfaces={"ids": np.arange(10, 18), "positions": x, "triangles": tris,
    ...                                  "body": [0] * 4 + [1] * 4, "penalty": 1e6}, objectID="s")
    >>> dem.setField(Field("surface_node_position", x, indices=np.arange(10, 18)), "s")
    >>> dem.solveStep(TimeStep(1, 1e-4, 1e-4, 1.0))
    >>> f = dem.getField("contact_node_force", 0.0, "s")
    >>> f.indices.tolist(), round(float(f.values[:, 2].sum()), 12)
    ([10, 11, 12, 13, 14, 15, 16, 17], 0.0)
    """

    surfaces: dict

    def _surfaces_initialize(self, spec: dict, objectID: Any, backend: str) -> None:
        refuse_backend(backend)
        if not isinstance(spec, dict):
            raise InvalidInput("dem.initialize: element_surfaces must be a dict (ids, positions, triangles, body, penalty)")
        known = {"ids", "positions", "triangles", "body", "penalty", "capture", "skin", "node_mass", "friction",
                 "shear_ratio", "spacing"}
        missing = {"ids", "positions", "triangles", "body", "penalty"} - set(spec)
        if missing or set(spec) - known:
            optional = {"capture", "skin", "node_mass", "friction", "shear_ratio", "spacing"}
            raise InvalidInput(f"dem.initialize: element_surfaces needs {sorted(known - optional)} "
                               f"(optional {', '.join(sorted(optional))}); missing {sorted(missing)}, unknown {sorted(set(spec) - known)}")
        self.surfaces[objectID] = ElementSurfaces(**spec)

    def _surface(self, objectID: Any) -> ElementSurfaces:
        try:
            return self.surfaces[objectID]
        except KeyError:
            raise InvalidInput(f"dem: no element surfaces with objectID {objectID!r}; have {sorted(map(str, self.surfaces))}") from None

    def _surfaces_set_field(self, field: Any, objectID: Any) -> None:
        s = self._surface(objectID)
        vals = np.asarray(field.values, float).reshape(-1, 3)
        meta = field.meta or {}
        partial = False
        if "rows_version" in meta:         # the node rows protocol (surface_node_rows): all rows, or the list's
            if field.indices is not None or int(meta["rows_version"]) != s.rows_version:
                raise InvalidInput(f"dem.setField({field.quantity}): rows_version {meta['rows_version']!r} (without "
                                   f"indices) is not this Verlet list's, {s.rows_version}: get surface_node_rows again")
            partial = len(vals) != len(s.ids)
            if partial and len(vals) != len(s.rows):
                raise InvalidInput(f"dem.setField({field.quantity}): {len(vals)} rows; expected all {len(s.ids)} "
                                   f"nodes or the {len(s.rows)} rows of surface_node_rows")
            rows = s.rows if partial else slice(None)
        elif field.indices is None:          # all surface nodes in the order of ids
            if len(vals) != len(s.ids):
                raise InvalidInput(f"dem.setField({field.quantity}): {len(vals)} rows without indices, these surfaces "
                                   f"have {len(s.ids)} nodes (give indices = FEM node ids for fewer)")
            rows = slice(None)
        else:
            rows = s.rows_of(field.indices)
            if len(rows) != len(vals):
                raise InvalidInput(f"dem.setField({field.quantity}): {len(vals)} rows for {len(rows)} node ids")
        if field.quantity == "surface_node_previous_position":
            if s.pending_previous is None:
                s.pending_previous = s.x.copy()
            s.pending_previous[rows] = vals
            return
        s.pending[rows] = vals
        s.pending_motion = s.check_motion(meta["motion"]) if "motion" in meta else None
        s.pending_rows = s.rows if partial else None
        if partial and s.pending_motion is None:
            raise InvalidInput(f"dem.setField({field.quantity}): the rows of surface_node_rows alone need the motion "
                               f"of all nodes in meta['motion'] (finite, worst, step, moved, moved_body)")

    def _surfaces_step(self, dt: float) -> None:
        for s in self.surfaces.values():
            previous, s.pending_previous = s.pending_previous, None     # given for this detection only
            motion, rows = s.pending_motion, s.pending_rows
            s.pending_motion = s.pending_rows = None
            s.detect(s.pending, dt, previous, motion, rows)

    def _surfaces_get_field(self, fieldID: str, time: float, objectID: Any) -> Any:
        from mupif_lite.field import Field, Location
        s = self._surface(objectID)
        rows = s.loaded_rows()
        state = {"contact_energy": s.energy, "max_penetration": s.max_depth, "contact_count": s.n_contacts,
                 "dissipated_energy": s.dissipated, "gap": s.gap, "rows_version": s.rows_version,
                 "compute_time": self.compute_time}     # the step's state with its forces: no call per number
        if s.rebuilt:                                   # the node rows of the new Verlet list
            state["rows"] = s.rows
        state.update(self.busy_report())
        return Field(fieldID, s.force.take(rows, axis=0), Location.NODE, time=time, indices=s.ids[rows], meta=state)

    def _surfaces_property(self, propID: str, objectID: Any) -> float:
        s = self._surface(objectID)
        if propID == "critical_time_step":
            return s.critical_time_step()
        if propID == "surface_node_rows":
            return s.node_rows()
        return {"contact_energy": s.energy, "max_penetration": s.max_depth, "contact_count": float(s.n_contacts),
                "dissipated_energy": s.dissipated, "detect_time": s.detect_time,
                "broad_phase_time": s.broad_phase_time, "broad_phase_rebuilds": float(s.rebuilds)}[propID]
