"""The Python interpreter that can run the YADE backend, and how to get it.

YADE 2023.02a from Debian (``apt-get install yade python3-yade``) lives in Debian's ``/usr/bin/python3``
(3.11.2, numpy 1.24), and even there a plain ``import yade`` fails because the
``dist-packages/yade`` link Debian ships is dangling. The working recipe (measured here):

    /usr/bin/python3 -m venv --system-site-packages VENV
    echo /usr/lib/x86_64-linux-gnu/yade-double/py > VENV/lib/python3.11/site-packages/yade-double.pth
    VENV/bin/pip install 'eclipse-zenoh==<the main environment's version>' numba h5py meshio  (numpy pinned)

plus a ``.pth`` line with this repository's root so ``mupif_lite`` / ``apps`` import from the checkout.
numba (the builtin engine, so one DEM process can hold scenes of both backends), h5py and meshio
(mupif_lite.io) are installed with Debian's numpy pinned (``-c`` constraint): YADE is built against it.

One command does all of it, idempotently::

    python -m apps.dem_app.yade_backend.env setup      # create/repair the venv, verify, print its python
    python -m apps.dem_app.yade_backend.env python     # print the venv's python (set up first if needed)
    python -m apps.dem_app.yade_backend.env check      # verify only; exit 1 with the reason

Location: ``$MUPIF_LITE_YADE_VENV`` or ``~/.cache/mupif-lite/yade-venv``. Other knobs:
``$MUPIF_LITE_YADE_SYSTEM_PYTHON`` (default ``/usr/bin/python3``), ``$MUPIF_LITE_YADE_PY`` (default
``/usr/lib/x86_64-linux-gnu/yade-double/py``).

Nothing here imports yade, so it runs in any interpreter.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_SYSTEM_PYTHON = "/usr/bin/python3"
DEFAULT_YADE_PY = "/usr/lib/x86_64-linux-gnu/yade-double/py"
DEFAULT_ZENOH = "eclipse-zenoh>=1.10,<1.11"
EXTRA_REQUIREMENTS = ("numba>=0.58", "h5py>=3.8", "meshio>=5.3")
INSTALL_HINT = "apt-get install yade python3-yade"
STAMP_NAME = "mupif-lite-yade.json"
_STAMP_VERSION = 1


class YadeUnavailable(RuntimeError):
    """YADE (or the interpreter that has it) is not installed here; the message says what to install."""


def system_python() -> str:
    return os.environ.get("MUPIF_LITE_YADE_SYSTEM_PYTHON", DEFAULT_SYSTEM_PYTHON)


def yade_py_dir() -> str:
    return os.environ.get("MUPIF_LITE_YADE_PY", DEFAULT_YADE_PY)


def venv_dir() -> Path:
    env = os.environ.get("MUPIF_LITE_YADE_VENV")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mupif-lite" / "yade-venv"


def venv_python() -> Path:
    return venv_dir() / "bin" / "python"


def set_thread_environment(threads: int | None = None) -> None:
    """OpenMP settings YADE reads once, at import: one thread unless told, and PASSIVE waits (with
    ACTIVE waits a busy neighbour core made -j2 15-30x slower here)."""
    if threads is not None:
        os.environ["OMP_NUM_THREADS"] = str(int(threads))
    else:
        os.environ.setdefault("OMP_NUM_THREADS", os.environ.get("MUPIF_LITE_YADE_THREADS", "1"))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def yade_importable_here() -> bool:
    """Can this interpreter import yade (the YADE venv can; pyenv's or Debian's bare python cannot)?"""
    if "yade" in sys.modules:
        return True
    from importlib.util import find_spec
    try:
        return find_spec("yade") is not None
    except (ImportError, ValueError):
        return False


def yade_missing_reason() -> str | None:
    """None if YADE is installed here, else why not (with the apt-get command): for skip messages."""
    try:
        _check_prerequisites()
    except YadeUnavailable as e:
        return str(e)
    return None


def _zenoh_requirement() -> str:
    """The main environment's zenoh version, pinned exactly, so both sides speak the same protocol."""
    try:
        from importlib.metadata import version
        v = version("eclipse-zenoh")
        if v.startswith("1.10."):
            return f"eclipse-zenoh=={v}"
    except Exception:
        pass
    return DEFAULT_ZENOH


def _check_prerequisites() -> None:
    py = system_python()
    if not (os.path.isfile(py) and os.access(py, os.X_OK)):
        raise YadeUnavailable(f"YADE backend: {py} (Debian's python3, which YADE is built for) does not exist; "
                              f"install YADE with `{INSTALL_HINT}` (or set MUPIF_LITE_YADE_SYSTEM_PYTHON)")
    if not Path(yade_py_dir(), "yade", "__init__.py").is_file():
        raise YadeUnavailable(f"YADE backend: YADE's python package is not at {yade_py_dir()}/yade; "
                              f"install YADE 2023.02a with `{INSTALL_HINT}` (or set MUPIF_LITE_YADE_PY)")


