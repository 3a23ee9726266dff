"""RVE generation for FE²: one periodic packing per (seed, size) and one scene per material on it.

The packing is the seed's code 7 ``randomPeriPack(r=0.001, cell=0.02)``: spheres of radius r (relative
fuzz ``fuzz``) compressed isotropically in a periodic cell to a stated confining pressure ``pressure``
with a reference contact stiffness (FrictMat ``young_ref``) and NO friction (a frictionless jammed
packing is in equilibrium without shear forces, so the frictional RVE built from its positions alone is
too), relaxed to unbalanced force < ``relax_tol``.
Its geometry (positions, radii, cell) is saved in HDF5 (``cache_dir``, file name = hash of the inputs)
and reused by every later run.

Each material's scene is that geometry with the FrictMat ``young`` scaled so that its eq. 17 Young's
modulus (isotropic projection of the Voigt-bound stiffness) equals the material's target ``modulus``
(40 MPa and 80 MPa in the seed's code 3): eq. 17 is linear in kN and kT, which are linear in ``young``
on a fixed geometry, so the target is met exactly and the two materials share one contact network.
The contact forces scale with ``young`` as well, so a material's prestress is (young / young_ref) times
the packing's confining pressure; the FE² workflow subtracts each RVE's initial stress (the macro stress
is the change from the confined state, :class:`workflows.rve_farm.RveFarm`).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput

DEFAULT_CACHE = Path(os.environ.get("MUPIF_LITE_CACHE", Path.home() / ".cache" / "mupif-lite")) / "rve"


@dataclass(frozen=True)
class PackingSpec:
    """The inputs that define a packing (and its cache key).

    >>> PackingSpec().n_spheres, PackingSpec(cell=0.008).n_spheres    # code 7's cell, the --quick one
    (1203, 77)
    """

    radius: float = 0.001          # code 7: randomPeriPack(.001, .02)
    cell: float = 0.02
    fuzz: float = 0.0              # randomPeriPack's default: one size
    pressure: float = 1e5          # confining pressure reached with young_ref [Pa]
    young_ref: float = 1e8
    ks_kn: float = 0.3             # FrictMat poisson (kT / kN)
    friction_deg: float = 30.0
    density: float = 2600.0
    seed: int = 1
    relax_tol: float = 1e-3
    start_fraction: float = 0.2     # of the loose cloud before compression
    compression: str = "frictionless"

    def __post_init__(self) -> None:
        for name in ("radius", "cell", "pressure", "young_ref", "density", "relax_tol"):
            if not getattr(self, name) > 0:
                raise InvalidInput(f"PackingSpec.{name}: must be > 0, got {getattr(self, name)}")
        if self.cell < 4 * self.radius:
            raise InvalidInput(f"PackingSpec.cell: must be >= 4 radii ({4 * self.radius}), got {self.cell}")

    @property
    def n_spheres(self) -> int:
        """Spheres for a final porosity of about 0.37 in the cell (what randomPeriPack reaches)."""
        from apps.dem_app.packing import mean_sphere_volume
        return max(8, int(round(0.63 * self.cell ** 3 / mean_sphere_volume(self.radius, self.fuzz))))

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RveMaterial:
    """A macro material made of RVEs: its name, eq. 17 target modulus [Pa] and the packing it uses.

    >>> soft = material_rve(RveMaterial("soft", 40e6, PackingSpec(cell=0.006)), cache_dir=None)
    >>> round(soft.eq17_young / 1e6, 6), soft.n_spheres
    (40.0, 32)
    """

    name: str
    modulus: float
    packing: PackingSpec = PackingSpec()

    def __post_init__(self) -> None:
        if not self.modulus > 0:
            raise InvalidInput(f"RveMaterial.modulus ({self.name}): must be > 0, got {self.modulus}")


def isotropic_fit(d: np.ndarray) -> tuple[float, float]:
    """(E, nu) of the isotropic projection of a 6x6 Voigt stiffness (bulk and shear moduli averaged).

    >>> from mupif_lite.voigt import isotropic_stiffness
    >>> [round(v, 6) for v in isotropic_fit(isotropic_stiffness(40e6, 0.2))]
    [40000000.0, 0.2]
    """
    d = np.asarray(d, float)
    k = (np.trace(d[:3, :3]) + 2 * (d[0, 1] + d[0, 2] + d[1, 2])) / 9
    g = (np.trace(d[:3, :3]) - (d[0, 1] + d[0, 2] + d[1, 2]) + 3 * np.trace(d[3:, 3:])) / 15
    return float(9 * k * g / (3 * k + g)), float((3 * k - 2 * g) / (2 * (3 * k + g)))


def make_packing(spec: PackingSpec, cache_dir: str | Path | None = DEFAULT_CACHE) -> dict[str, Any]:
    """{"center", "radius", "cell", "stress", "porosity", "cached"} of ``spec``'s packing (from the cache
    when it is there; else built with the builtin engine and saved)."""
    path = None if cache_dir is None else Path(cache_dir) / f"packing_{spec.key()}.h5"
    if path is not None and path.is_file():
        import h5py
        with h5py.File(path, "r") as h:
            return {k: h[k][()] for k in ("center", "radius", "cell", "stress")} | {
                "porosity": float(h.attrs["porosity"]), "cached": True, "path": str(path)}
    from apps.dem_app.packing import periodic_packing
    from apps.dem_app.scene import Material
    # frictionless compression: the jammed state is an equilibrium without shear forces, so the frictional
    # RVE built from the positions alone (no contact history) starts in equilibrium too
    mat = Material(young=spec.young_ref, poisson=spec.ks_kn, friction_angle=0.0, density=spec.density)
    b = periodic_packing(spec.n_spheres, spec.radius, spec.fuzz, mat, pressure=spec.pressure, seed=spec.seed,
                         tol=spec.relax_tol, start_fraction=spec.start_fraction)
    out = {"center": b.positions(), "radius": b.radii(), "cell": b.cell(), "stress": b.stress(),
           "porosity": float(b.porosity()), "cached": False, "path": str(path) if path else ""}
    if path is not None:
        import h5py
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with h5py.File(tmp, "w") as h:
            for k in ("center", "radius", "cell", "stress"):
                h[k] = out[k]
            h.attrs["porosity"] = out["porosity"]
            h.attrs["spec"] = json.dumps(asdict(spec))
        tmp.replace(path)
    return out


def material_scene(packing: dict[str, Any], spec: PackingSpec, young: float, damping: float = 0.4) -> dict:
    """The Scene.to_dict() of the packing with FrictMat ``young`` (the RVE of one material)."""
    from apps.dem_app.scene import Engines, Material, Scene, Spheres
    mat = Material(young=young, poisson=spec.ks_kn, friction_angle=math.radians(spec.friction_deg),
                   density=spec.density)
    scene = Scene(materials=[mat], spheres=Spheres(packing["center"], packing["radius"]), cell=packing["cell"],
                  engines=Engines(damping=damping, dt_safety=0.5))
    return scene.to_dict()


def eq17_of_geometry(packing: dict[str, Any], spec: PackingSpec, young: float) -> np.ndarray:
    """eq. 17 stiffness (6x6) of the packing's contact network with FrictMat ``young`` (no stepping)."""
    from apps.dem_app.engine import BuiltinBackend
    from apps.dem_app.periodic import analytical_stiffness
    from apps.dem_app.scene import Scene
    b = BuiltinBackend(Scene.from_dict(material_scene(packing, spec, young)))
    b.step(1)                                   # the contact list of the packing (forces of its overlaps)
    return analytical_stiffness(b.contacts(), abs(float(np.linalg.det(b.cell()))))


