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

The records: ``{"first", "steps", "stopped" ("gap" | "steps"), "increments_ahead" (steps so far that used
a product formed ahead), "mean_displacement": {set: (k, 3)},
"energy": (k, 3), "position": (w, 3) the watched nodes after the last step, "previous_position": (w, 3) one
step before (windows of more than one step), "compute_time"}`` (the app's compute_time, so a caller needs no call for it).

Fewer positions (a contact detection with a Verlet list reads only the nodes of its candidate pairs until its
next rebuild; :meth:`apps.dem_app.surface_contact.ElementSurfaces.node_rows`):

- ``rows`` (increasing rows of ``watch``, or None: all) and ``rows_version`` (echoed): the records' positions
  are only those rows, with ``motion`` of ALL watched nodes at the last step's state x (previous state x'):
  ``finite``, ``worst`` (the row of the largest |x - x'|, the first of equals), ``step`` (that move), ``moved``
  (the largest |x - built|), ``moved_body`` (each body's largest, bodies in increasing label), ``full`` and
  ``rows_version``; the same arithmetic on the same positions as the detection's own check, so the same bits;
- ``built`` (w, 3): the positions the list was built at; ``rebuild_moved`` (m): when ``moved`` exceeds it the
  detection rebuilds its list and needs all positions: the records then hold all rows (``full``), and
  ``built`` becomes those positions (the ones the list is rebuilt at);
- ``previous`` (bool, default True): ``previous_position`` when the window had more than one step (or the
  records are ``full``, with rows); False: never (a detection without friction needs none beside motion).

Work ahead: ``ahead`` (bool, default False): after a solveStep the app forms the next step's product with
K (and, when the next step's energy is due, its strain energy) as soon as it has replied (:func:`work_ahead`,
which the server calls), while the caller detects contact on the positions it got; the next step re-forms
only the rows of the force it was given (:class:`.solvers.CentralDifference`), so the bits are those of a
run without it. ``rest_step`` (int or None): no work ahead after a solveStep that ends at this step (the
caller will not call again soon: a checkpoint, the run's end), so nothing is left computing. In-process
nothing calls work_ahead: the next step forms the product itself.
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

SPEC_KEYS = ("steps", "gap", "watch", "watch_body", "record_sets", "energy_every", "energy_last", "rows", "rows_version",
             "built", "rebuild_moved", "previous", "ahead", "rest_step")


def distances(a: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """|a - b| per row of (n, 3) arrays: the sums of ``sqrt(((a - b) ** 2).sum(axis=1))`` (and of the
    detection's node_motion) in the same order, bit for bit, column by column (numpy's reduction over a
    3-long axis costs ~100 ns a row).

    >>> a = np.array([[3.0, 4.0, 12.0], [1.0, 1.0, 1.0]])
    >>> distances(a).tolist(), bool(np.array_equal(distances(a, a / 3), np.sqrt(((a - a / 3) ** 2).sum(axis=1))))
    ([13.0, 1.7320508075688772], True)
    """
    d = a if b is None else a - b
    s = d[:, 0] * d[:, 0]
    s += d[:, 1] * d[:, 1]
    s += d[:, 2] * d[:, 2]
    return np.sqrt(s, out=s)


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
    rows: np.ndarray | None = None
    rows_version: int = -1
    built: np.ndarray | None = None
    rebuild_moved: float = 0.0
    previous: bool = True
    ahead: bool = False
    rest_step: int | None = None

    def __post_init__(self) -> None:
        self._order, self._starts = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self._points: np.ndarray | None = None
        self.armed = False           # a solveStep ended: work_ahead has the next step's product to form
        self._strain_ahead: tuple[Any, int, float] | None = None    # (integrator, state's step, strain energy)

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
            if "rows" not in spec:
                self.rows = None          # rows of another watch set
            if "built" not in spec:
                self.built = None
        if "rows" in spec:
            rows = spec["rows"]
            if rows is not None:
                rows = np.asarray(rows, np.int64).ravel()
                if len(rows) and (rows.min() < 0 or rows.max() >= len(self.watch) or np.any(np.diff(rows) <= 0)):
                    raise InvalidInput(f"fem.setProperty(step_window): rows must increase strictly in 0..{len(self.watch) - 1} "
                                       f"(rows of watch), got {len(rows)} values in {rows.min()}..{rows.max()}")
            self.rows = rows
        if "rows_version" in spec:
            self.rows_version = int(spec["rows_version"])
        if "built" in spec:
            built = np.array(spec["built"], float)
            if built.shape != (len(self.watch), 3):
                raise InvalidInput(f"fem.setProperty(step_window): built must be ({len(self.watch)}, 3) positions of "
                                   f"the watched nodes, got shape {built.shape}")
            built.flags.writeable = False
            self.built = built
        if "rebuild_moved" in spec:
            moved = spec["rebuild_moved"]
            if not (isinstance(moved, (int, float)) and moved >= 0):
                raise InvalidInput(f"fem.setProperty(step_window): rebuild_moved must be a distance >= 0 (m), got {moved!r}")
            self.rebuild_moved = float(moved)
        if "previous" in spec:
            self.previous = bool(spec["previous"])
        if "ahead" in spec:
            if not isinstance(spec["ahead"], (bool, np.bool_)):
                raise InvalidInput(f"fem.setProperty(step_window): ahead must be a bool, got {spec['ahead']!r}")
            self.ahead = bool(spec["ahead"])
            self.armed = self.armed and self.ahead
        if "rest_step" in spec:
            rest = spec["rest_step"]
            if rest is not None and (not isinstance(rest, (int, np.integer)) or isinstance(rest, bool)):
                raise InvalidInput(f"fem.setProperty(step_window): rest_step must be a step number or None, got {rest!r}")
            self.rest_step = None if rest is None else int(rest)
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

    def strain_energy(self, app: Any, cd: Any) -> float:
        """1/2 u.K u of the app's state (step ``app.step``), formed ahead when it was (the same expression)."""
        ahead, self._strain_ahead = self._strain_ahead, None
        if ahead is not None and ahead[0] is cd and ahead[1] == app.step:
            return ahead[2]
        u = cd.u
        return 0.5 * u @ (app.model.stiffness @ u)

    def energy_due(self, n: int) -> bool:
        return bool(self.energy_every) and ((n - 1) % self.energy_every == 0 or n == self.energy_last)

    def row_records(self, x: np.ndarray, x_prev: np.ndarray, k: int) -> dict[str, Any]:
        """The positions ``x`` (all watched nodes) and ``x_prev`` (one step before) as the records give them
        with ``rows``: those rows and the motion of all (see the module docstring)."""
        if self.built is None:
            raise InvalidInput("fem.setProperty(step_window): rows need built (the positions the list was built at)")
        step, moved = distances(x, x_prev), distances(x, self.built)
        worst = int(np.argmax(step)) if len(step) else 0
        moved_max = float(moved.max()) if len(moved) else 0.0
        full = moved_max > self.rebuild_moved
        motion = {"finite": bool(np.isfinite(x).all()), "worst": worst, "step": float(step[worst]) if len(step) else 0.0,
                  "moved": moved_max, "moved_body": np.maximum.reduceat(moved[self._order], self._starts),
                  "full": full, "rows_version": self.rows_version}
        out: dict[str, Any] = {"motion": motion}
        if full:                 # the detection rebuilds its list at x: the next moves count from there
            x.flags.writeable = False
            self.built = x
            out["position"] = x
            if self.previous:
                out["previous_position"] = x_prev
        else:
            out["position"] = x.take(self.rows, axis=0)
            if self.previous and k > 1:
                out["previous_position"] = x_prev.take(self.rows, axis=0)
        return out

    def moved(self, disp: np.ndarray) -> float:
        """The sum over the watched bodies of their largest node displacement ``disp`` (w, 3)."""
        d = distances(disp)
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
            energy[j, 1] = win.strain_energy(app, cd)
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
        "first": first, "steps": k, "stopped": stopped, "increments_ahead": app._explicit.increments_ahead,
        "mean_displacement": {name: v[:k] for name, v in means.items()}}
    if win.rows is not None:
        records.update(win.row_records(points + current, points + previous, k))
    else:
        records["position"] = points + current
        if k > 1 and win.previous:     # after one step the caller's last positions are the previous ones
            records["previous_position"] = points + previous
    if energy is not None and not np.isnan(energy[:k, 0]).all():     # not when no step of it was due
        records["energy"] = energy[:k]
    win.armed = win.ahead and first + k - 1 != win.rest_step
    return records


def work_ahead(app: Any) -> bool:
    """After a windowed solveStep's reply: the next step's product with K, and its strain energy when due
    (see the module docstring); False when there is nothing to do."""
    win: StepWindow | None = app.window
    if win is None or not win.armed or app._explicit is None:
        return False
    win.armed = False
    cd = app._explicit
    cd.prepare_increment()
    if win.energy_due(app.step + 1):
        win._strain_ahead = (cd, app.step, win.strain_energy(app, cd))
    return True
