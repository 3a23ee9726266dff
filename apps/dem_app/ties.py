"""Arlequin support of the builtin engine: per-particle penalty ties and energy weights of the bonds.

- **Ties**: sphere i gets a spring of stiffness k_i (N/m) toward a target position (``tie_stiffness``,
  ``tie_target_position``); its force k_i (target - x) acts inside the DEM's own step loop
  (:func:`apps.dem_app.steploop.tie_forces`), so the spring is part of the DEM's equilibrium and of its
  stable step: k_i adds to the sphere's summed contact stiffness on each axis in the stiffness time step
  sqrt(m / (sum k_contact + k_tie)). When the scene's step came from ``dt_safety`` (no explicit
  ``Engines.dt``), setting ties rescales it by critical(after) / critical(before), so the margin to the critical
  step stays the scene's; an explicit step above the new critical step is refused.
- **Bond weights** (``bond_weight``, rows (id1, id2, w)): the bond's normal and shear stiffness and its two
  strengths are scaled by w: for a linear bond that is its energy weighted by w (force w k u, energy w k u^2 / 2,
  the same breaking strain). Only cohesive bonds can be weighted: a frictional contact's stiffness is rebuilt
  from the materials at each neighbour-list rebuild. Set the weights before the bonds carry force (the shear
  force is incremental and is not rescaled).
- **Mass weights** (``mass_weight``, per sphere): the sphere's mass and rotational inertia = their scene values x w
  (w > 0; the Arlequin kinetic energy weighted like the bonds' elastic energy, for explicit dynamics). Setting
  them replaces every earlier mass weight, enters the stiffness time step and rescales a ``dt_safety`` step as the
  ties do.
- **State**: the ties (stiffness and targets) and the weighted masses are part of the backend's snapshot (the
  in-memory rollback and the checkpointed ``state`` alike), as the bond weights are through the bond table and
  the step they set through the parameters: a state restored into a fresh app initialised with the bare scene
  goes on as the run it came from. A scene with neither ties nor mass weights stores none of these arrays (its
  state says so, and restoring it removes ties and weights set since). A state written before they were in it
  loads only where there was nothing to restore (no ties in it, none and the scene's masses in this app);
  otherwise it is refused, naming what it lacks.
"""
from __future__ import annotations

import numpy as np

from mupif_lite.errors import InstabilityError, InvalidInput

from . import kernels as K

BOND_COLUMNS = [6, 7, K.BF_W - 2, K.BF_W - 1]       # kN, kT, normal strength, shear strength
# what the ties and mass weights change: the backend's state holds them under ARLEQUIN (None where the scene has
# neither); the bond weights live in its bond table bf, the step they set in its parameters
ARLEQUIN = "arlequin"
ARLEQUIN_STATE = ("tie_k", "tie_target", "mass", "inv_mass", "inv_inertia")


