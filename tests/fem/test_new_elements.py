"""QSpace (hex20), QTRSpace (tet10) and LSpaceBB (B-bar hex8) decks; output-only modules; near incompressibility.

The decks in tests/fem/decks are written by tests/fem/decks/make_decks.py (their tolerances are explained
there): patch tests on distorted boxes exact to 1e-10 relative, cantilevers against the converged 0.040040.
"""
from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from apps.fem_app import cli
from apps.fem_app.app import FemApp
from apps.fem_app.meshes import box_mesh
from apps.fem_app.oofem_deck import parse_deck
from mupif_lite import Field, InvalidInput, TimeStep

DECKS = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "decks", "*.in")))


def _shared(name: str) -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    for root in (os.path.join(here, "..", "..", "..", "shared"), "/work/shared"):
        path = os.path.join(root, "oofem", name)
        if os.path.exists(path):
            return path
    pytest.skip("shared/oofem is not beside the repository")


def test_element_decks_pass_their_checks(capsys):
    assert len(DECKS) == 6
    assert cli.main(["check", *DECKS]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1] == "201 passed, 0 failed"
    assert "notice: " in out and "record 'hom': output module not written" in out


@pytest.mark.parametrize("module", ["hom tstep_all", "vtkxmlxfem tstep_all domain_all", "vtkhdf5 tstep_all",
                                    "matlab tstep_all mesh data", "gpexportmodule vars 1 1 tstep_all"])
def test_output_only_modules_are_accepted_with_one_notice(module):
    text = open(_shared("patch300_2013.in")).read().replace("LinearStatic nsteps 1", "LinearStatic nsteps 1 nmodules 1", 1)
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.lower().startswith("linearstatic")) + 1
    deck = parse_deck("\n".join(lines[:at] + [module] + lines[at:]), "p.in")
    assert len(deck.problem.notices) == 1 and "does not change the solution" in deck.problem.notices[0]
    assert f"p.in:{at + 1}: record '{module.split()[0]}'" in deck.problem.notices[0]
    assert not [w for w in deck.problem.warnings if "unread" in w]


@pytest.mark.parametrize("old,new,message", [
    ("LinearStatic nsteps 1", "LinearStatic nsteps 1 nmodules 1\nfancyexport tstep_all",
     r"p\.in:4: record 'fancyexport': not supported as export module; supported: vtk, vtkxml, errorcheck, .*hom"),
    ("LinearStatic nsteps 1", "LinearStatic nsteps 1 nmsteps 2", r"p\.in:3: record 'linearstatic': metasteps"),
    ("LTRSpace  2 nodes 4 4 5 2 3", "LTRSpace  2 nodes 4 4 5 2 3 nip 5", r"nip 5 is not supported for ltrspace; only 1"),
])
def test_records_that_change_the_solution_are_refused(old, new, message):
    text = open(_shared("patch300_2013.in")).read()
    assert old in text
    with pytest.raises(InvalidInput, match=message):
        parse_deck(text.replace(old, new, 1), "p.in")


# ---- near incompressibility: pure bending of a 4 x 1 x 1 prism, nu = 0.4999 ---------------------------
L, KAPPA, NU = 4.0, 1e-3, 0.4999


def saint_venant_bending(p: np.ndarray) -> np.ndarray:
    """The exact pure-bending field (curvature KAPPA about y, axes through the section centre): quadratic."""
    x, y, z = p[:, 0] - L / 2, p[:, 1] - 0.5, p[:, 2] - 0.5
    return np.stack([-KAPPA * x * z, NU * KAPPA * y * z, 0.5 * KAPPA * (x * x + NU * (z * z - y * y))], axis=1)


def bending_energy(element: str, n: int, bbar: bool = False) -> float:
    """Strain energy with the exact end displacements prescribed (the lateral faces are traction-free)."""
    pts, conn = box_mesh(element, (L, 1.0, 1.0), (4 * n, n, n))
    app = FemApp()
    app.initialize(problem={"mesh": {"points": pts, "cells": [(element, conn)]}, "bbar": bbar,
                            "materials": {"m": {"young": 1.0, "poisson": NU}}})
    ends = np.flatnonzero((np.abs(pts[:, 0]) < 1e-9) | (np.abs(pts[:, 0] - L) < 1e-9))
    app.setField(Field("prescribed_displacement", saint_venant_bending(pts[ends]), indices=ends))
    app.solveStep(TimeStep(1, 1.0, 1.0))
    return app.getProperty("strain_energy", 1.0).value


def test_bbar_brick_does_not_lock_at_nu_04999():
    exact = 0.5 * (1.0 / 12.0) * KAPPA ** 2 * L          # E I kappa^2 L / 2, E = 1
    quadratic = {el: bending_energy(el, 1) for el in ("tetra10", "hexahedron27", "hexahedron20")}
    for el, energy in quadratic.items():                  # the field is quadratic: these elements are exact
        assert abs(energy / exact - 1) < 1e-9, el         # measured 1e-11 .. 3e-11 (conditioning at nu = 0.4999)
    reference = quadratic["hexahedron27"]
    bbar = bending_energy("hexahedron", 8, bbar=True)
    hex8 = bending_energy("hexahedron", 8)
    assert abs(bbar / reference - 1) < 0.01               # measured +0.29 % (32x8x8); +1.0 % at 16x4x4
    assert hex8 / reference - 1 > 0.3                     # locked: measured +47 % stiffer on the same mesh
