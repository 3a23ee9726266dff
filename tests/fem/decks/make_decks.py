"""Writes the element decks beside this file: OOFEM text input (current syntax, errorcheck module) with
check blocks holding values known without this code.

- ``<element>_patch.in``: a box whose interior nodes are moved at random (curved edges for the quadratic
  elements), loaded on its six faces by the tractions sigma0 . n of one constant stress sigma0 (shear
  included) and held by three point supports (3-2-1). The exact solution is the constant stress sigma0 and
  the linear displacement (eps0 + W) x, W the rotation that the supports impose; every element here
  contains it, so the checks (displacements of interior nodes, stress and strain at Gauss points) hold to
  round-off: each line's tolerance is 1e-10 times the largest value of its quantity (measured: <= 1e-14
  relative at nu = 0.3, 8e-12 for the B-bar brick at nu = 0.4999). QTRSpace keeps straight edges (its
  4-point rule integrates curved tetrahedra inexactly, in OOFEM too); QSpace's edges curve.
- ``<element>_cantilever.in``: the cantilever of shared/anchors/fem.md (10 x 1 x 1, E = 1e5, nu = 0.3, clamped
  at x = 0, unit shear traction on the tip face); the check is the tip-face centre deflection against the
  converged 3D answer 0.040040, with a tolerance a stated factor above this mesh's discretisation error.

Run ``python -m tests.fem.decks.make_decks`` to rewrite them (deterministic: fixed seeds).
"""
from __future__ import annotations

import os

import numpy as np

from apps.fem_app.elements import ELEMENT_TYPES
from apps.fem_app.meshes import box_mesh

HERE = os.path.dirname(os.path.abspath(__file__))
RECORD = {"hexahedron20": "QSpace", "hexahedron-bbar": "LSpaceBB", "tetra10": "QTRSpace"}
SIGMA0 = np.array([2.0, -1.0, 0.5, 0.3, -0.4, 0.6])       # Voigt xx yy zz yz zx xy
# Cantilever tolerances: 3x the tip-centre deflection's measured error vs 0.040040 on these meshes
# (QSpace 20x2x2: -1.53e-4; LSpaceBB 40x4x4: -3.12e-4; QTRSpace 20x2x2: -1.77e-4).
CANTILEVER = {"hexahedron20": ((20, 2, 2), 4.6e-4), "hexahedron-bbar": ((40, 4, 4), 9.4e-4),
              "tetra10": ((20, 2, 2), 5.3e-4)}
REFERENCE_W = 0.040040


def _f(x: float) -> str:
    """A real written with every digit (repr of a Python float)."""
    return repr(float(x))


def _cell(element: str) -> str:
    return "hexahedron" if element == "hexahedron-bbar" else element


def _faces_on(points: np.ndarray, conn: np.ndarray, element: str, axis: int, value: float) -> list[tuple[int, int]]:
    """(element label, OOFEM surface number) of the faces lying in the plane x_axis = value."""
    et = ELEMENT_TYPES[_cell(element)]
    out = []
    for e, c in enumerate(conn):
        for s, face in enumerate(et.faces):
            if np.all(np.abs(points[c[list(face)], axis] - value) < 1e-12):
                out.append((e + 1, s + 1))
    return out


def _write(path: str, head: list[str], nodes: list[str], elements: list[str], tail: list[str], checks: list[str],
           tolerance: float) -> None:
    lines = head + nodes + elements + tail + [f"#%BEGIN_CHECK% tolerance {tolerance:g}"] + checks + ["#%END_CHECK%"]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def _element_lines(element: str, conn: np.ndarray) -> list[str]:
    return [f"{RECORD[element]} {e + 1} nodes {len(c)} " + " ".join(str(n + 1) for n in c) + " crossSect 1"
            for e, c in enumerate(conn)]


