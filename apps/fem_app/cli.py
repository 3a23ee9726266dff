"""`mupif-lite fem check DECK...`, `mupif-lite fem run DECK [--out DIR]`, `mupif-lite bench fem [--json F] [--quick]`."""
from __future__ import annotations

import argparse
import os
import sys

from mupif_lite.errors import MupifError

SOLVERS = ("auto", "cholmod", "superlu", "amg-cg")  # = solvers.SOLVERS (not imported: keeps --help fast)


def cmd_check(args: argparse.Namespace) -> int:
    from .checks import check_deck, summary
    all_results, failed_decks = [], 0
    for path in args.decks:
        try:
            results, app = check_deck(path, solver=args.solver)
        except MupifError as exc:
            print(f"ERROR {path}: {exc}")
            failed_decks += 1
            continue
        for note in app.problem.notices:
            print(f"notice: {note}")
        for w in app.problem.warnings:
            print(f"warning: {w}")
        for r in results:
            print(r.line(path))
        print(f"{path}: {summary(results)}")
        all_results.extend(results)
    line = summary(all_results)
    if failed_decks:
        line += f" ({failed_decks} deck(s) could not be solved)"
    print(line)
    return 0 if failed_decks == 0 and not any(r.status == "fail" for r in all_results) else 1


def cmd_run(args: argparse.Namespace) -> int:
    from mupif_lite.timestep import TimeStep
    from .app import FemApp
    out = args.out or os.path.splitext(os.path.basename(args.deck))[0] + "_vtk"
    app = FemApp()
    try:
        app.initialize(deck_path=args.deck, out_dir=out, solver=args.solver)
        an = app.problem.analysis
        for note in app.problem.notices:
            print(f"notice: {note}")
        for w in app.problem.warnings:
            print(f"warning: {w}")
        if app.problem.output_every == 0:
            app.problem.output_every = 1
        for n in range(1, an.nsteps + 1):
            ts = TimeStep(n, an.step_time(n), an.dt, an.step_time(an.nsteps))
            app.solveStep(ts)
            app.finishStep(ts)
        if an.nsteps % app.problem.output_every:
            app.write_vtu(an.nsteps, an.step_time(an.nsteps))
    except MupifError as exc:
        print(f"ERROR {args.deck}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.deck}: {an.nsteps} step(s) of {an.kind}; wrote {app._vtk.pvd_path} "
          f"({len(app._vtk.entries)} VTU file(s))")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mupif-lite fem", description="FEM app tools")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="solve decks and evaluate their #%%BEGIN_CHECK%% blocks")
    c.add_argument("decks", nargs="+", metavar="DECK")
    c.add_argument("--solver", choices=SOLVERS, default=None, help="linear solver (default: auto)")
    r = sub.add_parser("run", help="solve a deck, write VTU files and a PVD time series")
    r.add_argument("deck", metavar="DECK")
    r.add_argument("--out", metavar="DIR", help="output folder (default: <deck>_vtk)")
    r.add_argument("--solver", choices=SOLVERS, default=None, help="linear solver (default: auto)")
    b = sub.add_parser("bench", help="cantilever benchmark table, JSON with --json")
    b.add_argument("--json", metavar="FILE")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--solver", choices=SOLVERS[1:], action="append", help="solver rows to time (repeatable; default all)")
    b.add_argument("--skip-superlu-95k", action="store_true")
    args = p.parse_args(argv)
    if args.cmd == "check":
        return cmd_check(args)
    if args.cmd == "run":
        return cmd_run(args)
    from .bench import main as bench_main
    return bench_main((["--json", args.json] if args.json else []) + (["--quick"] if args.quick else [])
                      + [a for s in (args.solver or []) for a in ("--solver", s)]
                      + (["--skip-superlu-95k"] if args.skip_superlu_95k else []))


if __name__ == "__main__":
    raise SystemExit(main())
