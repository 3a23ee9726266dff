"""Checkpoint and resume of a coupled run: ONE HDF5 file per run folder with every app's state and the
workflow's own, written atomically every N coupling steps, read back by ``mupif-lite run SCENE --resume DIR``.

What is in ``<run dir>/checkpoint.h5`` (:func:`mupif_lite.io.save_checkpoint`, a temporary file renamed over
the previous one, so a kill while writing leaves the last complete checkpoint):

- ``apps/<role>/<objectID>``: ``getProperty("state", t, objectID)`` of every objectID the app lists in its
  metadata (a DEM app holding several scenes or RVEs has one state per scene), gathered from all apps at
  once (``call_async``);
- ``workflow``: what the workflow itself keeps (step number, rows, its own attributes such as the
  interface displacement or the accelerator's history; see ``workflows.base.Workflow.state_attrs``);
- the attribute ``meta`` (JSON): the workflow's name and the arguments it was started with, so a resume
  needs no other argument, the step, the number of steps and whether the run finished.

The run options (``--checkpoint-every N``, ``--resume DIR``) are set here by ``mupif-lite run`` and read by
the workflow's step loop; this module knows nothing of a particular workflow or app.
"""
from __future__ import annotations

import json
import os
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import MupifError
from .io import load_checkpoint, read_checkpoint_meta, save_checkpoint
from .property import Property

CHECKPOINT_NAME = "checkpoint.h5"
FORMAT = 1


class CheckpointError(MupifError, ValueError):
    """A checkpoint that cannot be used: unreadable, of another scene or app layout, or a finished run."""


@dataclass
class RunOptions:
    """How ``mupif-lite run`` asks the workflow to checkpoint and resume (None: not asked).

    >>> RunOptions(checkpoint_every=100).due(200), RunOptions().due(200)
    (True, False)
    """

    checkpoint_every: int | None = None
    resume: Path | None = None            # the checkpoint file to continue from
    workflow: str | None = None           # the scene / script name and its arguments (stored in the file)
    argv: list[str] = field(default_factory=list)

    def due(self, step: int) -> bool:
        return bool(self.checkpoint_every) and step % int(self.checkpoint_every) == 0


options = RunOptions()


def checkpoint_path(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / CHECKPOINT_NAME


# --- app states -------------------------------------------------------------------------------------
def _wait(futures: dict[str, Future]) -> dict[str, Any]:
    return {role: f.result() for role, f in futures.items()}


def app_objects(apps: dict[str, Any]) -> dict[str, list[Any]]:
    """The objectIDs of each app that has a state (its metadata declares the ``state`` quantity)."""
    metas = _wait({role: app.call_async("getMetadata") for role, app in apps.items()})
    out = {}
    for role, md in metas.items():
        md = md if isinstance(md, dict) else md.to_dict()
        names = [q["name"] for q in md["properties_out"]]
        out[role] = list(md["objects"]) if "state" in names else []
    return out


def gather_app_states(apps: dict[str, Any], time_: float = 0.0) -> dict[str, dict[str, Any]]:
    """``{role: {str(objectID): state tree}}`` of every app, all apps asked at once (one batch each)."""
    objects = app_objects(apps)
    futures = {role: apps[role].call_async("batch", [("getProperty", "state", time_, oid) for oid in oids])
               for role, oids in objects.items() if oids}
    states = _wait(futures)
    return {role: {str(oid): p.value for oid, p in zip(objects[role], states.get(role, []))} for role in objects}


def restore_app_states(apps: dict[str, Any], states: dict[str, dict[str, Any]], source: str) -> None:
    """Give every app its states back (all apps at once); the roles and objectIDs must be the checkpoint's."""
    objects = app_objects(apps)
    if set(objects) != set(states):
        raise CheckpointError(f"{source}: the checkpoint has apps {sorted(states)}, this run {sorted(objects)}")
    for role, oids in objects.items():
        have, saved = sorted(map(str, oids)), sorted(states[role])
        if have != saved:
            raise CheckpointError(f"{source}: app {role!r} has objects {have} here, {saved} in the checkpoint")
    futures = {role: apps[role].call_async("batch", [("setProperty", Property("state", states[role][str(oid)]), oid)
                                                     for oid in oids])
               for role, oids in objects.items() if oids}
    for role, f in futures.items():
        try:
            f.result()
        except MupifError as exc:
            raise CheckpointError(f"{source}: app {role!r} refused its state: {type(exc).__name__}: {exc}") from exc


# --- the file ---------------------------------------------------------------------------------------
def json_array(obj: Any) -> np.ndarray:
    """A JSON-able tree (rows of a run) as one uint8 array: thousands of small dicts as ONE dataset."""
    return np.frombuffer(json.dumps(obj).encode(), np.uint8)


def from_json_array(a: np.ndarray) -> Any:
    return json.loads(np.asarray(a, np.uint8).tobytes().decode())


def write(run_dir: str | os.PathLike, meta: dict[str, Any], workflow_state: dict[str, Any],
          app_states: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Write the checkpoint atomically; returns its size (bytes) and the write time (s)."""
    path = checkpoint_path(run_dir)
    started = time.perf_counter()
    save_checkpoint(path, {"workflow": workflow_state, "apps": app_states}, meta=dict(meta, format=FORMAT))
    return {"bytes": float(path.stat().st_size), "write_s": time.perf_counter() - started}


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's ``meta`` (workflow, argv, step, steps, finished); a clear error for anything else."""
    path = Path(path)
    if path.is_dir():
        path = checkpoint_path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint there (was the run started with --checkpoint-every N "
                              f"and --out {path.parent}?)")
    try:
        meta = read_checkpoint_meta(path)
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: not a readable mupif-lite checkpoint ({type(exc).__name__}: {exc})") from None
    missing = sorted({"workflow", "argv", "step", "steps", "finished", "format"} - set(meta))
    if missing or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint metadata lacks {missing} or has format {meta.get('format')!r} "
                              f"(expected {FORMAT})")
    return meta


def read(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Any]]:
    """(meta, {"workflow": ..., "apps": ...}) of a checkpoint file."""
    meta = read_meta(path)
    try:
        state = load_checkpoint(path)
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: the checkpoint's data cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or set(state) != {"workflow", "apps"}:
        raise CheckpointError(f"{path}: the checkpoint holds {sorted(state) if isinstance(state, dict) else type(state)}, "
                              f"expected workflow and apps")
    return meta, state