def patch_deck(element: str, seed: int = 1) -> str:
    from mupif_lite.voigt import isotropic_stiffness
    size = np.array([1.0, 1.2, 0.8])
    div = (3, 3, 3) if element == "hexahedron-bbar" else (2, 2, 2)
    points, conn = box_mesh(_cell(element), tuple(size), div)
    interior = np.all((points > 1e-9) & (points < size - 1e-9), axis=1)
    points[interior] += np.random.default_rng(seed).uniform(-0.06, 0.06, (interior.sum(), 3))
    if element == "tetra10":  # straight edges: QTRSpace's 4-point rule is exact only for affine tetrahedra
        edges = np.array([(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)])
        points[conn[:, 4:]] = 0.5 * (points[conn[:, edges[:, 0]]] + points[conn[:, edges[:, 1]]])
    young, nu = (1000.0, 0.4999) if element == "hexahedron-bbar" else (100.0, 0.3)
    eps0 = np.linalg.solve(isotropic_stiffness(young, nu), SIGMA0)
    e = np.array([[eps0[0], eps0[5] / 2, eps0[4] / 2], [eps0[5] / 2, eps0[1], eps0[3] / 2],
                  [eps0[4] / 2, eps0[3] / 2, eps0[2]]])
    w = np.zeros((3, 3))                          # supports: u(0) = 0; v = w = 0 at (Lx,0,0); w = 0 at (0,Ly,0)
    w[1, 0], w[2, 0], w[2, 1] = -e[1, 0], -e[2, 0], -e[2, 1]
    w -= w.T
    exact = points @ (e + w).T
    origin = int(np.argmin(np.linalg.norm(points, axis=1)))
    x_end = int(np.argmin(np.linalg.norm(points - [size[0], 0, 0], axis=1)))
    y_end = int(np.argmin(np.linalg.norm(points - [0, size[1], 0], axis=1)))
    assert np.allclose(exact[origin], 0) and np.allclose(exact[x_end, 1:], 0) and np.isclose(exact[y_end, 2], 0)
    bc = {origin: "bc 3 1 1 1", x_end: "bc 3 0 1 1", y_end: "bc 3 0 0 1"}
    nodes = [f"node {i + 1} coords 3 {_f(p[0])} {_f(p[1])} {_f(p[2])}" + (f" {bc[i]}" if i in bc else "")
             for i, p in enumerate(points)]
    stress = np.array([[SIGMA0[0], SIGMA0[5], SIGMA0[4]], [SIGMA0[5], SIGMA0[1], SIGMA0[3]],
                       [SIGMA0[4], SIGMA0[3], SIGMA0[2]]])
    loads, sets = [], []
    for axis in range(3):
        for side, value in ((-1, 0.0), (1, size[axis])):
            normal = np.zeros(3)
            normal[axis] = side
            t = stress @ normal
            sid = len(loads) + 2
            faces = _faces_on(points, conn, element, axis, value)
            loads.append(f"ConstantSurfaceLoad {sid} loadTimeFunction 1 loadType 3 components 3 {_f(t[0])} {_f(t[1])} "
                         f"{_f(t[2])} set {sid}")
            sets.append(f"Set {sid} elementBoundaries {2 * len(faces)} " + " ".join(f"{a} {b}" for a, b in faces))
    ne = len(conn)
    head = [f"{RECORD[element].lower()}_patch.out",
            f"{RECORD[element]} patch test: constant stress (shear included) on a distorted box, 3-2-1 supports",
            "LinearStatic nsteps 1 nmodules 3", "errorcheck", "hom tstep_all", "vtkxml tstep_all domain_all primvars 1 1",
            "domain 3d", "OutputManager tstep_all dofman_all element_all",
            f"ndofman {len(points)} nelem {ne} ncrosssect 1 nmat 1 nbc {1 + len(loads)} nic 0 nltf 1 nset {1 + len(sets)}"]
    tail = ["SimpleCS 1 material 1 set 1", f"IsoLE 1 d 1. E {_f(young)} n {_f(nu)} tAlpha 0.",
            "BoundaryCondition 1 loadTimeFunction 1 prescribedvalue 0.0"] + loads + ["ConstantFunction 1 f(t) 1.0",
            f"Set 1 elementranges {{(1 {ne})}}"] + sets
    # exact to 1e-10 relative: each line's tolerance is 1e-10 times the largest value of its quantity
    tol_u, tol_s, tol_e = (f"{1e-10 * np.abs(v).max():.1e}" for v in (exact, SIGMA0, eps0))
    checks = []
    for i in np.flatnonzero(interior)[:6]:
        for d in range(3):
            checks.append(f"#NODE tStep 1 number {i + 1} dof {d + 1} unknown d value {_f(exact[i, d])} tolerance {tol_u}")
    nq = ELEMENT_TYPES[_cell(element)].n_gauss
    for el in (1, ne):
        for gp in (1, nq):
            for c in range(6):
                checks.append(f"#ELEMENT tStep 1 number {el} gp {gp} keyword 1 component {c + 1} value {_f(SIGMA0[c])} "
                              f"tolerance {tol_s}")
                checks.append(f"#ELEMENT tStep 1 number {el} gp {gp} keyword 4 component {c + 1} value {_f(eps0[c])} "
                              f"tolerance {tol_e}")
    path = os.path.join(HERE, f"{RECORD[element].lower()}_patch.in")
    _write(path, head, nodes, _element_lines(element, conn), tail, checks, 1e-12)
    return path


