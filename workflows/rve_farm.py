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
"""
from __future__ import annotations

import hashlib
import os
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mupif_lite.errors import AppDied, InvalidInput
from mupif_lite.field import Field, Location
from mupif_lite.property import Property
from mupif_lite.timestep import TimeStep

TANGENTS = ("analytical", "numerical", "none")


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
    """``n`` DEM apps (default one per core) from an AppSet, ``threads`` numba threads each (default
    :func:`threads_per_worker`, so the farm never oversubscribes the cores)."""
    n = default_workers() if n is None else int(n)
    if n < 1:
        raise InvalidInput(f"start_workers: the number of workers must be >= 1, got {n}")
    t = threads_per_worker(n) if threads is None else int(threads)
    if t < 1:
        raise InvalidInput(f"start_workers: threads per worker must be >= 1, got {t}")
    env = {"NUMBA_NUM_THREADS": str(t), "OMP_NUM_THREADS": str(t)}
    return [apps.get("dem", name=f"{prefix}-{os.getpid()}-{i}", args=["--threads", str(t), "--backend", backend],
                     **({"env": env} if apps.mode == "process" else {})) for i in range(n)]


class RveFarm:
    """Gauss-point RVEs on ``workers`` (DEM app proxies); see the module docstring for the rules.

    ``tangent``: 'analytical' (eq. 17), 'numerical' (difference of the relaxed RVE, strain step
    ``tangent_delta``, ``tangent_scheme`` 'forward' or 'central') or 'none' (stress only). ``dem_options`` go to every DEM initialize (strain_steps,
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
                 strain_quantum: float = 1e-15, tangent_delta: float = 1e-5, tangent_scheme: str = "forward",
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
                                tangent_delta=tangent_delta, tangent_scheme=tangent_scheme)
        self.points: list[RvePoint] = []
        self.gp_run: list[_Run] = []             # the committed run of each Gauss point
        self.runs: list[_Run] = []
        self.load = [0.0] * len(self.workers)
        self._trial: list[tuple[_Run, np.ndarray]] | None = None
        self.rve_evaluations = 0                 # RVE solves (one per distinct trial strain)
        self._next_id = 0
        self.compute_s = [0.0] * len(self.workers)   # each worker's compute_time (cumulative, its own clock)
        self.critical_s = 0.0                    # sum over farm calls of the busiest worker's compute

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
        take the first committed state."""
        futures = {}
        for w in sorted({r.worker for r in runs}):
            scenes = {r.object_id: r.point.scene for r in runs if r.worker == w}
            futures[w] = self.workers[w].call_async("initialize", scenes=scenes, **self.dem_options)
        self._wait(futures)
        stress, _ = self._solve({id(r): (r, np.zeros(6)) for r in runs}, with_tangent=False)
        for r in runs:
            r.prestress = stress[id(r)]
        self._snapshot(runs)

    def _snapshot(self, runs: list[_Run]) -> None:
        futures = {}
        for w in sorted({r.worker for r in runs}):
            calls = [("setProperty", Property("state_action", "snapshot"), r.object_id) for r in runs if r.worker == w]
            futures[w] = _start_batch(self.workers[w], calls)
        self._wait(futures)

    def _new_run(self, point: RvePoint, history: list[np.ndarray], key: str, place: bool = True) -> _Run:
        run = _Run(point, -1, f"rve{self._next_id}", list(history), key)    # never reused: scenes stay
        self._next_id += 1
        self.runs.append(run)
        if place:
            self._place([run])
        return run

    def _place(self, runs: list[_Run]) -> None:
        for run in sorted(runs, key=lambda r: -r.cost):       # longest first onto the least loaded worker
            w = int(np.argmin(self.load))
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
        results = self._wait(futures)
        increments = [float(out[-1].value) - self.compute_s[w] for w, out in results.items()]
        self.critical_s += max(increments, default=0.0)
        stress, tangent = {}, {}
        for w, out in results.items():
            idx, keys = order[w]
            for i, (k, what) in zip(idx, keys):
                (stress if what == "stress" else tangent)[k] = np.asarray(out[i].values, float).reshape(
                    (6,) if what == "stress" else (6, 6))
            self.compute_s[w] = float(out[-1].value)
        self.rve_evaluations += len(jobs)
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
            self._wait({w: _start_batch(p, [("finishStep", tstep)]) for w, p in enumerate(self.workers)})

    # --- plumbing ------------------------------------------------------------------------------------
    def _wait(self, futures: dict[int, Future]) -> dict[int, Any]:
        out, first_error = {}, None
        for w, fut in futures.items():
            try:
                out[w] = fut.result()
            except AppDied as exc:
                first_error = first_error or AppDied(
                    f"RVE farm worker {self.worker_name(w)} (holding {sum(r.worker == w for r in self.runs)} RVEs) "
                    f"died: {exc}")
            except Exception as exc:                # noqa: BLE001 - the first failure is raised after all replied
                first_error = first_error or exc
        if first_error is not None:
            raise first_error
        return out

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

    def placement(self) -> dict[str, int]:
        return {self.worker_name(w): sum(1 for r in self.runs if r.worker == w) for w in range(len(self.workers))}
