"""`mupif-lite bench scene wave-zone`: the FEM - DEM - FEM bar of :mod:`.wave_bar` with an OVERLAP ZONE of
width W spacings at each interface, both models present in it, explicit dynamics; the spurious reflection of
master/slave and of Arlequin for a pulse shorter than the zone, over zone width (matched impedances: any
reflection is spurious).

    mupif-lite bench scene wave-zone [--widths 0 1 2 4 8 16 32] [--methods master-slave arlequin] [--pulse 10]
                                     [--penalties 1 ...] [--process] [--json FILE]

Bar (units: d = 2 r = 0.02 m, c = d sqrt(kN / m)): FEM piece 1 on [0, z1], the chain on [z0, b], FEM piece 2 on
[b - W, b + 35 d]; zone 1 = [z0 = W + 60 d, z1 = z0 + W d], zone 2 = [b - W d, b], b = z1 + 40 d + W d. h = d (the FEM stations sit on the
particles), hex8 one element across, nu = 0, lateral DOFs fixed, lumped mass, central differences; chain of
bonded spheres, no damping. A sin^2 velocity pulse c T = ``pulse`` d enters at x = 0. One round trip per app per
step, the same dt for both.

- **master/slave**: the particles in the zone are slaves: each step they are placed at the FEM displacement
  interpolated at their reference positions (``P``, DEM ``prescribed_displacement`` at='now'); their weighted bond
  forces go back through ``P^T``. Energy partition as :mod:`workflows.volume`: a slave-slave bond has weight 0 (the
  FEM's elements carry that material: the zone is FEM), a slave-free bond weight 1. So the zone's width cannot
  matter: the junction is at the zone's DEM-side end and lacks the last slave's half cell of mass, the point
  defect m / 2 of :mod:`.wave_bar` (W = 0 is exactly that bar).
- **Arlequin**: alpha_DEM linear across the zone (0 at the FEM-side end), alpha_FEM = 1 - alpha_DEM. Stiffness AND
  mass weighted: the FEM's zone elements get E and rho x alpha_FEM(centre) (a material per weight level: per-element
  weights through the FEM app's blocks); the DEM's bonds kN x alpha_DEM(midpoint) (``bond_weight``), its spheres'
  mass x the mean alpha_DEM of their two half cells (``mass_weight``: the same lumped rule as the FEM's, so the two
  lumped masses add up to the bar's at every station, the zone's ends included). Every particle of the zone is
  free and tied by a penalty spring kappa_i toward the FEM interpolation x0 + P u inside the DEM's own step
  (``tie_stiffness``, ``tie_target_position``); the FEM gets -P^T of the tie forces at the same state. Penalty,
  not Lagrange multipliers on the FEM space: multipliers solved per step with the lumped masses need the
  predicted velocities of both apps before the correction of either (a second round trip per app and step, or
  a predictor/corrector interface neither app has); the penalty fits one round trip. kappa_i = penalty kN x
  2 min(w_DEM,i, w_FEM,i): proportional to the lighter side's lumped mass, so the tied pair's frequency stays
  bounded: the rigorous stable step (Weyl: the apps' own bounds plus the ties' Gershgorin bound on M^-1 K) is
  sqrt(m / kN) / sqrt(1 + penalty) at every zone width (a uniform kappa would give sqrt(m d / (4 W kappa)) at the
  zone's ends, where one side's lumped weight is d / (4 W)). The step used is 0.9 x the smallest of that bound and
  the DEM app's own estimates (P-wave, and sqrt(m_i / (sum k + kappa_i)) ~ sqrt(m / kN) / sqrt(2 (1 + penalty)),
  sqrt(2) below the rigorous one; the app refuses a larger explicit step), which bind in practice.

Measured: reflected ENERGY. At a probe a travelling wave carries energy flux ~ Z v^2, so R_E = int v_ref^2 dt /
int v_inc^2 dt (time windows from the wave speed: the reflected one opens just before the reflection's first
arrival and shuts before the next arrival); R = sqrt(R_E) is the equivalent amplitude. Interface 1 (FEM -> zone ->
DEM) at a FEM probe W + 25 d from x = 0, interface 2 (DEM -> zone -> FEM) at a chain probe 10 d past zone 1. In the
reflected window the signal of the same bar WITHOUT that interface is subtracted (at the FEM probe: the uniform bar,
the FEM app alone; at the chain's: the coupled bar whose chain runs on to the end): the lattice's dispersion leaves
the pulse's short waves arriving late (group velocity < c), and at R_E ~ 1e-5 that tail would count as reflection. The known answer
(:mod:`.wave_zone_theory`): the exact reflection r(w) of the same discrete equations in the frequency domain
(mass defect for master/slave, a small linear solve for Arlequin), applied to the measured incident spectrum.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.errors import InvalidInput
from mupif_lite.field import Location
from mupif_lite.meshgen import box_mesh
from mupif_lite.workflow import AppSet

from ..base import Workflow
from ..volume import lattice_scene
from . import wave_zone_theory as theory
from .wave_bar import DENSITY, RADIUS, SPACING, VELOCITY, YOUNG

METHODS = ("master-slave", "arlequin")
PULSE = 10.0                        # c T in spacings: shorter than the zones of 16 and 32 spacings
PENALTY = 1.0                       # kappa / kN at the zone's middle
WIDTHS = (0, 1, 2, 4, 8, 16, 32)
FREE, TAIL = 40, 35                 # spacings: the chain between the zones, piece 2 beyond zone 2
ZONE_SET, PROBE_SET, DEM_PROBE_SET = "wave_zone_nodes", "wave_zone_probe", "wave_zone_dem_probe"
DT_SAFETY = 0.9
MAX_PULSE = 20.0


def check_width(method: str, width: float) -> int:
    """The zone width in spacings, as the whole number the scene needs, or a refusal that says what to change."""
    if method not in METHODS:
        raise InvalidInput(f"wave-zone: method must be one of {METHODS}, got {method!r}")
    if not width >= 0:
        raise InvalidInput(f"wave-zone: zone width must be >= 0 spacings, got {width}")
    if 0 < width < 1:
        raise InvalidInput(f"wave-zone: a zone of {width} spacings is thinner than one particle spacing: no particle "
                           f"lies inside it and the FEM (h = d) cannot end inside it; use 0 (a sharp master/slave "
                           f"interface) or a whole number >= 1 of spacings")
    if abs(width - round(width)) > 1e-9:
        raise InvalidInput(f"wave-zone: the zone's ends must sit on FEM nodes (h = d): width {width} spacings is "
                           f"not a whole number; use {int(np.floor(width))} or {int(np.ceil(width))}")
    if method == "arlequin" and round(width) == 0:
        raise InvalidInput("wave-zone: Arlequin needs a bridging zone (alpha goes from 0 to 1 across it): use a width "
                           ">= 1 spacing, or method 'master-slave' for a sharp interface (width 0)")
    return int(round(width))


class WaveZone(Workflow):
    """FEM - DEM - FEM bar, explicit, an overlap zone of ``width`` spacings at both interfaces (module docstring).

    >>> from workflows.scenes.wave_zone import WaveZone
    >>> WaveZone(None, None, method="arlequin", width=0)
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: wave-zone: Arlequin needs a bridging zone (alpha goes from 0 to 1 across it): use a width >= 1 spacing, or method 'master-slave' for a sharp interface (width 0)
    """

    app_name = "wave-zone"
    description = "1D bar FEM - DEM - FEM, explicit, overlap zones (master/slave or Arlequin) at both interfaces"

    def __init__(self, fem: Any, dem: Any, *, method: str = "arlequin", width: float = 4, pulse: float = PULSE,
                 penalty: float = PENALTY, second_zone: bool = True, progress: bool | None = None):
        self.second_zone = bool(second_zone)    # False: the chain runs on to the end (interface 1 alone, a reference)
        self.width = check_width(method, width)
        if not 0 < pulse <= MAX_PULSE:
            raise InvalidInput(f"wave-zone: pulse (c T in spacings) must be in (0, {MAX_PULSE}] (longer pulses overlap "
                               f"their reflections at the probes), got {pulse}")
        if method == "arlequin" and not penalty > 0:
            raise InvalidInput(f"wave-zone: penalty (kappa / kN) must be > 0, got {penalty}")
        super().__init__({"fem": fem, "dem": dem}, progress=progress)
        self.method, self.pulse, self.penalty = method, float(pulse), float(penalty)

    # --- geometry (in spacings) ----------------------------------------------------------------------
    def _geometry(self) -> None:
        w = self.width
        self.x_probe = w + 25
        self.z0 = self.x_probe + 35
        self.z1 = self.z0 + w
        self.b = self.z1 + FREE + w
        self.x_dem_probe = self.z1 + 10
        self.end = self.b + TAIL
        self.chain_end = self.b if self.second_zone else self.end

    def alpha_dem(self, x: np.ndarray) -> np.ndarray:
        """alpha_DEM at x (spacings): 0 outside the chain, linear in the zones, 1 between them."""
        x = np.asarray(x, float)
        if self.width == 0:
            return ((x >= self.z0) & (x <= self.chain_end)).astype(float)
        right = (self.b - x) / self.width if self.second_zone else np.where(x <= self.chain_end, 1.0, 0.0)
        return np.clip(np.minimum((x - self.z0) / self.width, right), 0.0, 1.0)

    def in_zone(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        return (x <= self.z1 + 1e-9) | (self.second_zone & (x >= self.b - self.width - 1e-9))

    def _setup(self) -> None:
        fem, dem = self.apps["fem"], self.apps["dem"]
        self._geometry()
        d = SPACING
        self.mass = DENSITY * 4 / 3 * np.pi * RADIUS ** 3
        self.kn = YOUNG * d                                   # lattice_scene's bond stiffness
        self.c = d * np.sqrt(self.kn / self.mass)
        self.period = self.pulse * d / self.c
        scene = lattice_scene(((self.z0 - 0.5) * d, 0, 0), ((self.chain_end + 0.5) * d, d, d), RADIUS, YOUNG, damping=0.0,
                              density=DENSITY)
        n = len(scene["spheres"]["center"])
        scene["spheres"]["blocked"] = ["yzXYZ"] * n
        scene["engines"]["track_energy"] = True               # kinetic energy at the step (energy balance)
        self.x0 = np.asarray(scene["spheres"]["center"], float)
        self.xs = self.x0[:, 0] / d                           # particle positions in spacings
        self.probe_particle = int(np.argmin(np.abs(self.xs - self.x_dem_probe)))
        problem, self.points = self._fem_problem()
        fem.initialize(problem=problem)
        nodes = fem.getField("displacement", 0.0, ZONE_SET)
        self.nodes = np.asarray(nodes.indices, np.int64)
        self.dem_ids = np.flatnonzero(self.in_zone(self.xs))  # slaves (master/slave) or tied (Arlequin), sorted
        self.P = self._interpolation(self.xs[self.dem_ids], self.points[self.nodes, 0] / d)
        dem.initialize(scene=scene)
        dt_dem0 = float(dem.getProperty("critical_time_step", 0.0).value)
        self.weights = self._dem_weights(n)
        self.dt_bound = self._coupled_bound(float(fem.getCriticalTimeStep()))
        self.dt = DT_SAFETY * min(self.dt_bound, dt_dem0, self.weights["dem_estimate"])
        dem.initialize(scene=dict(scene, engines=dict(scene["engines"], dt=self.dt, dt_safety=None)))
        self._send_dem_weights()
        slave_slave = self.weights["bond"] == 0 if self.method == "master-slave" else np.zeros(n - 1, bool)
        row_of = {int(i): k for k, i in enumerate(self.dem_ids)}
        self.slave_pairs = np.array([[row_of[int(i)], row_of[int(j)]] for i, j in
                                     zip(self.weights["a"][slave_slave], self.weights["b"][slave_slave])], np.int64).reshape(-1, 2)
        self.t_end = self.windows()["dem"][2] + d / self.c
        self.steps = int(np.ceil(self.t_end / self.dt))
        self.history: list[tuple[float, float, float]] = []
        self.energy: list[tuple[float, float]] = []
        self.u_nodes = np.zeros((len(self.nodes), 3))
        self.balance_max = 0.0

    def _fem_problem(self, reference: bool = False) -> tuple[dict[str, Any], np.ndarray]:
        """The two FEM pieces (Arlequin: zone elements weighted), or with ``reference`` the uniform bar [0, end]
        without DEM (the same discrete chain: its probe signals are the reflection-free ones)."""
        d, w = SPACING, self.width
        pieces = [(0, self.end)] if reference else [(0, self.z1), (self.b - w, self.end)][:1 + self.second_zone]
        pts, blocks, names, materials = [], [], [], {}
        offset = 0
        weighted = self.method == "arlequin" and not reference
        for lo, hi in pieces:
            one = box_mesh("hex8", ((hi - lo) * d, d, d), (hi - lo, 1, 1))
            p = np.asarray(one.points, float) + [lo * d, 0, 0]
            conn = np.asarray(one.cells[0][1]) + offset
            centre = p[conn - offset][:, :, 0].mean(axis=1) / d
            weight = np.round(1.0 - self.alpha_dem(centre), 12) if weighted else np.ones(len(conn))
            for level in np.unique(weight):
                name = f"bar_w{level:.12g}"
                materials[name] = {"young": YOUNG * level, "poisson": 0.0, "density": self.mass / d ** 3 * level}
                blocks.append(["hexahedron", conn[weight == level]])
                names.append(name)
            pts.append(p)
            offset += len(p)
        points = np.vstack(pts)
        eps = 1e-6 * d
        t = np.linspace(0, self.period, 401)
        u = VELOCITY * (t / 2 - self.period / (4 * np.pi) * np.sin(2 * np.pi * t / self.period))   # v = V sin^2(pi t/T)

        def slab(x0: float, x1: float) -> list:
            return [[x0 * d - eps, -1, -1], [x1 * d + eps, 1, 1]]

        sets = {"left": {"box": slab(0, 0)}, "all": {"box": slab(-1, self.end + 1)},
                PROBE_SET: {"box": slab(self.x_probe, self.x_probe)}}
        if reference:
            sets[DEM_PROBE_SET] = {"box": slab(self.x_dem_probe, self.x_dem_probe)}
        else:
            zone = _in_box(points, slab(self.z0, self.z1)) | (self.second_zone & _in_box(points, slab(self.b - w, self.b)))
            sets[ZONE_SET] = {"nodes": np.flatnonzero(zone)}
        return ({"mesh": {"points": points, "cells": blocks}, "materials": materials, "material": names, "sets": sets,
                 "functions": {"pulse": {"type": "piecewise_linear", "t": [*t, 1e6], "f": [*(u / u[-1]), 1.0]}},
                 "bcs": [{"set": "all", "dofs": ["y", "z"], "values": [0.0, 0.0]},
                         {"set": "left", "dofs": ["x"], "values": [u[-1]], "function": "pulse"}],
                 "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0}}, points)

    def reference_run(self, chunk: int = 100) -> None:
        """The uniform bar in the FEM app (re-initialized: call after the coupled run), the same dt and steps:
        its velocities at both probes (``self.reference``), ``chunk`` steps per round trip."""
        fem = self.apps["fem"]
        fem.initialize(problem=self._fem_problem(reference=True)[0])
        rows = []
        for first in range(1, self.steps + 1, chunk):
            calls = []
            for n in range(first, min(first + chunk, self.steps + 1)):
                ts = self.time_step(n)
                calls += [("solveStep", ts), ("getField", "velocity", ts.time, PROBE_SET),
                          ("getField", "velocity", ts.time, DEM_PROBE_SET)]
            out = fem.batch(calls)
            rows += [(float(np.asarray(out[k + 1].values)[:, 0].mean()), float(np.asarray(out[k + 2].values)[:, 0].mean()))
                     for k in range(0, len(out), 3)]
        self.reference = np.asarray(rows)

    @staticmethod
    def _interpolation(xp: np.ndarray, xn: np.ndarray) -> np.ndarray:
        """P (particles x zone nodes): linear along x between the two stations around each particle, each station's
        share split equally over its nodes (exact for the section's uniform motion; rows sum to 1)."""
        stations = np.unique(np.round(xn, 9))
        P = np.zeros((len(xp), len(xn)))
        for i, x in enumerate(xp):
            k = int(np.clip(np.searchsorted(stations, x + 1e-9) - 1, 0, len(stations) - 1))
            if abs(stations[k] - x) < 1e-9 or k == len(stations) - 1:
                share = {k: 1.0}
            else:
                xi = (x - stations[k]) / (stations[k + 1] - stations[k])
                share = {k: 1 - xi, k + 1: xi}
            for s, f in share.items():
                at = np.flatnonzero(np.abs(xn - stations[s]) < 1e-9)
                P[i, at] += f / len(at)
        return P

    def _dem_weights(self, n: int) -> dict[str, Any]:
        """Bond, mass and tie weights of the chain (1D neighbours k, k + 1) and the DEM's own stiffness-step
        estimate sqrt(m_i / (sum k + kappa_i)) with them."""
        x = self.xs
        order = np.argsort(x)
        a, b = order[:-1], order[1:]
        mid = 0.5 * (x[a] + x[b])
        if self.method == "master-slave":
            slave = self.in_zone(x)
            bond = np.where(slave[a] & slave[b], 0.0, 1.0)    # the FEM carries slave-slave material
            mass = np.ones(n)
            kappa = np.zeros(len(self.dem_ids))
        else:
            bond = self.alpha_dem(mid)
            mass = 0.5 * (self.alpha_dem(x - 0.5) + self.alpha_dem(x + 0.5))
            kappa = self.penalty * self.kn * theory.tie_factors(mass[self.dem_ids])
        k_sum = np.zeros(n)
        np.add.at(k_sum, a, bond * self.kn)
        np.add.at(k_sum, b, bond * self.kn)
        k_tie = np.zeros(n)
        k_tie[self.dem_ids] = kappa
        free = np.ones(n, bool) if self.method == "arlequin" else ~self.in_zone(x)
        estimate = float(np.min(np.sqrt(mass[free] * self.mass / (k_sum[free] + k_tie[free]))))
        return {"a": a, "b": b, "bond": bond, "mass": mass, "kappa": kappa, "k_sum": k_sum, "dem_estimate": estimate}

    def _coupled_bound(self, dt_fem: float) -> float:
        """2 / sqrt(lambda), lambda >= the largest eigenvalue of the coupled M^-1 K = M^-1 (K_apps + K_ties). The
        apps' blocks are disjoint, so lambda_apps = max(lambda_FEM, lambda_DEM); Weyl adds lambda_ties; lambda_DEM
        and lambda_ties are bounded by Gershgorin rows (sum_j |K_ij| / m_i), lambda_FEM is the FEM app's own."""
        wts = self.weights
        m = wts["mass"] * self.mass
        free = np.ones(len(m), bool) if self.method == "arlequin" else ~self.in_zone(self.xs)
        lam_dem = float(np.max(2 * wts["k_sum"][free] / m[free]))
        lam = max((2.0 / dt_fem) ** 2, lam_dem)
        if self.method == "arlequin":
            kap = wts["kappa"]
            lam_particle = float(np.max(2 * kap / m[self.dem_ids]))
            node_mass = self._fem_node_mass()
            lam_node = float(np.max(2 * (kap @ self.P) / node_mass))
            lam += max(lam_particle, lam_node)
            self.dt_bound_untied = 2.0 / np.sqrt(max((2.0 / dt_fem) ** 2, lam_dem))
        return 2.0 / np.sqrt(lam)

    def _fem_node_mass(self) -> np.ndarray:
        """Lumped mass of each zone node (from its station's weighted elements), as the FEM app builds it."""
        m = np.asarray(self.apps["fem"].getField("lumped_mass", 0.0, ZONE_SET).values, float).reshape(len(self.nodes), -1)
        return m[:, 0]

    def _send_dem_weights(self) -> None:
        dem, w = self.apps["dem"], self.weights
        if self.method == "master-slave":
            zero = w["bond"] == 0
            if zero.any():
                dem.setField(Field("contact_weight", np.column_stack([w["a"][zero], w["b"][zero], w["bond"][zero]]).astype(float),
                                   Location.POINT))
            return
        dem.setField(Field("bond_weight", np.column_stack([w["a"], w["b"], w["bond"]]).astype(float), Location.POINT))
        dem.setField(Field("mass_weight", w["mass"], Location.PARTICLE, indices=np.arange(len(w["mass"]))))
        dem.setField(Field("tie_stiffness", w["kappa"], Location.PARTICLE, indices=self.dem_ids))

    # --- the loop ------------------------------------------------------------------------------------
    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, n * self.dt, self.dt, self.steps * self.dt)

    def coupling_step(self, n: int) -> dict[str, Any]:
        t = self.time_step(n)
        t_state = (n - 1) * self.dt
        u_p = self.P @ self.u_nodes                          # FEM displacement at the zone particles, state n - 1
        energy = n % 20 == 0
        if self.method == "master-slave":
            calls = [("setField", Field("prescribed_displacement", u_p, Location.PARTICLE, indices=self.dem_ids,
                                        meta={"at": "now"})),
                     ("solveStep", t), ("getField", "weighted_contact_force", t_state)]
        else:
            calls = [("setField", Field("tie_target_position", self.x0[self.dem_ids] + u_p, Location.PARTICLE,
                                        indices=self.dem_ids)),
                     ("getField", "tie_force", t_state), ("solveStep", t)]
        calls.append(("getField", "particle_velocity", t.time))
        if energy:
            calls += [("getProperty", "kinetic_energy", t.time), ("getProperty", "contact_energy", t.time)]
        dem_out = self.exchange("dem", calls)
        if self.method == "master-slave":
            f_particles = np.asarray(dem_out[2].values, float)
        else:
            f_tie = np.asarray(dem_out[1].values, float)
            f_particles = -f_tie                             # the springs' reaction on the FEM
        load = self.P.T @ f_particles
        self.balance_max = max(self.balance_max, abs(load[:, 0].sum() - f_particles[:, 0].sum())
                               / max(np.abs(f_particles[:, 0]).max(), 1e-300))
        # the FEM's energies at the state the DEM's refer to (before its step, with this state's force set)
        calls = [("setField", Field("external_force", load, Location.NODE, indices=self.nodes, meta={"mode": "replace"}))]
        if energy:
            calls += [("getProperty", "kinetic_energy", t_state), ("getProperty", "strain_energy", t_state)]
        calls += [("solveStep", t), ("getField", "displacement", t.time, ZONE_SET), ("getField", "velocity", t.time, PROBE_SET)]
        fem_out = self.exchange("fem", calls)
        fem_energy = sum(float(o.value) for o in fem_out[1:3]) if energy else 0.0
        fem_out = [fem_out[0], *fem_out[-3:]]
        self.u_nodes = np.asarray(fem_out[2].values, float)
        v_fem = float(np.asarray(fem_out[3].values)[:, 0].mean())
        v_dem = float(np.asarray(dem_out[3].values)[self.probe_particle, 0])
        self.history.append((t.time, v_fem, v_dem))
        if energy:
            if self.method == "master-slave":   # the DEM's energy counts its slave-slave bonds, the FEM's material
                du = u_p[self.slave_pairs[:, 0], 0] - u_p[self.slave_pairs[:, 1], 0]
                extra = -0.5 * self.kn * float(np.sum(du ** 2))
            else:                               # the ties' energy
                extra = float(0.5 * np.sum(f_tie[:, 0] ** 2 / self.weights["kappa"]))
            total = float(dem_out[4].value) + float(dem_out[5].value) + fem_energy + extra
            self.energy.append((t_state, total))
        return {"step": n, "time": t.time, "v_fem_probe": v_fem, "v_dem_probe": v_dem}

    # --- results -------------------------------------------------------------------------------------
    def windows(self) -> dict[str, tuple[float, float, float]]:
        """(start of the incident, split incident | reflected, end of the reflected window), seconds, per probe."""
        u = SPACING / self.c
        # split just before the reflection's earliest arrival (the incident's dispersive tail, slower than c, is
        # still arriving well after the pulse); end before the next arrival: at the FEM probe the reflection's echo
        # off x = 0, at the chain's the echo of interface 1's reflection off x = 0 or the pulse back from the far end
        return {"fem": (0.0, (2 * self.z0 - self.x_probe - 1) * u, (2 * self.z0 + self.x_probe - 2) * u),
                "dem": (0.0, (2 * (self.b - self.width) - self.x_dem_probe - 1) * u,
                        (min(2 * (self.b + TAIL) - self.x_dem_probe, 2 * self.z0 + self.x_dem_probe) - 3) * u)}

    def reflections(self) -> dict[str, Any]:
        h = np.asarray(self.history)
        t = h[:, 0]
        omega_max = 2 * np.sqrt(self.kn / self.mass)
        out: dict[str, Any] = {"method": self.method, "width": self.width, "pulse": self.pulse,
                               "width_over_pulse": self.width / self.pulse, "steps": self.steps, "dt": self.dt,
                               "dt_over_chain_critical": self.dt / (SPACING / self.c)}
        if self.method == "arlequin":
            out["penalty"] = self.penalty
            out["tie_step_factor"] = self.dt_bound / self.dt_bound_untied   # the ties' effect on the rigorous bound
            reflection = lambda s: theory.arlequin_reflection(s, self.width, self.penalty)   # noqa: E731
        else:
            reflection = lambda s: theory.mass_defect_reflection(s, -0.5)                    # noqa: E731
        for key, col in (("fem_dem", 1), ("dem_fem", 2)):
            _, split, end = self.windows()[key.split("_")[0]]
            v = h[:, col]
            inc = np.where(t < split, v, 0.0)
            # what the bar without this interface has there too (the incident's dispersive tail, still arriving) is
            # not reflected: at the FEM probe the uniform bar, at the chain's the bar with interface 1 only
            ref = np.where((t >= split) & (t < end), v - self.reference[:, col - 1], 0.0)
            ratio = float(np.sum(ref ** 2) / np.sum(inc ** 2))
            expected = theory.expected_energy_ratio(inc[t < split], self.dt, omega_max, reflection)
            out[f"energy_{key}"] = ratio
            out[f"expected_energy_{key}"] = expected
            out[f"R_{key}"] = float(np.sqrt(ratio))
            out[f"expected_R_{key}"] = float(np.sqrt(expected))
        e = np.asarray(self.energy)
        after = e[e[:, 0] > 1.2 * self.period]
        if len(after):
            ref_e = after[0, 1]
            out["energy_drift_rel"] = float(np.max(np.abs(after[:, 1] - ref_e)) / ref_e)
            out["energy_total_J"] = float(ref_e)
        out["force_balance_rel_max"] = self.balance_max
        return out