def cantilever_deck(element: str) -> str:
    div, tol = CANTILEVER[element]
    points, conn = box_mesh(_cell(element), (10.0, 1.0, 1.0), div)
    clamp = np.abs(points[:, 0]) < 1e-12
    nodes = [f"node {i + 1} coords 3 {_f(p[0])} {_f(p[1])} {_f(p[2])}" + (" bc 3 1 1 1" if clamp[i] else "")
             for i, p in enumerate(points)]
    faces = _faces_on(points, conn, element, 0, 10.0)
    tip = int(np.argmin(np.linalg.norm(points - [10.0, 0.5, 0.5], axis=1)))
    assert np.allclose(points[tip], [10.0, 0.5, 0.5])
    ne = len(conn)
    head = [f"{RECORD[element].lower()}_cantilever.out",
            f"{RECORD[element]} cantilever 10x1x1 (shared/anchors/fem.md): tip-centre deflection vs the converged 0.040040",
            "LinearStatic nsteps 1 nmodules 2", "errorcheck", "matlab tstep_all",
            "domain 3d", "OutputManager tstep_all dofman_all element_all",
            f"ndofman {len(points)} nelem {ne} ncrosssect 1 nmat 1 nbc 2 nic 0 nltf 1 nset 2"]
    tail = ["SimpleCS 1 material 1 set 1", "IsoLE 1 d 0. E 1.0e5 n 0.3 tAlpha 0.",
            "BoundaryCondition 1 loadTimeFunction 1 prescribedvalue 0.0",
            "ConstantSurfaceLoad 2 loadTimeFunction 1 loadType 3 components 3 0. 0. 1.0 set 2",
            "ConstantFunction 1 f(t) 1.0", f"Set 1 elementranges {{(1 {ne})}}",
            f"Set 2 elementBoundaries {2 * len(faces)} " + " ".join(f"{a} {b}" for a, b in faces)]
    checks = [f"## tolerance: about 3x this mesh's measured error of the tip-centre deflection",
              f"#NODE tStep 1 number {tip + 1} dof 3 unknown d value {REFERENCE_W}"]
    path = os.path.join(HERE, f"{RECORD[element].lower()}_cantilever.in")
    _write(path, head, nodes, _element_lines(element, conn), tail, checks, tol)
    return path


def main() -> None:
    for element in RECORD:
        print(patch_deck(element))
        print(cantilever_deck(element))


if __name__ == "__main__":
    main()
