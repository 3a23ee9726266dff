"""The Workflow side of checkpoint and resume (:mod:`mupif_lite.checkpoint` has the file and the apps' side).

A checkpoint after coupling step n holds every app's ``state`` (one per objectID) and the workflow's own:
n, the rows so far, the timers (so wall_s, fem_s, dem_s count both parts of a resumed run) and the
attributes the workflow's classes list in ``state_attrs`` (each must exist at a checkpoint unless also listed
in ``optional_state_attrs``; arrays, scalars, lists, dicts; an object such
as an accelerator is saved as its attributes and restored into the object ``_setup`` made afresh), and
what ``checkpoint_extra()`` returns, given back to ``restore_extra(tree, source)`` after the apps' states
(the FE² workflow's RVE farm, :mod:`workflows.rve_farm_checkpoint`).
Resuming: the scene builds and initialises its workflow and apps exactly as the first run did (its
arguments come from the checkpoint), then :func:`resume` puts the states back and the loop goes on at n + 1.
"""
from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from mupif_lite import Field, InvalidInput, Mesh, Property, TimeStep
from mupif_lite import checkpoint as ckpt

VARS = "$vars"     # an object saved as its attributes
STACKED = "$stacked"   # a list of same-shaped arrays / tuples saved as stacked columns


def run_options(wf: Any) -> ckpt.RunOptions:
    """The run's checkpoint options; --checkpoint-every needs the run folder it writes into."""
    opts = ckpt.options
    if (opts.checkpoint_every or opts.resume is not None) and wf.out_dir is None:
        raise InvalidInput(f"{wf.app_name}: --checkpoint-every / --resume need a run folder (--out DIR): the "
                           f"checkpoint is DIR/{ckpt.CHECKPOINT_NAME}")
    if opts.checkpoint_every is not None and int(opts.checkpoint_every) < 0:
        raise InvalidInput(f"--checkpoint-every must be >= 0 coupling steps (0: none), got {opts.checkpoint_every}")
    return opts


def state_attr_names(wf: Any, which: str = "state_attrs") -> list[str]:
    """The names every class of ``wf`` lists in ``state_attrs`` (or ``optional_state_attrs``), base first."""
    names: list[str] = []
    for cls in reversed(type(wf).__mro__):
        names += [a for a in cls.__dict__.get(which, ()) if a not in names]
    return names


def _listed_by(wf: Any, name: str) -> str:
    return next(c.__name__ for c in type(wf).__mro__ if name in c.__dict__.get("state_attrs", ()))


def check_state_attrs(wf: Any) -> None:
    """A listed state attribute the workflow does not have is an error (a typo, or an attribute a step was
    expected to set) unless the class hierarchy lists it in ``optional_state_attrs`` too (set only by some
    steps: saved when it exists, left as ``_setup`` made it on a resume when it did not)."""
    optional = set(state_attr_names(wf, "optional_state_attrs"))
    missing = [n for n in state_attr_names(wf) if not hasattr(wf, n) and n not in optional]
    if missing:
        listed = ", ".join(f"{n!r} (state_attrs of {_listed_by(wf, n)})" for n in missing)
        raise ckpt.CheckpointError(
            f"{wf.app_name}: no checkpoint written at coupling step {wf.n}: the workflow has no attribute {listed}; "
            f"expected every name in state_attrs to be set by _setup or the steps before a checkpoint (list one "
            f"that only some steps set in optional_state_attrs too); the previous checkpoint, if any, is kept")


def state_attrs(wf: Any) -> dict[str, Any]:
    """The saved form of every listed state attribute the workflow has (:func:`check_state_attrs` first)."""
    return {name: _saved(getattr(wf, name)) for name in state_attr_names(wf) if hasattr(wf, name)}


def _stacked(items: list | tuple) -> dict[str, Any] | None:
    """A long list of same-shaped arrays, or of tuples of scalars / same-shaped arrays (the cantilever's
    stages: (time, displacement) every few steps), as a few stacked arrays: one HDF5 dataset per column
    instead of groups per item (200 stages: 250 ms of writing against 5)."""
    if len(items) < 2 or not isinstance(items, list):
        return None
    rows = [v if isinstance(v, tuple) else (v,) for v in items]
    if not all(isinstance(v, (tuple, np.ndarray)) for v in items) or len({len(r) for r in rows}) != 1:
        return None
    if not all(isinstance(c, (np.ndarray, np.generic, int, float)) for r in rows for c in r):
        return None
    try:
        cols = [np.stack([np.asarray(c) for c in col]) for col in zip(*rows)]
    except ValueError:           # ragged
        return None
    if not all(c.dtype.kind in "biuf" and c.dtype != object for c in cols):
        return None
    return {STACKED: cols, "tuples": isinstance(items[0], tuple)}


def _unstacked(saved: dict[str, Any]) -> list:
    cols = [np.asarray(c) for c in saved[STACKED]]
    rows = [tuple(c[k].item() if c[k].ndim == 0 else np.array(c[k]) for c in cols) for k in range(len(cols[0]))]
    return rows if saved["tuples"] else [r[0] for r in rows]


