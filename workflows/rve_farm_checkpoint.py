"""Checkpoint and resume of an :class:`~workflows.rve_farm.RveFarm` (the FE² scene's RVEs): the farm's
bookkeeping (which run holds which Gauss point, each run's committed strain history and hash key, its
prestress and worker) and every run's COMMITTED RVE state. A checkpoint is taken after a converged load
step, when every RVE has just been committed (snapshotted), so its current state IS the committed one:
it is read with ``getProperty("state")`` from all workers at once. Resuming: runs that a split made after
the start get their scenes created on their workers, every RVE gets its state back and is committed
again (``state_action`` 'snapshot'), so the next trial restores to exactly what the first run had.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from mupif_lite import checkpoint as ckpt
from mupif_lite.errors import MupifError
from mupif_lite.property import Property

from .rve_farm import RveFarm, _Run, _start_batch


def farm_state(farm: RveFarm) -> dict[str, Any]:
    point_index = {id(p): i for i, p in enumerate(farm.points)}
    run_index = {id(r): i for i, r in enumerate(farm.runs)}
    futures = {w: _start_batch(proxy, [("getProperty", "state", 0.0, r.object_id) for r in farm.runs if r.worker == w])
               for w, proxy in enumerate(farm.workers) if farm.alive[w]}  # a lost worker holds no runs
    states = farm._wait(futures)
    return {
        "workers": len(farm.workers),
        "runs": [{"point": point_index[id(r.point)], "worker": r.worker, "object_id": r.object_id,
                  "history": np.array(r.history, float).reshape(-1, 6), "history_key": r.history_key,
                  "prestress": r.prestress, "evaluations": r.evaluations} for r in farm.runs],
        "gp_run": np.array([run_index[id(r)] for r in farm.gp_run], np.int64),
        "load": list(farm.load), "next_id": farm._next_id, "rve_evaluations": farm.rve_evaluations,
        "states": {str(w): {r.object_id: p.value for r, p in zip([r for r in farm.runs if r.worker == w], out)}
                   for w, out in states.items()}}


def restore_farm(farm: RveFarm, tree: dict[str, Any], source: str) -> None:
    if int(tree["workers"]) != len(farm.workers):
        raise ckpt.CheckpointError(f"{source}: the RVE farm had {tree['workers']} workers, this run has "
                                   f"{len(farm.workers)} (give the same --workers)")
    have = {r.object_id: r for r in farm.runs}
    runs, new = [], []
    for d in tree["runs"]:
        run = have.get(d["object_id"])
        if run is None:
            run = _Run(farm.points[int(d["point"])], int(d["worker"]), str(d["object_id"]), [], "")
            new.append(run)
        run.point, run.worker = farm.points[int(d["point"])], int(d["worker"])
        run.history = [np.array(e) for e in np.asarray(d["history"])]
        run.history_key, run.evaluations = str(d["history_key"]), int(d["evaluations"])
        run.prestress = None if d["prestress"] is None else np.array(d["prestress"])
        runs.append(run)
    farm.runs = runs
    farm.gp_run = [runs[int(i)] for i in tree["gp_run"]]
    farm.load, farm._next_id = [float(x) for x in tree["load"]], int(tree["next_id"])
    farm.rve_evaluations = int(tree["rve_evaluations"])
    if new:     # runs a split made after the start: their scenes (the state comes next)
        farm._wait({w: farm.workers[w].call_async(
            "initialize", scenes={r.object_id: r.point.scene for r in new if r.worker == w}, **farm.dem_options)
            for w in sorted({r.worker for r in new})})
    futures = {}
    for w, states in tree["states"].items():
        calls: list[tuple] = []
        for oid, state in states.items():
            calls += [("setProperty", Property("state", state), oid),
                      ("setProperty", Property("state_action", "snapshot"), oid)]
        futures[int(w)] = _start_batch(farm.workers[int(w)], calls)
    try:
        farm._wait(futures)
    except MupifError as exc:
        raise ckpt.CheckpointError(f"{source}: an RVE worker refused its state: {type(exc).__name__}: {exc}") from exc
