"""The known answer of the wave-zone bar (:mod:`.wave_zone`): the reflection of a matched discrete bar at an
overlap zone, solved in the frequency domain, independently of the time-stepping apps.

Both models of the matched bar are the same discrete chain (FEM: lumped hex8, nu = 0, lateral DOFs fixed, one
element across, h = d: station mass m, element stiffness kN; DEM: spheres m, bonds kN). Central differences
with step dt turn a harmonic e^{-i w t} into -Omega^2 with Omega = (2 / dt) sin(w dt / 2), and the chain's waves
are u_j = e^{i q j} with sin(q / 2) = Omega / (2 sqrt(kN / m)). The reflection r(w) of a zone is the solution of
its equations of motion between a left lead (FEM, incident + reflected wave) and a right lead (DEM, transmitted):

- master/slave: the zone is FEM; the slaves carry no mass, so the junction lacks the slave's half cell beyond
  the FEM's last node: a point-mass defect eps = -1/2 of a uniform chain, |r| = |eps| s / sqrt(1 - s^2 + eps^2 s^2),
  s = sin(q / 2), whatever the zone's width.
- Arlequin (penalty tie): FEM stations and DEM particles of the zone, each with its weighted mass and
  stiffness, tied by kappa_i: a (2 W + 4) linear system per frequency (:func:`arlequin_reflection`).

Interface 2 (DEM -> zone -> FEM) is interface 1's mirror image with the two models' roles swapped; matched, the
two chains are the same chain and the weights swap with the mirror, so its r(w) is the same function.

The expected reflected energy of a measured incident pulse is sum |r|^2 |V|^2 / sum |V|^2 over its spectrum
(Parseval; the measured reflected energy at the probe is compared with it).
"""
from __future__ import annotations

import numpy as np


def lattice_sine(omega: np.ndarray, dt: float, omega_max: float) -> np.ndarray:
    """s = sin(q / 2) of the discrete-time chain (omega_max = 2 sqrt(kN / m)); NaN above the cutoff."""
    big_omega = 2.0 / dt * np.sin(np.asarray(omega, float) * dt / 2)
    s = big_omega / omega_max
    return np.where(np.abs(s) < 1, s, np.nan)


def mass_defect_reflection(s: np.ndarray, eps: float) -> np.ndarray:
    """|r| of a chain whose one site has mass m (1 + eps)."""
    s = np.asarray(s, float)
    return np.abs(eps) * np.abs(s) / np.sqrt(1 - s ** 2 + eps ** 2 * s ** 2)


def zone_weights(width: int) -> dict[str, np.ndarray]:
    """Arlequin weights of a zone of ``width`` spacings, stations 0..W (alpha_DEM = j / W): FEM element
    weights (alpha_FEM at the centres), bond weights (alpha_DEM at the midpoints), lumped mass weights of the FEM
    stations (half of each adjacent element) and of the particles (alpha_DEM averaged over its two half
    cells), all with the leads' weight 1 (FEM left of station 0, DEM right of station W) included."""
    w = int(width)
    mid = (np.arange(w) + 0.5) / w
    fem_el, bond = 1.0 - mid, mid
    fem_mass = 0.5 * (np.r_[1.0, fem_el] + np.r_[fem_el, 0.0])
    dem_mass = 0.5 * (np.r_[0.0, bond] + np.r_[bond, 1.0])
    return {"fem_element": fem_el, "bond": bond, "fem_mass": fem_mass, "dem_mass": dem_mass}


def tie_factors(dem_mass: np.ndarray) -> np.ndarray:
    """kappa_i / (penalty kN) = 2 min(w_DEM, w_FEM) of each zone particle (its coincident FEM station's lumped
    weight is 1 - w_DEM)."""
    return 2.0 * np.minimum(dem_mass, 1.0 - dem_mass)


def arlequin_reflection(s: np.ndarray, width: int, penalty: float) -> np.ndarray:
    """|r| of the Arlequin zone (``width`` >= 1 spacings, tie kappa_i = penalty kN tie_factors) for lattice sines
    ``s``; units m = kN = 1 (Omega^2 = 4 s^2)."""
    w = int(width)
    wt = zone_weights(w)
    kap = penalty * tie_factors(wt["dem_mass"])
    out = np.full(np.shape(s), np.nan)
    n = w + 1
    for idx, si in np.ndenumerate(np.asarray(s, float)):
        if not np.isfinite(si):
            continue
        if si == 0:
            out[idx] = 0.0
            continue
        om2 = 4.0 * si ** 2
        q = 2.0 * np.arcsin(si)
        e = np.exp(1j * q)
        # unknowns: u_F[0..W], u_D[0..W], r, t
        a = np.zeros((2 * n + 2, 2 * n + 2), complex)
        rhs = np.zeros(2 * n + 2, complex)
        F, D, R, T = 0, n, 2 * n, 2 * n + 1
        for j in range(n):                      # FEM station j: -om2 M u = -(K u) - kappa (u_F - u_D)
            row = F + j
            a[row, F + j] += -om2 * wt["fem_mass"][j] + kap[j]
            a[row, D + j] -= kap[j]
            if j == 0:                          # the lead's element (weight 1) to station -1 = e^{-iq} + r e^{iq}
                a[row, F + j] += 1.0
                a[row, R] -= e
                rhs[row] += 1.0 / e
            if j > 0:
                k = wt["fem_element"][j - 1]
                a[row, F + j] += k
                a[row, F + j - 1] -= k
            if j < w:
                k = wt["fem_element"][j]
                a[row, F + j] += k
                a[row, F + j + 1] -= k
        for j in range(n):                      # DEM particle j
            row = D + j
            a[row, D + j] += -om2 * wt["dem_mass"][j] + kap[j]
            a[row, F + j] -= kap[j]
            if j > 0:
                k = wt["bond"][j - 1]
                a[row, D + j] += k
                a[row, D + j - 1] -= k
            if j < w:
                k = wt["bond"][j]
                a[row, D + j] += k
                a[row, D + j + 1] -= k
            if j == w:                          # the lead's bond to particle W + 1 = t e^{iq}
                a[row, D + j] += 1.0
                a[row, T] -= e
        a[R + 0, F + 0], a[R + 0, R] = 1.0, -1.0        # u_F[0] = 1 + r (the left lead's wave at station 0)
        rhs[R + 0] = 1.0
        a[T, D + w], a[T, T] = 1.0, -1.0                # u_D[W] = t
        out[idx] = abs(np.linalg.solve(a, rhs)[R])
    return out


def expected_energy_ratio(incident: np.ndarray, dt: float, omega_max: float, reflection) -> float:
    """sum |r(w)|^2 |V(w)|^2 / sum |V(w)|^2 of a sampled incident velocity pulse; ``reflection(s)`` gives |r|
    at lattice sines s."""
    v = np.asarray(incident, float)
    spec = np.fft.rfft(v, n=4 * len(v))
    omega = 2 * np.pi * np.fft.rfftfreq(4 * len(v), dt)
    power = np.abs(spec) ** 2
    s = lattice_sine(omega, dt, omega_max)
    keep = np.isfinite(s) & (power > 1e-14 * power.max())
    r = np.zeros_like(power)
    r[keep] = reflection(s[keep])
    return float(np.sum(r ** 2 * power) / np.sum(power))
