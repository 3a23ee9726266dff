"""`mupif-lite dem ...` / `mupif-lite bench dem ...`: python -m apps.dem_app.cli <command>.

    bench [--json FILE] [--n 1000 10000] [--with-50k] [--threads 1] [--no-yade] [--quick] [--backend builtin]
"""
from __future__ import annotations

import argparse
import json
import os

BENCH_DESCRIPTION = """\
Gravity deposition of N spheres (the YADE anchor's bench_deposit.py scene: a cloud in a box with
5 walls, gravity, damping 0.4, dt = 0.5 P-wave step). For each N, one after the other in this run:
  1. the timed backend (--backend, default builtin),
  2. yade-raw: YADE running the raw reference script (apps/dem_app/yade_backend/bench_deposit_raw.py),
  3. yade-backend: YADE through our YadeBackend, by the same code and protocol as row 1, in the YADE
     python (the venv of `python -m apps.dem_app.yade_backend.env setup`).
Each: 6000 warm-up steps from the cloud, 50 untimed, then the timed steps in 10 chunks. Prints
particle-steps/s per row and the ratios (metrics yade_ratio_*, builtin_over_yade_backend_*,
yade_backend_over_raw_*). The YADE rows are skipped, with the reason, where YADE is not installed."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mupif-lite dem", description="DEM app commands.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    b = sub.add_parser("bench", help="gravity deposition benchmark: builtin, raw YADE and YadeBackend side by side",
                       description=BENCH_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("--json", metavar="FILE", help="write {'rows': [...], 'metrics': {...}} here")
    b.add_argument("--n", type=int, nargs="+", default=[1000, 10000], metavar="N",
                   help="particle counts (default: 1000 10000)")
    b.add_argument("--with-50k", action="store_true", help="add N = 50000")
    b.add_argument("--threads", type=int, default=1, help="threads of every engine (numba / YADE OpenMP; default 1)")
    b.add_argument("--no-yade", action="store_true", help="skip both YADE rows (raw script and YadeBackend)")
    b.add_argument("--quick", action="store_true", help="fewer timed steps (same warm-up)")
    b.add_argument("--backend", choices=("builtin", "yade"), default="builtin",
                   help="the backend of the first row (default builtin); yade runs it through YadeBackend "
                        "in the YADE python, so the third row is not repeated")
    args = parser.parse_args(argv)
    if args.command == "bench":
        if args.backend == "builtin":
            os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
            import numba
            numba.set_num_threads(max(1, min(args.threads, numba.config.NUMBA_NUM_THREADS)))
            from .engine import BuiltinBackend
            BuiltinBackend.threads = args.threads
        from .bench import bench
        sizes = list(args.n) + ([50000] if args.with_50k and 50000 not in args.n else [])
        try:
            result = bench(sizes, args.backend, threads=args.threads, with_yade=not args.no_yade, quick=args.quick)
        except RuntimeError as e:
            parser.exit(2, f"error: {e}\n")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=1)
            print(f"wrote {args.json}")
        return 0
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
