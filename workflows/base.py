"""The Workflow base: a workflow is itself an Application (it can be nested or served like any app).

It owns the time loop (:meth:`Workflow.run`, or :meth:`Workflow.step` as the seed's ``coupler.step()``),
the subcycling choice (:func:`subcycling`), a progress bar on runs longer than a few seconds, the timers
and the run folder. Wall time is split into FEM compute, DEM compute and the rest (transfer, mapping,
workflow Python) from the apps' OWN ``compute_time`` property (the cumulative time inside their
solveStep, kept by :class:`mupif_lite.api.Application`), fetched inside the batches a coupling already
sends (:meth:`Workflow.exchange`), so timing costs no extra round trip. A workflow whose apps overlap their
work (``busy_intervals = True``: each app's step results carry its busy intervals, ``timers.record(role,
compute_time, busy)``) has its overhead from the time in which no app computes (:mod:`.busy_time`), when
all its apps run on this host; elsewhere, and for the others, from the sum of the compute times.

Subclasses implement ``_setup(**params)`` (called by ``initialize``) and ``coupling_step(n) -> row`` (or a
list of rows: a step that advanced several, ending before ``stop_at``, the step :meth:`Workflow.run` stops at), and
list in ``state_attrs`` the attributes their steps change (checkpoint and resume, :mod:`workflows.checkpointing`).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mupif_lite import Application, InstabilityError, InvalidInput, MupifError, Property, QuantitySpec, TimeStep
from mupif_lite.api import host_boot_id
from mupif_lite.quantities import register_quantity

from . import checkpointing
from .busy_time import BusyTime

PROGRESS_DELAY_S = 3.0  # the bar appears only when a run lasts longer than this

register_quantity("coupling_step", "scalar", "1", "coupling steps done by a workflow")


class CouplingFailed(MupifError, RuntimeError):
    """An app failed (NaN, blow-up, refused request) during a coupled run; the message names the app,
    the coupling step and the app's own cause."""

    def __init__(self, app: str, step: int, cause: BaseException | str):
        text = cause if isinstance(cause, str) else f"{type(cause).__name__}: {cause}"
        super().__init__(f"{app} failed at coupling step {step}: {text}")
        self.app, self.step, self.cause = app, step, text


class CouplingDiverged(MupifError, RuntimeError):
    """The coupling scheme itself failed (staggered oscillation, implicit iterations not converging)."""


@dataclass
class Subcycling:
    """k DEM steps of dt_dem per coupling step of length dt = k * dt_dem."""

    k: int
    dt_dem: float
    dt_dem_critical: float

    @property
    def dt(self) -> float:
        return self.k * self.dt_dem


