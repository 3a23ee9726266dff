"""A call sent now and answered later (``AppProxy.start`` / ``Workflow.exchange_start``): the caller works while
the app computes, gets the same results as a batch, and a failure in flight is a clear error, never a hang."""
from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from mupif_lite import AppDied, InvalidInput, TimeStep
from mupif_lite.api import Metadata
from mupif_lite.workflow import AppSet
from workflows.base import CouplingFailed, Workflow


def test_start_returns_while_the_app_computes_and_gives_the_batch_results(run):
    app = run.start("echo", name=f"echo-start-{os.getpid()}")
    app.initialize(rows=2, sleep_in_solve=True)
    calls = [("solveStep", TimeStep(1, 1.0, 1.0)), ("getField", "displacement", 0.0), ("getMetadata",)]
    t0 = time.monotonic()
    started = app.start("batch", calls)
    sent = time.monotonic() - t0
    time.sleep(0.8)                       # the caller's own work, while the app sleeps 1 s in solveStep
    none, field, meta = started.result()
    total = time.monotonic() - t0
    assert sent < 0.5 and total < 1.0 + 0.6     # overlapped (one after the other: 1.8 s); generous for a loaded box
    assert none is None and isinstance(meta, Metadata) and meta.name == "echo"
    again = app.batch(calls[1:])
    np.testing.assert_array_equal(field.values, again[0].values)
    np.testing.assert_array_equal(field.values, np.arange(6.0).reshape(2, 3))


def test_an_error_in_a_started_batch_is_raised_by_result_and_the_app_keeps_serving(run):
    app = run.start("echo", name=f"echo-start-err-{os.getpid()}")
    started = app.start("batch", [("initialize", {"bogus": 1})])
    with pytest.raises(InvalidInput, match="unknown parameters"):
        started.result()
    assert app.start("getCriticalTimeStep").result() == 0.5
    with pytest.raises(InvalidInput, match="not an API method"):
        app.start("batch", [("launch_missiles",)])       # refused before anything is sent


def test_an_app_killed_while_a_started_call_is_in_flight_raises_app_died_not_a_hang(run):
    app = run.start("echo", name=f"echo-start-kill-{os.getpid()}")
    app.initialize(sleep_in_solve=True)
    proc = run.process(app).proc
    started = app.start("batch", [("solveStep", TimeStep(1, 30.0, 30.0)), ("getCriticalTimeStep",)])
    threading.Timer(0.3, lambda: os.kill(proc.pid, signal.SIGKILL)).start()
    t0 = time.monotonic()
    with pytest.raises(AppDied, match="is gone"):
        started.result()
    assert time.monotonic() - t0 < 0.3 + 1.0


class OneApp(Workflow):
    """Each step: a started batch to the app, the workflow's own work, then its results."""

    def coupling_step(self, n):
        started = self.exchange_start("app", [("solveStep", TimeStep(n, 30.0, 30.0))])
        self.between = True
        return {"step": n, "out": self.exchange_result("app", started)}


def test_a_workflow_names_the_app_and_step_when_an_app_dies_during_a_started_exchange(run):
    app = run.start("echo", name=f"echo-start-wf-{os.getpid()}")
    app.initialize(sleep_in_solve=True)
    proc = run.process(app).proc
    wf = OneApp({"app": app})
    wf.initialize(steps=1)
    threading.Timer(0.3, lambda: os.kill(proc.pid, signal.SIGKILL)).start()
    with pytest.raises(CouplingFailed, match="app failed at coupling step 1: AppDied"):
        wf.run()
    assert wf.between


def test_in_process_start_has_run_the_calls_already():
    with AppSet("inprocess") as apps:
        echo = apps.get("echo")
        started = echo.start("batch", [("initialize", {"rows": 1}), ("getField", "displacement", 0.0)])
        assert started.result()[1].values.shape == (1, 3)
        bad = echo.start("batch", [("initialize", {"bogus": 1})])
        with pytest.raises(InvalidInput, match="unknown parameters"):
            bad.result()
