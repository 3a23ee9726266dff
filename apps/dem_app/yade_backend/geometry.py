"""Triangle helpers for facets driven by FE nodes (numpy only, no YADE)."""
from __future__ import annotations

import numpy as np


def incenter_weights(tri: np.ndarray) -> np.ndarray:
    """(k, 3, 3) triangles -> (k, 3) barycentric weights of the incentres (side lengths opposite each vertex).

    YADE's Facet keeps its vertices relative to the incentre (Ig2_Facet_Sphere tests edges against the
    inscribed radius around the local origin), so a deformed facet is re-centred there.
    """
    a = np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1)
    b = np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1)
    c = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)
    w = np.stack([a, b, c], axis=1)
    return w / w.sum(axis=1, keepdims=True)


def barycentric(tri: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Barycentric weights of points projected onto triangles, clipped to the triangle (a contact on an
    edge or vertex region may lie just outside) and renormalised to sum to 1: ``tri`` (3, 3) and ``point``
    (3,) give (3,); ``tri`` (k, 3, 3) and ``point`` (k, 3) give (k, 3)."""
    tri, point = np.asarray(tri, float), np.asarray(point, float)
    if tri.ndim == 2:
        return barycentric(tri[None], point[None])[0]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d = point - tri[:, 0]
    dot = lambda a, b: np.einsum("kd,kd->k", a, b)
    g11, g12, g22 = dot(e1, e1), dot(e1, e2), dot(e2, e2)
    r1, r2 = dot(d, e1), dot(d, e2)
    det = g11 * g22 - g12 * g12
    u, v = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
    w = np.clip(np.stack([1.0 - u - v, u, v], axis=1), 0.0, None)
    s = w.sum(axis=1, keepdims=True)
    return np.where(s > 0, w / np.where(s > 0, s, 1.0), 1.0 / 3.0)


def rigid_fit(points: np.ndarray, velocities: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion of triangles: (k, 3, 3) node positions and velocities, (k, 3) reference
    points -> (k, 3) velocity of the reference point and (k, 3) angular velocity, minimising
    sum_i |v_i - (v_ref + w x (x_i - ref))|^2. Exact for a rigidly moving triangle (translation + rotation)."""
    r = points - ref[:, None, :]
    k = len(points)
    a = np.zeros((k, 9, 6))
    for i in range(3):
        a[:, 3 * i:3 * i + 3, :3] = np.eye(3)
        x, y, z = r[:, i, 0], r[:, i, 1], r[:, i, 2]
        # -[r]x, so that a @ (v, w) = v + w x r
        a[:, 3 * i, 4], a[:, 3 * i, 5] = z, -y
        a[:, 3 * i + 1, 3], a[:, 3 * i + 1, 5] = -z, x
        a[:, 3 * i + 2, 3], a[:, 3 * i + 2, 4] = y, -x
    sol = np.einsum("kij,kj->ki", np.linalg.pinv(a), velocities.reshape(k, 9))
    return sol[:, :3], sol[:, 3:]
