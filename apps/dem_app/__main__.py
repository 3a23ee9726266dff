"""Process entry: ``python -m apps.dem_app`` (what ``mupif-lite serve dem`` starts) serves a DemApp."""
from __future__ import annotations

import argparse
import os

from mupif_lite.api import Application


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("builtin", "yade"), default="builtin",
                        help="default backend of scenes whose initialize() does not name one")
    parser.add_argument("--threads", type=int, default=1, help="numba threads (omp layer)")


def make_app(args: argparse.Namespace) -> Application:
    os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from .app import DemApp
    if args.backend == "builtin":
        import numba
        numba.set_num_threads(max(1, min(args.threads, numba.config.NUMBA_NUM_THREADS)))
        from .engine import BuiltinBackend
        BuiltinBackend.threads = args.threads
    return DemApp(default_backend=args.backend)


if __name__ == "__main__":
    import sys

    # --backend yade: become the YADE python first (before numba or zenoh are imported)
    from apps.dem_app.yade_backend.reexec import reexec_under_yade_python
    reexec_under_yade_python(sys.argv[1:])
    from mupif_lite.server import app_main
    raise SystemExit(app_main(make_app, add_arguments, kind="dem"))
