"""`mupif-lite dem ...` / `mupif-lite bench dem ...`: python -m apps.dem_app.cli <command>.

    bench [--json FILE] [--n 1000 10000] [--with-50k] [--threads 1] [--no-yade] [--quick] [--backend builtin]
"""
from __future__ import annotations

import argparse
import json
import os


def _backend_class(name: str):
    if name == "builtin":
        from .engine import BuiltinBackend
        return BuiltinBackend
    if name == "yade":
        from .yade_backend import YadeBackend  # noqa: PLC0415 (lazy: YADE is optional)
        return YadeBackend
    raise SystemExit(f"--backend: {name!r} is not one of builtin, yade")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mupif-lite dem")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bench", help="gravity deposition benchmark, side by side with YADE")
    b.add_argument("--json", metavar="FILE", help="write {'rows', 'metrics'} here")
    b.add_argument("--n", type=int, nargs="+", default=[1000, 10000], help="particle counts (default 1000 10000)")
    b.add_argument("--with-50k", action="store_true", help="add N = 50000")
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--no-yade", action="store_true", help="do not run the YADE anchor script")
    b.add_argument("--quick", action="store_true", help="fewer timed steps")
    b.add_argument("--backend", default="builtin", help="backend to time: builtin (default) or yade")
    args = parser.parse_args(argv)
    if args.command == "bench":
        os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
        import numba
        numba.set_num_threads(max(1, min(args.threads, numba.config.NUMBA_NUM_THREADS)))
        from .bench import bench
        if args.backend == "builtin":
            from .engine import BuiltinBackend
            BuiltinBackend.threads = args.threads
        sizes = list(args.n) + ([50000] if args.with_50k and 50000 not in args.n else [])
        result = bench(sizes, _backend_class(args.backend), threads=args.threads, with_yade=not args.no_yade,
                       quick=args.quick)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=1)
        return 0
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
