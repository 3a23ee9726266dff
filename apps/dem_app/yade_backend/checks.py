"""Backend-neutral verification scenes: the same Scene, run through any Backend, measured the same way.

Each ``run_*`` function takes ``make_backend(scene) -> Backend`` and returns plain numbers together with
the analytical answer where one exists, so a test can compare YADE with the analysis, the builtin
engine with the analysis, and the two backends with each other. Nothing here imports YADE or numba.

Run one under the YADE python (what the tests do)::

    <yade venv python> -m apps.dem_app.yade_backend.checks collision --damping 0.2
    <yade venv python> -m apps.dem_app.yade_backend.checks deposition --n 1000 --seed 1

Each prints one JSON line on stdout.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable

import numpy as np

from ..backend import Backend
from ..scene import Engines, Facets, Material, Scene, Spheres, Wall

MakeBackend = Callable[[Scene], Backend]


def sphere_mass(r: float, density: float) -> float:
    return 4.0 / 3.0 * math.pi * r**3 * density


# --- two-sphere collision --------------------------------------------------------------------------------
def collision_analytic(kn: float, m_eff: float, damping: float) -> dict[str, float]:
    """Linear spring with YADE's Cundall non-viscous damping ζ on each body: the force is scaled by (1+ζ)
    while the spheres approach and by (1-ζ) while they separate, so each half of the contact is a half
    oscillation with its own frequency: T = π/2 (1/ω₊ + 1/ω₋), e = sqrt((1-ζ)/(1+ζ)), ω± = sqrt(kn (1±ζ)/m_eff)."""
    w_in = math.sqrt(kn * (1 + damping) / m_eff)
    w_out = math.sqrt(kn * (1 - damping) / m_eff)
    return {"duration": 0.5 * math.pi * (1 / w_in + 1 / w_out), "restitution": math.sqrt((1 - damping) / (1 + damping))}


def collision_scene(damping: float = 0.0, r: float = 0.01, v: float = 0.1, young: float = 1e7,
                    dt: float = 5e-7) -> Scene:
    gap = 1e-4
    return Scene(materials=[Material(young=young, poisson=0.3, density=2600.0)],
                 spheres=Spheres(np.array([[0.0, 0, 0], [2 * r + gap, 0, 0]]), np.array([r, r]),
                                 velocity=np.array([[v, 0, 0], [-v, 0, 0]])),
                 engines=Engines(damping=damping, dt=dt))


def run_collision(make_backend: MakeBackend, damping: float = 0.0) -> dict[str, float]:
    scene = collision_scene(damping)
    b = make_backend(scene)
    r = float(scene.spheres.radius[0])
    v0 = scene.spheres.velocity[1, 0] - scene.spheres.velocity[0, 0]
    dt = b.dt
    t_in = t_out = None
    prev_gap = None
    for _ in range(200000):
        x = b.positions()
        gap = x[1, 0] - x[0, 0] - 2 * r
        if prev_gap is not None:
            if t_in is None and gap < 0 <= prev_gap:
                t_in = b.time - dt * gap / (gap - prev_gap)          # linear interpolation of the crossing
            elif t_in is not None and gap >= 0 > prev_gap:
                t_out = b.time - dt * gap / (gap - prev_gap)
                break
        prev_gap = gap
        b.step(1)
    if t_out is None:
        raise RuntimeError("collision: the spheres did not separate")
    b.step(10)
    vel = b.velocities()
    m = sphere_mass(r, scene.materials[0].density)
    kn = scene.materials[0].young * r          # 2 E r E r / (E r + E r)
    res = {"duration": t_out - t_in, "restitution": float(-(vel[1, 0] - vel[0, 0]) / v0), "dt": dt,
           "momentum": float(m * (vel[0, 0] + vel[1, 0]))}
    res.update({f"analytic_{k}": v for k, v in collision_analytic(kn, m / 2, damping).items()})
    return res


# --- sphere resting on a facet that moves ----------------------------------------------------------------
def facet_scene(r: float = 0.01, young: float = 1e6, facet_velocity: tuple = (0.03, 0.0, 0.05)) -> Scene:
    half = 0.1
    nodes = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    m = sphere_mass(r, 2600.0)
    z0 = r - m * 9.81 / (4.0 / 3.0 * young * r)   # start at the static overlap (kN = 4/3 E r), with the facet
    v = np.array(facet_velocity, float)
    return Scene(materials=[Material(young=young, poisson=0.3, density=2600.0)],
                 spheres=Spheres(np.array([[-0.02, 0.02, z0]]), np.array([r]), velocity=v[None, :]),
                 facets=Facets(nodes, np.array([[0, 1, 2], [0, 2, 3]]), node_velocity=np.tile(v, (4, 1))),
                 engines=Engines(gravity=(0, 0, -9.81), damping=0.3, dt_safety=0.2))


def run_moving_facet(make_backend: MakeBackend, steps: int = 3000) -> dict[str, float]:
    """A sphere rides a pair of facets moving up and sideways at constant velocity, starting at the static
    overlap with the facets' velocity: it must keep that velocity (no spurious shear force: the facets'
    velocity enters the contact kinematics), the facets carry its weight m g, and the overlap stays
    m g / kN with kN = 4/3 E r (the scene's law for a facet, whose radius counts as 2 r). The second half of the run drives the nodes by
    positions every step instead of by velocities (the way a coupling sends an FE surface).
    Cundall damping cannot damp oscillations here (it keys on the absolute velocity, which never changes
    sign), so the test starts at equilibrium rather than waiting for one."""
    scene = facet_scene()
    b = make_backend(scene)
    r, mat = float(scene.spheres.radius[0]), scene.materials[0]
    m = sphere_mass(r, mat.density)
    v = np.array(scene.facets.node_velocity[0])
    b.step(steps)
    kn = 2 * mat.young * 2 * r * mat.young * r / (mat.young * 2 * r + mat.young * r)   # facet radius = 2 r
    out = {"weight": m * 9.81, "analytic_overlap": m * 9.81 / kn, "facet_vz": float(v[2]),
           "facet_vx": float(v[0])}

    def measure(tag: str) -> None:
        z_facet = float(scene.facets.nodes[:, 2].mean() + v[2] * b.time)    # kinematic: known exactly
        x = b.positions()[0]
        out[f"{tag}_sphere_vz"] = float(b.velocities()[0, 2])
        out[f"{tag}_sphere_vx"] = float(b.velocities()[0, 0])
        out[f"{tag}_facet_force_x"] = float(b.facet_forces()[:, 0].sum())
        out[f"{tag}_facet_force_z"] = float(b.facet_forces()[:, 2].sum())
        out[f"{tag}_node_force_z"] = float(b.facet_node_forces()[:, 2].sum())
        out[f"{tag}_overlap"] = float(r - (x[2] - z_facet))
        out[f"{tag}_sphere_z"] = float(x[2])

    measure("vel")
    nodes = np.array(scene.facets.nodes) + v * b.time
    b.set_facet_nodes(velocities=np.zeros_like(nodes))
    for _ in range(steps):                    # positions each step, as a coupling would send them
        nodes = nodes + v * b.dt
        b.set_facet_nodes(positions=nodes)
        b.step(1)
    measure("pos")
    out["time"] = b.time
    return out


def run_rotating_facet(make_backend: MakeBackend, omega: float = 1.0, steps: int = 20) -> dict[str, float]:
    """A held sphere pressed (overlap d) on a facet that spins in its own plane about the z axis through the
    origin: once sliding, the friction force on the sphere is mu * kN d along the surface's velocity at the
    contact point, omega z x p, which differs in direction from the facet centre's velocity."""
    r, young, overlap = 0.01, 1e6, 1e-5
    nodes = np.array([[-0.5, -0.5, 0.0], [0.8, -0.3, 0.0], [-0.2, 0.9, 0.0]])
    p = np.array([0.3, -0.1, r - overlap])
    mat = Material(young=young, poisson=0.3, density=2600.0)
    spin = lambda x: omega * np.cross([0.0, 0.0, 1.0], x)
    scene = Scene(materials=[mat], spheres=Spheres(p[None, :], np.array([r]), blocked=["xyzXYZ"]),
                  facets=Facets(nodes, np.array([[0, 1, 2]]), node_velocity=spin(nodes)),
                  engines=Engines(dt_safety=0.2))
    b = make_backend(scene)
    angle = 0.0
    for _ in range(steps):                    # rigid rotation: update the node velocities as they turn
        b.step(1)
        angle += omega * b.dt
        c, s_ = math.cos(angle), math.sin(angle)
        x = nodes @ np.array([[c, s_, 0], [-s_, c, 0], [0, 0, 1.0]])
        b.set_facet_nodes(positions=x, velocities=spin(x))
        b.step(0)
    f = b.forces()[0]
    u = spin(p * np.array([1, 1, 0]))
    kn = 2 * young * 2 * r * young * r / (young * 2 * r + young * r)
    return {"fn": float(f[2]), "analytic_fn": kn * overlap,
            "ft": float(np.hypot(f[0], f[1])), "analytic_ft": math.tan(mat.friction_angle) * kn * overlap,
            "direction_error": float(math.acos(min(1.0, (f[:2] @ u[:2]) / (np.hypot(*f[:2]) * np.hypot(*u[:2])))))}


# --- simple-cubic periodic RVE ---------------------------------------------------------------------------
def cubic_rve_scene(r: float = 0.01, overlap: float = 1e-4, young: float = 1e7, poisson: float = 0.3) -> Scene:
    a = 2 * r * (1 - overlap)                 # lattice spacing: every contact is pre-compressed by 2 r overlap
    g = np.arange(4) * a + a / 2              # 4^3 spheres: a sphere's bound must stay under half the cell
    centers = np.array([[x, y, z] for x in g for y in g for z in g])
    return Scene(materials=[Material(young=young, poisson=poisson, density=2600.0)],
                 spheres=Spheres(centers, np.full(len(centers), r)), cell=np.eye(3) * 4 * a,
                 engines=Engines(damping=0.0, dt_safety=0.3))


def cubic_rve_analytic(r: float, overlap: float, young: float, poisson: float) -> dict[str, float]:
    """Simple cubic, 3 contacts per sphere along the axes: eq. 17 gives D = diag(kN/a x3, kT/(2a) x3) (Voigt,
    engineering shear), all
    off-diagonal terms zero, and the affine field is exact here (each sphere is a centre of symmetry).
    Prestress: sigma_ii = -Fn / a^2 with Fn = kN * 2 r * overlap."""
    a = 2 * r * (1 - overlap)
    kn = young * r
    return {"D11": kn / a, "D66": poisson * kn / (2 * a), "D12": 0.0, "sigma0": -kn * 2 * r * overlap / a**2}


def run_cubic_rve(make_backend: MakeBackend, strain: float = 1e-5, steps: int = 50) -> dict[str, float]:
    scene = cubic_rve_scene()
    r, mat = float(scene.spheres.radius[0]), scene.materials[0]
    out: dict[str, float] = {}
    for tag, L in (("normal", np.diag([1.0, 0, 0])), ("shear", np.array([[0, 0.5, 0], [0.5, 0, 0], [0, 0, 0.0]]))):
        b = make_backend(scene)
        b.step(1)
        s0 = b.stress()
        rate = strain / (steps * b.dt)
        b.set_vel_grad(rate * L)
        b.step(steps)
        b.set_vel_grad(np.zeros((3, 3)))
        b.step(1)
        ds = b.stress() - s0
        eps = strain
        if tag == "normal":
            out.update(D11=ds[0] / eps, D21=ds[1] / eps, D31=ds[2] / eps, sigma0=s0[0], sigma0_yy=s0[1])
        else:
            out.update(D66=ds[5] / eps, D16=ds[0] / eps)
        out[f"{tag}_strain"] = eps
        close = getattr(b, "close", None)
        if close:
            close()
    out.update({f"analytic_{k}": v for k, v in cubic_rve_analytic(r, 1e-4, mat.young, mat.poisson).items()})
    return out


# --- gravity deposition --------------------------------------------------------------------------------
def deposition_box(n: int, r_mean: float = 0.01, fuzz: float = 0.2, height: float = 0.3, phi0: float = 0.30) -> float:
    """The side L of the square box that holds n spheres at solid fraction phi0 in height H (bench_deposit.py)."""
    a, b = r_mean * (1 - fuzz), r_mean * (1 + fuzz)
    vmean = 4 * math.pi / 3 * (b**4 - a**4) / (4 * (b - a))
    return math.sqrt(n * vmean / (phi0 * height))


def make_cloud(n: int, seed: int, r_mean: float = 0.01, fuzz: float = 0.2, height: float = 0.3,
               phi0: float = 0.30) -> tuple[np.ndarray, np.ndarray]:
    """A non-overlapping cloud like YADE's SpherePack.makeCloud (uniform radii in r(1±fuzz), uniform
    centres, rejection of overlaps, spheres inside the box), but in numpy, so both backends get it."""
    L = deposition_box(n, r_mean, fuzz, height, phi0)
    rng = np.random.default_rng(seed)
    centers = np.empty((n, 3))
    radii = np.empty(n)
    k = 0
    for _ in range(200 * n):
        r = r_mean * (1 + fuzz * (2 * rng.random() - 1))
        c = r + rng.random(3) * (np.array([L, L, height]) - 2 * r)
        if k and (np.einsum("ij,ij->i", centers[:k] - c, centers[:k] - c) < (radii[:k] + r) ** 2).any():
            continue
        centers[k], radii[k] = c, r
        k += 1
        if k == n:
            return centers, radii
    raise RuntimeError(f"make_cloud: placed only {k} of {n} spheres")


def deposition_scene(centers: np.ndarray, radii: np.ndarray, L: float, side_friction: bool = False) -> Scene:
    """bench_deposit.py's scene. ``side_friction=False`` (the tests) makes the four side walls frictionless,
    so that at rest the floor carries the whole weight (no Janssen arching onto the sides): the floor's
    normal stress is then exactly weight / area, a known answer for both backends."""
    mat = Material(young=1e7, poisson=0.3, friction_angle=math.radians(30), density=2600.0)
    side = Material(young=1e7, poisson=0.3, friction_angle=mat.friction_angle if side_friction else 0.0, density=2600.0)
    walls = [Wall(0, 0.0, material=1), Wall(0, L, material=1), Wall(1, 0.0, material=1), Wall(1, L, material=1),
             Wall(2, 0.0, material=0)]
    return Scene(materials=[mat, side], spheres=Spheres(centers, radii), walls=walls,
                 engines=Engines(gravity=(0, 0, -9.81), damping=0.4, dt_safety=0.5))


def slab_solid_volume(z: np.ndarray, r: np.ndarray, z1: float, z2: float) -> float:
    """Exact volume of the spheres (centre height z, radius r) between the planes z1 < z2."""
    lo = np.clip(z1 - z, -r, r)
    hi = np.clip(z2 - z, -r, r)
    prim = lambda u: math.pi * (r**2 * u - u**3 / 3)          # ∫ π (r² - u²) du
    return float(np.sum(prim(hi) - prim(lo)))


def settled_statistics(b: Backend, L: float, weight: float) -> dict[str, float]:
    x = b.positions()
    r = b.scene.spheres.radius
    top = float(np.quantile(x[:, 2] + r, 0.98))
    z1, z2 = 2 * float(r.max()), top - 4 * float(r.max())    # the bulk, off the floor layer and the rough top
    porosity = 1 - slab_solid_volume(x[:, 2], r, z1, z2) / (L * L * (z2 - z1))
    c = b.contact_counts()
    n = len(r)
    # The floor's reaction from the spheres' side: summed over all spheres the sphere-sphere forces cancel
    # and the frictionless side walls push horizontally, so the z-sum of the contact forces on the spheres
    # is the floor's push on them (works on any backend); wall_forces(), where a backend has it, measures
    # the same force on the wall itself.
    reaction = float(b.forces()[:, 2].sum())
    floor = -float(b.wall_forces()[4, 2]) if hasattr(b, "wall_forces") else reaction
    return {"porosity": porosity, "Z": 2.0 * c["sphere_sphere"] / n,
            "contacts_per_particle": (2.0 * c["sphere_sphere"] + c["sphere_wall"]) / n,
            "floor_pressure": floor / (L * L), "reaction_pressure": reaction / (L * L), "weight_pressure": weight / (L * L),
            "kinetic": b.energies()["kinetic"], "top": top, "time": b.time, "steps": b.iteration}


def run_deposition(make_backend: MakeBackend, n: int = 1000, seed: int = 1, settle_time: float = 2.5,
                   average_over: float = 0.25, samples: int = 5) -> dict[str, float]:
    """Settle the cloud for ``settle_time`` s; the settled state's statistics are averaged over ``samples``
    snapshots spread over the last ``average_over`` s (a bed at rest still has intermittent local
    rearrangements that move Z by ~2 % for a moment; the average is the state, not one instant)."""
    L = deposition_box(n)
    centers, radii = make_cloud(n, seed)
    scene = deposition_scene(centers, radii, L)
    b = make_backend(scene)
    weight = float(sum(sphere_mass(float(r), 2600.0) for r in radii) * 9.81)
    b.step(int(math.ceil((settle_time - average_over) / b.dt)))
    per = int(math.ceil(average_over / samples / b.dt))
    snaps = []
    for _ in range(samples):
        b.step(per)
        snaps.append(settled_statistics(b, L, weight))
    out = {k: float(np.mean([s[k] for s in snaps])) for k in snaps[0]}
    out.update({f"{k}_spread": float(np.ptp([s[k] for s in snaps])) for k in ("porosity", "Z", "floor_pressure")})
    out.update(time=b.time, steps=b.iteration, kinetic=snaps[-1]["kinetic"], n=n, seed=seed, L=L, dt=b.dt,
               samples=samples)
    return out


# --- external forces and prescribed (slave) displacements --------------------------------------------------
def run_loads(make_backend: MakeBackend, steps: int = 10) -> dict[str, float]:
    """A free sphere under a permanent external force F gains exactly F/m * n dt in n steps (the force acts
    from the first step); a slave sphere reaches ref + d at the end of the step call and stays there."""
    r, F = 0.01, 0.2
    scene = Scene(materials=[Material()], spheres=Spheres(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.array([r, r])),
                  engines=Engines(dt=1e-5))
    b = make_backend(scene)
    m = sphere_mass(r, scene.materials[0].density)
    b.set_external_forces(np.array([0]), np.array([[F, 0.0, 0.0]]))
    d = np.array([[1e-4, -2e-4, 3e-4]])
    b.prescribe_displacements(np.array([1]), d)
    b.step(steps)
    v1 = float(b.velocities()[0, 0])
    x_slave = b.positions()[1]
    f_out = float(b.forces()[0, 0])
    b.set_external_forces(np.array([0]), np.zeros((1, 3)))
    b.step(steps)
    return {"v_after_force": v1, "analytic_v": F / m * steps * b.dt, "v_after_release": float(b.velocities()[0, 0]),
            "force_reported": f_out, "slave_error": float(np.abs(x_slave - (scene.spheres.center[1] + d[0])).max()),
            "slave_error_later": float(np.abs(b.positions()[1] - (scene.spheres.center[1] + d[0])).max())}


# --- cohesive bond (CohFrictMat) -------------------------------------------------------------------------
def run_cohesive_bond(make_backend: MakeBackend, cohesion: float = 1e5) -> dict[str, float]:
    """Two bonded spheres pulled apart by a slave displacement: the bond holds a tensile force up to
    normal_cohesion * r_min^2 (CohFrictPhys.normalAdhesion) and then breaks (fragile)."""
    r = 0.01
    mat = Material(type="CohFrictMat", young=1e7, poisson=0.3, normal_cohesion=cohesion, shear_cohesion=cohesion)
    x1 = 2 * r * (1 - 1e-4)
    scene = Scene(materials=[mat], spheres=Spheres(np.array([[0.0, 0, 0], [x1, 0, 0]]), np.array([r, r]),
                                                 blocked=["xyzXYZ", ""]), engines=Engines(dt=1e-6))
    b = make_backend(scene)
    kn = mat.young * r
    strength = cohesion * r * r
    pull = 1.2 * strength / kn                # beyond the break
    n_inc = 600
    peak = 0.0
    broken_at = None
    for k in range(1, n_inc + 1):
        b.prescribe_displacements(np.array([1]), np.array([[pull * k / n_inc, 0, 0]]))
        b.step(1)
        f = float(b.forces()[1, 0])           # tension pulls sphere 1 back: negative x
        peak = max(peak, -f)
        if broken_at is None and b.contact_counts()["sphere_sphere"] == 0:
            broken_at = k
    return {"peak_tension": peak, "analytic_strength": strength, "resolution": 1.2 * strength / n_inc,
            "broken": broken_at is not None}


# --- CPM (concrete) bond: the seed's material, YADE only ------------------------------------------------
def cpm_material(young: float = 1e9, eps_crack_onset: float = 1e-4) -> Material:
    """A CpmMat material (YADE backend only; bonds touching pairs: bond_factor 1)."""
    return Material(type="CpmMat", young=young, poisson=0.2, density=2600.0, sigma_t=3e6,
                    eps_crack_onset=eps_crack_onset, rel_ductility=5.0, bond_factor=1.0)


def run_cpm_bond(make_backend: MakeBackend, n_inc: int = 400) -> dict[str, float]:
    """Two CPM-bonded spheres pulled apart: YADE's CPM law has kN = E A / L0 (A = pi r_min^2, L0 the initial
    distance) and is linear up to the tensile strain eps_crack_onset, so the peak force is E eps0 A."""
    r = 0.01
    mat = cpm_material()
    x1 = 2 * r * (1 - 1e-6)
    scene = Scene(materials=[mat], spheres=Spheres(np.array([[0.0, 0, 0], [x1, 0, 0]]), np.array([r, r]),
                                                 blocked=["xyzXYZ", ""]), engines=Engines(dt=1e-7))
    b = make_backend(scene)
    b.step(1)
    area = math.pi * r * r
    d_probe = 1e-6 * x1                       # a small stretch well inside the elastic range
    b.prescribe_displacements(np.array([1]), np.array([[d_probe, 0, 0]]))
    b.step(1)
    b.step(1)                                 # forces are evaluated at the start of a step: one more
    f_probe = -float(b.forces()[1, 0])
    peak, total = 0.0, 9 * mat.eps_crack_onset * x1
    for k in range(1, n_inc + 1):
        b.prescribe_displacements(np.array([1]), np.array([[d_probe + total * k / n_inc, 0, 0]]))
        b.step(1)
        peak = max(peak, -float(b.forces()[1, 0]))
    return {"kn": f_probe / d_probe, "analytic_kn": mat.young * area / x1, "peak": peak,
            "analytic_peak": mat.young * mat.eps_crack_onset * area, "resolution": total / n_inc / x1 / mat.eps_crack_onset}


# --- refusals: each bad request names what is wrong ---------------------------------------------------------
def run_refusals(make_backend: MakeBackend) -> dict[str, str]:
    """The messages of the errors a backend must raise (type name: message)."""
    out: dict[str, str] = {}

    def catch(tag: str, fn) -> None:
        try:
            fn()
            out[tag] = "no error"
        except Exception as e:  # noqa: BLE001 - the test checks type and message
            out[tag] = f"{type(e).__name__}: {e}"

    scene = collision_scene()
    catch("dt_above_critical", lambda: make_backend(Scene(materials=scene.materials, spheres=scene.spheres,
                                                          engines=Engines(dt=1.0))))
    b = make_backend(scene)
    catch("set_dt_above_critical", lambda: b.set_dt(10 * b.critical_time_step()))
    catch("no_facets", lambda: b.set_facet_nodes(velocities=np.zeros((3, 3))))
    catch("no_cell", lambda: b.stress())
    catch("bad_ids", lambda: b.set_external_forces(np.array([5]), np.zeros((1, 3))))
    return out


# --- several scenes in one process (RVE farm) ------------------------------------------------------------
def run_farm(make_backend: MakeBackend) -> dict[str, float]:
    """Three collisions with different damping, stepped interleaved in one process, must give the same
    numbers as each run alone (each backend owns its own scene)."""
    dampings = (0.0, 0.1, 0.3)
    solo = [run_collision(make_backend, z)["restitution"] for z in dampings]
    backs = [make_backend(collision_scene(z)) for z in dampings]
    for _ in range(3000):
        for bk in backs:
            bk.step(1)
    v0 = -0.2
    inter = [float(-(bk.velocities()[1, 0] - bk.velocities()[0, 0]) / v0) for bk in backs]
    return {"solo": solo, "interleaved": inter, "iterations": [bk.iteration for bk in backs]}


def start_in_yade(case: str, *args: str, module: str = "apps.dem_app.yade_backend.checks"):
    """Start ``case`` of ``module`` (this one by default) in the YADE venv python (a Popen; see :func:`collect`)."""
    import os
    import subprocess
    from .env import REPO_ROOT, ensure_yade_python
    py = ensure_yade_python()
    # this checkout's code, whichever checkout last wrote the venv's repo .pth (only this path: the caller's
    # PYTHONPATH may name another python's packages)
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(REPO_ROOT))
    proc = subprocess.Popen([py, "-m", module, case, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    proc.what = f"{case} {' '.join(args)}"
    return proc


def collect(proc, timeout: float = 300.0) -> dict:
    """Wait for a :func:`start_in_yade` process and return its JSON result (kill it on timeout)."""
    import subprocess
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    if proc.returncode != 0:
        raise RuntimeError(f"YADE check {proc.what} failed (exit {proc.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_in_yade(case: str, *args: str, timeout: float = 300.0, module: str = "apps.dem_app.yade_backend.checks") -> dict:
    """Run ``case`` of ``module`` (this one by default) in the YADE venv python; return its JSON result."""
    return collect(start_in_yade(case, *args, module=module), timeout)


# --- command line (run under the YADE python by the tests) ------------------------------------------------
def _yade_factory() -> MakeBackend:
    from .backend import YadeBackend
    return YadeBackend


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.dem_app.yade_backend.checks")
    p.add_argument("case", choices=["collision", "facet", "rotating-facet", "rve", "deposition", "loads", "bond", "cpm", "farm", "refusals"])
    p.add_argument("--damping", type=float, default=0.0)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--settle-time", type=float, default=2.5)
    a = p.parse_args(argv)
    make = _yade_factory()
    if a.case == "collision":
        res = run_collision(make, a.damping)
    elif a.case == "facet":
        res = run_moving_facet(make)
    elif a.case == "rotating-facet":
        res = run_rotating_facet(make)
    elif a.case == "rve":
        res = run_cubic_rve(make)
    elif a.case == "loads":
        res = run_loads(make)
    elif a.case == "bond":
        res = run_cohesive_bond(make)
    elif a.case == "cpm":
        res = run_cpm_bond(make)
    elif a.case == "refusals":
        res = run_refusals(make)
    elif a.case == "farm":
        res = run_farm(make)
    else:
        res = run_deposition(make, a.n, a.seed, a.settle_time)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
