"""The #%BEGIN_CHECK% block of OOFEM decks, evaluated as OOFEM's own checkers read it.

- Decks with the ``errorcheck`` module (current OOFEM): ``tStep`` is the step number, the tolerance is
  absolute, 1e-6 unless the header gives one; a ``tolerance`` on a line overrides it.
- Decks without it (2013, checked by the old extractor script): ``tStep`` is the step's output time
  (NonLinearStatic prints (n-1) deltaT), keywords are "strains" / "stresses", the default tolerance 1e-4.
- A check naming a step the deck never computes is skipped (OOFEM never evaluates it).
"""
from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from typing import Any

from mupif_lite.errors import InvalidInput
from mupif_lite.timestep import TimeStep

DEFAULT_TOLERANCE = {"errorcheck": 1e-6, "extractor": 1e-4}
ELEMENT_KEYWORDS = {"1": "stress", "4": "strain", "stresses": "stress", "strains": "strain",
                    "stress": "stress", "strain": "strain"}


@dataclass
class Check:
    kind: str                  # NODE, REACTION, ELEMENT
    attrs: dict[str, str]
    line: int
    text: str
    tolerance: float

    def attr(self, name: str) -> str:
        try:
            return self.attrs[name.lower()]
        except KeyError:
            raise InvalidInput(f"check line {self.line}: '{self.text}' lacks '{name}'") from None


@dataclass
class CheckResult:
    check: Check
    status: str                # "pass", "fail", "skip"
    value: float | None = None
    message: str = ""

    def line(self, source: str) -> str:
        c = self.check
        head = f"{self.status.upper():4s} {source}:{c.line}  {c.text.lstrip('#')}"
        if self.status == "skip" or self.value is None:
            return f"{head}  -- {self.message}"
        return f"{head}  got {self.value:.9g}  {self.message}"


def parse_checks(text: str, checker: str) -> list[Check]:
    lines = text.splitlines()
    inside, checks, tol = False, [], DEFAULT_TOLERANCE[checker]
    for no, raw in enumerate(lines, start=1):
        s = raw.strip()
        if s.upper().startswith("#%BEGIN_CHECK%"):
            inside = True
            m = re.search(r"tolerance\s+(\S+)", s, re.IGNORECASE)
            if m:
                tol = float(m.group(1))
            continue
        if s.upper().startswith("#%END_CHECK%"):
            inside = False
            continue
        if not inside or not s.startswith("#") or s.startswith("##"):
            continue
        try:
            toks = shlex.split(s[1:])
        except ValueError:
            toks = s[1:].split()
        if not toks:
            continue
        kind = toks[0].upper()
        attrs = {k.lower(): v for k, v in zip(toks[1::2], toks[2::2])}
        line_tol = float(attrs["tolerance"]) if "tolerance" in attrs else tol
        checks.append(Check(kind, attrs, no, s, line_tol))
    return checks


def step_of(check: Check, checker: str, analysis) -> int | None:
    """The step number a check refers to, or None when it is not an integer step / output time."""
    ts = float(check.attr("tStep"))
    if checker == "errorcheck":
        return int(ts) if ts.is_integer() else None
    for n in range(0, analysis.nsteps + 1):
        if abs(analysis.output_time(n) - ts) <= 1e-9 * max(1.0, abs(ts)):
            return n
    return None


def evaluate(check: Check, app: Any) -> CheckResult:
    """Compare one check with the current state of a FemApp."""
    model, pb = app.model, app.problem
    try:
        expected = float(check.attr("value"))
        if check.kind == "NODE":
            row = pb.node_index(int(check.attr("number")), "check")
            dof = int(check.attr("dof")) - 1
            unknown = check.attrs.get("unknown", "d").lower()
            if unknown == "d":
                vec = app.u
            elif unknown == "v":
                vec = app._velocity()
            else:
                return CheckResult(check, "fail", None, f"unknown '{unknown}' is not supported (d, v)")
            got = float(vec[3 * row + dof])
        elif check.kind == "REACTION":
            row = pb.node_index(int(check.attr("number")), "check")
            dof = 3 * row + int(check.attr("dof")) - 1
            fixed = app._constraints(app.time)[0]
            if dof not in set(fixed.tolist()):
                return CheckResult(check, "fail", None, "no reaction: that DOF is not prescribed")
            got = float(app._reactions()[dof])
        elif check.kind == "ELEMENT":
            which = ELEMENT_KEYWORDS.get(check.attr("keyword").lower())
            if which is None:
                return CheckResult(check, "fail", None, f"keyword {check.attr('keyword')} is not supported (1/stresses, 4/strains)")
            row = model.gauss_row(int(check.attr("number")), int(check.attr("gp")))
            comp = int(check.attr("component")) - 1
            if not 0 <= comp < 6:
                return CheckResult(check, "fail", None, f"component {comp + 1} outside 1..6")
            values = model.gauss_strain(app.u) if which == "strain" else app._current_stress()
            got = float(values[row, comp])
        else:
            return CheckResult(check, "fail", None, f"check record #{check.kind} is not supported (NODE, REACTION, ELEMENT)")
    except InvalidInput as exc:
        return CheckResult(check, "fail", None, str(exc))
    diff = abs(got - expected)
    ok = diff <= check.tolerance
    return CheckResult(check, "pass" if ok else "fail", got,
                       f"expected {expected:.9g} |diff| {diff:.2e} {'<=' if ok else '>'} tol {check.tolerance:g}")


def check_deck(path: str, out_dir: str | None = None, solver: str | None = None) -> tuple[list[CheckResult], Any]:
    """Solve a deck step by step and evaluate its checks after the step they name."""
    from .app import FemApp
    app = FemApp()
    app.initialize(deck_path=path, out_dir=out_dir, solver=solver)
    deck, an = app.deck, app.problem.analysis
    checks = parse_checks(deck.text, deck.checker)
    by_step: dict[int, list[Check]] = {}
    results: list[CheckResult] = []
    for c in checks:
        try:
            n = step_of(c, deck.checker, an)
        except (InvalidInput, ValueError) as exc:
            results.append(CheckResult(c, "fail", None, f"malformed tStep: {exc}"))
            continue
        if n is None or not 1 <= n <= an.nsteps:
            results.append(CheckResult(c, "skip", None, f"tStep {c.attrs.get('tstep')} is never computed "
                                                          f"(the deck has {an.nsteps} step(s))"))
            continue
        by_step.setdefault(n, []).append(c)
    last = max(by_step, default=0)
    for n in range(1, max(last, an.nsteps if out_dir else 0) + 1):
        ts = TimeStep(n, an.step_time(n), an.dt, an.step_time(an.nsteps))
        app.solveStep(ts)
        app.finishStep(ts)
        results.extend(evaluate(c, app) for c in by_step.get(n, []))
    results.sort(key=lambda r: r.check.line)
    return results, app


def summary(results: list[CheckResult]) -> str:
    n_pass = sum(r.status == "pass" for r in results)
    n_fail = sum(r.status == "fail" for r in results)
    n_skip = sum(r.status == "skip" for r in results)
    return f"{n_pass} passed, {n_fail} failed" + (f", {n_skip} skipped" if n_skip else "")