def subcycling(dt_dem: float, dt_dem_critical: float, k: int | None = None, dt_coupling: float | None = None,
               dt_other_critical: float = float("inf")) -> Subcycling:
    """Choose k: given, or from ``dt_coupling`` (rounded up so dt_dem stays as set), or the most DEM steps
    that fit in the other app's critical step (an explicit FEM); a DEM step above its critical one is refused."""
    if not dt_dem > 0:
        raise InvalidInput(f"subcycling: the DEM time step must be > 0, got {dt_dem}")
    if dt_dem > dt_dem_critical:
        raise InstabilityError(f"subcycling: DEM time step {dt_dem:.6g} s is above its critical step "
                               f"{dt_dem_critical:.6g} s; use dt <= {dt_dem_critical:.6g} s")
    if k is None:
        if dt_coupling is not None:
            k = int(np.ceil(dt_coupling / dt_dem - 1e-9))
        elif np.isfinite(dt_other_critical):
            k = max(1, int(dt_other_critical // dt_dem))
        else:
            raise InvalidInput("subcycling: give k (DEM steps per coupling step) or dt_coupling "
                               "(neither app limits the coupling step)")
    if int(k) < 1:
        raise InvalidInput(f"subcycling: k (DEM steps per coupling step) must be >= 1, got {k}")
    if int(k) * dt_dem > dt_other_critical * (1 + 1e-12):
        raise InstabilityError(f"subcycling: coupling step {int(k) * dt_dem:.6g} s is above the other app's critical "
                               f"step {dt_other_critical:.6g} s")
    return Subcycling(int(k), float(dt_dem), float(dt_dem_critical))


@dataclass
class Timers:
    """Wall time of the coupling loop and each app's compute time inside it (from its compute_time); with
    :meth:`use_busy`, also the time in which at least one app computes (:mod:`.busy_time`)."""

    apps: dict[str, float] = field(default_factory=dict)   # name -> compute_time at the start of the loop
    latest: dict[str, float] = field(default_factory=dict)
    wall: float = 0.0
    busy: BusyTime | None = None
    _started: float | None = None

    def use_busy(self, roles: list[str], before_s: float = 0.0) -> None:
        """Count the union of the ``roles``' busy intervals (their clock is ours), ``before_s`` seconds of it so far."""
        self.busy = BusyTime(roles)
        self.busy.folded = float(before_s)
        if self._started is not None:
            self.busy.window_start(self._started)

    def start(self) -> None:
        if self._started is None:      # still running: a call started for the next step was in flight
            self._started = time.perf_counter()
            if self.busy is not None:
                self.busy.window_start(self._started)

    def stop(self) -> None:
        if self._started is not None:
            now = time.perf_counter()
            self.wall += now - self._started
            self._started = None
            if self.busy is not None:
                self.busy.window_stop(now)

    def record(self, app: str, compute_time: float, busy: np.ndarray | None = None, busy_dropped: int = 0) -> None:
        self.apps.setdefault(app, compute_time)
        self.latest[app] = compute_time
        if busy is not None and self.busy is not None:
            self.busy.add(app, busy, busy_dropped)

    def compute(self, app: str) -> float:
        return self.latest.get(app, 0.0) - self.apps.get(app, 0.0)

    def wall_now(self) -> float:
        return self.wall + (time.perf_counter() - self._started if self._started is not None else 0.0)

    def busy_seconds(self) -> float | None:
        """The wall time so far in which some app computed; None unless every role reported all its intervals."""
        if self.busy is None or not self.busy.complete:
            return None
        return self.busy.seconds(time.perf_counter())


class Workflow(Application):
    """Couples apps step by step; itself an Application (solveStep = one coupling step).

    ``apps`` maps a role ("fem", "dem") to an app proxy (``AppSet.get``). Example with a tiny workflow
    that only counts its steps:

    >>> class Count(Workflow):
    ...     def coupling_step(self, n):
    ...         return {"step": n}
    >>> wf = Count({})
    >>> wf.initialize(steps=3)
    >>> summary = wf.run()
    >>> [r["step"] for r in summary["rows"]], summary["metrics"]["coupling_steps"]
    ([1, 2, 3], 3)
    """

    app_name = "workflow"
    description = "a coupled run of several apps"
    properties_out = [QuantitySpec("coupling_step", "global")]
    busy_intervals = False   # True: the apps' step results carry their busy intervals (see the module docstring)
    # attributes a coupling step changes, saved in a checkpoint beside n, rows and the timers (each class
    # lists its own; the base collects them over the class hierarchy); everything else is rebuilt by _setup
    state_attrs: tuple[str, ...] = ()
    optional_state_attrs: tuple[str, ...] = ()   # those of state_attrs that only some steps set (may be absent)

    def __init__(self, apps: dict[str, Any], out_dir: str | Path | None = None, progress: bool | None = None):
        super().__init__()
        self.apps = dict(apps)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.progress = progress
        self.timers = Timers()
        self.rows: list[dict[str, Any]] = []
        self.n = 0
        self.steps = 0
        self.stop_at = 0
        self.failure = ""
        self.checkpoints: list[dict[str, float]] = []   # size and time of each checkpoint written
        # a call a step started for the next one (its app computes meanwhile); the wall clock runs on until the
        # next step takes it, and only run() lets a step start one (a caller of step() finds the apps at rest)
        self.in_flight: Any = None
        self.in_run = False

    # --- Application hooks ---------------------------------------------------------------------------
    def _initialize(self, steps: int = 1, **params: Any) -> None:
        if int(steps) < 1:
            raise InvalidInput(f"{self.app_name}.initialize: steps must be >= 1, got {steps}")
        self.steps = int(steps)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self._setup(**params)
        for name, app in self.apps.items():   # the compute-time baseline (once, before the loop)
            self.timers.record(name, float(app.getProperty("compute_time", 0.0).value))
        if self.busy_intervals and self.apps:
            ours = host_boot_id()
            clocks = [app.getProperty("compute_clock", 0.0).value["boot_id"] for app in self.apps.values()]
            if ours and all(c == ours for c in clocks):     # elsewhere: their clocks are not ours
                self.timers.use_busy(list(self.apps))

    def _setup(self, **params: Any) -> None:
        if params:
            raise InvalidInput(f"{self.app_name}.initialize: unknown parameters {sorted(params)}")

    def _solve_step(self, tstep: TimeStep) -> None:
        self.n = int(tstep.number)
        row = self.coupling_step(self.n)
        if isinstance(row, list):  # a window of several steps (one row each): n is the last of them
            self.rows.extend(row)
            self.n += max(len(row), 1) - 1
        elif row:                  # a workflow may report only every few steps (an empty row: none)
            self.rows.append(row)

    def _get_property(self, propID: str, time: float, objectID: int | str) -> Property:
        return Property(propID, self.n, time=time)

    def coupling_step(self, n: int) -> dict[str, Any]:
        raise NotImplementedError(f"{type(self).__name__} must implement coupling_step(n)")

    def time_step(self, n: int) -> TimeStep:
        """The workflow's own TimeStep of coupling step n (subclasses give each app its own time axis)."""
        return TimeStep(n, float(n), 1.0, float(self.steps))

    # --- the loop ------------------------------------------------------------------------------------
    def step(self) -> dict[str, Any]:
        """One coupling step (the seed's ``coupler.step()``; it may advance several steps, a window: loop on
        ``n``); returns its (last) row."""
        before = len(self.rows)
        self.timers.start()
        try:
            self.solveStep(self.time_step(self.n + 1))
        except BaseException:
            self.drop_in_flight()
            raise
        finally:
            if self.in_flight is None:
                self.timers.stop()
        return self.rows[-1] if len(self.rows) > before else {}

    def drop_in_flight(self) -> None:
        """Wait for the call started for the next step and drop its result (a failed step: nothing is left in
        flight, the app's error, if any, stays with it)."""
        started, self.in_flight = self.in_flight, None
        if started is not None:
            try:
                started.result()
            except Exception:
                pass

    def run(self, steps: int | None = None, on_row: Callable[[dict], None] | None = None) -> dict[str, Any]:
        """Steps up to ``steps`` (default: initialize's), then the summary (written to the run folder).
        On a failure the summary (with ``failure``) and the figure of the rows so far are written first."""
        last = self.steps if steps is None else int(steps)
        self.stop_at = last        # a coupling step that advances several steps stops here
        opts = checkpointing.run_options(self)
        if opts.resume is not None and self.n == 0:
            checkpointing.resume(self, opts.resume)
        bar = self._progress_bar(last - self.n)
        self.in_run = True
        try:
            while self.n < last:
                before = self.n
                row = self.step()
                if on_row is not None:
                    on_row(row)
                if bar is not None:
                    bar.update(self.n - before)
                    bar.set_postfix_str(self.progress_text(row), refresh=False)
                if opts.due(self.n) or (opts.checkpoint_every and self.n == self.steps):
                    checkpointing.write(self, opts)    # the last one marks the run finished
        except MupifError as exc:
            self.failure = str(exc)
            self.write_outputs()
            raise
        finally:
            self.in_run = False
            self.drop_in_flight()      # none after the last step; one only when on_row or a checkpoint raised
            self.timers.stop()
            if bar is not None:
                bar.close()
        return self.write_outputs()

    def _progress_bar(self, total: int):
        if self.progress is False or total <= 1:
            return None
        try:
            from tqdm import tqdm
        except ImportError:
            return None
        return tqdm(total=total, desc=self.app_name, unit="step", delay=PROGRESS_DELAY_S, file=sys.stderr, disable=None,
                    leave=False, dynamic_ncols=True)

    def progress_text(self, row: dict[str, Any]) -> str:
        return ""

    # --- talking to apps -----------------------------------------------------------------------------
    def exchange(self, role: str, calls: list[tuple], timed: bool = True) -> list[Any]:
        """ONE round trip to the app ``role``: ``calls`` plus its compute_time; a failure names the app and step.
        ``timed=False``: no compute_time call (a reply carries it; the caller records it, ``timers.record``)."""
        try:
            out = self.apps[role].batch([*calls, ("getProperty", "compute_time", 0.0)] if timed else calls)
        except MupifError as exc:
            raise CouplingFailed(role, self.n, exc) from exc
        if not timed:
            return out
        self.timers.record(role, float(out[-1].value))
        return out[:-1]

    def exchange_start(self, role: str, calls: list[tuple]) -> Any:
        """Send the round trip of ``exchange(role, calls, timed=False)`` now and return at once; the workflow's
        own work between this and :meth:`exchange_result` runs while the app computes (in-process: the calls
        have run already)."""
        try:
            return self.apps[role].start("batch", calls)
        except MupifError as exc:
            raise CouplingFailed(role, self.n, exc) from exc

    def exchange_result(self, role: str, started: Any) -> list[Any]:
        """The results of :meth:`exchange_start`'s round trip (waits for them); a failure names the app and step."""
        try:
            return started.result()
        except MupifError as exc:
            raise CouplingFailed(role, self.n, exc) from exc

    # --- summary -------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        wall = self.timers.wall
        out: dict[str, Any] = {"wall_s": wall, "coupling_steps": self.n}
        for role in self.apps:
            out[f"{role}_s"] = self.timers.compute(role)
        apps_s = sum(self.timers.compute(r) for r in self.apps)
        busy = self.timers.busy_seconds()
        out["overhead_fraction"] = 1.0 - (apps_s if busy is None else busy) / wall if wall > 0 else 0.0
        out["overhead_basis"] = "sum of compute" if busy is None else "union of busy intervals"
        if self.timers.busy is not None and self.timers.busy.dropped:
            out["overhead_basis"] += f" (busy intervals dropped: {self.timers.busy.dropped})"
        if busy is not None:
            out["busy_s"] = busy
        if self.failure:
            out["failure"] = self.failure
        if self.checkpoints:
            out.update(checkpointing.metrics(self.checkpoints))
        return out

    def summary(self) -> dict[str, Any]:
        return {"rows": self.rows, "metrics": self.metrics()}

    def write_outputs(self) -> dict[str, Any]:
        summary = self.summary()
        if self.out_dir is not None:
            write_json(self.out_dir / "summary.json", summary)
            self.write_figure(self.out_dir / "figure.png")
        return summary

    def write_figure(self, path: Path) -> Path | None:
        """The PNG of :meth:`plot` (matplotlib, the optional extra ``plot``); None without matplotlib."""
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return None
        fig = self.plot(plt)
        if fig is None:
            return None
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    def plot(self, plt) -> Any:
        """A matplotlib Figure of the rows (subclasses draw their scene); None draws nothing."""
        return None


def json_ready(obj: Any) -> Any:
    """A JSON-ready copy of a tree of rows and metrics (numpy scalars and arrays to Python, keys to str).

    >>> json_ready({"a": np.float64(1.5), 2: (np.arange(2), [np.int32(3)])})
    {'a': 1.5, '2': [[0, 1], [3]]}
    """
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """``obj`` (rows, metrics: see :func:`json_ready`) as indented JSON in ``path``; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(json_ready(obj), indent=1))
    return path


_plain = json_ready   # the old private name, still imported by the scenes of other branches
