"""Process entry: ``python -m apps.fem_app`` (what ``mupif-lite serve fem`` starts) serves a FemApp."""
from __future__ import annotations

import argparse

from mupif_lite.api import Application


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--solver", choices=("auto", "cholmod", "superlu", "amg-cg"), default=None,
                        help="default linear solver when neither initialize() nor the problem names one")


def make_app(args: argparse.Namespace) -> Application:
    from .app import FemApp
    app = FemApp()
    if getattr(args, "solver", None):
        app.default_solver = args.solver
    return app


if __name__ == "__main__":
    from mupif_lite.server import app_main
    raise SystemExit(app_main(make_app, add_arguments, kind="fem"))