@dataclass
class MaterialRve:
    """What the FE² workflow needs of one material: the scene dict and its stated numbers (made by
    :func:`material_rve`, see the example of :class:`RveMaterial`)."""

    material: RveMaterial
    scene: dict
    young: float                 # FrictMat young (contact stiffness) chosen for the target modulus
    eq17: np.ndarray             # 6x6
    eq17_young: float
    eq17_poisson: float
    porosity: float
    n_spheres: int
    prestress: np.ndarray        # Voigt, of the packing scaled to this young (the relaxed RVE's is measured)
    cached: bool

    @property
    def key(self) -> str:
        """Hash of everything that defines this RVE's answer to a strain history."""
        return hashlib.sha256(json.dumps([self.material.packing.key(), self.young]).encode()).hexdigest()[:16]

    def describe(self) -> str:
        return (f"{self.material.name}: {self.n_spheres} spheres r={self.material.packing.radius:g} in a "
                f"{self.material.packing.cell:g} cell, porosity {self.porosity:.4f}, FrictMat young {self.young:.5g} Pa "
                f"-> eq. 17 E = {self.eq17_young / 1e6:.4g} MPa, nu = {self.eq17_poisson:.4f}; prestress "
                f"p0 = {-np.mean(self.prestress[:3]) / 1e3:.4g} kPa (subtracted as initial stress)"
                f"{' [packing from cache]' if self.cached else ''}")


def material_rve(material: RveMaterial, cache_dir: str | Path | None = DEFAULT_CACHE) -> MaterialRve:
    """The RVE of ``material``: its packing (cached), FrictMat young scaled to the eq. 17 target modulus."""
    spec = material.packing
    packing = make_packing(spec, cache_dir)
    d_ref = eq17_of_geometry(packing, spec, spec.young_ref)
    e_ref, _ = isotropic_fit(d_ref)
    young = spec.young_ref * material.modulus / e_ref
    d = d_ref * (young / spec.young_ref)          # eq. 17 is linear in young on a fixed geometry
    e, nu = isotropic_fit(d)
    return MaterialRve(material, material_scene(packing, spec, young), young, d, e, nu, packing["porosity"],
                       len(packing["radius"]), np.asarray(packing["stress"]) * (young / spec.young_ref),
                       bool(packing["cached"]))
