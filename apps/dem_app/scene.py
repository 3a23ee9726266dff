"""Backend-neutral DEM scene description, shared by the builtin numba engine and the YADE backend.

Conventions follow YADE so that both backends build the same physics from one description:
- ``FrictMat``: ``young`` [Pa], ``poisson`` = ks/kn ratio (YADE's meaning, not Poisson's ratio),
  ``friction_angle`` [rad], ``density`` [kg/m3]. Contact stiffness kN = 2 E1 r1 E2 r2 / (E1 r1 + E2 r2)
  (YADE Ip2_FrictMat_FrictMat_FrictPhys). A wall takes the sphere's radius (kN = E r when both E are
  equal); a facet takes twice the sphere's radius (YADE Ig2_Facet_Sphere_ScGeom sets refR1 = 2 r, so
  kN = 4/3 E r for equal E; both checked in YADE 2023.02a). kT is the same harmonic mean of E r poisson
  (= kN * poisson for equal materials); friction coefficient tan(min(phi1, phi2)).
- ``CohFrictMat`` adds bonds with ``normal_cohesion`` / ``shear_cohesion`` [Pa] (strength = cohesion *
  r_min**2, YADE's CohFrictPhys convention) between spheres touching at the start (``bond_at_start``); a bond
  breaks for good in tension above the normal strength or in shear above shear strength + Fn tan(phi)
  (YADE's cohesionDisablesFriction=False), after which the contact is a plain frictional one.
- ``CpmMat`` is YADE's concrete law (Ip2_CpmMat_CpmMat_CpmPhys + Law2_ScGeom_CpmPhys_Cpm): ``sigma_t``
  [Pa] tensile strength, ``eps_crack_onset`` strain, ``rel_ductility``, ``never_damage`` (YADE's sigmaT,
  epsCrackOnset, relDuctility, neverDamage); pairs closer than ``bond_factor`` * (r1 + r2) at the first
  step are bonded (YADE's aabbEnlargeFactor = interactionDetectionFactor, 1 = touching only).
- Not every backend has every material: :func:`check_supported` is the refusal a backend calls
  (``BACKEND_MATERIALS``: the builtin engine has no CpmMat).
- Walls are YADE's ``utils.wall``: an infinite plane normal to ``axis`` at ``position``; ``sense`` 0 acts
  on both sides, +1 / -1 only on the positive / negative side.
- ``blocked`` uses YADE's ``blockedDOFs`` letters: ``"xyz"`` translations, ``"XYZ"`` rotations.
- Facets are triangles on shared nodes (an FEM surface); their nodes move kinematically (prescribed
  positions or velocities), so they have no mass and are never integrated.
- A periodic ``cell`` (3x3 matrix, columns = cell vectors) makes the scene an RVE; it deforms with a
  velocity gradient ``vel_grad`` (``dh/dt = L h``).

Everything here is plain numbers and arrays, so it encodes with :mod:`mupif_lite.codec` via
:meth:`Scene.to_dict` / :meth:`Scene.from_dict` (no pickle).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput

MATERIAL_TYPES = ("FrictMat", "CohFrictMat", "CpmMat")
BACKEND_MATERIALS = {"builtin": ("FrictMat", "CohFrictMat"), "yade": MATERIAL_TYPES}
DOF_LETTERS = "xyzXYZ"


@dataclass
class Material:
    type: str = "FrictMat"
    young: float = 1e7
    poisson: float = 0.3
    friction_angle: float = np.radians(30.0)
    density: float = 2600.0
    normal_cohesion: float = 0.0
    shear_cohesion: float = 0.0
    bond_at_start: bool = True
    sigma_t: float = 3.5e6                   # CpmMat only, from here on
    eps_crack_onset: float = 1e-4
    rel_ductility: float = 30.0
    never_damage: bool = False
    bond_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.type not in MATERIAL_TYPES:
            raise InvalidInput(f"Material.type: {self.type!r} is not one of {MATERIAL_TYPES}")
        for name in ("young", "density", "sigma_t", "eps_crack_onset", "rel_ductility"):
            if not getattr(self, name) > 0:
                raise InvalidInput(f"Material.{name}: must be > 0, got {getattr(self, name)}")
        if not self.bond_factor >= 1.0:
            raise InvalidInput(f"Material.bond_factor: must be >= 1 (1 = bond touching pairs only), got {self.bond_factor}")
        if not self.poisson >= 0:
            raise InvalidInput(f"Material.poisson (ks/kn): must be >= 0, got {self.poisson}")
        if not 0 <= self.friction_angle < np.pi / 2:
            raise InvalidInput(f"Material.friction_angle: must be in [0, pi/2) rad, got {self.friction_angle}")


def check_supported(scene: "Scene", backend: str, supported: tuple[str, ...] | None = None) -> None:
    """Raise InvalidInput naming the first material that ``backend`` cannot run and a backend that can.

    ``supported`` defaults to ``BACKEND_MATERIALS[backend]``."""
    have = BACKEND_MATERIALS.get(backend) if supported is None else supported
    if have is None:
        raise InvalidInput(f"check_supported: unknown backend {backend!r}; expected one of {sorted(BACKEND_MATERIALS)}")
    for i, m in enumerate(scene.materials):
        if m.type not in have:
            others = [b for b, types in BACKEND_MATERIALS.items() if b != backend and m.type in types]
            hint = f"; use backend {' or '.join(others)} for it" if others else ""
            raise InvalidInput(f"scene.materials[{i}]: Material.type {m.type!r} is not implemented by the {backend} "
                               f"backend (it has {', '.join(have)}){hint}")


@dataclass
class Spheres:
    center: np.ndarray                       # (n, 3)
    radius: np.ndarray                       # (n,)
    material: np.ndarray | None = None       # (n,) index into Scene.materials (default 0)
    velocity: np.ndarray | None = None       # (n, 3)
    angular_velocity: np.ndarray | None = None
    blocked: list[str] | None = None         # per sphere, YADE blockedDOFs letters, e.g. "xyzXYZ"

    def __post_init__(self) -> None:
        self.center = np.ascontiguousarray(self.center, dtype=float).reshape(-1, 3)
        n = len(self.center)
        self.radius = np.ascontiguousarray(self.radius, dtype=float).reshape(n)
        if n and not (self.radius > 0).all():
            raise InvalidInput(f"Spheres.radius: all radii must be > 0 (sphere {int(np.argmin(self.radius))} has {self.radius.min()})")
        self.material = np.zeros(n, np.int64) if self.material is None else np.asarray(self.material, np.int64).reshape(n)
        self.velocity = np.zeros((n, 3)) if self.velocity is None else np.asarray(self.velocity, float).reshape(n, 3)
        self.angular_velocity = (np.zeros((n, 3)) if self.angular_velocity is None
                                 else np.asarray(self.angular_velocity, float).reshape(n, 3))
        if self.blocked is None:
            self.blocked = [""] * n
        if len(self.blocked) != n:
            raise InvalidInput(f"Spheres.blocked: expected {n} entries, got {len(self.blocked)}")
        for i, b in enumerate(self.blocked):
            if set(b) - set(DOF_LETTERS):
                raise InvalidInput(f"Spheres.blocked[{i}]: {b!r} has letters outside {DOF_LETTERS!r}")

    def __len__(self) -> int:
        return len(self.center)


@dataclass
class Facets:
    nodes: np.ndarray                        # (m, 3) node positions
    triangles: np.ndarray                    # (k, 3) node indices
    material: int = 0
    node_velocity: np.ndarray | None = None  # (m, 3)

    def __post_init__(self) -> None:
        self.nodes = np.ascontiguousarray(self.nodes, dtype=float).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int64).reshape(-1, 3)
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= len(self.nodes)):
            raise InvalidInput(f"Facets.triangles: node indices must be in 0..{len(self.nodes) - 1}")
        self.node_velocity = (np.zeros_like(self.nodes) if self.node_velocity is None
                              else np.asarray(self.node_velocity, float).reshape(self.nodes.shape))

    def __len__(self) -> int:
        return len(self.triangles)


@dataclass
class Wall:
    axis: int
    position: float
    sense: int = 0
    material: int = 0

    def __post_init__(self) -> None:
        if self.axis not in (0, 1, 2):
            raise InvalidInput(f"Wall.axis: must be 0, 1 or 2, got {self.axis}")
        if self.sense not in (-1, 0, 1):
            raise InvalidInput(f"Wall.sense: must be -1, 0 or 1, got {self.sense}")


@dataclass
class Engines:
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    damping: float = 0.0                     # Cundall non-viscous (YADE NewtonIntegrator.damping)
    dt: float | None = None                  # None: dt_safety * P-wave critical step
    dt_safety: float = 0.5
    verlet_skin: float = 0.5                 # Verlet distance as a fraction of the smallest radius
    vel_grad: np.ndarray | None = None       # (3, 3) velocity gradient of a periodic cell
    track_energy: bool = False               # accumulate kinetic (at the step), friction and damping energies


@dataclass
class Scene:
    materials: list[Material] = field(default_factory=lambda: [Material()])
    spheres: Spheres = field(default_factory=lambda: Spheres(np.zeros((0, 3)), np.zeros(0)))
    facets: Facets | None = None
    walls: list[Wall] = field(default_factory=list)
    cell: np.ndarray | None = None           # (3, 3) periodic cell, columns are the cell vectors
    engines: Engines = field(default_factory=Engines)

    def __post_init__(self) -> None:
        nmat = len(self.materials)
        if len(self.spheres) and (self.spheres.material.min() < 0 or self.spheres.material.max() >= nmat):
            raise InvalidInput(f"Spheres.material: indices must be in 0..{nmat - 1}")
        for w in self.walls:
            if not 0 <= w.material < nmat:
                raise InvalidInput(f"Wall.material: {w.material} is not in 0..{nmat - 1}")
        if self.cell is not None:
            self.cell = np.asarray(self.cell, dtype=float).reshape(3, 3)
            if np.linalg.det(self.cell) <= 0:
                raise InvalidInput("Scene.cell: the cell matrix must have a positive determinant")

    # --- plain-data form for the codec -------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        def dc(obj):
            return None if obj is None else {f.name: getattr(obj, f.name) for f in fields(obj)}
        return {"materials": [dc(m) for m in self.materials], "spheres": dc(self.spheres), "facets": dc(self.facets),
                "walls": [dc(w) for w in self.walls], "cell": self.cell, "engines": dc(self.engines)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Scene":
        def build(kind, data, where):
            if data is None:
                return None
            if not isinstance(data, dict):
                raise InvalidInput(f"scene.{where}: expected a mapping, got {type(data).__name__}")
            names = {f.name for f in fields(kind)}
            unknown = set(data) - names
            if unknown:
                raise InvalidInput(f"scene.{where}: unknown keys {sorted(unknown)}; expected {sorted(names)}")
            return kind(**data)
        known = {"materials", "spheres", "facets", "walls", "cell", "engines"}
        if set(d) - known:
            raise InvalidInput(f"scene: unknown keys {sorted(set(d) - known)}; expected {sorted(known)}")
        return cls(
            materials=[build(Material, m, f"materials[{i}]") for i, m in enumerate(d.get("materials") or [{}])],
            spheres=build(Spheres, d.get("spheres"), "spheres") or Spheres(np.zeros((0, 3)), np.zeros(0)),
            facets=build(Facets, d.get("facets"), "facets"),
            walls=[build(Wall, w, f"walls[{i}]") for i, w in enumerate(d.get("walls") or [])],
            cell=d.get("cell"),
            engines=build(Engines, d.get("engines"), "engines") or Engines(),
        )
