"""The thread bench's ceiling reference: T independent one-thread engines at once, in T processes started
together from the same snapshot, each running the same steps. Nothing is shared between them but the host (cores,
caches, memory bus), so T / (their per-process time / one engine's time alone) is the throughput T cores give
this scene: what T threads of one engine could reach at best on this box now.

A worker (``python -m apps.dem_app.pair_ceiling N SNAPSHOT``) builds the bench scene, restores the snapshot
(``save_snapshot``: arrays in an .npz, scalars in a .json; nothing is pickled), says ``ready`` and then, per
``go STEPS`` line on stdin, restores it again, runs one untimed step and STEPS - 1 timed ones on one thread
(the one-chunk engine, as the bench's 1-thread row), and answers ``seconds-per-step state-hash``. It ends at
``quit``, at the end of stdin, or after its own time limit, whatever happens to the bench.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

LIMIT_S = 1800.0          # a worker ends itself after this
READY_TIMEOUT_S = 300.0   # building the scene and loading the compiled kernels


def save_snapshot(snap: dict, base: Path) -> None:
    """``snap`` (BuiltinBackend.snapshot) to base.npz (arrays) and base.json (floats, ints, None)."""
    arrays = {k: v for k, v in snap.items() if isinstance(v, np.ndarray)}
    rest = {k: v for k, v in snap.items() if k not in arrays}
    bad = [k for k, v in rest.items() if not (v is None or isinstance(v, (int, float, bool)))]
    if bad:
        raise ValueError(f"pair ceiling: snapshot entries {bad} are neither arrays nor scalars (a scene with "
                         f"slaves or node targets is not the bench scene)")
    np.savez(base.with_suffix(".npz"), **arrays)
    base.with_suffix(".json").write_text(json.dumps(rest))


def load_snapshot(base: Path) -> dict:
    with np.load(base.with_suffix(".npz"), allow_pickle=False) as z:
        snap = {k: z[k] for k in z.files}
    snap.update(json.loads(base.with_suffix(".json").read_text()))
    return snap


def state_hash(pos: np.ndarray, vel: np.ndarray, angvel: np.ndarray) -> str:
    """Of positions, velocities and angular velocities: equal hashes, bit-identical states."""
    h = hashlib.blake2b(digest_size=16)
    for a in (pos, vel, angvel):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _worker(n: int, base: Path) -> None:
    threading.Timer(LIMIT_S, lambda: os._exit(3)).start()
    from .engine import BuiltinBackend
    from .packing import deposition_scene
    from .thread_bench import timed_from
    from .thread_policy import ThreadGovernor
    snap = load_snapshot(base)
    scene, _ = deposition_scene(n, seed=1)
    backend = BuiltinBackend(scene)
    backend.governor = ThreadGovernor(1, n, adaptive=False)
    backend.restore(snap)
    backend.step(1)                  # kernels loaded, one-chunk layout built
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] != "go":
            break
        per_step = timed_from(backend, snap, int(words[1]))
        print(f"{per_step!r} {state_hash(backend.pos, backend.vel, backend.angvel)}", flush=True)
    os._exit(0)


class IndependentEngines:
    """``count`` worker processes holding the bench scene at ``snap``; :meth:`run` times them at once.

    >>> import tempfile
    >>> from apps.dem_app.engine import BuiltinBackend
    >>> from apps.dem_app.packing import deposition_scene
    >>> b = BuiltinBackend(deposition_scene(300, seed=1)[0])
    >>> with tempfile.TemporaryDirectory() as tmp, IndependentEngines(2, 300, b.snapshot(), Path(tmp)) as pair:
    ...     times, hashes = pair.run(5)
    >>> len(times), hashes[0] == hashes[1], all(t > 0 for t in times)
    (2, True, True)
    """

    def __init__(self, count: int, n: int, snap: dict, tmp: Path):
        base = Path(tmp) / f"pair_ceiling_{n}"
        save_snapshot(snap, base)
        env = dict(os.environ, NUMBA_NUM_THREADS="1")
        self.procs = [subprocess.Popen([sys.executable, "-m", "apps.dem_app.pair_ceiling", str(n), str(base)],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
                      for _ in range(count)]
        try:
            deadline = time.monotonic() + READY_TIMEOUT_S
            for p in self.procs:
                self._expect_line(p, deadline, "ready")
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _expect_line(p: subprocess.Popen, deadline: float, want: str | None = None) -> str:
        out: list = []
        reader = threading.Thread(target=lambda: out.append(p.stdout.readline()), daemon=True)
        reader.start()
        reader.join(max(0.0, deadline - time.monotonic()))
        line = out[0].strip() if out else ""
        if not line or (want is not None and line != want):
            raise RuntimeError(f"pair ceiling: worker {p.pid} answered {line!r} (wanted {want or 'a time'}; "
                               f"exit code {p.poll()})")
        return line

    def run(self, steps: int, timeout_s: float = 600.0) -> tuple[list[float], list[str]]:
        """All workers run ``steps`` from the snapshot at once: (seconds per step of each, final state hashes)."""
        for p in self.procs:
            p.stdin.write(f"go {int(steps)}\n")
            p.stdin.flush()
        deadline = time.monotonic() + timeout_s
        answers = [self._expect_line(p, deadline).split() for p in self.procs]
        return [float(a[0]) for a in answers], [a[1] for a in answers]

    def close(self) -> None:
        for p in self.procs:
            try:
                if p.poll() is None:
                    p.stdin.write("quit\n")
                    p.stdin.close()
                p.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired, ValueError):
                p.kill()
                p.wait()

    def __enter__(self) -> "IndependentEngines":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    _worker(int(sys.argv[1]), Path(sys.argv[2]))
