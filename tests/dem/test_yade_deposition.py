"""1000-sphere gravity deposition on YADE and on the builtin engine: statistics of the settled bed agree.

Scene: bench_deposit.py's (radii 8-12 mm, E 1e7, ks/kn 0.3, 30 deg, damping 0.4, dt = 0.5 P-wave step, a
0.22 m square box), except that the four side walls are frictionless, so that at rest the floor carries the
whole weight (no arching onto the sides): the floor's normal stress is then weight / area exactly.
The cloud is generated once (numpy, checks.make_cloud) and the same positions go to both backends; the bed
settles for 2.25 s of simulated time (fall 0.25 s; the kinetic energy is then ~1e-5 of its peak) and its
statistics are averaged over 5 snapshots in the next 0.25 s (a bed at rest still has intermittent local
rearrangements that move Z by ~2 % for a moment).

Why 2 % is attainable although the two codes do not produce particle-identical packings (round-off
differences grow chaotically during the fall): porosity of the bulk (about 700 spheres' volume) and the mean
coordination number are averages over ~1000 spheres and ~2000 contacts. Their spread between realisations
is measured here with YADE itself on two different clouds (seeds 1 and 2): it is < 1 % for porosity and
< 1.5 % for Z on this machine, so two correct codes land within 2 % of each other, while a wrong contact
law (kN, kT, friction, damping) shifts these numbers by more. The floor stress is set by the weight
(exact at rest); 2 % bounds what is left of the settling motion.
"""
from __future__ import annotations

import pytest

from apps.dem_app.yade_backend import checks
from apps.dem_app.yade_backend.env import yade_missing_reason

MISSING = yade_missing_reason()
pytestmark = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")

SETTLE = "2.5"
TOL = 0.02


@pytest.fixture(scope="module")
def runs():
    """YADE on seeds 1 and 2 (two processes), the builtin engine on seed 1 meanwhile, in this process."""
    procs = {seed: checks.start_in_yade("deposition", "--n", "1000", "--seed", str(seed), "--settle-time", SETTLE)
             for seed in (1, 2)}
    try:
        from apps.dem_app.engine import BuiltinBackend      # our own module: an import error fails the tests
        builtin = checks.run_deposition(BuiltinBackend, 1000, 1, float(SETTLE))
        yade = {seed: checks.collect(p, timeout=400) for seed, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()
    return {"yade": yade, "builtin": builtin}


def rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def test_yade_deposition_floor_carries_the_weight(runs):
    for seed, r in runs["yade"].items():
        assert rel(r["floor_pressure"], r["weight_pressure"]) < TOL, (seed, r)
        assert rel(r["reaction_pressure"], r["floor_pressure"]) < 1e-9    # wall side == spheres' side
        assert r["steps"] > 38000


def test_yade_deposition_realisation_spread_is_below_2_percent(runs):
    a, b = runs["yade"][1], runs["yade"][2]
    assert 0.40 < a["porosity"] < 0.50 and 3.5 < a["Z"] < 4.8, a       # a poured frictional bed
    assert rel(a["porosity"], b["porosity"]) < TOL
    assert rel(a["Z"], b["Z"]) < TOL


def test_yade_deposition_same_as_builtin(runs):
    b = runs["builtin"]
    y = runs["yade"][1]
    assert rel(b["floor_pressure"], b["weight_pressure"]) < TOL, b
    assert rel(b["porosity"], y["porosity"]) < TOL, (b, y)
    assert rel(b["Z"], y["Z"]) < TOL, (b, y)
    assert rel(b["contacts_per_particle"], y["contacts_per_particle"]) < TOL, (b, y)
    assert rel(b["floor_pressure"], y["floor_pressure"]) < TOL, (b, y)
