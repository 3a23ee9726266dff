"""`mupif-lite dem ...` / `mupif-lite bench dem ...`: python -m apps.dem_app.cli <command>.

    bench [--json FILE] [--n 1000 10000] [--with-50k] [--threads 1] [--no-yade] [--quick] [--backend builtin]
    bench --threads 1,2 [--load] [--n 10000 50000] [--rounds 10] [--steps K] [--json FILE]   (thread scaling)
"""
from __future__ import annotations

import argparse
import json

BENCH_DESCRIPTION = """\
Gravity deposition of N spheres (the YADE anchor's bench_deposit.py scene: a cloud in a box with
5 walls, gravity, damping 0.4, dt = 0.5 P-wave step). For each N, one after the other in this run:
  1. the timed backend (--backend, default builtin),
  2. yade-raw: YADE running the raw reference script (apps/dem_app/yade_backend/bench_deposit_raw.py),
  3. yade-backend: YADE through our YadeBackend, by the same code and protocol as row 1, in the YADE
     python (the venv of `python -m apps.dem_app.yade_backend.env setup`).
Each: 6000 warm-up steps from the cloud, 50 untimed, then the timed steps in 10 chunks. Prints
particle-steps/s per row and the ratios (metrics yade_ratio_*, builtin_over_yade_backend_*,
yade_backend_over_raw_*). The YADE rows are skipped, with the reason, where YADE is not installed.

--threads 1,2 (a list): the builtin engine's thread scaling instead (apps/dem_app/thread_bench.py): after
one warm-up, each count runs the same steps from one snapshot, interleaved over --rounds; metrics
thread_speedup_T_<N>, and with --load (one busy process started and stopped by the bench)
thread_loaded_ratio_T. Every count must end in the same state as one thread (printed per row)."""


def _thread_list(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threads: expected a count or a comma list like 1,2, got {text!r}")
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"--threads: counts must be >= 1, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mupif-lite dem", description="DEM app commands.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    b = sub.add_parser("bench", help="gravity deposition benchmark: builtin, raw YADE and YadeBackend side by side",
                       description=BENCH_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("--json", metavar="FILE", help="write {'rows': [...], 'metrics': {...}} here")
    b.add_argument("--n", type=int, nargs="+", default=[1000, 10000], metavar="N",
                   help="particle counts (default: 1000 10000)")
    b.add_argument("--with-50k", action="store_true", help="add N = 50000")
    b.add_argument("--threads", type=_thread_list, default=[1], metavar="T[,T...]",
                   help="threads of every engine (numba / YADE OpenMP; default 1); a list (1,2) runs the thread "
                        "scaling bench of the builtin engine")
    b.add_argument("--load", action="store_true", help="thread scaling: also under one competing busy process")
    b.add_argument("--rounds", type=int, default=None,
                   help="thread scaling: interleaved rounds (default 10, thread_bench.ROUNDS)")
    b.add_argument("--steps", type=int, default=None, help="timed steps per run (default: per N)")
    b.add_argument("--warmup", type=int, default=6000, help="warm-up steps from the cloud (default 6000)")
    b.add_argument("--no-yade", action="store_true", help="skip both YADE rows (raw script and YadeBackend)")
    b.add_argument("--quick", action="store_true", help="fewer timed steps (same warm-up)")
    b.add_argument("--backend", choices=("builtin", "yade"), default="builtin",
                   help="the backend of the first row (default builtin); yade runs it through YadeBackend "
                        "in the YADE python, so the third row is not repeated")
    args = parser.parse_args(argv)
    if args.command == "bench":
        sizes = list(args.n) + ([50000] if args.with_50k and 50000 not in args.n else [])
        try:
            if len(args.threads) > 1 or args.load:
                if args.backend != "builtin":
                    parser.exit(2, "error: --threads with a list / --load: the thread scaling bench is builtin only\n")
                from .thread_bench import thread_bench
                result = thread_bench(sizes, args.threads, load=args.load, rounds=args.rounds, steps=args.steps,
                                      warmup=args.warmup)
            else:
                threads = args.threads[0]
                if args.backend == "builtin":
                    from .engine import BuiltinBackend
                    from .thread_policy import resolve_threads
                    BuiltinBackend.threads = resolve_threads(threads)
                    BuiltinBackend.adaptive_threads = False        # the bench times the count it was given
                from .bench import bench
                result = bench(sizes, args.backend, threads=threads, with_yade=not args.no_yade, quick=args.quick,
                               warmup=args.warmup, steps=args.steps)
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