class TieHost:
    """Mixin of :class:`apps.dem_app.engine.BuiltinBackend` (uses its pos, perm, inv, bij, bf, flags, params).

    >>> import numpy as np
    >>> from apps.dem_app.engine import BuiltinBackend
    >>> from apps.dem_app.scene import Engines, Material, Scene, Spheres
    >>> b = BuiltinBackend(Scene(materials=[Material(young=1e8)], spheres=Spheres([[0, 0, 0]], [0.01]), engines=Engines()))
    >>> b.set_ties(np.array([0]), np.array([1e4]))
    >>> b.set_tie_targets(np.array([0]), np.array([[1e-6, 0.0, 0.0]]))
    >>> b.tie_forces().round(9).tolist(), bool(np.isclose(b.stiffness_time_step(), np.sqrt(b.mass[0] / 1e4)))
    ([[0.01, 0.0, 0.0]], True)
    """

    def _setup_ties(self, auto_dt: bool) -> None:
        n = len(self.rad)
        self.tie_k = np.zeros(n)
        self.tie_target = np.zeros((n, 3))
        self._auto_dt = auto_dt
        self._bond_keys0 = self._bond_keys()
        self._bond_base = self.bf[:, BOND_COLUMNS].copy()
        self._mass_base = self.mass.copy()
        self._inertia_base = 1.0 / self.inv_inertia
        self._inv_mass_base, self._inv_inertia_base = self.inv_mass.copy(), self.inv_inertia.copy()   # bit for bit

    def _arlequin_state(self) -> dict[str, dict[str, np.ndarray] | None]:
        """The ties and weighted masses as they are now, or None when there is none of either (nothing to carry
        in the state of a scene without them)."""
        if not np.any(self.tie_k > 0) and np.array_equal(self.mass, self._mass_base):
            return {ARLEQUIN: None}
        return {ARLEQUIN: {k: getattr(self, k).copy() for k in ARLEQUIN_STATE}}

    def _check_arlequin_state(self, snap: dict) -> None:
        """Before anything is restored: the arrays and their shapes, or the rule for a state without them."""
        if ARLEQUIN not in snap:            # written before they were part of the state
            tied_then = bool(np.asarray(snap["flags"])[K.F_TIES])
            if tied_then or self._arlequin_state()[ARLEQUIN] is not None:
                raise InvalidInput(f"builtin DEM restore: the state lacks {ARLEQUIN!r} (the ties and mass weights: "
                                   f"{', '.join(ARLEQUIN_STATE)}; written before they were part of the state) and "
                                   f"{'it had ties' if tied_then else 'this scene has ties or mass weights'}: restoring "
                                   f"it would run without them; start the run again (or from a newer checkpoint)")
            return
        saved = snap[ARLEQUIN]
        if saved is None:
            return
        missing = [k for k in ARLEQUIN_STATE if k not in saved]
        if missing:
            raise InvalidInput(f"builtin DEM restore: the state's {ARLEQUIN!r} lacks {missing}")
        wrong = [f"{k} {np.shape(saved[k])} (this scene: {getattr(self, k).shape})" for k in ARLEQUIN_STATE
                 if np.shape(saved[k]) != getattr(self, k).shape]
        if wrong:
            raise InvalidInput(f"builtin DEM restore: the state is not of this scene: {', '.join(wrong)}")

    def _restore_arlequin(self, snap: dict) -> None:
        """Ties and masses as saved; none and the scene's masses for a state without them (checked above)."""
        saved = snap.get(ARLEQUIN)
        if saved is None:
            self.tie_k[:] = 0.0
            self.tie_target[:] = 0.0
            self.mass[:], self.inv_mass[:], self.inv_inertia[:] = self._mass_base, self._inv_mass_base, self._inv_inertia_base
            return
        for k in ARLEQUIN_STATE:
            getattr(self, k)[...] = saved[k]

    def _bond_keys(self) -> np.ndarray:
        i, j = self.bij[:, 0], self.bij[:, 1]
        return np.minimum(i, j) * len(self.rad) + np.maximum(i, j)

    def set_ties(self, ids: np.ndarray, stiffness: np.ndarray) -> None:
        """Spring stiffness (N/m) of spheres ``ids`` (scene order); every other sphere untied. The targets start
        at the spheres' current positions."""
        ids = self._check_ids(ids, "tie_stiffness")
        k = np.asarray(stiffness, float).reshape(-1)
        if len(k) != len(ids) or not np.all(np.isfinite(k)) or np.any(k < 0):
            raise InvalidInput(f"tie_stiffness: expected {len(ids)} finite values >= 0 (N/m), one per sphere id")
        before = self.critical_time_step()
        internal = self.inv[ids]
        self.tie_k[:] = 0.0
        self.tie_k[internal] = k
        self.tie_target[internal] = self.pos[internal]
        self.flags[K.F_TIES] = bool(np.any(self.tie_k > 0))
        self._rescale_dt(before, "tie_stiffness", "softer ties")

    def set_mass_weights(self, ids: np.ndarray, weight: np.ndarray) -> None:
        """Mass and rotational inertia of spheres ``ids`` (scene order) = scene value x weight (> 0); every other
        sphere back to its scene mass."""
        ids = self._check_ids(ids, "mass_weight")
        w = np.asarray(weight, float).reshape(-1)
        if len(w) != len(ids) or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise InvalidInput(f"mass_weight: expected {len(ids)} finite weights > 0, one per sphere id (a sphere of "
                               f"weight 0 has no inertia to integrate: leave it out of the DEM, or make it a slave)")
        before = self.critical_time_step()
        scale = np.ones(len(self.rad))
        scale[self.inv[ids]] = w
        self.mass[:] = self._mass_base * scale
        self.inv_mass[:] = 1.0 / self.mass
        self.inv_inertia[:] = 1.0 / (self._inertia_base * scale)
        self._rescale_dt(before, "mass_weight", "heavier weights")

    def _rescale_dt(self, before: float, what: str, remedy: str) -> None:
        after = self.critical_time_step()
        if self._auto_dt:
            self.params[K.P_DT] = self.dt * after / before if np.isfinite(before) and np.isfinite(after) else self.dt
        elif self.dt > after:
            raise InstabilityError(f"{what}: the critical step drops to {after:.6g} s, below the scene's explicit dt "
                                   f"{self.dt:.6g} s; use Engines.dt <= {after:.6g} s or {remedy}")

    def set_tie_targets(self, ids: np.ndarray, positions: np.ndarray) -> None:
        ids = self._check_ids(ids, "tie_target_position")
        x = np.asarray(positions, float).reshape(len(ids), 3)
        internal = self.inv[ids]
        if np.any(self.tie_k[internal] == 0):
            raise InvalidInput("tie_target_position: some ids have no tie; set tie_stiffness for them first")
        self.tie_target[internal] = x

    def tied_ids(self) -> np.ndarray:
        """Scene ids of the tied spheres, sorted."""
        return np.sort(self.perm[np.flatnonzero(self.tie_k > 0)])

    def tie_forces(self) -> np.ndarray:
        """(n, 3) spring force on every sphere now, k (target - x) (zero when untied), scene order."""
        f = self.tie_k[:, None] * (self.tie_target - self.pos)
        return f[self.inv]

    def tie_energy(self) -> float:
        return float(0.5 * np.sum(self.tie_k[:, None] * (self.tie_target - self.pos) ** 2))

    def tie_stiffness_per_axis(self) -> np.ndarray:
        """(n, 3) the ties' stiffness on each axis (internal order), for the stiffness time step."""
        return np.repeat(self.tie_k[:, None], 3, axis=1)

    def set_bond_weights(self, id1: np.ndarray, id2: np.ndarray, weight: np.ndarray) -> None:
        """Bond (id1, id2) stiffness and strength = its initial value x weight; bonds not given: weight 1."""
        n = len(self.rad)
        a, b = self.inv[self._check_ids(id1, "bond_weight")], self.inv[self._check_ids(id2, "bond_weight")]
        w = np.asarray(weight, float).reshape(-1)
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise InvalidInput("bond_weight: the weights (column 2) must be finite and >= 0")
        key = np.minimum(a, b) * n + np.maximum(a, b)
        cur = self._bond_keys()
        srt = np.argsort(cur)
        loc = np.minimum(np.searchsorted(cur[srt], key), max(len(cur) - 1, 0))
        hit = cur[srt][loc] == key if len(cur) else np.zeros(len(key), bool)
        if not hit.all():
            bad = np.flatnonzero(~hit)[:3]
            pairs = [(int(self.perm[a[q]]), int(self.perm[b[q]])) for q in bad]
            raise InvalidInput(f"bond_weight: {int((~hit).sum())} pairs are not bonded, e.g. {pairs}: weights apply to "
                               f"cohesive bonds (CohFrictMat, bond at start) only; a frictional contact's stiffness is "
                               f"rebuilt from its materials")
        rows = srt[loc]
        o0 = np.argsort(self._bond_keys0)        # bonds only disappear (compacted), never appear
        base = self._bond_base[o0[np.searchsorted(self._bond_keys0[o0], cur)]]
        self.bf[:, BOND_COLUMNS] = base
        self.bf[np.ix_(rows, BOND_COLUMNS)] = base[rows] * w[:, None]
