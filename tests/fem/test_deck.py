"""OOFEM decks: the three shared decks pass their checks; lexing rules; refusals with line numbers."""
from __future__ import annotations

import os

import meshio
import numpy as np
import pytest

from apps.fem_app import cli
from apps.fem_app.checks import check_deck, parse_checks, summary
from apps.fem_app.oofem_deck import parse_deck
from mupif_lite import InvalidInput

DECKS = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "oofem")  # shared/ beside the checkout
if not os.path.isdir(DECKS):
    DECKS = "/work/shared/oofem"
PATCH300 = os.path.join(DECKS, "patch300_2013.in")
PATCH301 = os.path.join(DECKS, "patch301_2013.in")
DEADWEIGHT = os.path.join(DECKS, "deadweight02.in")
pytestmark = pytest.mark.skipif(not os.path.exists(PATCH300), reason="shared OOFEM decks not found")


def read(path):
    with open(path) as fh:
        return fh.read()


@pytest.mark.parametrize("deck,n_pass,n_skip", [(PATCH300, 48, 0), (PATCH301, 48, 0), (DEADWEIGHT, 8, 1)])
def test_shared_decks_pass_all_their_checks(deck, n_pass, n_skip):
    results, _ = check_deck(deck)
    assert summary(results) == f"{n_pass} passed, 0 failed" + (f", {n_skip} skipped" if n_skip else "")


