"""The RVE farm: periodic DEM RVEs of many Gauss points on a pool of DEM app processes.

- Each worker is one DEM app (a process, or in-process for tests) holding many RVE scenes (objectID);
  the RVEs are placed by cost (spheres x evaluations, longest first onto the least loaded worker) and
  every worker gets ONE batch per Newton iteration, all workers at once (``call_async``).
- Deduplication (``dedup=True``): a Gauss point's RVE answer depends only on its RVE (material, packing
  seed: :attr:`workflows.multiscale_rve.MaterialRve.key`) and its strain history. The strains an RVE
  gets are first rounded to a grid of ``strain_quantum`` (1e-15 absolute: far below any strain that
  matters, and above the FEM's round-off, 1e-19 in the seed scene); Gauss points with the same RVE key,
  the same committed history key and bit-identical rounded trial strains share one computation. The
  history key is a SHA-256 chain over the exact bytes of the strains the RVE was driven to, so the
  grouping is exact (a hash of the inputs, no tolerance). Two strains within round-off that straddle a
  grid line stay apart (a missed share, never a wrong one; probability ~ round-off / quantum).
  Rounding matters because a random packing amplifies input differences: strains 1e-19 apart gave
  stresses 6e-11 apart after one step (relaxation to 1e-9) and more later.
- Commit / rollback through the API: before every trial strain the RVE is restored
  (``state_action`` 'restore') to its committed state; :meth:`RveFarm.commit` (a converged load step)
  snapshots every RVE. A group that splits at a commit (two different converged strains from one
  committed state) gets a new RVE that is replayed through the committed history (deterministic: it
  reaches the same state bit for bit).
- The packing's prestress is subtracted: stress out = RVE stress - its stress at zero macro strain.
- A lost worker (its app died: AppDied; or, for placed apps, the proxy's ``lost`` report from the
  placement monitor: liveliness or heartbeat) is dropped and its live RVEs are re-placed on the
  remaining workers and replayed there from their committed macro-strain history, which the farm keeps
  on the workflow side (initialize, relax at zero, then restore / strain / relax / snapshot per committed
  step: deterministic, so the same state bit for bit); the interrupted call is then redone for those
  RVEs only. Each loss is in :attr:`RveFarm.losses`. A second loss during a recovery, or the loss of the
  last worker, ends the run with an AppDied naming every loss.
"""
from __future__ import annotations

import hashlib
import os
import sys
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mupif_lite.errors import AppDied, InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.property import Property
from mupif_lite.timestep import TimeStep

TANGENTS = ("analytical", "numerical", "none")
LOST_POLL_S = 0.05       # how often a pending batch checks its worker's loss report
LOSS_REPORT_WAIT_S = 5.0  # after an AppDied, how long the loss report of a placed app may take (lease 2 s + log)


class WorkersLost(AppDied):
    """Some workers were lost during a farm call (``lost``: index -> report; ``done``: the other workers'
    replies). The farm recovers from it; code outside the farm that waits through ``_wait`` sees an AppDied."""

    def __init__(self, lost: dict[int, str], done: dict[int, Any]):
        super().__init__("RVE farm workers lost: " + "; ".join(f"{w}: {r}" for w, r in sorted(lost.items())))
        self.lost, self.done = lost, done


@dataclass(frozen=True)
class RvePoint:
    """The RVE of one Gauss point: a key (material + packing) and the Scene.to_dict() that realises it."""

    key: str
    scene: dict = field(hash=False, compare=False)
    cost: float = 0.0            # 0: the number of spheres


@dataclass
class _Run:
    """One RVE computation: a scene on a worker, its committed strain history (as a hash chain)."""

    point: RvePoint
    worker: int
    object_id: str
    history: list[np.ndarray]
    history_key: str
    prestress: np.ndarray | None = None
    evaluations: int = 0

    @property
    def cost(self) -> float:
        return self.point.cost or float(len(self.point.scene["spheres"]["radius"]))


