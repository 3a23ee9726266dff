"""Surface coupling (seed §2.3): a named part of the FEM boundary becomes the DEM's facets.

The facets follow the FEM displacement (their nodes are moved to x0 + u at the end of each coupling
step, so their velocity during the step is the FEM increment over the step); the force and moment the spheres
put on each facet (about its centroid) go back to the FEM as nodal loads on its three nodes that carry
exactly that force and moment (:func:`nodal_loads`), so the totals are the same on both sides.
Only interface rows cross the wire (Field ``indices``): the FEM node set is the boundary part of the
interface (``"boundary": True`` in the FEM problem's set), the DEM facet nodes are exactly those nodes.

Schemes (``scheme=``):
- ``staggered``: DEM with the facets at the last FEM displacement, then FEM with those forces (one round
  trip per app per step). It is unstable when the FEM interface compliance exceeds the contact compliance
  (the interface gain |G| > 1): the interface residual grows, or each increment reverses the previous
  one without decaying (a limit cycle bounded by contacts opening). Both are detected
  (:meth:`SurfaceCoupling._detect_oscillation`) and the run stops with :class:`CouplingDiverged` naming
  the implicit scheme.
- ``implicit``: per coupling step, fixed-point iterations on the interface displacement (linear
  predictor, then Aitken relaxation, or IQN-ILS with ``accelerator="iqn-ils"``) until
  ``|u_FEM - u_DEM|_inf <= atol + rtol * |u_FEM|_inf`` (default rtol 1e-2; the soil-tire scene uses 1e-3).
  Each iteration after the first rolls the DEM back to the start of the step through the Application
  API (``state_action`` snapshot / restore: in memory, in the same batch as the iteration's other calls,
  so still one round trip per app per iteration). The tolerance is relative to the interface
  displacement, not the step's increment: frictional contacts switching between stick and slip make
  the DEM's response piecewise linear on a fine scale (measured on the demo block at rest: the force
  slope varies +-30 % between 1e-8 m perturbations), which leaves a residual floor near 0.4 % of |u|.

Quasi-static DEM (``relax_tol=``): the DEM app relaxes after the k steps of each solveStep, facets held,
until its unbalanced-force ratio is <= relax_tol (at most relax_max extra steps); rows carry
``unbalanced_force`` and ``relax_steps``, the metrics ``relax_capped_steps`` (steps that hit the cap).

Checks kept per step (summary metrics): force and moment balance between the DEM facet forces/moments
and the FEM nodal loads, the interface work on both sides (trapezoidal rule over the steps).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mupif_lite import Field, Property, TimeStep
from mupif_lite.errors import InvalidInput

from .base import CouplingDiverged, Workflow, subcycling

SCHEMES = ("staggered", "implicit")
INTERFACE_SET = "coupling_interface"
DETECT_VISIBLE = 0.01
DETECT_GROWTH_STEPS = 3
OMEGA_MIN = 1e-4


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: the boundary nodes inside it form the interface."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


def interface_set(problem: dict[str, Any], interface: None | str | Box) -> tuple[dict[str, Any], str]:
    """The FEM problem with the interface node set added (boundary nodes only) and the objectID to use."""
    if interface is None:
        return problem, "surface"
    sets = dict(problem.get("sets", {}))
    if isinstance(interface, Box):
        spec = {"box": [list(interface.lo), list(interface.hi)]}
    elif isinstance(interface, str):
        if interface not in sets:
            raise InvalidInput(f"SurfaceCoupling.interface: node set {interface!r} is not in the FEM problem's sets "
                               f"({sorted(sets)})")
        spec = sets[interface]
        spec = dict(spec) if isinstance(spec, dict) else {"nodes": spec}
    else:
        raise InvalidInput(f"SurfaceCoupling.interface: expected None (all the boundary), a node set name or a Box, "
                           f"got {type(interface).__name__}")
    sets[INTERFACE_SET] = dict(spec, boundary=True)
    return dict(problem, sets=sets), INTERFACE_SET


class SurfaceCoupling(Workflow):
    """FEM body + DEM spheres coupled through the FEM's boundary facets (staggered or implicit).

    A tiny in-process example: four spheres resting on an elastic block's top face.

    >>> import numpy as np
    >>> from mupif_lite.meshgen import box_mesh
    >>> from mupif_lite.workflow import AppSet
    >>> mesh = box_mesh("hex8", (0.02, 0.02, 0.01), (1, 1, 1))
    >>> problem = {"mesh": {"points": mesh.points, "cells": [[n, c] for n, c in mesh.cells]},
    ...            "materials": {"m": {"young": 1e7, "poisson": 0.3}},
    ...            "sets": {"base": {"box": [[-1, -1, -1e-9], [1, 1, 1e-9]]}},
    ...            "bcs": [{"set": "base", "dofs": ["x", "y", "z"], "values": [0, 0, 0]}]}
    >>> centres = np.array([[0.005, 0.005, 0.0125], [0.015, 0.005, 0.0125], [0.005, 0.015, 0.0125], [0.015, 0.015, 0.0125]])
    >>> scene = {"materials": [{"young": 1e6, "density": 2600.0}], "spheres": {"center": centres, "radius": np.full(4, 0.0025)},
    ...          "engines": {"gravity": (0.0, 0.0, -9.81), "damping": 0.4}}
    >>> with AppSet("inprocess") as apps:
    ...     wf = SurfaceCoupling(apps.get("fem"), apps.get("dem"), interface=Box((-1, -1, 0.0099), (1, 1, 1)),
    ...                          scheme="implicit", substeps=10, progress=False)
    ...     wf.initialize(fem_problem=problem, dem_scene=scene, steps=5)
    ...     s = wf.run()
    >>> s["metrics"]["coupling_steps"], s["metrics"]["force_balance_rel"] < 1e-10
    (5, True)
    """

    app_name = "surface-coupling"
    state_attrs = ("u_dem", "u_dem_prev", "u_fem", "f_prev", "accelerator", "work_dem", "work_fem", "_last_increment",
                   "_gains", "_residuals", "_growth")
    description = "FEM boundary facets in a DEM scene: staggered or implicit (Aitken) surface coupling"

    def __init__(self, fem: Any, dem: Any, *, interface: None | str | Box = None, scheme: str = "staggered",
                 substeps: int | None = None, dt_coupling: float | None = None, rtol: float = 1e-2,
                 atol: float = 1e-12, max_iter: int = 60, accelerator: str = "aitken", detect_window: int = 8,
                 detect_gain: float = 0.9, output_every: int = 0, unbalanced_every: int = 1,
                 relax_tol: float | None = None, relax_chunk: int = 10, relax_max: int = 1000, out_dir: Any = None,
                 progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, out_dir=out_dir, progress=progress)
        if scheme not in SCHEMES:
            raise InvalidInput(f"SurfaceCoupling.scheme: {scheme!r} is not one of {SCHEMES}")
        if not (rtol > 0 and atol >= 0 and int(max_iter) >= 1 and int(detect_window) >= 2):
            raise InvalidInput("SurfaceCoupling: needs rtol > 0, atol >= 0, max_iter >= 1 and detect_window >= 2")
        if accelerator not in ACCELERATORS:
            raise InvalidInput(f"SurfaceCoupling.accelerator: {accelerator!r} is not one of {sorted(ACCELERATORS)}")
        self.interface, self.scheme, self.accelerator_name = interface, scheme, accelerator
        self.k_given, self.dt_given = substeps, dt_coupling
        self.rtol, self.atol, self.max_iter = float(rtol), float(atol), int(max_iter)
        self.detect_window, self.detect_gain = int(detect_window), float(detect_gain)
        self.output_every, self.unbalanced_every = int(output_every), max(1, int(unbalanced_every))
        # quasi-static soil: after its k steps the DEM relaxes with the facets held until its unbalanced-force
        # ratio is <= relax_tol (chunks of relax_chunk steps, at most relax_max extra steps per solveStep)
        self.relax = None if relax_tol is None else {"step_relax_tol": float(relax_tol),
                                                      "step_relax_chunk": int(relax_chunk), "step_relax_max": int(relax_max)}

    # --- setup ---------------------------------------------------------------------------------------
    def _setup(self, fem_problem: dict[str, Any], dem_scene: dict[str, Any], fem_steps: int | None = None) -> None:
        """``fem_steps``: the FEM's pseudo-time runs 1..fem_steps over the run (default: steps), the time
        axis of its load functions (as an OOFEM deck's step numbers)."""
        fem, dem = self.apps["fem"], self.apps["dem"]
        problem, self.fem_object = interface_set(fem_problem, self.interface)
        out = str(self.out_dir) if self.out_dir is not None else None
        fem.initialize(problem=problem, out_dir=out)
        surface = fem.getField("position", 0.0, objectID="surface")
        wire_ids = np.asarray(fem.getField("position", 0.0, objectID=self.fem_object).indices, np.int64)
        tris_fem = np.asarray(surface.indices)[np.asarray(surface.mesh.cells[0][1])]
        on = np.zeros(int(max(tris_fem.max(), wire_ids.max(initial=0))) + 1, bool)
        on[wire_ids] = True
        tris_fem = tris_fem[on[tris_fem].all(axis=1)]
        if not len(tris_fem):
            raise InvalidInput(f"SurfaceCoupling.interface: {self.interface!r} contains no boundary triangle of the FEM mesh")
        self.fem_ids, local = np.unique(tris_fem, return_inverse=True)
        self.tris = local.reshape(-1, 3)
        self.wire_rows = np.searchsorted(wire_ids, self.fem_ids)     # facet node -> row of the FEM's set field
        pos = {int(i): r for i, r in zip(surface.indices, range(len(surface.indices)))}
        self.x0 = np.asarray(surface.values)[[pos[int(i)] for i in self.fem_ids]]
        scene = dict(dem_scene, facets={"nodes": self.x0, "triangles": self.tris})
        dem.initialize(scene=scene, out_dir=out, vtk_every=1, **(self.relax or {}))
        dt_dem = float(dem.getProperty("time_step", 0.0).value)
        fem_meta = fem.getMetadata().extra
        fem_crit = fem.getCriticalTimeStep() if fem_meta.get("analysis") == "explicit" else float("inf")
        self.sub = subcycling(dt_dem, dem.getCriticalTimeStep(), self.k_given, self.dt_given, fem_crit)
        self.fem_steps = int(fem_steps or self.steps)
        m = len(self.fem_ids)
        self.u_dem = np.zeros((m, 3))       # where the DEM's facets are (displacement from x0)
        self.u_dem_prev = np.zeros((m, 3))
        self.u_fem = np.zeros((m, 3))       # the FEM's interface displacement
        self.f_prev = np.zeros((m, 3))
        self.accelerator = ACCELERATORS[self.accelerator_name]()
        self.work_dem = self.work_fem = 0.0
        self._last_increment: np.ndarray | None = None
        self._gains: list[float] = []
        self._residuals: list[float] = []
        self._growth = 0

    def dem_time_step(self, n: int) -> TimeStep:
        dt = self.sub.dt
        return TimeStep(n, n * dt, dt, self.steps * dt)

    def fem_time_step(self, n: int) -> TimeStep:
        h = self.fem_steps / self.steps
        return TimeStep(n, n * h, h, float(self.fem_steps))

    # --- hooks for scenes ----------------------------------------------------------------------------
    def fem_probes(self, n: int) -> list[tuple]:
        """Extra FEM calls appended to the step's (final) FEM batch; results go to :meth:`record_probes`."""
        return []

    def record_probes(self, row: dict[str, Any], results: list[Any]) -> None:
        pass

    # --- one coupling step ---------------------------------------------------------------------------
    def coupling_step(self, n: int) -> dict[str, Any]:
        if self.scheme == "staggered":
            res = self._staggered(n)
        else:
            res = self._implicit(n)
        return self._finish(n, res)

    def _dem(self, n: int, u: np.ndarray, state: str | None = None, finish: bool = False) -> dict[str, Any]:
        """One DEM round trip: (roll back,) move the facets to x0 + u, step, read the interface forces."""
        t = self.dem_time_step(n)
        calls: list[tuple] = [("setProperty", Property("state_action", state))] if state else []
        calls += [("setField", Field("facet_node_position", self.x0 + u, time=t.time)), ("solveStep", t),
                  ("getField", "facet_force", t.time), ("getField", "facet_moment", t.time)]
        sample = self.relax is not None or n % self.unbalanced_every == 0 or n == self.steps
        extra = [("getProperty", "unbalanced_force", t.time)] if sample else []
        extra += [("getProperty", "relaxation_steps", t.time)] if self.relax is not None else []
        calls += extra
        out = self.exchange("dem", calls + ([("finishStep", t)] if finish else []))[len(calls) - 2 - len(extra):]
        facet_f, facet_m = np.asarray(out[0].values), np.asarray(out[1].values)
        relaxed = int(out[3].value) if self.relax is not None else 0
        # the last DEM step's forces act on the facets before its final move of 1/k of the step's increment
        # (after relaxation steps: at their final place)
        x_eval = self.x0 + u - (0.0 if relaxed else (u - self.u_dem) / self.sub.k)
        return {"node_f": nodal_loads(x_eval, self.tris, facet_f, facet_m), "facet_f": facet_f, "facet_m": facet_m,
                "x_eval": x_eval, "unbalanced": float(out[2].value) if sample else None, "relax_steps": relaxed}

    def _fem(self, n: int, f: np.ndarray, probes: list[tuple], finish: bool = False) -> tuple[np.ndarray, list[Any]]:
        """One FEM round trip: the facet node forces as nodal loads, a solve, the interface displacement."""
        t = self.fem_time_step(n)
        load = Field("external_force", f, indices=self.fem_ids, meta={"mode": "replace"}, time=t.time)
        calls = [("setField", load), ("solveStep", t), ("getField", "displacement", t.time, self.fem_object), *probes]
        out = self.exchange("fem", calls + ([("finishStep", t)] if finish else []))
        return np.asarray(out[2].values)[self.wire_rows], out[3:3 + len(probes)]

    def _output_step(self, n: int) -> bool:
        return self.out_dir is not None and (n == self.steps or (self.output_every > 0 and n % self.output_every == 0))

    def _staggered(self, n: int) -> dict[str, Any]:
        u_start, u = self.u_dem.copy(), self.u_fem.copy()
        finish = self._output_step(n)
        dem = self._dem(n, u, finish=finish)
        u_fem, probes = self._fem(n, dem["node_f"], self.fem_probes(n), finish=finish)
        self._detect_oscillation(n, u_fem - self.u_fem)
        return dict(u_start=u_start, u_dem=u, u_fem=u_fem, dem=dem, probes=probes, iterations=1,
                    residual=float(np.abs(u_fem - u).max()))

    def _implicit(self, n: int) -> dict[str, Any]:
        u_start = self.u_dem.copy()
        u = u_start + (u_start - self.u_dem_prev)        # linear predictor
        acc = self.accelerator
        acc.start()
        for it in range(1, self.max_iter + 1):
            dem = self._dem(n, u, "snapshot" if it == 1 else "restore")
            u_fem, probes = self._fem(n, dem["node_f"], self.fem_probes(n))
            r = u_fem - u
            residual = float(np.abs(r).max())
            limit = self.atol + self.rtol * float(np.abs(u_fem).max())
            if residual <= limit:
                break
            u = acc.next(u, u_fem, r)
        else:
            raise CouplingDiverged(
                f"implicit surface coupling ({acc.name}): not converged at coupling step {n} after {self.max_iter} "
                f"iterations (interface residual {residual:.3e} m > {limit:.3e} m); raise max_iter, loosen rtol, "
                f"take smaller coupling steps or use another accelerator ({', '.join(ACCELERATORS)})")
        acc.finish()
        if self._output_step(n):
            self.exchange("dem", [("finishStep", self.dem_time_step(n))])
            self.exchange("fem", [("finishStep", self.fem_time_step(n))])
        return dict(u_start=u_start, u_dem=u, u_fem=u_fem, dem=dem, probes=probes, iterations=it, residual=residual)

    def _detect_oscillation(self, n: int, increment: np.ndarray) -> None:
        """Staggered instability, two signatures (either stops the run):

        - growth: the interface residual (here the increment d_n) grew by > 10 % for
          ``DETECT_GROWTH_STEPS`` steps running and now exceeds the interface displacement itself
          (measured: a soft tire, E = 1e6, reaches 1.4x at step 6 and 10 m at step 13; a stable run stays
          near 1/steps of it);
        - sustained reversal: each increment reverses the previous one with a gain
          g = -(d_n . d_n-1) / |d_n-1|^2, mean >= ``detect_gain`` and all >= 0.5 over ``detect_window``
          steps, with an amplitude above DETECT_VISIBLE of the interface displacement (a limit cycle
          bounded by contacts opening: the demo block at E = 2e6 gives window means 0.97-1.03, stable
          E = 2e7 0.4-0.7; at rest the DEM noise alone, 1e-10 m against 5e-7, can reverse with gain 0.9).
        """
        prev = self._last_increment
        self._last_increment = increment.copy()
        size, scale = float(np.abs(increment).max()), float(np.abs(self.u_fem + increment).max())
        grew = bool(self._residuals) and size > 1.1 * self._residuals[-1]
        self._growth = self._growth + 1 if grew else 0
        self._residuals = (self._residuals + [size])[-max(self.detect_window, DETECT_GROWTH_STEPS + 1):]
        if self._growth >= DETECT_GROWTH_STEPS and size > scale:
            start = self._residuals[-DETECT_GROWTH_STEPS - 1]
            self._diverged(n, f"the interface residual grew from {start:.3e} to {size:.3e} m over "
                              f"{DETECT_GROWTH_STEPS} steps and exceeds the interface displacement ({scale:.3e} m)")
        norm_prev = float(np.vdot(prev, prev)) if prev is not None else 0.0
        if norm_prev <= self.atol ** 2:
            return
        self._gains = (self._gains + [-float(np.vdot(increment, prev)) / norm_prev])[-self.detect_window:]
        g = np.array(self._gains)
        if (len(g) == self.detect_window and g.mean() >= self.detect_gain and g.min() >= 0.5
                and size > DETECT_VISIBLE * scale):
            self._diverged(n, f"over the last {self.detect_window} steps every interface increment reversed the "
                              f"previous one (mean gain {g.mean():.2f}, residual {self._residuals[-self.detect_window]:.3e}"
                              f" -> {size:.3e} m, not decaying)")

    def _diverged(self, n: int, what: str) -> None:
        raise CouplingDiverged(
            f"staggered surface coupling oscillates at coupling step {n}: {what}; the FEM interface compliance "
            f"exceeds the contact compliance. Use the implicit scheme (scheme='implicit', --scheme implicit)")

    def _finish(self, n: int, res: dict[str, Any]) -> dict[str, Any]:
        f, facet_f, facet_m = res["dem"]["node_f"], res["dem"]["facet_f"], res["dem"]["facet_m"]
        fb, mb = balance(res["dem"]["x_eval"], self.tris, f, facet_f, facet_m)
        self.work_dem -= float(np.sum(0.5 * (f + self.f_prev) * (res["u_dem"] - res["u_start"])))
        self.work_fem += float(np.sum(0.5 * (f + self.f_prev) * (res["u_fem"] - self.u_fem)))
        self.f_prev = f
        self.u_dem_prev, self.u_dem, self.u_fem = res["u_start"], res["u_dem"], res["u_fem"]
        total = f.sum(axis=0)
        row = {"step": n, "time": self.dem_time_step(n).time, "iterations": res["iterations"],
               "interface_residual": res["residual"], "force_x": float(total[0]), "force_y": float(total[1]),
               "force_z": float(total[2]), "force_balance_rel": fb, "moment_balance_rel": mb,
               "unbalanced_force": res["dem"]["unbalanced"], "relax_steps": res["dem"]["relax_steps"],
               "dem_steps": res["iterations"] * self.sub.k + res["dem"]["relax_steps"], "work_dem": self.work_dem, "work_fem": self.work_fem,
               "max_interface_displacement": float(np.abs(self.u_fem).max())}
        self.record_probes(row, res["probes"])
        return row

    def progress_text(self, row: dict[str, Any]) -> str:
        unbalanced = row["unbalanced_force"]
        return (f"it {row['iterations']}" + (f" unbal {unbalanced:.2g}" if unbalanced is not None else "")
                + (f" relax {row['relax_steps']}" if self.relax is not None else ""))

    def metrics(self) -> dict[str, Any]:
        out = super().metrics()
        out.update(scheme=self.scheme, dem_steps=sum(r["dem_steps"] for r in self.rows), dem_substeps=self.sub.k,
                   dem_dt=self.sub.dt_dem, dem_dt_critical=self.sub.dt_dem_critical, facets=len(self.tris),
                   interface_nodes=len(self.fem_ids))
        if self.rows:
            out["force_balance_rel"] = max(r["force_balance_rel"] for r in self.rows)
            out["moment_balance_rel"] = max(r["moment_balance_rel"] for r in self.rows)
            out["interface_energy_rel"] = interface_energy_rel(self.work_dem, self.work_fem)
            out["work_dem"], out["work_fem"] = self.work_dem, self.work_fem
            its = [r["iterations"] for r in self.rows]
            out["iterations_mean"], out["iterations_max"] = float(np.mean(its)), int(max(its))
            out["unbalanced_force_max"] = max(r["unbalanced_force"] for r in self.rows if r["unbalanced_force"] is not None)
            if self.relax is not None:
                tol, cap = self.relax["step_relax_tol"], self.relax["step_relax_max"]
                relaxed = [r["relax_steps"] for r in self.rows]
                out.update(relax_tol=tol, relax_max=cap, relax_steps_total=int(sum(relaxed)),
                           relax_steps_max=int(max(relaxed)),
                           relax_capped_steps=sum(r["unbalanced_force"] > tol for r in self.rows))
        return out


class Aitken:
    """Fixed-point iterations with Aitken's dynamic relaxation (Irons-Tuck / Kuettler-Wall): one scalar
    factor from two successive residuals, kept in [OMEGA_MIN, 1]; the last factor starts the next step."""

    name = "aitken"

    def __init__(self, omega: float = 0.5):
        self.omega = omega

    def start(self) -> None:
        self.r_old: np.ndarray | None = None
        self.omega = min(max(self.omega, OMEGA_MIN), 1.0)

    def next(self, u: np.ndarray, u_fem: np.ndarray, r: np.ndarray) -> np.ndarray:
        if self.r_old is not None:
            dr = (r - self.r_old).ravel()
            denom = float(dr @ dr)
            if denom > 0:
                self.omega = min(max(-self.omega * float(self.r_old.ravel() @ dr) / denom, OMEGA_MIN), 1.0)
        self.r_old = r
        return u + self.omega * r

    def finish(self) -> None:
        pass


class IQNILS:
    """Interface quasi-Newton with an inverse Jacobian from least squares (IQN-ILS, Degroote et al. 2009):
    the residual and FEM-output differences of this step and the last ``reuse`` steps give the update
    u = u_fem + W c with c = argmin |V c + r|. Unlike one Aitken factor it damps every interface mode at
    its own rate, which a soft body whose contacts open and close needs."""

    name = "iqn-ils"

    def __init__(self, omega: float = 0.1, reuse: int = 4):
        self.omega, self.reuse = omega, reuse
        self.old: list[tuple[list[np.ndarray], list[np.ndarray]]] = []

    def start(self) -> None:
        self.v: list[np.ndarray] = []
        self.w: list[np.ndarray] = []
        self.prev: tuple[np.ndarray, np.ndarray] | None = None

    def next(self, u: np.ndarray, u_fem: np.ndarray, r: np.ndarray) -> np.ndarray:
        if self.prev is not None:
            self.v.insert(0, (r - self.prev[0]).ravel())
            self.w.insert(0, (u_fem - self.prev[1]).ravel())
        self.prev = (r, u_fem)
        v = self.v + [c for vs, _ in self.old for c in vs]
        w = self.w + [c for _, ws in self.old for c in ws]
        if not v:
            return u + self.omega * r
        keep = min(len(v), r.size)
        vm, wm = np.stack(v[:keep], 1), np.stack(w[:keep], 1)
        c = np.linalg.lstsq(vm, -r.ravel(), rcond=1e-12)[0]
        u_new = u_fem + (wm @ c).reshape(u.shape)
        if np.abs(u_new - u).max() < 1e-3 * np.abs(r).max():
            # the differences went linearly dependent (the model's fixed point is the current iterate while
            # the residual is not zero): restart from a relaxed step
            self.v, self.w, self.old = [], [], []
            return u + self.omega * r
        return u_new

    def finish(self) -> None:
        if self.v and self.reuse > 0:
            self.old = ([(self.v, self.w)] + self.old)[:self.reuse]


ACCELERATORS = {"aitken": Aitken, "iqn-ils": IQNILS}


def nodal_loads(nodes: np.ndarray, tris: np.ndarray, facet_f: np.ndarray, facet_m: np.ndarray) -> np.ndarray:
    """FEM nodal loads carrying each facet's force F and moment M (about its centroid) exactly: per facet
    the least-squares (minimum-norm) node forces f_i = F/3 + lam x r_i with J lam = M, where r_i are the
    nodes about the centroid and J = sum(|r_i|^2 I - r_i r_i^T) (sum f_i = F and sum r_i x f_i = M)."""
    x = nodes[tris]                                      # (k, 3, 3)
    r = x - x.mean(axis=1, keepdims=True)
    j = np.einsum("kn,ab->kab", (r * r).sum(axis=2), np.eye(3)) - np.einsum("kna,knb->kab", r, r)
    lam = np.linalg.solve(j, facet_m[..., None])[..., 0]
    per_node = facet_f[:, None, :] / 3.0 + np.cross(lam[:, None, :], r)
    out = np.zeros_like(nodes)
    np.add.at(out, tris, per_node)
    return out


def balance(nodes: np.ndarray, tris: np.ndarray, node_f: np.ndarray, facet_f: np.ndarray,
            facet_m: np.ndarray) -> tuple[float, float]:
    """Relative differences of the total force and the moment about the nodes' centroid between the FEM
    nodal loads (``node_f`` at ``nodes``) and the DEM facet forces / moments (about each facet centroid)."""
    origin = nodes.mean(axis=0)
    f_fem, f_dem = node_f.sum(axis=0), facet_f.sum(axis=0)
    m_fem = np.cross(nodes - origin, node_f).sum(axis=0)
    centroids = nodes[tris].mean(axis=1) - origin
    m_dem = (np.cross(centroids, facet_f) + facet_m).sum(axis=0)
    size = float(np.ptp(nodes, axis=0).max()) or 1.0
    f_scale = float(np.linalg.norm(facet_f, axis=1).sum())
    if f_scale == 0.0:
        return 0.0, 0.0
    fb = float(np.linalg.norm(f_fem - f_dem)) / f_scale
    mb = float(np.linalg.norm(m_fem - m_dem)) / (f_scale * size)
    return fb, mb


def interface_energy_rel(work_on_dem: float, work_on_fem: float) -> float:
    """|W_on_DEM + W_on_FEM| / max(|W|): the interface passes the work from one side to the other."""
    scale = max(abs(work_on_dem), abs(work_on_fem))
    return abs(work_on_dem + work_on_fem) / scale if scale > 0 else 0.0