def _in_box(points: np.ndarray, box: list) -> np.ndarray:
    lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
    return np.all((points >= lo) & (points <= hi), axis=1)


def run_case(method: str, width: float, pulse: float = PULSE, penalty: float = PENALTY,
             mode: str = "inprocess") -> dict[str, Any]:
    t0 = time.perf_counter()
    with AppSet(mode) as apps:
        wf = WaveZone(apps.get("fem"), apps.get("dem"), method=method, width=width, pulse=pulse, penalty=penalty,
                      progress=False)
        wf.initialize()
        wf.run(wf.steps)
        m = wf.metrics()
        single = WaveZone(apps.get("fem"), apps.get("dem"), method=method, width=width, pulse=pulse, penalty=penalty,
                          second_zone=False, progress=False)
        single.initialize()
        single.run(single.steps)
        wf.reference_run()
        wf.reference[:, 1] = np.asarray(single.history)[:, 2]
        out = wf.reflections()
        out.update(wall_s=time.perf_counter() - t0, fem_s=m["fem_s"], dem_s=m["dem_s"],
                   overhead_fraction=m["overhead_fraction"])
    return out


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene wave-zone", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--widths", type=float, nargs="+", default=list(WIDTHS), help="zone widths in spacings")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--pulse", type=float, default=PULSE, help="pulse length c T in spacings")
    p.add_argument("--penalties", type=float, nargs="+", default=[PENALTY],
                   help="Arlequin tie kappa / kN at the zone's middle (one row per width and penalty)")
    p.add_argument("--process", action="store_true", help="apps as processes (default in-process)")
    p.add_argument("--json", help="write the rows here too")
    a = p.parse_args(argv)
    rows = []
    print(f"pulse c T = {a.pulse:g} d; R = sqrt(reflected / incident energy) at the probes; expected: the discrete "
          f"bar's exact r(w) on the measured incident spectrum")
    print("dt/dt_c: the step used / the chain's critical step d / c; tie: the ties' factor on the rigorous coupled "
          "bound (the DEM app's own estimate binds while it is larger than 0.49); wall s: the row's three runs (the "
          "coupled bar, the bar with interface 1 only, the uniform FEM bar); overhead: the coupled run's")
    print(f"{'method':>12} {'P':>4} {'W/d':>4} {'W/cT':>5} {'R FEM->DEM':>10} {'expected':>9} {'R DEM->FEM':>10} "
          f"{'expected':>9} {'dt/dt_c':>7} {'tie':>5} {'E drift':>8} {'steps':>5} {'wall s':>6} {'overhead':>8}")
    plan = [(m, w, p) for m in a.methods for w in a.widths for p in (a.penalties if m == "arlequin" else [None])
            if not (m == "arlequin" and w == 0)]
    for method, width, penalty in plan:
        r = run_case(method, width, a.pulse, penalty or PENALTY, "process" if a.process else "inprocess")
        rows.append(r)
        print(f"{method:>12} {penalty or 0:4g} {r['width']:4d} {r['width_over_pulse']:5.2f} {r['R_fem_dem']:10.4g} "
              f"{r['expected_R_fem_dem']:9.4g} {r['R_dem_fem']:10.4g} {r['expected_R_dem_fem']:9.4g} "
              f"{r['dt_over_chain_critical']:7.3f} {r.get('tie_step_factor', 1.0):5.3f} "
              f"{r.get('energy_drift_rel', float('nan')):8.1e} {r['steps']:5d} {r['wall_s']:6.1f} "
              f"{r['overhead_fraction']:8.3f}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0