def _site_packages(python: Path) -> Path:
    out = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         check=True, capture_output=True, text=True)
    return Path(out.stdout.strip())


_VERIFY = (
    "import os, sys, json, contextlib, io\n"
    "os.environ.setdefault('OMP_NUM_THREADS', '1'); os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')\n"
    "with contextlib.redirect_stdout(io.StringIO()):\n"
    "    import yade\n"
    "import zenoh, numpy, numba, h5py, mupif_lite, mupif_lite.codec, mupif_lite.voigt, apps.dem_app.scene\n"
    "from importlib.metadata import version\n"
    "print(json.dumps({'python': sys.executable, 'yade': yade.__file__, 'numpy': numpy.__version__, 'numba': numba.__version__,\n"
    "                  'zenoh': version('eclipse-zenoh'), 'mupif_lite': mupif_lite.__file__}))\n"
)


def verify(python: Path | str | None = None) -> dict:
    """Import yade, zenoh, numba, h5py and mupif_lite in ``python`` (default: the venv's); raise YadeUnavailable if not."""
    py = str(python or venv_python())
    if not os.path.exists(py):
        raise YadeUnavailable(f"YADE backend: no venv python at {py}; run `python -m apps.dem_app.yade_backend.env setup`")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    res = subprocess.run([py, "-c", _VERIFY], capture_output=True, text=True, env=env, cwd="/")
    if res.returncode != 0:
        raise YadeUnavailable(f"YADE backend: `import yade, zenoh, mupif_lite` failed in {py}:\n{res.stderr.strip()[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _stamp() -> dict:
    return {"v": _STAMP_VERSION, "repo": str(REPO_ROOT), "yade_py": yade_py_dir(), "zenoh": _zenoh_requirement(),
            "extra": list(EXTRA_REQUIREMENTS), "system_python": system_python()}


def _read_stamp() -> dict | None:
    try:
        return json.loads((venv_dir() / STAMP_NAME).read_text())
    except (OSError, ValueError):
        return None


def setup(force: bool = False, quiet: bool = False) -> Path:
    """Create or repair the YADE venv (idempotent); verify it; return its python."""
    _check_prerequisites()
    vdir, py = venv_dir(), venv_python()
    log = (lambda *a: None) if quiet else (lambda *a: print("[yade-env]", *a, file=sys.stderr, flush=True))
    if force or not py.exists():
        log(f"creating venv {vdir} from {system_python()} --system-site-packages")
        vdir.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([system_python(), "-m", "venv", "--system-site-packages", "--clear", str(vdir)], check=True)
    site = _site_packages(py)
    (site / "yade-double.pth").write_text(yade_py_dir() + "\n")
    (site / "mupif-lite-repo.pth").write_text(str(REPO_ROOT) + "\n")
    want = _stamp()
    have = _read_stamp() or {}
    if force or any(have.get(k) != want[k] for k in ("zenoh", "extra")) or not _imports(py, "zenoh", "numba", "h5py"):
        numpy_version = subprocess.run([str(py), "-c", "import numpy; print(numpy.__version__)"], check=True,
                                       capture_output=True, text=True).stdout.strip()
        pin = vdir / "numpy-constraint.txt"
        pin.write_text(f"numpy=={numpy_version}\n")
        reqs = [want["zenoh"], *EXTRA_REQUIREMENTS]
        log(f"pip install {' '.join(reqs)} into {vdir} (numpy pinned to Debian's {numpy_version})")
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", "-c", str(pin), *reqs], check=True)
    info = verify(py)
    (vdir / STAMP_NAME).write_text(json.dumps(dict(want, verified=info), indent=1))
    log(f"ok: {json.dumps(info)}")
    return py


def _imports(py: Path, *modules: str) -> bool:
    return subprocess.run([str(py), "-c", "import " + ", ".join(modules)], capture_output=True).returncode == 0


def ensure_yade_python() -> str:
    """Path of a python that imports yade, zenoh and mupif_lite; sets the venv up on first use.

    Fast when already set up (a stamp file that matches this checkout and zenoh version); raises
    :class:`YadeUnavailable` with the apt-get command when YADE is not installed.
    """
    _check_prerequisites()
    stamp = _read_stamp()
    if venv_python().exists() and stamp is not None and {k: stamp.get(k) for k in _stamp()} == _stamp():
        return str(venv_python())
    return str(setup(quiet=False))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.dem_app.yade_backend.env", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=["setup", "python", "check"], help="setup: create/repair + verify; "
                   "python: print the venv python (setting up if needed); check: verify only")
    p.add_argument("--force", action="store_true", help="recreate the venv from scratch")
    a = p.parse_args(argv)
    try:
        if a.command == "setup":
            print(setup(force=a.force))
        elif a.command == "python":
            print(ensure_yade_python())
        else:
            print(json.dumps(verify()))
    except YadeUnavailable as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except subprocess.CalledProcessError as e:
        print(f"error: YADE venv set-up failed: {' '.join(map(str, e.cmd))} exited with {e.returncode}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
