"""Arlequin with a penalty tie: the FEM and the DEM each keep their own displacement field in the bridging zone,
tied by a spring kappa per zone particle toward the FEM interpolation, and the DEM's energy is weighted by
alpha_DEM inside its own equilibrium.

Energy (quasi-static):
    Pi = sum_e (1 - alpha_e) W_e(u) + sum_c w_c W_c(x) + kappa / 2 sum_{p in zone} |x_p - (x0_p + (P u)_p)|^2 - f . u
- FEM: the zone elements' E is scaled by 1 - alpha (as :class:`ArlequinCoupling`), the core's removed.
- DEM: every bond's stiffness and strength are scaled by its weight w_c (alpha_DEM of the elements its branch
  crosses, 1 in the core: the DEM app's ``bond_weight``), so the DEM relaxes to the equilibrium of ITS weighted
  energy plus the ties. The zone particles are free (their rotations blocked, as the slaves', since the FEM
  gives no rotation) and move under their weighted contacts and their tie.
- Tie: penalty, per particle, kappa = ``penalty`` x the lattice's normal contact stiffness kN (the DEM app's
  ``tie_stiffness`` / ``tie_target_position``, its reaction ``tie_force``). Why penalty and per particle rather
  than Lagrange multipliers on the FEM nodal space of the zone: it needs no saddle-point solve (the FEM app
  factorises K once; multipliers would need Uzawa iterations or a bordered matrix no app holds) and it gives
  each particle a tie of its own, where coarse multipliers leave the particle-scale fluctuation free.
  The reaction on the FEM is -tie_force at the particles' reference points, sent through P^T: the same
  exact transpose as master/slave, so force and moment balance hold to round-off.
- Price, the time step: a tied particle's stiffness is sum k_contact + kappa on each axis, so the DEM's critical
  step shrinks by about sqrt(k / (k + kappa)) (k = 6 kN for a simple cubic particle with kT = kN); the DEM app
  rescales its step with it (reported: ``dem_time_step`` against ``dem_time_step_untied``).
- Price, the patch test: where alpha varies the weighted contact forces on a zone particle do not cancel under
  a uniform strain; the tie must carry the difference, so x_p - target = F / kappa: a ghost displacement of
  order (weighted force) / kappa. The strong tie (kappa -> infinity, :class:`ArlequinCoupling`) has none. The
  sweep ``mupif-lite bench scene arlequin-penalty`` prints kappa against that error, the DEM step and the
  iterations; :data:`DEFAULT_PENALTY` is chosen from it.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite import Field
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Location

from .arlequin import ArlequinCoupling
from .volume import CONTACT_MARGIN

DEFAULT_PENALTY = 100.0      # kappa / kN: see the sweep table in the README (three-point bending section)


class ArlequinPenaltyCoupling(ArlequinCoupling):
    """Arlequin with a per-particle penalty tie of ``penalty`` x kN (see the module docstring).

    >>> from workflows.arlequin_penalty import ArlequinPenaltyCoupling
    >>> from workflows.volume import Box
    >>> ArlequinPenaltyCoupling(None, None, region=Box((0, 0, 0), (1, 1, 1)), zone=0.1, penalty=0.0)
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: ArlequinPenaltyCoupling.penalty: kappa / kN must be > 0 (the tie's stiffness per particle in units of the lattice's normal contact stiffness), got 0.0; the strong tie is ArlequinCoupling
    """

    app_name = "volume-arlequin-penalty"
    description = "FEM and DEM overlapping in a bridging zone, weighted energies, tied by a penalty per particle"

    def __init__(self, fem: Any, dem: Any, *, penalty: float = DEFAULT_PENALTY, **options: Any):
        if not penalty > 0:
            raise InvalidInput(f"ArlequinPenaltyCoupling.penalty: kappa / kN must be > 0 (the tie's stiffness per particle "
                               f"in units of the lattice's normal contact stiffness), got {penalty}; the strong tie is "
                               f"ArlequinCoupling")
        super().__init__(fem, dem, **options)
        self.penalty = float(penalty)

    def _send_contact_weights(self) -> None:
        """Bond weights of every bonded pair (alpha_DEM share of its branch, 1 in the core) and the ties, once."""
        from scipy.spatial import cKDTree
        dem = self.apps["dem"]
        x, r = self.x0, self.rad
        pairs = cKDTree(x).query_pairs(2 * float(r.max()) * (1 + CONTACT_MARGIN), output_type="ndarray")
        near = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1) <= (r[pairs[:, 0]] + r[pairs[:, 1]]) * (1 + CONTACT_MARGIN)
        a, b = pairs[near, 0], pairs[near, 1]
        w = self._contact_weights(x[a], x[b])
        self.bond_weights = w
        dem.setField(Field("bond_weight", np.column_stack([a, b, w]).astype(float), Location.POINT))
        self.kn = self._normal_stiffness()
        self.kappa = self.penalty * self.kn
        self.dem_time_step_untied = self.dt_dem
        self.dem_critical_untied = float(dem.getProperty("critical_time_step", 0.0).value)
        dem.setField(Field("tie_stiffness", np.full(len(self.slaves), self.kappa), Location.PARTICLE, indices=self.slaves))
        self.dt_dem = float(dem.getProperty("time_step", 0.0).value)
        self.dem_critical = float(dem.getProperty("critical_time_step", 0.0).value)

    def _normal_stiffness(self) -> float:
        """kN of the lattice's bonds: E_mat r for equal spheres of one material (YADE's Ip2 harmonic mean)."""
        mats = self.dem_scene["materials"]
        ids = np.asarray(self.dem_scene["spheres"].get("material", np.zeros(len(self.x0), int)), int).reshape(-1)
        young = np.array([float(m["young"]) for m in mats])[ids]
        return float(np.median(young * self.rad))

    def _setup(self, fem_problem: dict[str, Any], dem_scene: dict[str, Any]) -> None:
        self.dem_scene = dem_scene
        super()._setup(fem_problem, dem_scene)

    # one round trip per relaxation, as master/slave: tie targets to x0 + u_s, the DEM relaxed in one solveStep
    # (weighted bonds + ties), the tie forces back
    slave_force_field = "tie_force"

    @property
    def relax_hint(self) -> str:
        return f"raise relax_max_steps, or lower the penalty (kappa / kN = {self.penalty:g} stiffens the tied particles)"

    def _slave_motion(self, u_s: np.ndarray) -> Field:
        return Field("tie_target_position", self.x0[self.slaves] + u_s, Location.PARTICLE, indices=self.slaves)

    def _slave_forces(self) -> np.ndarray:
        """The ties' reaction on the FEM at each zone particle: -(force of the spring on the particle)."""
        out = -super()._slave_forces()
        self.tie_gap = float(np.abs(out).max() / self.kappa) if len(out) else 0.0
        return out

    def coupling_step(self, n: int) -> dict[str, Any]:
        row = super().coupling_step(n)
        row["tie_gap_max"] = self.tie_gap        # largest |x_p - target|, m
        return row

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        out.update(penalty=getattr(self, "penalty", None), kappa=getattr(self, "kappa", None),
                   dem_time_step=getattr(self, "dt_dem", None), dem_time_step_untied=getattr(self, "dem_time_step_untied", None),
                   dem_critical_step=getattr(self, "dem_critical", None),
                   dem_critical_step_untied=getattr(self, "dem_critical_untied", None))
        if self.rows:
            out["tie_gap_max"] = max(r["tie_gap_max"] for r in self.rows)
        return out
