"""`mupif-lite bench scene wave-bar`: a 1D bar FEM - DEM - FEM under explicit dynamics, a velocity pulse through
both interfaces; measured reflection coefficients against (Z2 - Z1) / (Z2 + Z1).

    mupif-lite bench scene wave-bar [--pulse 80] [--ratios 1 4] [--process] [--json FILE]

The bar: square section d x d (d = 2 r = 0.02 m), FEM hex8 pieces [0, a] and [b, b + a] (one element across,
h = d, nu = 0, lateral DOFs fixed, lumped mass), between them a bonded chain of spheres (r = 0.01, kN = E d) with
centres at a + k d, k = 0 .. N (translations y, z and rotations blocked). The chain's end particles are slaves of
the FEM end nodes (master/slave with a one-particle layer): each step the DEM places them at the FEM's
displacement (DEM app ``prescribed_displacement`` with meta at='now'), steps once (its forces at the state of the
step), returns their bond forces, which load the FEM end faces (1/4 per node: the exact transpose of the
face-centre interpolation), then the FEM steps once: one round trip per app per step, the same dt for both
(0.5 x the smaller critical step; no damping anywhere).

Impedances: FEM Z_F = d^2 sqrt(E rho); chain Z_D = sqrt(kN m) (its long-wave continuum: E = kN / d,
rho = m / d^3). Matched: the FEM gets E = kN / d and rho = m / d^3 (same wave speed). ``--ratios`` scales the
chain's particle density by q: Z_D = sqrt(q) Z_F, so the force reflection going FEM -> DEM is
(sqrt(q) - 1) / (sqrt(q) + 1) (1/3 at q = 4) and DEM -> FEM its negative. Lengths: FEM pieces of 400 elements,
a chain of 200 bonds (arrival windows of the incident and reflected pulses at both probes kept apart).

Measured: the velocity at a probe node halfway along the first FEM piece (incident, then the reflection from
interface 1) and at the chain's middle particle (the pulse transmitted, then its reflection from interface 2);
R = -(signed extreme of the reflected velocity) / (peak incident velocity) (a force reflection R sends back a
velocity -R). Errors: the master/slave interface drops the slave particle's mass (the half cell of chain beyond
the FEM's last node, m / 2): a point mass M at a junction reflects about M |dv/dt| / (2 Z), i.e. a spurious
reflection of pi m V / (T 4 Z) / V = pi d / (4 c T) for this pulse (0.039 / 0.020 / 0.010 at c T = 20 / 40 / 80 d;
bipolar, the derivative of the pulse), plus the dispersion of the lattice and the mesh (~(omega d / c)^2 / 24): the
pulse is long compared with the spacing (``--pulse``: c T in spacings, default 80).

Overlap zones (master/slave and Arlequin with a zone wider than the pulse, over zone width): :mod:`.wave_zone`.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite import Field, TimeStep
from mupif_lite.field import Location
from mupif_lite.meshgen import box_mesh
from mupif_lite.workflow import AppSet

from ..base import Workflow
from ..volume import lattice_scene

RADIUS, YOUNG, DENSITY = 0.01, 1e9, 2500.0       # the chain (lattice_scene: kN = YOUNG d)
SPACING = 2 * RADIUS
# FEM elements per piece, chain bonds: the first piece is twice the chain, so that the echo of interface 1's
# reflection off the loaded end reaches the chain's probe after interface 2's reflection has passed it
PIECE, CHAIN = 400, 200
PULSE = 80.0                                      # c T in spacings
VELOCITY = 1e-3                                   # m/s, pulse amplitude (strain ~1e-6)
INTERFACE_SET, PROBE_SET = "wave_interfaces", "wave_probe"


def expected_reflection(density_ratio: float) -> float:
    """Force reflection FEM -> DEM, (Z_D - Z_F) / (Z_D + Z_F), Z_D = sqrt(q) Z_F (DEM -> FEM: its negative)."""
    z = np.sqrt(density_ratio)
    return float((z - 1) / (z + 1))


class WaveBar(Workflow):
    """FEM - DEM - FEM bar, explicit, master/slave at both interfaces (one round trip per app per step).

    >>> from workflows.scenes.wave_bar import expected_reflection
    >>> round(expected_reflection(4.0), 6), expected_reflection(1.0)
    (0.333333, 0.0)
    """

    app_name = "wave-bar"
    description = "1D bar FEM - DEM - FEM, explicit, a pulse through master/slave interfaces"

    def __init__(self, fem: Any, dem: Any, *, density_ratio: float = 1.0, pulse: float = PULSE,
                 progress: bool | None = None):
        super().__init__({"fem": fem, "dem": dem}, progress=progress)
        self.q, self.pulse = float(density_ratio), float(pulse)

    def _setup(self) -> None:
        fem, dem = self.apps["fem"], self.apps["dem"]
        d = SPACING
        self.a = PIECE * d
        self.b = self.a + CHAIN * d
        mass = DENSITY * 4 / 3 * np.pi * RADIUS ** 3
        self.c = d * np.sqrt(YOUNG * d / mass)                       # both sides' wave speed when matched
        self.c_dem = self.c / np.sqrt(self.q)
        self.period = self.pulse * d / self.c
        scene = lattice_scene((self.a - RADIUS, 0, 0), (self.b + RADIUS, d, d), RADIUS, YOUNG, damping=0.0,
                              density=DENSITY * self.q)
        n = len(scene["spheres"]["center"])
        scene["spheres"]["blocked"] = ["yzXYZ"] * n
        self.x0 = np.asarray(scene["spheres"]["center"], float)
        self.slaves = np.array([0, n - 1])
        self.probe_particle = n // 2
        problem = self._fem_problem(mass / d ** 3)
        fem.initialize(problem=problem)
        dem.initialize(scene=scene)
        dt = 0.5 * min(float(fem.getCriticalTimeStep()), float(dem.getProperty("critical_time_step", 0.0).value))
        dem.initialize(scene=dict(scene, engines=dict(scene["engines"], dt=dt, dt_safety=None)))
        self.dt = dt
        self.t_end = (self.a / self.c + 1.5 * CHAIN * d / self.c_dem + 1.6 * self.period)
        self.steps = int(np.ceil(self.t_end / dt))
        nodes = fem.getField("displacement", 0.0, INTERFACE_SET)
        self.nodes = np.asarray(nodes.indices, np.int64)
        x = np.asarray(problem["mesh"].points)[self.nodes]
        self.face = [np.flatnonzero(np.abs(x[:, 0] - s) < 1e-9 * self.b) for s in (self.a, self.b)]
        self.history: list[tuple[float, float, float]] = []

    def _fem_problem(self, rho: float) -> dict[str, Any]:
        d = SPACING
        one = box_mesh("hex8", (self.a, d, d), (PIECE, 1, 1))
        pts = np.vstack([one.points, one.points + [self.b, 0, 0]])
        conn = np.vstack([one.cells[0][1], one.cells[0][1] + len(one.points)])
        from mupif_lite.mesh import Mesh
        mesh = Mesh(pts, [("hexahedron", conn)])
        eps = 1e-9 * self.b
        t = np.linspace(0, self.period, 401)
        u = VELOCITY * (t / 2 - self.period / (4 * np.pi) * np.sin(2 * np.pi * t / self.period))   # v = V sin^2(pi t/T)
        u_total = u[-1]
        x_probe = 0.5 * self.a
        return {"mesh": mesh, "materials": {"bar": {"young": YOUNG, "poisson": 0.0, "density": rho}},
                "sets": {"left": {"box": [[-eps, -1, -1], [eps, 1, 1]]}, "all": {"box": [[-1, -1, -1], [2 * self.b + 1, 1, 1]]},
                         INTERFACE_SET: {"box": [[self.a - eps, -1, -1], [self.b + eps, 1, 1]]},
                         PROBE_SET: {"box": [[x_probe - eps, -1, -1], [x_probe + eps, 1, 1]]}},
                "functions": {"pulse": {"type": "piecewise_linear", "t": [*t, 1e6], "f": [*(u / u_total), 1.0]}},
                "bcs": [{"set": "all", "dofs": ["y", "z"], "values": [0.0, 0.0]},
                        {"set": "left", "dofs": ["x"], "values": [u_total], "function": "pulse"}],
                "analysis": {"type": "explicit", "nsteps": 1, "dt": 1.0}}

    def time_step(self, n: int) -> TimeStep:
        return TimeStep(n, n * self.dt, self.dt, self.steps * self.dt)

    def coupling_step(self, n: int) -> dict[str, Any]:
        t = self.time_step(n)
        t_state = (n - 1) * self.dt
        if n == 1:
            self.u_nodes = np.zeros((len(self.nodes), 3))
        u_slaves = np.array([self.u_nodes[f].mean(axis=0) for f in self.face])
        dem_out = self.exchange("dem", [
            ("setField", Field("prescribed_displacement", u_slaves, Location.PARTICLE, indices=self.slaves,
                               meta={"at": "now"})),
            ("solveStep", t), ("getField", "weighted_contact_force", t_state), ("getField", "particle_velocity", t.time)])
        f_slaves = np.asarray(dem_out[2].values, float)
        load = np.zeros((len(self.nodes), 3))
        for k, f in enumerate(self.face):
            load[f] = f_slaves[k] / len(f)
        fem_out = self.exchange("fem", [
            ("setField", Field("external_force", load, Location.NODE, indices=self.nodes, meta={"mode": "replace"})),
            ("solveStep", t), ("getField", "displacement", t.time, INTERFACE_SET),
            ("getField", "velocity", t.time, PROBE_SET)])
        self.u_nodes = np.asarray(fem_out[2].values, float)
        v_fem = float(np.asarray(fem_out[3].values)[:, 0].mean())
        v_dem = float(np.asarray(dem_out[3].values)[self.probe_particle, 0])
        self.history.append((t.time, v_fem, v_dem))
        return {"step": n, "time": t.time, "v_fem_probe": v_fem, "v_dem_probe": v_dem}

    def reflections(self) -> dict[str, float]:
        """Incident and reflected pulses in their arrival windows (from the wave speeds; +-0.3 T margins)."""
        h = np.asarray(self.history)
        t, v_f, v_d = h[:, 0], h[:, 1], h[:, 2]
        T, pad = self.period, 0.3 * self.period

        def window(sig: np.ndarray, start: float) -> np.ndarray:
            return sig[(t >= start - pad) & (t <= start + T + pad)]

        x_p, x_d = 0.5 * self.a, self.probe_particle * SPACING
        inc_f = window(v_f, x_p / self.c)
        ref_f = window(v_f, (2 * self.a - x_p) / self.c)
        t_in = self.a / self.c
        inc_d = window(v_d, t_in + x_d / self.c_dem)
        ref_d = window(v_d, t_in + (2 * CHAIN * SPACING - x_d) / self.c_dem)

        def signed_extreme(sig: np.ndarray) -> float:
            return float(sig[np.argmax(np.abs(sig))])

        r1 = -signed_extreme(ref_f) / inc_f.max()
        r2 = -signed_extreme(ref_d) / inc_d.max()
        return {"density_ratio": self.q, "pulse_spacings": self.pulse, "reflection_fem_dem": r1,
                "reflection_dem_fem": r2, "expected_fem_dem": expected_reflection(self.q),
                "expected_dem_fem": -expected_reflection(self.q),
                "transmitted_peak_ratio": float(inc_d.max() / inc_f.max())}


def run_case(density_ratio: float, pulse: float = PULSE, mode: str = "inprocess") -> dict[str, Any]:
    t0 = time.perf_counter()
    with AppSet(mode) as apps:
        wf = WaveBar(apps.get("fem"), apps.get("dem"), density_ratio=density_ratio, pulse=pulse, progress=False)
        wf.initialize()
        wf.run(wf.steps)
        out = wf.reflections()
        out.update(steps=wf.steps, wall_s=time.perf_counter() - t0, overhead_fraction=wf.metrics()["overhead_fraction"])
    out["error_fem_dem"] = abs(out["reflection_fem_dem"] - out["expected_fem_dem"])
    out["error_dem_fem"] = abs(out["reflection_dem_fem"] - out["expected_dem_fem"])
    return out


def bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite bench scene wave-bar", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--pulse", type=float, nargs="+", default=[PULSE], help="pulse length c T in spacings")
    p.add_argument("--ratios", type=float, nargs="+", default=[1.0, 4.0],
                   help="chain density / matched density (>= 1: a lighter chain's pulse is longer than its probe's "
                        "distance to interface 2, and the incident and reflected pulses overlap there)")
    p.add_argument("--process", action="store_true", help="apps as processes (default in-process)")
    p.add_argument("--json", help="write the rows here too")
    a = p.parse_args(argv)
    rows = []
    print(f"{'cT/d':>5} {'q':>5} {'R FEM->DEM':>10} {'expected':>9} {'R DEM->FEM':>10} {'expected':>9} {'steps':>6} {'wall s':>7}")
    for pulse in a.pulse:
        for q in a.ratios:
            r = run_case(q, pulse, "process" if a.process else "inprocess")
            rows.append(r)
            print(f"{pulse:5.0f} {q:5.2f} {r['reflection_fem_dem']:10.4f} {r['expected_fem_dem']:9.4f} "
                  f"{r['reflection_dem_fem']:10.4f} {r['expected_dem_fem']:9.4f} {r['steps']:6d} {r['wall_s']:7.1f}",
                  flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0