# --- `mupif-lite run SCENE --resume DIR` ----------------------------------------------------------------
def _option_values(argv: list[str]) -> dict[str, list[str]]:
    """``--name value...`` groups of an argument list (a flag has no values); positional ones under ''."""
    out: dict[str, list[str]] = {}
    key = ""
    for a in argv:
        if a.startswith("--"):
            name, eq, value = a.partition("=")
            key = name
            out[key] = [value] if eq else []
        else:
            out.setdefault(key, []).append(a)
    return out


def resume_options(target: str, run_dir: str | os.PathLike, extra: list[str]) -> RunOptions:
    """The RunOptions that continue ``run_dir``'s checkpoint of ``target``. Arguments given besides
    ``--resume`` must be the ones the run was started with (they are taken from the checkpoint)."""
    path = checkpoint_path(run_dir)
    meta = read_meta(path)
    if meta["workflow"] != target:
        raise CheckpointError(f"{path}: a checkpoint of {meta['workflow']!r}, not of {target!r}")
    if meta["finished"]:
        raise CheckpointError(f"{path}: the run is finished (step {meta['step']} of {meta['steps']}); nothing to "
                              f"resume (its results are in {Path(run_dir)})")
    stored, given = _option_values(list(meta["argv"])), _option_values(extra)
    conflicts = []
    for k, v in given.items():
        if stored.get(k) != v:
            used = f"the run used {k} {' '.join(stored[k])}".strip() if k in stored else "the run did not use it"
            conflicts.append(f"{k or 'positional'} {' '.join(v)}".strip() + f" ({used})")
    if conflicts:
        raise CheckpointError(f"--resume {run_dir}: arguments that differ from the run's: {'; '.join(conflicts)}; "
                              f"a resume takes the run's own arguments ({' '.join(meta['argv'])}), give none or "
                              f"the same")
    return RunOptions(checkpoint_every=meta.get("checkpoint_every"), resume=path, workflow=target,
                      argv=list(meta["argv"]))


def take_run_options(target: str, argv: list[str]) -> list[str]:
    """For ``mupif-lite run TARGET ARGS``: take ``--checkpoint-every N`` and ``--resume DIR`` out of ARGS, set
    :data:`options`, and return the workflow's arguments (on a resume: the run's own, from its checkpoint)."""
    rest, every, resume_dir = [], None, None
    it = iter(argv)
    for a in it:
        name, eq, value = a.partition("=")
        if name in ("--checkpoint-every", "--resume"):
            value = value if eq else next(it, None)
            if value is None:
                raise CheckpointError(f"{name} needs a value ({'N coupling steps' if name[2] == 'c' else 'the run folder'})")
            if name == "--resume":
                resume_dir = value
            else:
                try:
                    every = int(value)
                except ValueError:
                    raise CheckpointError(f"--checkpoint-every: expected a number of coupling steps, got {value!r}") from None
                if every < 0:
                    raise CheckpointError(f"--checkpoint-every: expected >= 0 coupling steps (0: none), got {every}")
        else:
            rest.append(a)
    global options
    if resume_dir is not None:
        options = resume_options(target, resume_dir, rest)
        if every is not None:
            options.checkpoint_every = every
        return list(options.argv)
    options = RunOptions(checkpoint_every=every, workflow=target, argv=list(rest))
    return rest
