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
    """Barycentric weights (3,) of ``point`` projected onto triangle ``tri`` (3, 3), clipped to the triangle
    (a contact on an edge or vertex region may lie just outside) and renormalised to sum to 1."""
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    d = point - tri[0]
    g = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    u, v = np.linalg.solve(g, np.array([d @ e1, d @ e2]))
    w = np.clip(np.array([1.0 - u - v, u, v]), 0.0, None)
    s = w.sum()
    return w / s if s > 0 else np.full(3, 1.0 / 3.0)