def _saved(value: Any) -> Any:
    if isinstance(value, (np.ndarray, np.generic, str, int, float, bool, Field, Mesh, TimeStep, Property)) or value is None:
        return value      # what the HDF5 checkpoint holds as it is
    if isinstance(value, dict):
        return {str(k): _saved(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return _stacked(value) or type(value)(_saved(v) for v in value)
    return {VARS: {k: _saved(v) for k, v in vars(value).items()}}


def _restored(current: Any, saved: Any) -> Any:
    if isinstance(saved, dict) and STACKED in saved:
        return _unstacked(saved)
    if isinstance(saved, dict) and VARS in saved:
        for k, v in saved[VARS].items():
            setattr(current, k, _restored(getattr(current, k, None), v))
        return current
    if isinstance(saved, dict):
        return {k: _restored(None, v) for k, v in saved.items()}
    if isinstance(saved, (list, tuple)):
        return type(saved)(_restored(None, v) for v in saved)
    if isinstance(saved, np.ndarray):
        return np.array(saved)
    return saved


def workflow_state(wf: Any) -> dict[str, Any]:
    from .base import json_ready
    busy = wf.timers.busy_seconds()
    return {"n": wf.n, "steps": wf.steps, "rows": ckpt.json_array(json_ready(wf.rows)),
            "wall_s": wf.timers.wall_now(), "compute_s": {role: wf.timers.compute(role) for role in wf.apps},
            **({} if busy is None else {"busy_s": busy}),
            **({"busy_dropped": wf.timers.busy.dropped} if wf.timers.busy is not None and wf.timers.busy.dropped else {}),
            "attrs": state_attrs(wf),
            "extra": wf.checkpoint_extra() if hasattr(wf, "checkpoint_extra") else {}}


def restore_workflow_state(wf: Any, state: dict[str, Any], source: str) -> None:
    if int(state["steps"]) != wf.steps:
        raise ckpt.CheckpointError(f"{source}: a run of {state['steps']} steps, this one has {wf.steps}")
    wf.n = int(state["n"])
    wf.rows = ckpt.from_json_array(state["rows"])
    wf.timers.wall = float(state["wall_s"])
    if wf.timers.busy is not None:         # the union goes on from the saved one (none saved: the apps' sum)
        before = state.get("busy_s", sum(float(v) for v in state["compute_s"].values()))
        wf.timers.use_busy(sorted(wf.timers.busy.roles), float(before))
        wf.timers.busy.dropped = {str(k): int(v) for k, v in state.get("busy_dropped", {}).items()}
    for role, spent in state["compute_s"].items():     # compute(role) goes on from the saved total
        now = wf.timers.latest.get(role, wf.timers.apps.get(role, 0.0))
        wf.timers.apps[role] = now - float(spent)
        wf.timers.latest[role] = now
    optional = set(state_attr_names(wf, "optional_state_attrs"))
    missing = [n for n in state_attr_names(wf) if n not in state["attrs"] and n not in optional]
    if missing:
        raise ckpt.CheckpointError(f"{source}: the checkpoint holds no state attribute {missing} of {wf.app_name} "
                                   f"(it has {sorted(state['attrs'])}): written by another version of the workflow?")
    for name, saved in state["attrs"].items():
        setattr(wf, name, _restored(getattr(wf, name, None), saved))


def write(wf: Any, opts: ckpt.RunOptions) -> dict[str, float]:
    """One checkpoint after step wf.n: the apps' states (all at once) and the workflow's, atomically."""
    check_state_attrs(wf)        # before anything is asked of the apps or written
    started = time.perf_counter()
    apps = ckpt.gather_app_states(wf.apps, wf.time_step(max(wf.n, 1)).time)
    gathered = time.perf_counter() - started
    meta = {"workflow": opts.workflow or wf.app_name, "argv": list(opts.argv if opts.workflow else sys.argv[1:]),
            "step": wf.n, "steps": wf.steps, "finished": wf.n >= wf.steps, "checkpoint_every": opts.checkpoint_every}
    stats = ckpt.write(wf.out_dir, meta, workflow_state(wf), apps)
    stats.update(step=float(wf.n), gather_s=gathered)
    wf.checkpoints.append(stats)
    return stats


def resume(wf: Any, path: Any) -> None:
    """Continue from the checkpoint ``path``: the apps (initialised as in the first run) get their states."""
    meta, state = ckpt.read(path)
    if meta["finished"]:
        raise ckpt.CheckpointError(f"{path}: the run is finished (step {meta['step']} of {meta['steps']})")
    restore_workflow_state(wf, state["workflow"], str(path))
    ckpt.restore_app_states(wf.apps, state["apps"], str(path))
    if hasattr(wf, "restore_extra"):     # what a workflow keeps beyond its apps (the FE² RVE farm)
        wf.restore_extra(state["workflow"]["extra"], str(path))
    print(f"{wf.app_name}: resumed from {path} at coupling step {wf.n} of {wf.steps}", file=sys.stderr, flush=True)


def metrics(checkpoints: list[dict[str, float]]) -> dict[str, float]:
    """Checkpoint cost for the summary: count, size of the last one, mean gather and write times."""
    return {"checkpoint_writes": len(checkpoints), "checkpoint_bytes": checkpoints[-1]["bytes"],
            "checkpoint_gather_s": float(np.mean([c["gather_s"] for c in checkpoints])),
            "checkpoint_write_s": float(np.mean([c["write_s"] for c in checkpoints]))}
