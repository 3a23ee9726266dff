"""The interface every DEM backend implements (builtin numba engine, YADE).

A backend holds ONE scene. The DEM Application (``apps.dem_app.app``) holds many backends keyed by
objectID (an RVE farm) and maps API calls onto these methods, so the API layer is written once.
Arrays returned are float64 in SI units; sphere order is the order of ``Scene.spheres``; facet order is
the order of ``Scene.facets.triangles``; stress and strain follow :mod:`mupif_lite.voigt`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from mupif_lite.errors import InstabilityError, InvalidInput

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

    def checked_dt(self, dt: float) -> float:
        """``dt`` as a float when it is a positive finite step at most the critical one (for ``set_dt``)."""
        dt = float(dt)
        if not (dt > 0 and np.isfinite(dt)):
            raise InvalidInput(f"{type(self).__name__}.set_dt: the time step must be a positive finite number, got {dt}")
        crit = self.critical_time_step()
        if dt > crit:
            raise InstabilityError(f"{type(self).__name__}.set_dt: time step {dt:.6g} s is above the critical step "
                                   f"{crit:.6g} s; use at most {crit:.6g} s (e.g. {0.5 * crit:.6g} s)")
        return dt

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
    def facet_node_positions(self) -> np.ndarray:
        """(m, 3) current facet node positions (what getField("facet_node_position") and the VTU show)."""

    @abstractmethod
    def facet_node_velocities(self) -> np.ndarray:
        """(m, 3) persistent facet node velocities (as last set; a positions target does not change them)."""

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

    # --- optional extensions (added for the builtin engine; defaults raise or derive) ----------------
    def radii(self) -> np.ndarray:
        """(n,) sphere radii in scene order."""
        return np.asarray(self.scene.spheres.radius, float).copy()

    def angular_velocities(self) -> np.ndarray:
        raise NotImplementedError(f"{self.name}: angular_velocities")

    def facet_moments(self) -> np.ndarray:
        """(k, 3) moment of the sphere forces on each facet about the facet's centroid (not YADE's
        facet position, which is the incentre: M_centroid = M_p + (p - centroid) x F)."""
        raise NotImplementedError(f"{self.name}: facet_moments")

    def unbalanced_force(self) -> float:
        """YADE's unbalancedForce: mean |resultant (contacts + external + gravity)| over free spheres
        divided by the mean |contact force| over real contacts (sphere, wall and facet contacts)."""
        raise NotImplementedError(f"{self.name}: unbalanced_force")

    def contacts(self) -> dict[str, np.ndarray]:
        """Real sphere-sphere contacts: ``id1``, ``id2`` (scene sphere ids), ``branch`` (c, 3) = x2 + h k - x1
        (k the integer image ``shift``, zero without a cell), ``normal`` (unit, from 1 to 2), ``kn``, ``ks``,
        ``force`` (c, 3) = the force on sphere id2 (normal + shear), ``shift`` (c, 3)."""
        raise NotImplementedError(f"{self.name}: contacts")

    # Arlequin (apps.dem_app.ties): only the builtin engine has them
    def _no_arlequin(self, what: str) -> InvalidInput:
        return InvalidInput(f"{what}: the {self.name} DEM backend has no per-particle penalty ties or bond energy "
                            f"weights or mass weights (the Arlequin penalty tie); use backend 'builtin', or the strong tie "
                            f"(tie='strong': slaves through prescribed_displacement)")

    def place_slaves(self, ids: np.ndarray, displacements: np.ndarray) -> None:
        """Slaves at ref + displacement at once (explicit dynamic coupling: the next step's forces see them there)."""
        raise InvalidInput(f"prescribed_displacement with meta at='now': the {self.name} DEM backend only moves slaves "
                           f"over the next step; use backend 'builtin'")

    def set_ties(self, ids: np.ndarray, stiffness: np.ndarray) -> None:
        raise self._no_arlequin("tie_stiffness")

    def set_tie_targets(self, ids: np.ndarray, positions: np.ndarray) -> None:
        raise self._no_arlequin("tie_target_position")

    def tie_forces(self) -> np.ndarray:
        raise self._no_arlequin("tie_force")

    def tied_ids(self) -> np.ndarray:
        raise self._no_arlequin("tie_force")

    def set_bond_weights(self, id1: np.ndarray, id2: np.ndarray, weight: np.ndarray) -> None:
        raise self._no_arlequin("bond_weight")

    def set_mass_weights(self, ids: np.ndarray, weight: np.ndarray) -> None:
        raise self._no_arlequin("mass_weight")

    def snapshot(self) -> object:
        """Opaque copy of the dynamic state (positions, velocities, contacts with history, cell)."""
        raise NotImplementedError(f"{self.name}: snapshot")

    def restore(self, snap: object) -> None:
        raise NotImplementedError(f"{self.name}: restore")

    def porosity(self) -> float:
        """1 - solid volume / cell volume (periodic) or / bounding box of the spheres."""
        r = self.radii()
        vs = float((4.0 / 3.0 * np.pi * r ** 3).sum())
        if self.scene.cell is not None:
            return 1.0 - vs / abs(float(np.linalg.det(self.cell())))
        x = self.positions()
        if len(x) == 0:
            return 1.0
        box = np.prod((x + r[:, None]).max(0) - (x - r[:, None]).min(0))
        return 1.0 - vs / float(box)

    def coordination_number(self) -> float:
        """2 x sphere-sphere real contacts / number of spheres (YADE avgNumInteractions)."""
        n = len(self.scene.spheres)
        return 2.0 * self.contact_counts()["sphere_sphere"] / n if n else 0.0

    # --- periodic cell (RVE) ------------------------------------------------------------------------
    def set_vel_grad(self, vel_grad: np.ndarray) -> None:
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")

    def stress(self) -> np.ndarray:
        """Love-Weber stress (eq. 15) of a periodic cell, Voigt (6,), tension positive."""
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")

    def cell(self) -> np.ndarray:
        raise NotImplementedError(f"{self.name}: this scene has no periodic cell")
