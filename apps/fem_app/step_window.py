"""Several explicit steps in one solveStep, with what a coupling needs of every step recorded on the way.

``setProperty(Property("step_window", SPEC))`` (the keys given replace the stored ones) and then every
explicit solveStep(tstep) runs up to ``steps`` central-difference steps of ``tstep.dt`` (numbers
``tstep.number``, ``+1``, ...; times ``tstep.time + j dt``), each exactly as a solveStep of its own, and
``getProperty("step_records")`` tells what happened:

- ``steps`` (int >= 1): the most steps of the next solveStep;
- ``gap`` (m, or None): stop after the first state where the sum over the watched bodies of their largest
  watched-node displacement since the window started reaches ``gap``. A contact coupling gives the gap its
  detection measured between the bodies' surfaces: before that state no surface point can have moved
  (points on triangles move by convex combinations of their nodes' displacements), relative to the other
  body, by the gap, so no contact started and the steps without a contact force were exact; the state it
  stops at is the first that may touch, and the caller detects there (the Verlet-skin argument);
- ``watch`` (FEM node ids) and ``watch_body`` (a body label per node): the nodes the gap rule watches and
  whose positions the records return (the contact surface, in the caller's order);
- ``record_sets`` (node-set names): the mean displacement of each, of the state before every step;
- ``energy_every`` (0: none), ``energy_last``: the kinetic, strain and load-potential energy of the state
  before step n when (n - 1) % energy_every == 0 or n == energy_last (NaN rows otherwise; no ``energy`` in
  the records when none of the window's steps was due). The kinetic
  energy uses the step's own increment (central differences' v_n = (u_{n+1} - u_{n-1}) / 2 dt, with the
  load that step n applies), so it costs no product; the strain energy one product with K when due.

The records: ``{"first", "steps", "stopped" ("gap" | "steps"), "mean_displacement": {set: (k, 3)},
"energy": (k, 3), "position": (w, 3) the watched nodes after the last step, "previous_position": (w, 3) one
step before (windows of more than one step), "compute_time"}`` (the app's compute_time, so a caller needs no call for it).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput
from mupif_lite.quantities import register_quantity
from mupif_lite.timestep import TimeStep

register_quantity("step_window", "array", "1", "several explicit steps per solveStep: steps, gap, watch, records")
register_quantity("step_records", "array", "1", "what the last solveStep's steps recorded (see step_window)")

SPEC_KEYS = ("steps", "gap", "watch", "watch_body", "record_sets", "energy_every", "energy_last")


@dataclass
class StepWindow:
    """The stored step_window spec (validated against the app's problem).

    >>> w = StepWindow().update({"steps": 30, "gap": 0.01}, n_nodes=10, sets={})
    >>> w.steps, w.gap, len(w.watch)
    (30, 0.01, 0)
    """

    steps: int = 1
    gap: float | None = None
    watch: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    watch_body: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    record_sets: dict[str, np.ndarray] = field(default_factory=dict)
    energy_every: int = 0
    energy_last: int = -1

    def __post_init__(self) -> None:
        self._order, self._starts = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self._points: np.ndarray | None = None

    def update(self, spec: Any, n_nodes: int, sets: dict) -> "StepWindow":
        if not isinstance(spec, dict) or set(spec) - set(SPEC_KEYS):
            unknown = sorted(set(spec) - set(SPEC_KEYS)) if isinstance(spec, dict) else type(spec).__name__
            raise InvalidInput(f"fem.setProperty(step_window): expected a dict with keys among {SPEC_KEYS}, got {unknown}")
        if "steps" in spec:
            if not isinstance(spec["steps"], (int, np.integer)) or isinstance(spec["steps"], bool) or spec["steps"] < 1:
                raise InvalidInput(f"fem.setProperty(step_window): steps must be an int >= 1, got {spec['steps']!r}")
            self.steps = int(spec["steps"])
        if "gap" in spec:
            gap = spec["gap"]
            if gap is not None and not (isinstance(gap, (int, float)) and gap >= 0):
                raise InvalidInput(f"fem.setProperty(step_window): gap must be a distance >= 0 (m) or None, got {gap!r}")
            self.gap = None if gap is None else float(gap)
        if "watch" in spec or "watch_body" in spec:
            watch = np.asarray(spec.get("watch", self.watch), np.int64).ravel()
            body = np.asarray(spec.get("watch_body", self.watch_body), np.int64).ravel()
            if len(body) != len(watch) or (len(watch) and (watch.min() < 0 or watch.max() >= n_nodes)):
                raise InvalidInput(f"fem.setProperty(step_window): watch must be node ids in 0..{n_nodes - 1} and "
                                   f"watch_body one label per watched node ({len(watch)} ids, {len(body)} labels)")
            order = np.argsort(body, kind="stable")
            self.watch, self.watch_body = watch, body
            self._points = None
            self._order = order
            self._starts = np.flatnonzero(np.r_[True, np.diff(body[order]) != 0]) if len(body) else np.zeros(0, np.int64)
        if "record_sets" in spec:
            names = list(spec["record_sets"])
            missing = [n for n in names if n not in sets]
            if missing:
                raise InvalidInput(f"fem.setProperty(step_window): record_sets {missing} are not node sets "
                                   f"of the problem ({list(sets)})")
            self.record_sets = {str(n): np.asarray(sets[n], np.int64) for n in names}
        if "energy_every" in spec:
            self.energy_every = max(0, int(spec["energy_every"]))
        if "energy_last" in spec:
            self.energy_last = int(spec["energy_last"])
        return self

    def energy_due(self, n: int) -> bool:
        return bool(self.energy_every) and ((n - 1) % self.energy_every == 0 or n == self.energy_last)

    def moved(self, disp: np.ndarray) -> float:
        """The sum over the watched bodies of their largest node displacement ``disp`` (w, 3)."""
        d = np.sqrt((disp * disp).sum(axis=1))
        return float(np.maximum.reduceat(d[self._order], self._starts).sum()) if len(d) else 0.0


def advance(app: Any, tstep: TimeStep) -> dict[str, Any]:
    """Up to ``window.steps`` explicit steps from ``tstep`` (see the module docstring); returns the records."""
    win: StepWindow = app.window
    m = app.model
    dt, first = float(tstep.dt), int(tstep.number)
    k_max = max(1, win.steps)
    means = {name: np.empty((k_max, 3)) for name in win.record_sets}
    energy = np.full((k_max, 3), np.nan) if win.energy_every else None
    if win._points is None:             # the watched nodes' reference positions, gathered once per watch set
        win._points = app.problem.points[win.watch]
    points = win._points
    start = app.u.reshape(-1, 3).take(win.watch, axis=0)
    current = start
    stopped, k = "steps", 0
    for j in range(k_max):
        ts = tstep if j == 0 else TimeStep(first + j, tstep.time + j * dt, dt, tstep.targetTime)
        cd = app._explicit_prepare(ts)
        u = cd.u
        for name, rows in win.record_sets.items():
            means[name][j] = u.reshape(-1, 3)[rows].mean(axis=0)
        due = energy is not None and win.energy_due(first + j)
        if due:
            state_time = ts.time - dt
            energy[j, 1] = 0.5 * u @ (m.stiffness @ u)
            energy[j, 2] = -m.load(state_time) @ u
            w_before = cd.w.copy()
        app._explicit_advance(cd, ts)
        if due:
            v = (w_before + cd.w) / (2.0 * dt)
            energy[j, 0] = 0.5 * v @ (m.lumped_mass * v)
        previous, current = current, app.u.reshape(-1, 3).take(win.watch, axis=0)
        k = j + 1
        if win.gap is not None and win.moved(current - start) >= win.gap:
            stopped = "gap"
            break
    records: dict[str, Any] = {
        "first": first, "steps": k, "stopped": stopped,
        "mean_displacement": {name: v[:k] for name, v in means.items()}, "position": points + current}
    if k > 1:                 # after one step the caller's last positions are the previous ones
        records["previous_position"] = points + previous
    if energy is not None and not np.isnan(energy[:k, 0]).all():     # not when no step of it was due
        records["energy"] = energy[:k]
    return records
