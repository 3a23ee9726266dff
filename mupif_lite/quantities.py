"""Registry of quantity ids (field and property names) with their kind and SI unit.

Ids are plain strings so that apps and workflows can add their own (``register_quantity``) without
editing a central enum. Kinds: ``scalar``, ``vector`` (3), ``voigt`` (6, see :mod:`mupif_lite.voigt`),
``tangent`` (6x6), ``tensor`` (3x3), ``array`` (any shape).
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

from .errors import InvalidInput, UnknownQuantity

KIND_SHAPES: dict[str, tuple[int, ...] | None] = {
    "scalar": (),
    "vector": (3,),
    "voigt": (6,),
    "tangent": (6, 6),
    "tensor": (3, 3),
    "array": None,
}


@dataclass(frozen=True)
class Quantity:
    """One registered id: its kind decides the shape of one value.

    >>> quantity("stress").component_shape
    (6,)
    >>> register_quantity("pore_pressure", "scalar", "Pa", "fluid pressure in the pores")
    Quantity(name='pore_pressure', kind='scalar', unit='Pa', description='fluid pressure in the pores')
    >>> register_quantity("pore_pressure", "vector", "Pa")
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: quantity 'pore_pressure' already registered as scalar [Pa]
    """

    name: str
    kind: str
    unit: str
    description: str = ""

    @property
    def component_shape(self) -> tuple[int, ...] | None:
        """Shape of one value (per node, Gauss point, particle), None when free."""
        return KIND_SHAPES[self.kind]


_REGISTRY: dict[str, Quantity] = {}
_snapshot: Mapping[str, Quantity] = MappingProxyType({})   # what quantities() returns; rebuilt on a new id


def register_quantity(name: str, kind: str, unit: str, description: str = "") -> Quantity:
    """Add a quantity id; registering the same id twice with a different definition is an error."""
    if kind not in KIND_SHAPES:
        raise InvalidInput(f"quantity {name!r}: kind {kind!r} is not one of {sorted(KIND_SHAPES)}")
    q = Quantity(name, kind, unit, description)
    old = _REGISTRY.get(name)
    if old is not None and (old.kind, old.unit) != (kind, unit):
        raise InvalidInput(f"quantity {name!r} already registered as {old.kind} [{old.unit}]")
    if old is None:
        global _snapshot
        _REGISTRY[name] = q
        _snapshot = MappingProxyType(dict(_REGISTRY))
    return _REGISTRY[name]


def quantity(name: str) -> Quantity:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownQuantity(f"unknown quantity id {name!r}; registered: {', '.join(sorted(_REGISTRY))}") from None


def quantities() -> Mapping[str, Quantity]:
    """Every registered id -> Quantity, as a read-only snapshot: the registry is copied once per NEW id
    (:func:`register_quantity`), not per call, so asking costs nothing; a snapshot taken before a
    registration does not change.

    >>> q = quantities()
    >>> q["stress"].unit, q is quantities()
    ('Pa', True)
    """
    return _snapshot


def is_registered(name: str) -> bool:
    """Whether ``name`` is a registered quantity id."""
    return name in _REGISTRY


# The quantities both DEM backends and the FEM app agree on (DESIGN.md). Units are SI.
for _name, _kind, _unit, _desc in [
    ("displacement", "vector", "m", "nodal or particle displacement"),
    ("velocity", "vector", "m/s", "nodal or particle velocity"),
    ("acceleration", "vector", "m/s2", "nodal acceleration"),
    ("external_force", "vector", "N", "external nodal / particle force"),
    ("reaction_force", "vector", "N", "reaction at supported nodes"),
    ("prescribed_displacement", "vector", "m", "imposed displacement of a node / particle set"),
    ("position", "vector", "m", "current position (nodes, Gauss points, particles)"),
    ("gauss_position", "vector", "m", "Gauss point positions"),
    ("strain", "voigt", "1", "small strain, Voigt order, engineering shear"),
    ("stress", "voigt", "Pa", "Cauchy stress, Voigt order"),
    ("tangent", "tangent", "Pa", "material tangent dσ/dε in Voigt form"),
    ("nodal_stress", "voigt", "Pa", "stress averaged to nodes, for output"),
    ("macro_strain", "voigt", "1", "macroscopic strain imposed on an RVE"),
    ("rve_stress", "voigt", "Pa", "homogenised RVE stress"),
    ("rve_tangent", "tangent", "Pa", "homogenised RVE tangent"),
    ("surface", "array", "1", "boundary surface triangles (mesh) with the map to node ids"),
    ("particle_position", "vector", "m", "particle centres"),
    ("particle_velocity", "vector", "m/s", "particle velocities"),
    ("particle_force", "vector", "N", "total force on particles"),
    ("particle_radius", "scalar", "m", "particle radii"),
    ("facet_force", "vector", "N", "force on facets (or on facet nodes)"),
    ("facet_moment", "vector", "N*m", "moment on facets"),
    ("facet_node_force", "vector", "N", "facet forces spread onto the facet nodes"),
    ("facet_node_position", "vector", "m", "positions of facet nodes (a moving FEM surface)"),
    ("facet_node_velocity", "vector", "m/s", "velocities of facet nodes"),
    ("kinetic_energy", "scalar", "J", "kinetic energy"),
    ("strain_energy", "scalar", "J", "elastic strain energy"),
    ("contact_energy", "scalar", "J", "elastic energy stored in contacts"),
    ("dissipated_energy", "scalar", "J", "energy dissipated by damping and friction"),
    ("time_step", "scalar", "s", "time step"),
    ("critical_time_step", "scalar", "s", "critical (stable) time step"),
    ("porosity", "scalar", "1", "porosity"),
    ("coordination_number", "scalar", "1", "mean contacts per particle"),
    ("unbalanced_force", "scalar", "1", "unbalanced force ratio"),
    ("contact_weight", "array", "1", "(id1, id2, weight) rows: the weight of the contact between two particles"),
    ("weighted_contact_force", "vector", "N", "sum of the weighted contact forces on each particle"),
    ("stiffness", "tangent", "Pa", "analytical (Voigt) stiffness of a packing"),
    ("compute_time", "scalar", "s", "cumulative wall time an app spent inside solveStep"),
    ("compute_clock", "array", "1", "the host's boot id: an app's busy intervals (perf_counter s) compare with "
     "a caller's when it is the same"),
    ("state_action", "array", "1", "'snapshot' | 'restore' | 'drop' an object's state (in memory)"),
    ("state", "array", "1", "an object's whole state as a tree of arrays and scalars (checkpoint / restore)"),
    # contact analysis: FEM surfaces as element-shaped DEM bodies, FEM energies a workflow sums
    ("surface_node_position", "vector", "m", "current positions of FEM surface nodes (element bodies)"),
    ("contact_node_force", "vector", "N", "contact forces on FEM surface nodes (element bodies)"),
    ("surface_node_previous_position", "vector", "m", "FEM surface node positions one step before the current ones"),
    ("max_penetration", "scalar", "m", "deepest contact penetration of the last detection"),
    ("contact_count", "scalar", "1", "number of contacts of the last detection"),
    ("lumped_mass", "scalar", "kg", "diagonal (lumped) mass of each node"),
    ("load_potential_energy", "scalar", "J", "-f_loads(t) . u: potential of an FEM problem's own loads"),
    # Arlequin (volume coupling): a workflow in another process than the DEM app builds these fields too
    ("tie_stiffness", "scalar", "N/m", "per-particle penalty spring toward tie_target_position (Arlequin tie)"),
    ("tie_target_position", "vector", "m", "target positions of the tied particles' springs"),
    ("tie_force", "vector", "N", "force of each tied particle's spring on it, k (target - x)"),
    ("bond_weight", "array", "1", "(id1, id2, weight): a cohesive bond's stiffness and strength scaled by weight"),
    ("mass_weight", "scalar", "1", "per-particle factor on mass and rotational inertia (Arlequin kinetic energy)"),
]:
    register_quantity(_name, _kind, _unit, _desc)
