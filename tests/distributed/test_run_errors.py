"""`mupif-lite run` ends a failed run with one line (what failed, at which step, the app's log) and exit
status 1; `--debug` prints the traceback first. The app kill is real: SIGKILL to the demo's DEM process
while the coupled run steps."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from procs import cmdline

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _run_demo_and_kill_dem(tmp_path: Path, *run_options: str) -> tuple[int, str, list[int]]:
    """Start the demo, wait for its first printed step, SIGKILL its DEM app; return (exit status, stderr,
    pids of the apps)."""
    cmd = [sys.executable, "-m", "mupif_lite.cli", "run", *run_options, "demo", "--spheres", "60",
           "--steps", "1000000", "--report-every", "20", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    try:
        deadline = time.monotonic() + 240             # a cold numba cache compiles the DEM kernels first
        while time.monotonic() < deadline:
            ready, _, _ = select.select([proc.stdout], [], [], 1.0)
            line = proc.stdout.readline() if ready else ""
            if line.strip()[:1].isdigit():            # a row of the step table: the coupled loop runs
                break
            assert proc.poll() is None, f"the demo ended before stepping: {proc.stderr.read()}"
        else:
            pytest.fail("the demo printed no step within 240 s")
        apps = _children(proc.pid)
        dem = [p for p in apps if "apps.dem_app" in cmdline(p)]
        assert len(dem) == 1, [cmdline(p) for p in apps]
        os.kill(dem[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err, apps


def test_killed_app_ends_the_run_with_one_line(tmp_path):
    code, err, apps = _run_demo_and_kill_dem(tmp_path)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 1
    assert len(lines) == 1 and "Traceback" not in err, err
    line = lines[0]
    log = tmp_path / "demo-dem.log"
    assert line.startswith("mupif-lite run demo: step ")                    # the step it died in: after the
    assert int(line.split("step ")[1].split()[0]) >= 20                     # row printed at step 20
    assert "AppDied: demo-dem." in line                                    # the app and the call
    assert f"see its log {log}" in line and log.exists()
    time.sleep(0.5)
    assert not any(_alive(p) for p in apps), "the other app is stopped with the run"


def test_debug_shows_the_traceback_then_the_line(tmp_path):
    code, err, _ = _run_demo_and_kill_dem(tmp_path, "--debug")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 1
    assert lines[0] == "Traceback (most recent call last):"
    assert lines[-1].startswith("mupif-lite run demo: step ") and "AppDied: demo-dem." in lines[-1]


WORKFLOW = '''
from mupif_lite import TimeStep
from mupif_lite.errors import InvalidInput
import sys
for k in range(1, 10):
    ts = TimeStep(k, 0.5 * k, 0.5)
    if k == 3:
        raise {error}
'''


@pytest.mark.parametrize("error, expect", [
    ("InvalidInput('fem.setField: bad rows')", "mupif-lite run {f}: step 3 (t = 1.5 s): InvalidInput: fem.setField: bad rows"),
    ("ZeroDivisionError('division by zero')", "mupif-lite run {f}: step 3 (t = 1.5 s): ZeroDivisionError: division by zero"
                                              " [at {f}:8]; --debug shows the traceback"),
])
def test_any_workflow_error_is_one_line_naming_the_step(tmp_path, error, expect):
    script = tmp_path / "wf.py"
    script.write_text(WORKFLOW.format(error=error))
    res = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", str(script)], capture_output=True, text=True,
                         env=ENV, cwd=REPO, timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip() == expect.format(f=script)


def test_debug_after_the_workflow_name_is_taken_by_run_and_help_goes_to_the_workflow(tmp_path):
    script = tmp_path / "wf.py"
    script.write_text(WORKFLOW.format(error="ZeroDivisionError('division by zero')"))
    res = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", str(script), "--debug"], capture_output=True,
                         text=True, env=ENV, cwd=REPO, timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 1 and lines[0] == "Traceback (most recent call last):"
    assert lines[-1] == f"mupif-lite run {script}: step 3 (t = 1.5 s): ZeroDivisionError: division by zero [at {script}:8]"
    res = subprocess.run([sys.executable, "-m", "mupif_lite.cli", "run", "demo", "--help"], capture_output=True,
                         text=True, env=ENV, cwd=REPO, timeout=60)
    assert res.returncode == 0 and "--dem-backend" in res.stdout and "--report-every" in res.stdout
