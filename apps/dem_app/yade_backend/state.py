"""A YADE scene's dynamic state as plain arrays (no ``O.sceneToString`` blob): what ``YadeBackend.snapshot``
returns for the in-memory rollback and for a checkpoint alike, and what ``restore`` rebuilds the scene from.

- every body: position, orientation (x, y, z, w), velocity, angular velocity and momentum, reference
  position / orientation, blocked DOFs (bit mask, x = 1 ... Z = 32); facets also their vertices;
- every real interaction, grouped by geometry and physics class: the body ids, the periodic cell shift
  (``cellDist``), ``iterBorn`` / ``iterMadeReal`` and EVERY attribute of its geometry and physics
  (``dict()``): normal, contact point, penetration, the shear force that carries the contact's history,
  stiffnesses, and for CPM / cohesive laws their damage and bond state;
- permanent forces, the periodic cell (hSize, reference and previous sizes, velocity gradients), the
  integrator's previous velocity gradient, time and iteration (YADE's own are read-only: kept as offsets).

Restoring into a fresh scene of the same Scene (another process): the interactions are created virtual,
then given their geometry and physics objects; the collider re-sorts on the next step. YADE's energy
tracker (``O.energy``, only with ``track_energy``) has no Python setter and is not restored: dissipated
energies restart from the restore. Force summation order may differ from the original run's (interactions
are re-inserted), so a restored run follows the original to round-off, not bit for bit.
"""
from __future__ import annotations

from typing import Any

import numpy as np

_DOFS = "xyzXYZ"


def _mask(letters: str) -> int:
    return sum(1 << _DOFS.index(c) for c in letters)


def _letters(mask: int) -> str:
    return "".join(c for k, c in enumerate(_DOFS) if mask >> k & 1)


def _kind(v: Any) -> str:
    name = type(v).__name__
    return name if name in ("Vector3", "Quaternion", "Matrix3", "Vector3i", "Vector2", "Vector2i") else "scalar"


def _column(values: list, kind: str) -> np.ndarray:
    if kind == "scalar":
        return np.asarray(values)
    return np.array([list(v) if kind != "Matrix3" else np.array(v) for v in values], dtype=int if kind.endswith("i") else float)


def _value(y: Any, row: np.ndarray, kind: str) -> Any:
    if kind == "scalar":
        return row.item()
    if kind == "Quaternion":
        x, yy, z, w = (float(c) for c in row)
        return y.Quaternion(w, x, yy, z)
    if kind == "Matrix3":
        return y.Matrix3(*(float(c) for c in np.asarray(row).ravel()))
    if kind == "Vector3i":
        import yade
        return yade.Vector3i(*(int(c) for c in row))
    return getattr(y, kind, None)(*(float(c) for c in row)) if hasattr(y, kind) else tuple(row.tolist())


def _attrs(objs: list) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    dicts = [o.dict() for o in objs]
    kinds = {k: _kind(v) for k, v in dicts[0].items()}
    return {k: _column([d[k] for d in dicts], kinds[k]) for k in kinds}, kinds


def _perm_forces(O: Any, n: int) -> np.ndarray:
    # permF of a container that never had a permanent force segfaults (YADE 2023.02a): ask first
    if not O.forces.getPermForceUsed():
        return np.zeros((n, 3))
    return np.array([list(O.forces.permF(i)) for i in range(n)], float).reshape(-1, 3)


def snapshot(backend: Any) -> dict[str, Any]:
    """The state tree of ``backend``'s YADE scene (it must be active)."""
    y = backend._y
    O = y.O
    bodies = list(O.bodies)
    states = [b.state for b in bodies]
    out: dict[str, Any] = {
        "pos": np.array([list(s.pos) for s in states], float).reshape(-1, 3),
        "ori": np.array([list(s.ori) for s in states], float).reshape(-1, 4),
        "vel": np.array([list(s.vel) for s in states], float).reshape(-1, 3),
        "ang_vel": np.array([list(s.angVel) for s in states], float).reshape(-1, 3),
        "ang_mom": np.array([list(s.angMom) for s in states], float).reshape(-1, 3),
        "ref_pos": np.array([list(s.refPos) for s in states], float).reshape(-1, 3),
        "ref_ori": np.array([list(s.refOri) for s in states], float).reshape(-1, 4),
        "blocked": np.array([_mask(s.blockedDOFs) for s in states], np.int64),
        "facet_vertices": np.array([[list(v) for v in bodies[int(i)].shape.vertices] for i in backend._facet_ids],
                                   float).reshape(-1, 3, 3),
        "perm_force": _perm_forces(O, backend.n),
        "time": float(O.time) + backend._time_offset, "iteration": int(O.iter) + backend._iter_offset,
        "dt": float(O.dt), "newton_prev_vel_grad": np.array(backend._newton.prevVelGrad),
    }
    if O.periodic:
        c = O.cell.dict()
        out["cell"] = {k: np.array(c[k]) for k in ("hSize", "refHSize", "prevHSize", "trsf", "velGrad", "nextVelGrad",
                                                  "prevVelGrad")}
        out["cell"]["homoDeform"], out["cell"]["velGradChanged"] = int(c["homoDeform"]), bool(c["velGradChanged"])
    groups: dict[str, list] = {}
    for i in O.interactions:
        if i.isReal:
            groups.setdefault(f"{type(i.geom).__name__}+{type(i.phys).__name__}", []).append(i)
    out["interactions"] = {}
    for key, items in groups.items():
        geom, geom_kinds = _attrs([i.geom for i in items])
        phys, phys_kinds = _attrs([i.phys for i in items])
        out["interactions"][key] = {
            "ids": np.array([(i.id1, i.id2) for i in items], np.int64),
            "cell_dist": np.array([list(i.cellDist) for i in items], np.int64),
            "iters": np.array([(i.iterBorn, i.iterMadeReal) for i in items], np.int64) + backend._iter_offset,
            "geom": geom, "phys": phys, "geom_kinds": geom_kinds, "phys_kinds": phys_kinds}
    return out