def chain(key: str, strain: np.ndarray) -> str:
    """The history key after ``strain``: sha256(previous key + the exact float64 bytes of the strain)."""
    return hashlib.sha256(key.encode() + np.ascontiguousarray(strain, np.float64).tobytes()).hexdigest()[:24]


def _start_batch(proxy: Any, calls: list[tuple]) -> Future:
    """One batch in flight (``call_async``: a remote proxy's runs in a thread, an in-process one at once)."""
    return proxy.call_async("batch", calls)


def default_workers() -> int:
    """One DEM process per core."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def threads_per_worker(n: int) -> int:
    """numba threads of each of ``n`` DEM workers so that n x threads does not exceed the cores: 1 with one
    worker per core (the default), more when fewer workers share the machine."""
    return max(1, default_workers() // max(1, int(n)))


def start_workers(apps: Any, n: int | None = None, backend: str = "builtin", prefix: str = "rve-worker",
                  threads: int | None = None) -> list:
    """``n`` DEM apps from an AppSet, ``threads`` numba threads each (default :func:`threads_per_worker` on
    this machine, so the farm never oversubscribes the cores; 1 on a Dask cluster). Default ``n``: one per core; on a Dask cluster
    (``apps.mode == "dask"``) one per ``dem`` slot (workers started with ``--resources dem=K``), each app
    taking one slot, or else one per worker offering dem, spread round-robin over those workers."""
    placements: list[dict[str, Any]] = []
    if apps.mode == "dask":
        slots = apps.capacity("dem")
        hosts = apps.placement.candidates("dem")
        n = (slots or len(hosts)) if n is None else int(n)
        placements = [{"resources": {"dem": 1}} if slots else {"worker": hosts[i % len(hosts)]} for i in range(max(n, 0))]
    n = default_workers() if n is None else int(n)
    if n < 1:
        raise InvalidInput(f"start_workers: the number of workers must be >= 1, got {n}")
    t = (1 if apps.mode == "dask" else threads_per_worker(n)) if threads is None else int(threads)
    if t < 1:
        raise InvalidInput(f"start_workers: threads per worker must be >= 1, got {t}")
    env = {"NUMBA_NUM_THREADS": str(t), "OMP_NUM_THREADS": str(t)}
    options = [dict(placements[i] if placements else {}, **({"env": env} if apps.mode != "inprocess" else {}))
               for i in range(n)]
    return [apps.get("dem", name=f"{prefix}-{os.getpid()}-{i}", args=["--threads", str(t), "--backend", backend], **options[i])
            for i in range(n)]


class RveFarm:
    """Gauss-point RVEs on ``workers`` (DEM app proxies); see the module docstring for the rules.

    ``tangent``: 'analytical' (eq. 17), 'numerical' (difference of the relaxed RVE, strain step
    ``tangent_delta``, default the DEM app's, ``tangent_scheme`` 'forward' or 'central') or 'none' (stress only). ``dem_options`` go to every DEM initialize (strain_steps,
    relax_tol, ...).

    Example (a frictionless simple cubic lattice RVE of 27 spheres, in-process; E = kN/d = 5e7 Pa)::

    >>> import numpy as np
    >>> from apps.dem_app.packing import simple_cubic
    >>> from apps.dem_app.scene import Material, Scene
    >>> from mupif_lite.workflow import AppSet
    >>> sp, cell = simple_cubic(3, 0.001)
    >>> scene = Scene(materials=[Material(young=1e8, poisson=0.0)], spheres=sp, cell=cell).to_dict()
    >>> with AppSet("inprocess") as apps:
    ...     farm = RveFarm([apps.get("dem")], tangent="analytical")
    ...     farm.add_points([RvePoint("lattice", scene)] * 4)
    ...     s, d = farm.evaluate(np.tile([0, 0, -1e-4, 0, 0, 0], (4, 1)))
    ...     farm.commit()
    ...     (farm.gauss_points, farm.rve_runs, round(float(s[0, 2]) / -1e-4 / 5e7, 9))
    (4, 1, 1.0)
    """

    def __init__(self, workers: list[Any], tangent: str = "analytical", dedup: bool = True,
                 strain_quantum: float = 1e-15, tangent_delta: float | None = None, tangent_scheme: str = "forward",
                 **dem_options: Any):
        if not workers:
            raise InvalidInput("RveFarm: give at least one DEM worker")
        if tangent not in TANGENTS:
            raise InvalidInput(f"RveFarm.tangent: {tangent!r} is not one of {TANGENTS}")
        if not strain_quantum > 0:
            raise InvalidInput(f"RveFarm.strain_quantum: must be > 0, got {strain_quantum}")
        self.workers = list(workers)
        self.tangent, self.dedup, self.quantum = tangent, bool(dedup), float(strain_quantum)
        self.dem_options = dict(dem_options, tangent="numerical" if tangent == "numerical" else "analytical",
                                tangent_scheme=tangent_scheme)
        if tangent_delta is not None:
            self.dem_options["tangent_delta"] = float(tangent_delta)
        self.points: list[RvePoint] = []
        self.gp_run: list[_Run] = []             # the committed run of each Gauss point
        self.runs: list[_Run] = []
        self.load = [0.0] * len(self.workers)
        self._trial: list[tuple[_Run, np.ndarray]] | None = None
        self.rve_evaluations = 0                 # RVE solves (one per distinct trial strain)
        self._next_id = 0
        self.compute_s = [0.0] * len(self.workers)   # each worker's compute_time (cumulative, its own clock)
        self.critical_s = 0.0                    # sum over farm calls of the busiest worker's compute
        self.alive = [True] * len(self.workers)
        self.losses: list[dict[str, Any]] = []  # one per lost worker: its name, the report, the RVEs moved
        self._recovering = False

    # --- setup ---------------------------------------------------------------------------------------
    def add_points(self, points: list[RvePoint]) -> None:
        """One RVE per Gauss point (rows in order); identical keys share a run when dedup is on."""
        shared: dict[str, _Run] = {}
        new = []
        for p in points:
            start = chain(p.key, np.zeros(0))
            if self.dedup and start in shared:
                self.gp_run.append(shared[start])
            else:
                run = self._new_run(p, [], start, place=False)
                shared[start] = run
                new.append(run)
                self.gp_run.append(run)
            self.points.append(p)
        self._place(new)
        self._start(new)

    def _start(self, runs: list[_Run]) -> None:
        """Create the scenes, relax them at zero macro strain (their stress there is the prestress) and
        take the first committed state. A worker lost meanwhile: its share is created on the others
        first, and all are relaxed in one call (a scene created but not yet strained would be stepped by
        another scene's solveStep on its worker), then the other RVEs it held are replayed."""
        pending, replay = list(runs), []
        while pending:
            futures = {}
            for w in sorted({r.worker for r in pending}):
                scenes = {r.object_id: r.point.scene for r in pending if r.worker == w}
                futures[w] = self.workers[w].call_async("initialize", scenes=scenes, **self.dem_options)
            try:
                self._wait(futures)
                pending = []
            except WorkersLost as exc:
                pending = [r for r in runs if r.worker in exc.lost]
                replay += self._recover(exc.lost, fresh=runs, replay=False)
        stress, _ = self._solve({id(r): (r, np.zeros(6)) for r in runs}, with_tangent=False)
        for r in runs:
            r.prestress = stress[id(r)]
        self._snapshot(runs)
        if replay:
            self._replay_recovered(replay)

    def _snapshot(self, runs: list[_Run]) -> None:
        futures = {}
        for w in sorted({r.worker for r in runs}):
            calls = [("setProperty", Property("state_action", "snapshot"), r.object_id) for r in runs if r.worker == w]
            futures[w] = _start_batch(self.workers[w], calls)
        try:
            self._wait(futures)
        except WorkersLost as exc:
            self._recover(exc.lost)          # the moved RVEs are replayed up to (and snapshotted at) their history

    def _new_run(self, point: RvePoint, history: list[np.ndarray], key: str, place: bool = True) -> _Run:
        run = _Run(point, -1, f"rve{self._next_id}", list(history), key)    # never reused: scenes stay
        self._next_id += 1
        self.runs.append(run)
        if place:
            self._place([run])
        return run

    def _place(self, runs: list[_Run]) -> None:
        for run in sorted(runs, key=lambda r: -r.cost):       # longest first onto the least loaded worker
            w = int(np.argmin([load if ok else np.inf for load, ok in zip(self.load, self.alive)]))
            run.worker = w
            self.load[w] += run.cost

    # --- Newton iterations ---------------------------------------------------------------------------
    def evaluate(self, strains: np.ndarray, with_tangent: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Stress (n, 6) minus prestress and tangent (n, 6, 6) (None for tangent 'none' or without
        ``with_tangent``) of every Gauss point at the trial ``strains`` (n, 6), each RVE restored to its
        committed state first."""
        with_tangent = with_tangent and self.tangent != "none"
        strains = np.asarray(strains, float)
        if strains.shape != (len(self.points), 6):
            raise InvalidInput(f"RveFarm.evaluate: strains must be ({len(self.points)}, 6), got {strains.shape}")
        if not np.all(np.isfinite(strains)):
            raise InvalidInput("RveFarm.evaluate: strains must be finite")
        rounded = self.rounded(strains)
        groups: list[tuple[_Run, np.ndarray, list[int]]] = []
        index: dict[tuple, int] = {}
        for g, (run, eps) in enumerate(zip(self.gp_run, rounded)):
            key = (run.history_key, id(run), eps.tobytes()) if self.dedup else (g,)
            if key in index:
                groups[index[key]][2].append(g)
            else:
                index[key] = len(groups)
                groups.append((run, eps.copy(), [g]))
        stress, tangent = self._solve({k: (run, eps) for k, (run, eps, _) in enumerate(groups)},
                                      with_tangent=with_tangent)
        s_out = np.zeros((len(self.points), 6))
        d_out = np.zeros((len(self.points), 6, 6)) if with_tangent else None
        for k, (run, _, members) in enumerate(groups):
            s_out[members] = stress[k] - run.prestress
            if d_out is not None:
                d_out[members] = tangent[k]
        self._trial = [(run, eps) for run, eps, _ in groups]
        self._trial_of_gp = np.empty(len(self.points), np.int64)
        for k, (_, _, members) in enumerate(groups):
            self._trial_of_gp[members] = k
        return s_out, d_out

    def rounded(self, strains: np.ndarray) -> np.ndarray:
        """The strains as the RVEs get them: on the ``strain_quantum`` grid (+ 0.0: no -0.0 bytes)."""
        return np.round(np.asarray(strains, float) / self.quantum) * self.quantum + 0.0

    def _solve(self, jobs: dict[Any, tuple[_Run, np.ndarray]], with_tangent: bool):
        """Restore + strain + solveStep + stress (+ tangent) for every job; one run may have several jobs
        (rounds: one solveStep per round). One batch per worker, all workers at once."""
        rounds: dict[int, list[list[tuple[Any, _Run, np.ndarray]]]] = {}
        seen: dict[int, int] = {}
        for k, (run, eps) in jobs.items():
            r = seen.get(id(run), 0)
            seen[id(run)] = r + 1
            per = rounds.setdefault(run.worker, [])
            while len(per) <= r:
                per.append([])
            per[r].append((k, run, eps))
        futures, order = {}, {}
        for w, per in rounds.items():
            calls: list[tuple] = []
            keys: list[tuple[Any, str]] = []
            for jobs_r in per:
                for _, run, eps in jobs_r:
                    if run.prestress is not None:          # the committed state (taken at every commit)
                        calls.append(("setProperty", Property("state_action", "restore"), run.object_id))
                    calls.append(("setField", Field("macro_strain", eps.reshape(1, 6), Location.GLOBAL), run.object_id))
                calls.append(("solveStep", TimeStep(0, 0.0, 1.0)))
                for k, run, _ in jobs_r:
                    calls.append(("getField", "rve_stress", 0.0, run.object_id))
                    keys.append((k, "stress"))
                    if with_tangent:
                        calls.append(("getField", "rve_tangent", 0.0, run.object_id))
                        keys.append((k, "tangent"))
                    run.evaluations += 1
            calls.append(("getProperty", "compute_time", 0.0))
            futures[w] = _start_batch(self.workers[w], calls)
            order[w] = [i for i, c in enumerate(calls) if c[0] == "getField"], keys
        lost_jobs: dict[Any, tuple[_Run, np.ndarray]] = {}
        stress_done: dict[Any, np.ndarray] = {}
        try:
            results = self._wait(futures)
        except WorkersLost as exc:
            results = exc.done
            lost_jobs = {k: (run, eps) for w in exc.lost for per in rounds[w] for k, run, eps in per}
            unstarted = {k for k, (run, _) in lost_jobs.items() if run.prestress is None}
            self._recover(exc.lost)          # their RVEs now sit, at their committed state, on other workers
            for k in unstarted:              # a prestress solve: the replay has just done it, the same way
                stress_done[k] = lost_jobs.pop(k)[0].prestress
        increments = [float(out[-1].value) - self.compute_s[w] for w, out in results.items()]
        self.critical_s += max(increments, default=0.0)
        stress, tangent = dict(stress_done), {}
        for w, out in results.items():
            idx, keys = order[w]
            for i, (k, what) in zip(idx, keys):
                (stress if what == "stress" else tangent)[k] = np.asarray(out[i].values, float).reshape(
                    (6,) if what == "stress" else (6, 6))
            self.compute_s[w] = float(out[-1].value)
        self.rve_evaluations += len(jobs) - len(lost_jobs) - len(stress_done)
        if lost_jobs:                        # the interrupted solves, redone where their RVEs went
            s2, t2 = self._solve(lost_jobs, with_tangent)
            stress.update(s2)
            tangent.update(t2)
        return stress, tangent

    def commit(self) -> None:
        """The load step converged at the last evaluated strains: every Gauss point's history takes its
        trial strain, and every RVE state is snapshotted (what the next trial is restored to)."""
        if self._trial is None:
            raise InvalidInput("RveFarm.commit: evaluate() first")
        rounds: dict[int, list[int]] = {}          # run -> its trials in round order
        for k, (run, _) in enumerate(self._trial):
            rounds.setdefault(id(run), []).append(k)
        target: dict[int, _Run] = {}
        replay: list[_Run] = []
        for ks in rounds.values():
            run = self._trial[ks[0]][0]
            target[ks[-1]] = run                       # a run's state is that of its last round
            for k in ks[:-1]:
                target[k] = self._new_run(run.point, run.history, run.history_key)
                replay.append(target[k])
        for k, (_, eps) in enumerate(self._trial):
            target[k].history.append(eps.copy())
            target[k].history_key = chain(target[k].history_key, eps)
        self.gp_run = [target[int(k)] for k in self._trial_of_gp]
        # every run keeps the Gauss points of its last round, so no run is ever left unused
        self._snapshot([r for r in self.runs if all(r is not x for x in replay)])
        if replay:
            self._replay(replay)
        self._trial = None

    def _replay(self, runs: list[_Run]) -> None:
        """Bring new runs to their committed history the way the original got there: from each committed
        state, restore, the next strain, relax, snapshot (deterministic, so the same state bit for bit)."""
        self._start(runs)
        for j in range(max(len(r.history) for r in runs)):
            todo = [r for r in runs if j < len(r.history)]
            self._solve({id(r): (r, r.history[j]) for r in todo}, with_tangent=False)
            self._snapshot(todo)

    def finish_step(self, tstep: TimeStep) -> None:
        """finishStep on every worker (the DEM app writes its VTU/PVD series when given an out_dir)."""
        if self.dem_options.get("out_dir"):
            try:
                self._wait({w: _start_batch(p, [("finishStep", tstep)]) for w, p in enumerate(self.workers) if self.alive[w]})
            except WorkersLost as exc:
                self._recover(exc.lost)

    # --- plumbing ------------------------------------------------------------------------------------
    def _wait(self, futures: dict[int, Future]) -> dict[int, Any]:
        """Every worker's reply; a worker found lost meanwhile (AppDied, or its proxy's ``lost`` report:
        a frozen or cut-off app never replies) raises :class:`WorkersLost` once the others replied."""
        out, lost, first_error = {}, {}, None
        for w, fut in futures.items():
            while True:
                report = getattr(self.workers[w], "lost", None)
                if report:
                    lost[w] = report
                    break
                try:
                    out[w] = fut.result(timeout=LOST_POLL_S)
                    break
                except TimeoutError:
                    continue
                except AppDied as exc:           # a placed app's monitor writes who, where and the log tail
                    wait_lost = getattr(self.workers[w], "wait_lost", None)
                    lost[w] = (wait_lost(LOSS_REPORT_WAIT_S) if wait_lost else None) or str(exc)
                    break
                except Exception as exc:                # noqa: BLE001 - the first failure is raised after all replied
                    first_error = first_error or exc
                    break
        if first_error is not None:
            raise first_error
        if lost:
            raise WorkersLost(lost, out)
        return out

    def _live_runs(self) -> list[_Run]:
        """The runs the Gauss points use (committed states to keep); older ones are never used again."""
        return list({id(r): r for r in self.gp_run}.values())

    def _recover(self, lost: dict[int, str], fresh: list[_Run] = (), replay: bool = True) -> list[_Run]:
        """Drop the lost workers, re-place their live RVEs on the others and replay them there from their
        committed history (``fresh``: runs the caller is starting, re-placed only; ``replay=False``: the
        caller replays the returned runs later)."""
        moved = [r for r in self._live_runs() if r.worker in lost]
        if self._trial is not None:          # an evaluated, not yet committed step: its trial runs too
            moved += [r for r, _ in self._trial if r.worker in lost and all(r is not m for m in moved)]
        moved += [r for r in fresh if r.worker in lost and all(r is not m for m in moved)]
        for w, report in lost.items():
            self.alive[w] = False
            signals = getattr(getattr(self.workers[w], "placed", None), "signals", None) or {}
            self.losses.append({"worker": self.worker_name(w), "report": report, "recovered_at": time.time(),
                                "detected_at": min(signals.values(), default=time.time()), "signals": dict(signals),
                                "moved": sum(r.worker == w for r in moved)})
        if self._recovering or not any(self.alive):
            raise AppDied("RVE farm: " + ("a second worker was lost during a recovery" if self._recovering else
                                          "no worker left") + "; losses:\n" + "\n".join(
                f"- {x['worker']}: {x['report']}" for x in self.losses))
        for r in self.runs:
            if r.worker in lost:
                r.worker, r.prestress = -1, None       # their scenes went with the worker
        self._place(moved)
        print(f"RVE farm: lost {', '.join(f'{self.worker_name(w)} ({lost[w]})' for w in lost)}; {len(moved)} RVEs moved to "
              f"{', '.join(self.worker_name(w) for w in range(len(self.workers)) if self.alive[w])}",
              file=sys.stderr, flush=True)
        todo = [r for r in moved if all(r is not f for f in fresh)]
        if replay and todo:
            self._replay_recovered(todo)
        return todo

    def _replay_recovered(self, runs: list[_Run]) -> None:
        self._recovering = True
        try:
            self._replay(runs)
        finally:
            self._recovering = False

    def worker_name(self, w: int) -> str:
        return str(getattr(self.workers[w], "name", w))

    # --- what the workflow reports -------------------------------------------------------------------
    @property
    def gauss_points(self) -> int:
        return len(self.points)

    @property
    def rve_runs(self) -> int:
        """Distinct RVE computations now (a shared one counts once)."""
        return len({id(r) for r in self.gp_run})

    def locations(self) -> dict[str, str]:
        """Where each worker runs: its Dask worker address when placed on a cluster, else "local"."""
        return {self.worker_name(w): str(getattr(p, "worker", "") or "local") for w, p in enumerate(self.workers)}

    def placement(self) -> dict[str, int]:
        return {self.worker_name(w): sum(1 for r in self.runs if r.worker == w) for w in range(len(self.workers))}
