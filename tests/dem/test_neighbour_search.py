"""The neighbour-list rebuild (``build_sphere_pairs``): the rows a brute-force O(n^2) search finds, in rows by
i, on the single-search path (rows of at most CAND_CAP candidates) and on the path that searches a fuller row
again, with the shear history of touching pairs carried over."""
from __future__ import annotations

import numpy as np
import pytest

from apps.dem_app import kernels as K
from apps.dem_app.engine import BuiltinBackend
from apps.dem_app.packing import deposition_scene


def _landed(n: int = 1500) -> BuiltinBackend:
    scene, _ = deposition_scene(n, seed=5)
    b = BuiltinBackend(scene)
    b.step(3000)
    return b


def _build(b: BuiltinBackend, skin: float, pij=None, pf=None, start=None):
    return K.build_sphere_pairs(b.pos, b.rad, b.young, b.pois, b.tanphi, b.mat, skin, b.h, False,
                                b.pij if pij is None else pij, b.pf if pf is None else pf,
                                b.start if start is None else start, b.bij, b.bf, b.bstart)


def _brute(pos: np.ndarray, rad: np.ndarray, skin: float) -> set:
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    i, j = np.nonzero((d < rad[:, None] + rad[None] + skin) & np.triu(np.ones_like(d, bool), 1))
    return set(zip(i.tolist(), j.tolist()))


@pytest.mark.parametrize("skin_over_r", [0.5, 3.0])      # rows of <= 11 candidates; rows of up to ~40 (> CAND_CAP)
def test_rows_are_the_brute_force_pairs(skin_over_r):
    b = _landed()
    skin = skin_over_r * float(b.rad.min())
    pij, pf, start = _build(b, skin)
    rows = np.diff(start)
    assert (rows.max() > K.CAND_CAP) == (skin_over_r > 1)     # both paths of the fill pass are exercised
    assert np.all(pij[:, 0] == np.repeat(np.arange(len(b.rad)), rows))
    found = set(zip(pij[:, 0].tolist(), pij[:, 1].tolist()))
    assert len(found) == len(pij) and found == _brute(b.pos, b.rad, skin)
    ri, rj = b.rad[pij[:, 0]], b.rad[pij[:, 1]]
    kn = 2 * b.young[0] * ri * b.young[0] * rj / (b.young[0] * ri + b.young[0] * rj)
    assert np.allclose(pf[:, 6], kn, rtol=1e-15, atol=0)     # measured difference 0 (same harmonic mean)


def test_shear_history_follows_its_pair_into_the_new_rows():
    b = _landed()
    skin = 0.5 * float(b.rad.min())
    pij, pf, start = _build(b, skin)
    rng = np.random.default_rng(0)
    pij[:, 2] = rng.integers(0, 2, len(pij))
    pf[:, :6] = rng.normal(size=(len(pij), 6))
    new_pij, new_pf, _ = _build(b, 3.0 * float(b.rad.min()), pij, pf, start)   # wider: more rows, same pairs kept
    old = {(i, j): (t, h) for (i, j, t), h in zip(pij.tolist(), pf[:, :6])}
    for (i, j, t), h in zip(new_pij.tolist(), new_pf[:, :6]):
        if (i, j) in old and old[(i, j)][0]:
            assert t == 1 and np.array_equal(h, old[(i, j)][1])
        else:
            assert t == 0 and not h.any()
