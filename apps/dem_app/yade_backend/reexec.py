"""Run the DEM app's process under the YADE python when a YADE backend is asked for.

The DEM app's ``__main__`` calls, before anything else (before importing numba or zenoh)::

    from apps.dem_app.yade_backend.reexec import reexec_under_yade_python
    reexec_under_yade_python(sys.argv[1:])            # returns only if no re-exec is needed

If ``argv`` selects the YADE backend (``--backend yade`` / ``--backend=yade``, or ``--dem-backend ...``)
and this interpreter cannot import yade, the process is replaced (``os.execv``) by
``<YADE venv python> -m apps.dem_app <argv>``, with the venv set up first if needed. The environment is
kept (so --connect etc. work unchanged); OMP_NUM_THREADS is ``--threads`` if given (else 1, or as set) and
OMP_WAIT_POLICY defaults to PASSIVE: YADE reads both once, at import.
"""
from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from .env import REPO_ROOT, YadeUnavailable, ensure_yade_python, set_thread_environment, yade_importable_here

BACKEND_OPTIONS = ("--backend", "--dem-backend")
_GUARD = "MUPIF_LITE_YADE_REEXEC"


def _option_value(argv: Sequence[str], options: Sequence[str]) -> str | None:
    value = None
    for k, a in enumerate(argv):
        for opt in options:
            if a == opt and k + 1 < len(argv):
                value = argv[k + 1]
            elif a.startswith(opt + "="):
                value = a.split("=", 1)[1]
    return value


def argv_wants_yade(argv: Sequence[str]) -> bool:
    """True if an option in BACKEND_OPTIONS is given the value ``yade`` (last occurrence wins)."""
    return _option_value(argv, BACKEND_OPTIONS) == "yade"


def reexec_under_yade_python(argv: Sequence[str], module: str = "apps.dem_app", force: bool = False,
                             exit_on_error: bool = True) -> None:
    """Replace this process by the YADE python running ``-m module argv`` if needed; else return.

    ``force``: re-exec whenever yade is not importable here, whatever argv says. When YADE is not
    installed: print the reason (with the apt-get command) and exit with status 2, or raise
    :class:`YadeUnavailable` if ``exit_on_error`` is false.
    """
    if not (force or argv_wants_yade(argv)) or yade_importable_here():
        return
    try:
        if os.environ.get(_GUARD):
            raise YadeUnavailable(f"YADE backend: re-executed under {sys.executable} but yade is still not importable; "
                                  f"run `python -m apps.dem_app.yade_backend.env setup --force`")
        python = ensure_yade_python()
    except YadeUnavailable as e:
        if not exit_on_error:
            raise
        print(f"error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    os.environ[_GUARD] = "1"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    threads = _option_value(argv, ("--threads",))
    set_thread_environment(int(threads) if threads and threads.isdigit() else None)   # read by YADE at import
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(python, [python, "-m", module, *argv], dict(os.environ))

if __name__ == "__main__":
    # probe: `python -m apps.dem_app.yade_backend.reexec --backend yade` prints which python ended up running
    import json
    reexec_under_yade_python(sys.argv[1:], module="apps.dem_app.yade_backend.reexec")
    from importlib.util import find_spec
    print(json.dumps({"executable": sys.executable, "yade": find_spec("yade") is not None, "argv": sys.argv[1:],
                      "omp_threads": os.environ.get("OMP_NUM_THREADS")}))
