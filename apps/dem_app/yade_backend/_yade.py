"""Import YADE once, the way that works with Debian's 2023.02a packages.

OpenMP reads OMP_NUM_THREADS / OMP_WAIT_POLICY when libyade loads, so they are set before the import;
the import prints "Using python version ..." to stdout, which is swallowed (stdout may be a protocol).
"""
from __future__ import annotations

import contextlib
import importlib
import io
import sys
from types import SimpleNamespace

from .env import INSTALL_HINT, YadeUnavailable, set_thread_environment, yade_py_dir

_Y: SimpleNamespace | None = None


def yade_modules() -> SimpleNamespace:
    """``ns.O`` (Omega), ``ns.W`` (yade.wrapper classes), ``ns.utils``, ``ns.pack``, ``ns.Vector3``, ``ns.Matrix3``."""
    global _Y
    if _Y is not None:
        return _Y
    if "yade" not in sys.modules:
        set_thread_environment()
        path = yade_py_dir()
        if path not in sys.path:
            sys.path.append(path)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                importlib.import_module("yade")
        except ImportError as e:
            raise YadeUnavailable(
                f"YADE backend: cannot import yade in {sys.executable} ({e}); YADE runs in Debian's /usr/bin/python3 "
                f"via the venv made by `python -m apps.dem_app.yade_backend.env setup` (install YADE with "
                f"`{INSTALL_HINT}`)") from e
    import yade
    from yade import pack, utils
    import yade.wrapper as wrapper
    _Y = SimpleNamespace(O=yade.O, W=wrapper, utils=utils, pack=pack, Vector3=yade.Vector3, Matrix3=yade.Matrix3,
                         Quaternion=yade.Quaternion)
    return _Y
