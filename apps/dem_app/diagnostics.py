"""Compiled diagnostics of the builtin engine: one pass over bodies and contacts, no temporaries.

:func:`unbalanced_ratio` is YADE's ``unbalancedForce()``: the mean |resultant| (contact + external +
gravity) over the spheres with a free translation, divided by the mean |contact force| over the real
contacts (sphere-sphere incl. live bonds, sphere-wall, sphere-facet). As a numba reduction it costs
~0.1 ms on 10k spheres, against ~6 ms for the numpy version it replaces (which built the rows of every
contact first), so a scene can ask for it after every chunk of steps.
"""
from __future__ import annotations

import numpy as np
from . import _numba_cache  # noqa: F401  (sets the cache folder before any @njit(cache=True))
from numba import njit


@njit(cache=True, error_model="numpy")
def unbalanced_ratio(force, ext_force, mass, gravity, blocked, pij, pf, bij, bf, bond_gone, won, wfs, fij, ff):
    """(mean |F_i + F_ext,i + m_i g| over free spheres) / (mean |F_contact| over real contacts);
    0 with neither, inf with an unbalanced sphere but no contact."""
    num = 0.0
    nfree = 0
    for i in range(force.shape[0]):
        if (blocked[i] & 7) != 7:
            r0 = force[i, 0] + ext_force[i, 0] + mass[i] * gravity[0]
            r1 = force[i, 1] + ext_force[i, 1] + mass[i] * gravity[1]
            r2 = force[i, 2] + ext_force[i, 2] + mass[i] * gravity[2]
            num += np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            nfree += 1
    total = 0.0
    count = 0
    for p in range(pij.shape[0]):        # sphere pairs: shear (0:3) and normal (12) force
        if pij[p, 2] != 0:
            total += np.sqrt(pf[p, 0] ** 2 + pf[p, 1] ** 2 + pf[p, 2] ** 2 + pf[p, 12] ** 2)
            count += 1
    for p in range(bij.shape[0]):        # bonds: the same layout
        if bij[p, 2] != bond_gone:
            total += np.sqrt(bf[p, 0] ** 2 + bf[p, 1] ** 2 + bf[p, 2] ** 2 + bf[p, 12] ** 2)
            count += 1
    for i in range(won.shape[0]):        # walls: shear (0:3) and normal (3)
        for w in range(won.shape[1]):
            if won[i, w] != 0:
                total += np.sqrt(wfs[i, w, 0] ** 2 + wfs[i, w, 1] ** 2 + wfs[i, w, 2] ** 2 + wfs[i, w, 3] ** 2)
                count += 1
    for p in range(fij.shape[0]):        # facets: shear (0:3) and normal (9)
        if fij[p, 2] != 0:
            total += np.sqrt(ff[p, 0] ** 2 + ff[p, 1] ** 2 + ff[p, 2] ** 2 + ff[p, 9] ** 2)
            count += 1
    mean_num = num / nfree if nfree else 0.0
    if count == 0 or total == 0.0:
        return np.inf if mean_num > 0 else 0.0
    return mean_num / (total / count)
