"""The interface every DEM backend implements (builtin numba engine, YADE).

A backend holds ONE scene. The DEM Application (``apps.dem_app.app``) holds many backends keyed by
objectID (an RVE farm) and maps API calls onto these methods, so the API layer is written once.
Arrays returned are float64 in SI units; sphere order is the order of ``Scene.spheres``; facet order is
the order of ``Scene.facets.triangles``; stress and strain follow :mod:`mupif_lite.voigt`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from .scene import Scene


class Backend(ABC):
    name: str = "abstract"

    def __init__(self, scene: Scene):
        self.scene = scene

    # --- time ---------------------------------------------------------------------------------------
    @property
    @abstractmethod
    def dt(self) -> float: ...

    @abstractmethod
    def set_dt(self, dt: float) -> None:
        """Set the time step; refuse (InstabilityError naming the stable value) above the critical one."""

    @property
    @abstractmethod
    def time(self) -> float: ...

    @property
    @abstractmethod
    def iteration(self) -> int: ...

    @abstractmethod
    def critical_time_step(self) -> float:
        """The stable step (P-wave / stiffness estimate), before any safety factor."""

    @abstractmethod
    def step(self, n: int = 1) -> None:
        """Advance n steps; raise InstabilityError (step, body, cause) on NaN or energy blow-up."""

    # --- state out ----------------------------------------------------------------------------------
    @abstractmethod
    def positions(self) -> np.ndarray: ...          # (n, 3)

    @abstractmethod
    def velocities(self) -> np.ndarray: ...         # (n, 3)

    @abstractmethod
    def forces(self) -> np.ndarray: ...             # (n, 3) total force on each sphere from the last step

    @abstractmethod
    def facet_forces(self) -> np.ndarray: ...       # (k, 3) force exerted by spheres on each facet

    @abstractmethod
    def facet_node_forces(self) -> np.ndarray:
        """(m, 3) facet forces spread onto facet nodes with the contact point's barycentric weights."""

    @abstractmethod
    def energies(self) -> dict[str, float]:
        """{'kinetic', 'contact' (elastic, in contacts), 'dissipated' (damping + friction)} in J."""

    @abstractmethod
    def contact_counts(self) -> dict[str, int]:
        """{'sphere_sphere', 'sphere_wall', 'sphere_facet'}: real (touching) contacts now."""

    # --- state in -----------------------------------------------------------------------------------
    @abstractmethod
    def set_facet_nodes(self, positions: np.ndarray | None = None, velocities: np.ndarray | None = None) -> None:
        """Move the facet nodes: positions are reached at the end of the next step; velocities persist."""

    @abstractmethod
    def set_external_forces(self, ids: np.ndarray, forces: np.ndarray) -> None:
        """Permanent external forces on spheres ``ids`` (acting in every following step until changed)."""

    @abstractmethod
    def prescribe_displacements(self, ids: np.ndarray, displacements: np.ndarray) -> None:
        """Slave spheres: their translations are blocked and they move to ref + displacement over the next step."""

    # --- periodic cell (RVE) ------------------------------------------------------------------------
    def set_vel_grad(self, vel_grad: np.ndarray) -> None:
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")

    def stress(self) -> np.ndarray:
        """Love-Weber stress (eq. 15) of a periodic cell, Voigt (6,), tension positive."""
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")

    def cell(self) -> np.ndarray:
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")
