"""FE²: a nonlinear static FEM whose Gauss points take their stress and tangent from periodic DEM RVEs.

Per load step n (the FEM's TimeStep n): the FEM makes one Newton correction (solveStep), its Gauss-point
strains go down to the RVE farm, the RVE stresses and tangents come back (setField stress / tangent),
and the FEM's ``residual_norm`` decides whether to iterate again; when it meets ``rtol`` the RVE states
are committed (:meth:`workflows.rve_farm.RveFarm.commit`), so every trial strain of the next step starts
from the converged state of this one (a frictional RVE's answer does not depend on the Newton path).

Tangent per run (``tangent``):
- ``analytic``: eq. 17 (Voigt bound) of each RVE's current contact network.
- ``numerical``: forward (default) or central difference of the relaxed RVE (the farm's
  ``tangent_scheme``; strain step ``tangent_delta`` (the DEM app's default 1e-5), each of the six columns from the same relaxed
  state, relaxation to the DEM's relax_tol), symmetrised for the FEM's Cholesky factorisation.
- ``secant``: eq. 17 at zero strain scaled per Gauss point by the secant ratio (eps . sigma) /
  (eps . D17 . eps) of its current total strain and stress; no tangent is computed by the RVEs after
  the start.
Newton iterations per step are in every row (``newton``) and in the metrics.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite import InvalidInput, QuantitySpec, TimeStep
from mupif_lite.field import Field, Location

from .base import CouplingDiverged, Workflow
from .rve_farm import RveFarm, RvePoint

TANGENT_MODES = ("analytic", "numerical", "secant")


def secant_stiffness(d0: np.ndarray, eps: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """The initial stiffness ``d0`` scaled by the secant ratio (eps . sig) / (eps . d0 . eps) of the total
    strain and stress (d0 itself at zero strain or for a non-positive ratio): symmetric positive definite
    whenever d0 is, no RVE tangent needed."""
    den = float(eps @ d0 @ eps)
    ratio = float(eps @ sig) / den if den > 0 else 1.0
    return d0 * ratio if ratio > 0 and np.isfinite(ratio) else d0


class FE2(Workflow):
    """FE² with an :class:`RveFarm`; ``apps`` = {"fem": proxy of a FEM app}. See the module docstring.

    Example (two hex8 elements of frictionless simple cubic lattice RVEs, oedometric, in-process)::

    >>> from mupif_lite.workflow import AppSet
    >>> from workflows.scenes.uniaxial_strain import lattice_points, oedometer_problem
    >>> with AppSet("inprocess") as apps:
    ...     farm = RveFarm([apps.get("dem")], tangent="analytical")
    ...     fe2 = FE2({"fem": apps.get("fem")}, farm, progress=False)
    ...     fe2.initialize(steps=2, problem=oedometer_problem(strain=-1e-3, nsteps=2, layout="layered"),
    ...                    points=lattice_points(), materials=["lattice"] * 16)
    ...     summary = fe2.run()
    >>> [r["newton"] for r in summary["rows"]], summary["metrics"]["rve_runs"]
    ([1, 1], 1)
    """

    app_name = "fe2"
    state_attrs = ("strain", "stress", "tangent_gp", "newton_history", "strain_history", "residuals")
    description = "FE2: nonlinear static FEM with periodic DEM RVEs at its Gauss points"
    properties_out = [QuantitySpec("coupling_step", "global")]

    def __init__(self, apps: dict[str, Any], farm: RveFarm, out_dir: str | Path | None = None,
                 progress: bool | None = None):
        super().__init__(apps, out_dir=out_dir, progress=progress)
        self.farm = farm

    def _setup(self, problem: dict | None = None, points: list[RvePoint] | None = None,
               materials: list[str] | None = None, tangent: str = "analytic", rtol: float | None = None,
               max_newton: int = 30, fem_output: bool = False) -> None:
        if problem is None or points is None:
            raise InvalidInput("fe2.initialize: give problem (FEM nonlinear_static description) and points "
                               "(one RvePoint per Gauss point)")
        if tangent not in TANGENT_MODES:
            raise InvalidInput(f"fe2.initialize: tangent {tangent!r} is not one of {TANGENT_MODES}")
        if (tangent == "numerical") != (self.farm.tangent == "numerical"):
            raise InvalidInput(f"fe2.initialize: tangent {tangent!r} needs an RveFarm with tangent "
                               f"{'numerical' if tangent == 'numerical' else 'analytical'}, it has {self.farm.tangent!r}")
        rtol = float(problem.get("analysis", {}).get("rtol", 1e-6) if rtol is None else rtol)
        if not rtol > 0 or int(max_newton) < 1:
            raise InvalidInput(f"fe2.initialize: need rtol > 0 and max_newton >= 1, got {rtol}, {max_newton}")
        if problem.get("analysis", {}).get("type") != "nonlinear_static":
            raise InvalidInput("fe2.initialize: problem.analysis.type must be 'nonlinear_static'")
        self.tangent, self.rtol, self.max_newton = tangent, float(rtol), int(max_newton)
        fem = self.apps["fem"]
        opts = {"out_dir": str(self.out_dir / "fem")} if fem_output and self.out_dir is not None else {}
        fem.initialize(problem=problem, **opts)
        n_gauss = int(fem.getMetadata().extra["n_gauss"])
        if len(points) != n_gauss:
            raise InvalidInput(f"fe2.initialize: {len(points)} RVE points for {n_gauss} Gauss points")
        self.materials = list(materials) if materials is not None else [p.key for p in points]
        if len(self.materials) != n_gauss:
            raise InvalidInput(f"fe2.initialize: materials needs one name per Gauss point ({n_gauss})")
        self.an = problem["analysis"]
        self.farm.add_points(points)
        # step 0: the RVEs at zero strain give the first tangent (stress zero: the prestress is subtracted)
        self.strain = np.zeros((n_gauss, 6))
        self.stress, self.tangent_gp = self.farm.evaluate(self.strain)
        self.initial_tangent = self.tangent_gp.copy()
        # no commit: the committed state stays the one the farm relaxed at zero strain (a second relaxation
        # there would move the RVE by round-off, and a random packing amplifies such differences)
        self.farm_baseline = (list(self.farm.compute_s), self.farm.critical_s, self.farm.rve_evaluations)
        self._send(fem, self.stress, self.tangent_gp)
        self.newton_history: list[int] = []
        self.strain_history: list[np.ndarray] = []      # converged Gauss-point strains of every step

    def checkpoint_extra(self) -> dict[str, Any]:
        from .rve_farm_checkpoint import farm_state
        return {"farm": farm_state(self.farm), "base_evaluations": self.farm_baseline[2]}

    def restore_extra(self, tree: dict[str, Any], source: str) -> None:
        from .rve_farm_checkpoint import restore_farm
        restore_farm(self.farm, tree["farm"], source)
        # the workers' compute clocks restarted: farm times count from here, evaluations from the first run
        self.farm_baseline = (list(self.farm.compute_s), self.farm.critical_s, int(tree["base_evaluations"]))

    def _send(self, fem: Any, stress: np.ndarray, tangent: np.ndarray | None, extra: list[tuple] = ()) -> list:
        calls: list[tuple] = [("setField", Field("stress", stress, Location.GAUSS))]
        if tangent is not None:
            sym = 0.5 * (tangent + np.swapaxes(tangent, 1, 2))
            calls.append(("setField", Field("tangent", sym, Location.GAUSS)))
        return self.exchange("fem", [*calls, *extra])

    def time_step(self, n: int) -> TimeStep:
        dt = float(self.an.get("dt", 1.0))
        return TimeStep(n, n * dt, dt, float(self.steps) * dt)

    def coupling_step(self, n: int) -> dict[str, Any]:
        ts = self.time_step(n)
        want_tangent = self.tangent != "secant"
        residual, self.residuals = np.inf, []
        for it in range(1, self.max_newton + 1):
            strain = self.exchange("fem", [("solveStep", ts), ("getField", "strain", ts.time)])[1].values
            stress, tangent = self.farm.evaluate(strain, with_tangent=want_tangent)
            if self.tangent == "secant":
                tangent = np.array([secant_stiffness(d0, e, s) for d0, e, s in zip(self.initial_tangent, strain, stress)])
            self.strain, self.stress, self.tangent_gp = np.array(strain), stress, tangent
            residual = float(self._send(self.apps["fem"], stress, tangent,
                                        [("getProperty", "residual_norm", ts.time)])[-1].value)
            self.residuals.append(residual)
            if residual <= self.rtol:
                break
            if len(self.residuals) >= 5 and residual > 0.5 * self.residuals[-5]:   # not halved in 4 iterations
                raise CouplingDiverged(
                    f"fe2: Newton stagnates at step {n}: residual norms {', '.join(f'{r:.2e}' for r in self.residuals)} "
                    f"stay above rtol {self.rtol:g} (tangent {self.tangent}). Either the tangent is too far from the "
                    f"RVE's response (try tangent='numerical'), or the RVE stress is not a smooth function of the "
                    f"strain at this level (a small RVE's relaxed state jumps between nearby equilibria: use a larger "
                    f"rtol, larger RVEs or a tighter relax_tol)")
        else:
            raise CouplingDiverged(f"fe2: Newton did not converge in {self.max_newton} iterations at step {n} "
                                   f"(residual norms {', '.join(f'{r:.2e}' for r in self.residuals)} > rtol {self.rtol:g}; tangent {self.tangent})")
        self.farm.commit()
        self.farm.finish_step(ts)
        self.exchange("fem", [("finishStep", ts)])
        self.newton_history.append(it)
        self.strain_history.append(self.strain.copy())
        return self._row(n, it, residual)

    def _row(self, n: int, it: int, residual: float) -> dict[str, Any]:
        row: dict[str, Any] = {"step": n, "newton": it, "residual": residual, "residuals": list(self.residuals),
                               "rve_runs": self.farm.rve_runs}
        for name in dict.fromkeys(self.materials):
            rows = [g for g, m in enumerate(self.materials) if m == name]
            e, s = self.strain[rows].mean(0), self.stress[rows].mean(0)
            row[name] = {"eps_zz": float(e[2]), "sigma_zz": float(s[2]), "sigma_lateral": float(0.5 * (s[0] + s[1])),
                         "eps_lateral": float(0.5 * (e[0] + e[1]))}
        return row

    def progress_text(self, row: dict[str, Any]) -> str:
        return f"newton {row['newton']} residual {row['residual']:.1e}"

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        base, base_critical, base_evals = getattr(self, "farm_baseline", (self.farm.compute_s, self.farm.critical_s, 0))
        busy = [c - b for c, b in zip(self.farm.compute_s, base)]
        critical = self.farm.critical_s - base_critical
        wall = out["wall_s"]
        out.update(gauss_points=self.farm.gauss_points, rve_runs=self.farm.rve_runs,
                   rve_evaluations=self.farm.rve_evaluations, rve_evaluations_run=self.farm.rve_evaluations - base_evals,
                   workers=len(self.farm.workers), placement=self.farm.placement(),
                   worker_locations=self.farm.locations(), worker_losses=self.farm.losses,
                   dem_busy_s=busy, dem_critical_s=critical, tangent=self.tangent,
                   newton_iterations=list(getattr(self, "newton_history", [])),
                   newton_iterations_mean=float(np.mean(self.newton_history)) if getattr(self, "newton_history", None) else 0.0)
        # the farm computes in parallel: per farm call only its busiest worker is on the critical path
        out["overhead_fraction"] = 1.0 - (out.get("fem_s", 0.0) + critical) / wall if wall > 0 else 0.0
        return out
