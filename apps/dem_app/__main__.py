"""Process entry: ``python -m apps.dem_app`` (what ``mupif-lite serve dem`` starts) serves a DemApp."""
from __future__ import annotations

import argparse
import logging

from mupif_lite.api import Application


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("builtin", "yade"), default="builtin",
                        help="default backend of scenes whose initialize() does not name one")
    parser.add_argument("--threads", type=int, default=0,
                        help="numba threads of the builtin engine (default 0: every core of this process's affinity "
                             "mask; a step slower on them than on one thread drops to one, with a warning in the log)")


def make_app(args: argparse.Namespace) -> Application:
    from .app import DemApp
    if args.backend == "builtin":
        from .engine import BuiltinBackend
        from .thread_policy import resolve_threads, wait_policy
        try:
            BuiltinBackend.threads = resolve_threads(args.threads)
        except ValueError as e:
            raise SystemExit(f"dem: --threads: {e}")
        logging.getLogger("apps.dem_app.threads").info("builtin engine: up to %d thread(s), %s",
                                                        BuiltinBackend.threads, wait_policy())
    return DemApp(default_backend=args.backend)


if __name__ == "__main__":
    import sys

    # --backend yade: become the YADE python first (before numba or zenoh are imported)
    from apps.dem_app.yade_backend.reexec import reexec_under_yade_python
    reexec_under_yade_python(sys.argv[1:])
    from mupif_lite.server import app_main
    raise SystemExit(app_main(make_app, add_arguments, kind="dem"))
