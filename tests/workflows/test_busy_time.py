"""What happens to the union of the apps' busy intervals (workflows/busy_time.py; its docstring checks the
union itself on intervals known by hand) when an app could not keep all of them."""
import time
from types import SimpleNamespace

import numpy as np

from mupif_lite.api import BUSY_KEPT, Application
from workflows.base import Timers
from workflows.checkpointing import restore_workflow_state, workflow_state


def _timers(roles):
    timers = Timers()
    timers.use_busy(roles)
    timers.start()
    return timers


def test_an_app_that_dropped_intervals_turns_the_union_off_for_the_rest_of_the_run():
    """An app keeps BUSY_KEPT intervals between two reports; beyond, its report says how many it dropped. The
    union would then be short by their length, so the workflow no longer claims it (the overhead falls back to
    the sum of the apps' compute times, and the basis says why), also after a resume from a checkpoint."""
    app = Application()
    app.getProperty("compute_clock", 0.0)
    for _ in range(BUSY_KEPT + 5):
        app.count_compute(time.perf_counter())
    report = app.busy_report()
    assert report["busy"].shape == (BUSY_KEPT, 2) and report["busy_dropped"] == 5
    assert "busy_dropped" not in app.busy_report()         # counted since the last report only

    timers = _timers(["fem", "dem"])
    timers.record("fem", 1.0, report["busy"], report["busy_dropped"])
    timers.record("dem", 1.0, np.zeros((0, 2)))
    assert timers.busy_seconds() is None and timers.busy.dropped == {"fem": 5}
    timers.record("fem", 1.5, np.zeros((0, 2)))           # a later complete report does not bring it back
    assert timers.busy_seconds() is None

    wf = SimpleNamespace(n=3, steps=10, rows=[], timers=timers, apps={"fem": None, "dem": None})
    state = workflow_state(wf)
    assert "busy_s" not in state and state["busy_dropped"] == {"fem": 5}
    resumed = SimpleNamespace(n=0, steps=10, rows=[], timers=_timers(["fem", "dem"]), apps={"fem": None, "dem": None})
    restore_workflow_state(resumed, state, "test")
    resumed.timers.record("fem", 2.0, np.zeros((0, 2)))
    resumed.timers.record("dem", 2.0, np.zeros((0, 2)))
    assert resumed.timers.busy_seconds() is None and resumed.timers.busy.dropped == {"fem": 5}


def test_a_complete_report_keeps_the_union():
    app = Application()
    app.getProperty("compute_clock", 0.0)
    app.count_compute(time.perf_counter())
    report = app.busy_report()
    assert set(report) == {"busy"}
    timers = _timers(["fem"])
    timers.record("fem", 0.0, report["busy"], report.get("busy_dropped", 0))
    assert timers.busy_seconds() is not None
