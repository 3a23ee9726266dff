"""MuPIF's own transport as a peer row of ``mupif-lite bench transport``: Pyro5 with the serpent
serializer, a daemon on 127.0.0.1 in a child process (``python -m mupif_lite.bench_pyro5 PORT``),
reached by its URI (no name server). Fields travel as MuPIF sends them, ``{"arr": a.tolist()}``, and
as raw bytes (which serpent carries base64-encoded). Needs the ``bench`` extra (``pip install Pyro5``).
"""
from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

import numpy as np

OBJECT_ID = "mupif_lite.bench"


class BenchApp:
    """The served object: a tiny call and fields of a requested size, both ways.

    >>> app = BenchApp(); app.getCriticalTimeStep(), len(app.getFieldList(80)["arr"]), len(app.getFieldBytes(80))
    (0.5, 10, 80)
    """

    def __init__(self) -> None:
        self._sources: dict[int, np.ndarray] = {}
        self.stored: np.ndarray | None = None

    def _source(self, nbytes: int) -> np.ndarray:
        if nbytes not in self._sources:
            self._sources[nbytes] = np.random.rand(nbytes // 8)
        return self._sources[nbytes]

    def getCriticalTimeStep(self) -> float:
        return 0.5

    def getFieldList(self, nbytes: int) -> dict[str, Any]:
        return {"arr": self._source(nbytes).tolist()}

    def setFieldList(self, field: dict[str, Any]) -> int:
        self.stored = np.asarray(field["arr"], dtype=np.float64)
        return int(self.stored.size)

    def getFieldBytes(self, nbytes: int) -> bytes:
        return self._source(nbytes).tobytes()

    def setFieldBytes(self, data: Any) -> int:
        import serpent
        self.stored = np.frombuffer(serpent.tobytes(data), dtype=np.float64)
        return int(self.stored.size)


def serve(port: int) -> None:
    import Pyro5.api
    cls = Pyro5.api.expose(BenchApp)
    with Pyro5.api.Daemon(host="127.0.0.1", port=port) as daemon:
        daemon.register(cls(), OBJECT_ID)
        print("ready", flush=True)
        daemon.requestLoop()


class Pyro5Peer:
    """The client side: starts the daemon process and calls it the way a MuPIF workflow would.

    >>> from mupif_lite.transport import free_tcp_port
    >>> peer = Pyro5Peer(free_tcp_port())
    >>> peer.tiny(), bool((peer.get_list(800) == peer.get_bytes(800)).all())
    (0.5, True)
    >>> peer.close()
    """

    def __init__(self, port: int, start_timeout: float = 20.0):
        import Pyro5.api
        self.proc = subprocess.Popen([sys.executable, "-m", "mupif_lite.bench_pyro5", str(port)],
                                     stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "ready":
            self.proc.kill()
            raise RuntimeError("the Pyro5 daemon did not start")
        self.proxy = Pyro5.api.Proxy(f"PYRO:{OBJECT_ID}@127.0.0.1:{port}")
        self.proxy._pyroSerializer = "serpent"
        deadline = time.monotonic() + start_timeout
        while True:
            try:
                self.proxy._pyroBind()
                break
            except Exception:
                if time.monotonic() > deadline:
                    self.close()
                    raise
                time.sleep(0.05)

    def tiny(self) -> float:
        return self.proxy.getCriticalTimeStep()

    def get_list(self, nbytes: int) -> np.ndarray:
        return np.asarray(self.proxy.getFieldList(nbytes)["arr"], dtype=np.float64)

    def set_list(self, a: np.ndarray) -> None:
        self.proxy.setFieldList({"arr": a.tolist()})

    def get_bytes(self, nbytes: int) -> np.ndarray:
        import serpent
        return np.frombuffer(serpent.tobytes(self.proxy.getFieldBytes(nbytes)), dtype=np.float64)

    def set_bytes(self, a: np.ndarray) -> None:
        self.proxy.setFieldBytes(a.tobytes())

    def close(self) -> None:
        try:
            self.proxy._pyroRelease()
        except Exception:
            pass
        self.proc.kill()
        self.proc.wait()


def available() -> bool:
    import importlib.util
    return all(importlib.util.find_spec(m) is not None for m in ("Pyro5", "serpent"))


if __name__ == "__main__":
    serve(int(sys.argv[1]))
