"""The YADE interpreter set-up and the re-exec of the DEM app under it (skipped where YADE is absent)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from apps.dem_app.yade_backend.env import ensure_yade_python, verify, yade_missing_reason
from apps.dem_app.yade_backend.reexec import argv_wants_yade

REPO = Path(__file__).resolve().parents[2]
MISSING = yade_missing_reason()
needs_yade = pytest.mark.skipif(MISSING is not None, reason=f"YADE not installed: {MISSING}")


def test_yade_argv_detection():
    assert argv_wants_yade(["--name", "d", "--backend", "yade"])
    assert argv_wants_yade(["--dem-backend=yade"])
    assert not argv_wants_yade(["--backend", "builtin"])
    assert not argv_wants_yade(["--backend", "yade", "--backend", "builtin"])   # last one wins, like argparse
    assert not argv_wants_yade(["--name", "yade"])


def test_yade_missing_gives_the_install_command(monkeypatch, tmp_path):
    monkeypatch.setenv("MUPIF_LITE_YADE_PY", str(tmp_path / "nowhere"))
    reason = yade_missing_reason()
    assert reason is not None and "apt-get install yade python3-yade" in reason


@needs_yade
def test_yade_env_is_idempotent_and_imports_everything():
    py1 = ensure_yade_python()
    py2 = ensure_yade_python()
    assert py1 == py2 and os.path.exists(py1)
    info = verify(py1)
    # Debian's numpy (1.24) under our code, and the same zenoh minor as the main environment
    assert info["numpy"].startswith("1.24"), info
    assert info["zenoh"].startswith("1.10."), info
    assert Path(info["mupif_lite"]).resolve().parent.parent == REPO


@needs_yade
def test_yade_reexec_replaces_the_interpreter():
    ensure_yade_python()
    env = dict(os.environ)
    env.pop("MUPIF_LITE_YADE_REEXEC", None)
    env.pop("OMP_NUM_THREADS", None)
    out = subprocess.run([sys.executable, "-m", "apps.dem_app.yade_backend.reexec", "--backend", "yade", "--name", "d1"],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["yade"] is True and info["argv"] == ["--backend", "yade", "--name", "d1"]
    assert info["executable"] == ensure_yade_python()
    assert info["omp_threads"] == "1"
    # no re-exec for the builtin backend
    out = subprocess.run([sys.executable, "-m", "apps.dem_app.yade_backend.reexec", "--backend", "builtin"],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert json.loads(out.stdout.strip().splitlines()[-1])["executable"] == sys.executable


def test_yade_reexec_without_yade_exits_with_the_install_command(tmp_path):
    env = dict(os.environ, MUPIF_LITE_YADE_PY=str(tmp_path / "nowhere"))
    env.pop("MUPIF_LITE_YADE_REEXEC", None)
    out = subprocess.run([sys.executable, "-m", "apps.dem_app.yade_backend.reexec", "--backend", "yade"],
                         capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert out.returncode == 2
    assert "apt-get install yade python3-yade" in out.stderr and "Traceback" not in out.stderr
