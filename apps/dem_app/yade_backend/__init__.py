"""The YADE backend of the DEM app (YADE 2023.02a from Debian: ``apt-get install yade python3-yade``).

Importing this package does not import YADE (so the DEM app can ask whether to re-exec itself under the
YADE python from any interpreter); ``YadeBackend`` is loaded on first access.

- ``YadeBackend(scene)``: the backend (:mod:`.backend`); needs the YADE python.
- ``reexec_under_yade_python(argv)``: call first thing in ``apps/dem_app/__main__.py`` (:mod:`.reexec`).
- ``ensure_yade_python()``: path of the venv python that has yade + zenoh + mupif_lite (:mod:`.env`).
"""
from __future__ import annotations

from importlib import import_module
from typing import Any

_WHERE = {"YadeBackend": ".backend", "YadeUnavailable": ".env", "ensure_yade_python": ".env",
          "yade_importable_here": ".env", "yade_missing_reason": ".env", "reexec_under_yade_python": ".reexec",
          "argv_wants_yade": ".reexec"}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(import_module(_WHERE[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
