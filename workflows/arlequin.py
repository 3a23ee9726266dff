"""Arlequin volume coupling (seed §2.4, Fig. 4b): a bridging zone where the FEM and the DEM both exist and
their energies are weighted, alpha_FEM + alpha_DEM = 1.

alpha_DEM ramps linearly from 0 on the DEM region's interior faces to 1 at depth ``zone`` (a product of the
ramps across each interior face, so it is 1 in the core and 0 outside the region; faces on the FEM's outer
boundary have no ramp). It is taken per FEM element, at the element's centroid: the FEM weights an element's
energy by alpha_FEM = 1 - alpha_DEM (its E scaled, in a block of its own), and a DEM contact's energy is
weighted by the alpha_DEM of the elements its branch crosses, in proportion to the length in each. Both
models therefore carry complementary shares of the same element-wise partition of the volume, and on a
lattice whose planes lie on the element faces a uniform strain stays an equilibrium (the patch test); the
ramp is piecewise constant by element layer, so a zone narrower than one element gives no bridging element
and the method falls back to master/slave (refused below: use that method).

Tie between the two displacement fields in the zone: strong here (every particle in the zone is a slave of the
FEM interpolation, as in master/slave); :class:`workflows.arlequin_penalty.ArlequinPenaltyCoupling` ties them by a
penalty per particle instead, with the DEM's energy weighted inside its own equilibrium. Why strong: in a
quasi-static run with the DEM relaxed each iteration, a strong tie needs no multiplier (Uzawa) iterations and
adds no stiffness, so the DEM time step stays its own critical step (a penalty kappa would add kappa V_p to
each zone particle's stiffness and shrink the step by sqrt(k / (k + kappa V_p))); the price is that the DEM
has no fluctuation of its own relative to the FEM field in the zone (the multipliers on the FEM nodal space
restricted to the zone would allow it). Because zone particles are slaves, every contact the DEM integrates
with a free particle lies where alpha_DEM = 1, and the weighted contacts join two slaves whose motion is
prescribed: weighting their forces in the sum sent to the FEM is the same as weighting them inside the DEM,
so the DEM app needs no per-particle weights for this formulation (a dynamic Arlequin would need the zone
masses weighted: not done).

Everything else (iterations, DEM relaxation, transfer through P^T, checks) is :class:`MasterSlaveCoupling`'s.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput

from .volume import Box, MasterSlaveCoupling


class ArlequinCoupling(MasterSlaveCoupling):
    """Master/slave with a bridging zone of width ``zone`` where both energies are weighted (linear alpha).

    >>> from workflows.arlequin import ArlequinCoupling
    >>> from workflows.volume import Box
    >>> ArlequinCoupling(None, None, region=Box((0, 0, 0), (1, 1, 1)), zone=0.0)
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: ArlequinCoupling.zone: a bridging zone of width 0 is the master/slave method: use MasterSlaveCoupling (--method master-slave), or a zone of at least one element
    """

    app_name = "volume-arlequin"
    description = "FEM and DEM overlapping in a bridging zone, energies weighted alpha_FEM + alpha_DEM = 1"

    def __init__(self, fem: Any, dem: Any, *, region: Box, zone: float, **options: Any):
        if not zone > 0:
            raise InvalidInput("ArlequinCoupling.zone: a bridging zone of width 0 is the master/slave method: use "
                               "MasterSlaveCoupling (--method master-slave), or a zone of at least one element")
        super().__init__(fem, dem, region=region, layer=float(zone), **options)
        self.zone = float(zone)

    def _element_alpha(self, pts: np.ndarray, conn: np.ndarray, t_lo: np.ndarray, t_hi: np.ndarray,
                       region: tuple, tol: float) -> np.ndarray:
        lo, hi, outer_lo, outer_hi = region
        x = pts[conn]
        inside = np.all((x >= lo - tol) & (x <= hi + tol), axis=(1, 2))
        c = x.mean(axis=1)
        ramp = np.ones_like(c)
        for k in range(3):
            if not outer_lo[k]:
                ramp[:, k] = np.minimum(ramp[:, k], (c[:, k] - lo[k]) / self.zone)
            if not outer_hi[k]:
                ramp[:, k] = np.minimum(ramp[:, k], (hi[k] - c[:, k]) / self.zone)
        alpha = np.where(inside, np.prod(np.clip(ramp, 0.0, 1.0), axis=1), 0.0)
        if not np.any((alpha > 1e-12) & (alpha < 1 - 1e-12)):
            raise InvalidInput(f"ArlequinCoupling.zone: no FEM element lies in the bridging zone of width {self.zone:.4g} "
                               f"(alpha is taken at element centroids): widen the zone to at least one element of the "
                               f"region, or use master/slave")
        return alpha

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        out["bridging_elements"] = len(getattr(self, "zone_cells", []))
        return out