def test_check_command_output_and_exit_status(capsys, tmp_path):
    assert cli.main(["check", PATCH300, PATCH301, DEADWEIGHT]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == "104 passed, 0 failed, 1 skipped"
    assert sum(line.startswith("PASS ") for line in out) == 104
    assert any(line.startswith("SKIP ") and "tStep 5" in line for line in out)
    # a wrong expected value fails, and the status says so
    bad = tmp_path / "bad.in"
    bad.write_text(read(PATCH300).replace("number 4 dof 3 unknown d value -0.333333333",
                                          "number 4 dof 3 unknown d value -0.3334"))
    assert cli.main(["check", str(bad)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == "47 passed, 1 failed"
    assert any(line.startswith("FAIL ") and "number 4 dof 3" in line for line in out)


def test_tolerance_rules_of_the_two_checkers():
    text = read(DEADWEIGHT)
    checks = parse_checks(text, "errorcheck")
    assert {c.tolerance for c in checks} == {1e-3}
    no_header = text.replace("#%BEGIN_CHECK% tolerance 1.e-3", "#%BEGIN_CHECK%")
    assert {c.tolerance for c in parse_checks(no_header, "errorcheck")} == {1e-6}
    assert {c.tolerance for c in parse_checks(no_header, "extractor")} == {1e-4}
    line = no_header.replace("unknown d value -4.00000000e-01\n", "unknown d value -4.00000000e-01 tolerance 0.5\n", 1)
    assert sorted({c.tolerance for c in parse_checks(line, "errorcheck")}) == [1e-6, 0.5]


def test_case_continuation_and_comments():
    text = read(PATCH300)
    text = text.replace("IsoLE 1 d 0.0 E 15.0 n 0.25 tAlpha 0.000012", "isole 1 D 0.0 \\\n  e 15.0 N 0.25 TALPHA 0.000012")
    text = text.replace("LinearStatic nsteps 1", "# a comment line\nLINEARSTATIC NSteps 1")
    deck = parse_deck(text, "case.in")
    m = deck.problem.materials[1]
    assert (m.young, m.poisson, m.density) == (15.0, 0.25, 0.0)
    assert deck.problem.analysis.kind == "linear_static"


def test_2013_and_current_syntax_give_the_same_problem():
    a, b = parse_deck(read(PATCH300)).problem, parse_deck(read(PATCH301)).problem
    from apps.fem_app.model import FemModel
    ma, mb = FemModel(a), FemModel(b)
    assert np.array_equal(ma.fixed_dofs, mb.fixed_dofs)
    # 3 nodal loads of -1.5 and a -1 traction on the 4.5 m^2 top face: the same resultant
    assert np.isclose(ma.load(1.0).sum(), mb.load(1.0).sum()) and np.isclose(ma.load(1.0).sum(), -4.5)


@pytest.mark.parametrize("old,new,message", [
    ("LTRSpace  2 nodes 4 4 5 2 3", "QSpace  2 nodes 4 4 5 2 3", r"patch\.in:14: record 'qspace': not supported as element"),
    ("node 3 coords 3 0. 3. 0. bc 3 1 1 1", "node 3 coords 3 0. 3. bc 3 1 1 1", r"patch\.in:9: record 'node'.*coords"),
    ("node 2 coords 3 3. 0. 0. bc 3 1 1 1", "node 2 coords 3 3. 0. 0. bc 2 1 1", r":8: record 'node': bc size mismatch"),
    ("LinearStatic nsteps 1", "EigenValueDynamic nsteps 1", r":3: record 'eigenvaluedynamic': not supported as analysis"),
    ("IsoLE 1 d 0.0 E 15.0", "IsoLE 1 d 0.0 Ee 15.0", r":17: record 'isole': attribute 'e' \(a real number\) is required"),
    ("NodalLoad 2 loadTimeFunction 1", "NodalLoad 2 loadTimeFunction 7", r":19: record 'nodalload': loadtimefunction 7"),
    ("node 6 coords 3 0. 3. 6. bc 3 1 1 0 load 1 2", "node 6 coords 3 0. 3. 6. bc 3 1 1 0 load 1 1",
     r":12: record 'node': load 1 does not refer to a nodalload"),
])
def test_refusals_name_the_line_and_record(old, new, message):
    text = read(PATCH300)
    assert old in text
    with pytest.raises(InvalidInput, match=message):
        parse_deck(text.replace(old, new), "patch.in")


SEED_CONTACT = """test_contact.oofem.out
contact coupling test - cantilever impact (seed paper code 4, reduced mesh)
DEIDynamic nsteps 30 nmodules 1 dumpcoef 0 deltaT 1e-4
vtk 1 tstep_step 10 domain_all vars 2 1 4 primvars 1 1
domain 3d
OutputManager tstep_all dofman_all element_all
ndofman 12 nelem 2 ncrosssect 1 nmat 1 nbc 2 nic 0 nltf 1
node 1 coords 3 0.0 0.0 0.0 bc 3 1 1 1
node 2 coords 3 0.0 1.0 0.0 bc 3 1 1 1
node 3 coords 3 0.0 1.0 1.0 bc 3 1 1 1
node 4 coords 3 0.0 0.0 1.0 bc 3 1 1 1
node 5 coords 3 1.0 0.0 0.0
node 6 coords 3 1.0 1.0 0.0
node 7 coords 3 1.0 1.0 1.0
node 8 coords 3 1.0 0.0 1.0
node 9 coords 3 2.0 0.0 0.0
node 10 coords 3 2.0 1.0 0.0
node 11 coords 3 2.0 1.0 1.0
node 12 coords 3 2.0 0.0 1.0
lspace 1 nodes 8 4 3 7 8 1 2 6 5 crosssect 1 mat 1 bodyloads 1 2
lspace 2 nodes 8 8 7 11 12 5 6 10 9 crosssect 1 mat 1 bodyloads 1 2
SimpleCS 1 thick 1.0 width 1
IsoLE 1 d 1000. E 1e8 n 0.2 talpha 0.0
BoundaryCondition 1 loadTimeFunction 1 prescribedvalue 0.0
deadweight 2 loadTimeFunction 1 components 3 0 0 10
ConstantFunction 1 f(t) 1.
"""


def test_seed_contact_deck_runs_explicitly_and_writes_vtu(tmp_path):
    deck = parse_deck(SEED_CONTACT)
    pb = deck.problem
    assert pb.analysis.kind == "explicit" and pb.analysis.dt == 1e-4 and pb.output_every == 10
    assert any("unread token(s) 1" in w for w in pb.warnings)  # the seed's "vtk 1": an unread token, as in OOFEM
    path = tmp_path / "contact.in"
    path.write_text(SEED_CONTACT)
    assert cli.main(["run", str(path), "--out", str(tmp_path / "vtk")]) == 0
    pvd = (tmp_path / "vtk" / "fem.pvd").read_text()
    assert pvd.count("<DataSet") == 3 and 'timestep="0.003' in pvd
    m = meshio.read(tmp_path / "vtk" / "fem_00030.vtu")
    w = m.point_data["displacement"][:, 2]
    # dead weight +z with the x=0 face clamped: the free end moves +z, fixed nodes stay
    assert np.all(w[4:] > 0) and np.all(w[:4] == 0)
    assert m.cells_dict["hexahedron"].shape == (2, 8)


def test_unstable_deck_step_is_refused(tmp_path):
    path = tmp_path / "fast.in"
    path.write_text(SEED_CONTACT.replace("deltaT 1e-4", "deltaT 1e-2"))
    assert cli.main(["run", str(path), "--out", str(tmp_path / "o")]) == 1


def test_zero_density_dead_weight_warns():
    text = SEED_CONTACT.replace("DEIDynamic nsteps 30 nmodules 1 dumpcoef 0 deltaT 1e-4", "LinearStatic nsteps 1 nmodules 1")
    pb = parse_deck(text.replace("IsoLE 1 d 1000.", "IsoLE 1 d 0.")).problem
    assert any("density d = 0" in w and "no load" in w for w in pb.warnings)


SEED_MULTI = """test_multi.oofem.out
multiscale coupling test (seed paper code 3 records; two bricks side by side, uniaxial compression)
NonLinearStatic nsteps 2 nmodules 1
vtk 1 tstep_step 1 domain_all vars 2 1 4 primvars 1 1
domain 3d
OutputManager tstep_all dofman_all element_all
ndofman 12 nelem 2 ncrosssect 1 nmat 2 nbc 2 nic 0 nltf 2
node 1 coords 3 0.0 0.0 1.0 bc 3 0 0 2
node 2 coords 3 0.0 1.0 1.0 bc 3 0 0 2
node 3 coords 3 1.0 1.0 1.0 bc 3 0 0 2
node 4 coords 3 1.0 0.0 1.0 bc 3 0 0 2
node 5 coords 3 0.0 0.0 0.0 bc 3 1 1 1
node 6 coords 3 0.0 1.0 0.0 bc 3 1 0 1
node 7 coords 3 1.0 1.0 0.0 bc 3 0 0 1
node 8 coords 3 1.0 0.0 0.0 bc 3 0 0 1
node 9 coords 3 2.0 1.0 1.0 bc 3 0 0 2
node 10 coords 3 2.0 0.0 1.0 bc 3 0 0 2
node 11 coords 3 2.0 1.0 0.0 bc 3 0 0 1
node 12 coords 3 2.0 0.0 0.0 bc 3 0 0 1
lspace 1 nodes 8 1 2 3 4 5 6 7 8 crosssect 1 mat 1
lspace 2 nodes 8 4 3 9 10 8 7 11 12 crosssect 1 mat 2
SimpleCS 1 thick 1.0 width 1.0
MultiScaleSMMat 1 d 0. E 40e6 n 0.2 talpha 0.0
MultiScaleSMMat 2 d 0. E 80e6 n 0.2 talpha 0.0
BoundaryCondition 1 loadTimeFunction 2 prescribedvalue 0.0
BoundaryCondition 2 loadTimeFunction 1 prescribedvalue -1e-2
PiecewiseLinFunction 1 npoints 2 t 2 0 50 f(t) 2 0. 1.
ConstantFunction 2 f(t) 1.
#%BEGIN_CHECK%
#NODE tStep 0. number 9 dof 3 unknown d value -2.0e-4
#ELEMENT tStep 0. number 1 gp 8 keyword "stresses" component 3 value -8.0e3
#ELEMENT tStep 1. number 2 gp 1 keyword "stresses" component 3 value -3.2e4
#ELEMENT tStep 1. number 2 gp 3 keyword "strains" component 1 value 8.0e-5
#ELEMENT tStep 1. number 2 gp 3 keyword "stresses" component 1 value 0.0
#NODE tStep 2. number 9 dof 3 unknown d value -6.0e-4
#%END_CHECK%
"""


def test_seed_multiscale_records_and_the_2013_nonlinear_step_times(tmp_path):
    deck = parse_deck(SEED_MULTI)
    pb = deck.problem
    assert pb.analysis.kind == "nonlinear_static" and deck.checker == "extractor"
    assert {m.kind for m in pb.materials.values()} == {"external"}
    assert any("controlmode 0" in w for w in pb.warnings)
    path = tmp_path / "multi.in"
    path.write_text(SEED_MULTI)
    results, app = check_deck(str(path))
    # NonLinearStatic prints step n at (n-1) deltaT: "tStep 0." is step 1 (w = -1e-2 * 1/50), "tStep 1." step 2;
    # uniaxial stress in each brick: sigma_z = E eps_z, eps_x = -nu eps_z. "tStep 2." is never computed.
    assert summary(results) == "5 passed, 0 failed, 1 skipped", [r.line("multi") for r in results]


def test_multiscale_deck_driven_by_external_stresses():
    from mupif_lite import Field, TimeStep
    from apps.fem_app.app import FemApp
    app = FemApp()
    app.initialize(deck=SEED_MULTI)
    d = app.model.elastic_gauss_tangent * 0.5  # the "RVE" answers half the deck's stiffness
    ts = TimeStep(1, 1.0, 1.0)
    for _ in range(3):
        eps = app.getField("strain", 1.0).values
        app.setField(Field("stress", np.einsum("gij,gj->gi", d, eps), "gauss"))
        app.setField(Field("tangent", d, "gauss"))
        app.solveStep(ts)
    sz = app.getField("stress", 1.0).values[:, 2]
    # stresses are what the outside law returns at the converged strain: half of E eps_z per brick
    assert np.allclose(sz[:8], -4.0e3, rtol=1e-9) and np.allclose(sz[8:], -8.0e3, rtol=1e-9)


def test_include_quotes_and_unread_tokens(tmp_path):
    text = read(PATCH300)
    nodes = "\n".join(line for line in text.splitlines() if line.startswith("node "))
    (tmp_path / "Nodes.In").write_text(nodes + "\n")
    main = text.replace(nodes, '@include "Nodes.In"')  # the quoted file name keeps its case
    main = main.replace("SimpleCS 1", "SimpleCS 1 thick 1.0 colour 7")
    path = tmp_path / "main.in"
    path.write_text(main)
    results, app = check_deck(str(path))
    assert summary(results) == "48 passed, 0 failed"
    assert any("'simplecs': unread token(s) colour 7" in w for w in app.problem.warnings)


def test_piecewise_function_datafile_is_refused():
    text = read(PATCH300).replace("ConstantFunction 1 f(t) 1.0", 'PiecewiseLinFunction 1 datafile "f.dat"')
    with pytest.raises(InvalidInput, match=r":20: record 'piecewiselinfunction': 'datafile' is not supported"):
        parse_deck(text, "p.in")


def test_piecewise_function_before_its_first_point_returns_the_time_value():
    text = read(PATCH300).replace("ConstantFunction 1 f(t) 1.0", "PiecewiseLinFunction 1 t 2 2. 4. f(t) 2 1. 3.")
    pb = parse_deck(text).problem
    # OOFEM's quirk (OOFEM_FORMAT.md): before the first point the *time* value comes back, with a warning
    assert pb.function_value(1, 1.0) == 2.0 and pb.function_value(1, 3.0) == 2.0 and pb.function_value(1, 9.0) == 3.0
    assert any("before its first point" in w for w in pb.warnings)


def test_deadweight02_reactions_carry_the_weight_on_its_computed_step():
    """The deck's only reaction check names tStep 5, which its one step never reaches (skipped above). On
    step 1: the supports carry the weight d V g = 2 x 8 x 10 = 160 (the deck's Set 3 = nodes 5-8, its z
    supports, in OOFEM's counted-array syntax); the x / y supports (nodes 5, 8) only remove rigid motions,
    so their reactions vanish and the problem is symmetric about x = 1 and y = 1: 40 on each base node."""
    results, app = check_deck(DEADWEIGHT)
    assert app.time == 1.0 and [r.status for r in results].count("pass") == 8
    r = app.getField("reaction_force", app.time).values
    weight = 2.0 * 8.0 * 10.0
    base = [app.problem.node_index(n, "test") for n in (5, 6, 7, 8)]
    assert r[:, 2].sum() == pytest.approx(weight, rel=2e-15)        # measured 0 (round-off only)
    assert r[base, 2] == pytest.approx(np.full(4, weight / 4), rel=2e-15)   # measured 2.2e-16 (9x)
    assert np.abs(r[:, :2]).max() < 1e-16 * weight                  # measured 1.4e-17 of the weight (7x)
    others = np.setdiff1d(np.arange(len(r)), base)
    assert not r[others].any()                                      # top nodes are free