def restore(backend: Any, tree: dict[str, Any]) -> None:
    """Rebuild ``backend``'s YADE scene state from :func:`snapshot`'s tree (same Scene; any process)."""
    from mupif_lite.errors import InvalidInput
    y = backend._y
    O, W = y.O, y.W
    bodies = O.bodies
    if np.shape(tree["pos"]) != (len(bodies), 3) or np.shape(tree["facet_vertices"])[0] != len(backend._facet_ids):
        raise InvalidInput(f"YADE restore: the state has {np.shape(tree['pos'])[0]} bodies and "
                           f"{np.shape(tree['facet_vertices'])[0]} facets, this scene {len(bodies)} and "
                           f"{len(backend._facet_ids)}: not a state of this scene")
    V, Q = y.Vector3, y.Quaternion
    for k, b in enumerate(bodies):
        s = b.state
        s.pos, s.vel, s.angVel, s.angMom = (V(*map(float, tree[a][k])) for a in ("pos", "vel", "ang_vel", "ang_mom"))
        s.refPos = V(*map(float, tree["ref_pos"][k]))
        s.ori, s.refOri = (_value(y, tree[a][k], "Quaternion") for a in ("ori", "ref_ori"))
        s.blockedDOFs = _letters(int(tree["blocked"][k]))
    for fid, verts in zip(backend._facet_ids, np.asarray(tree["facet_vertices"])):
        bodies[int(fid)].shape.vertices = [V(*map(float, v)) for v in verts]
    current = _perm_forces(O, backend.n)
    for i in np.flatnonzero(np.any(current != 0, axis=1) | np.any(np.asarray(tree["perm_force"]) != 0, axis=1)):
        O.forces.setPermF(int(i), V(*map(float, tree["perm_force"][i])))
    if "cell" in tree:
        c = tree["cell"]
        O.cell.hSize = _value(y, c["hSize"], "Matrix3")       # the setter resets the reference sizes: then those
        O.cell.updateAttrs({k: _value(y, c[k], "Matrix3") for k in ("refHSize", "prevHSize", "trsf", "velGrad",
                                                                    "nextVelGrad", "prevVelGrad")})
        O.cell.updateAttrs({"homoDeform": int(c["homoDeform"]), "velGradChanged": bool(c["velGradChanged"])})
    backend._newton.prevVelGrad = _value(y, tree["newton_prev_vel_grad"], "Matrix3")
    O.dt = float(tree["dt"])
    backend._time_offset = float(tree["time"]) - float(O.time)
    backend._iter_offset = int(tree["iteration"]) - int(O.iter)
    O.interactions.clear()
    create = y.utils.createInteraction
    import yade
    for key, g in tree["interactions"].items():
        geom_type, phys_type = key.split("+")
        geom_cls, phys_cls = getattr(W, geom_type), getattr(W, phys_type)
        gk, pk = g["geom_kinds"], g["phys_kinds"]
        for r, (id1, id2) in enumerate(np.asarray(g["ids"])):
            i = create(int(id1), int(id2), True)
            i.cellDist = yade.Vector3i(*(int(c) for c in g["cell_dist"][r]))
            geom, phys = geom_cls(), phys_cls()
            geom.updateAttrs({k: _value(y, np.asarray(g["geom"][k][r]), gk[k]) for k in gk})
            phys.updateAttrs({k: _value(y, np.asarray(g["phys"][k][r]), pk[k]) for k in pk})
            i.geom, i.phys = geom, phys
            i.updateAttrs({"iterBorn": int(g["iters"][r][0]) - backend._iter_offset,
                           "iterMadeReal": int(g["iters"][r][1]) - backend._iter_offset})
    backend._collider.doSort = True
