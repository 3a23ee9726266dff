"""Start app processes from a workflow, wait until they serve, stop them on exit, error or Ctrl-C.

    with launch("fem", name="fem1") as fem:      # fem is an AppProxy
        fem.initialize(...)

    with Launcher() as run:                       # several apps sharing one run folder
        fem = run.start("fem"); dem = run.start("dem", args=["--backend", "yade"])

Each app logs to ``<run_dir>/<name>.log``; the path is in every AppDied error. Children get
PR_SET_PDEATHSIG=SIGTERM so a dead workflow leaves no orphans; SHM segments of dead children are removed.
"""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from .errors import AppDied
from .registry import module_for
from .security import ENV_VARS
from .shm import remove_orphan_segments
from .transport import LOCAL_ZENOH_RUNTIME, AppProxy, Node, default_node

_REPO_ROOT = Path(__file__).resolve().parent.parent
STOP_GRACE_S = 3.0


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds process ``pid`` has run, all its threads (Linux ``/proc/<pid>/stat``; OSError
    where that is missing).

    >>> process_cpu_seconds(os.getpid()) >= 0.0
    True
    """
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()       # the name in parentheses may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _tail(path: Path, n: int = 20) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-n:])
    except OSError:
        return ""


class AppProcess:
    def __init__(self, kind: str, name: str, proc: subprocess.Popen, log_path: Path, proxy: AppProxy):
        self.kind, self.name, self.proc, self.log_path, self.proxy = kind, name, proc, log_path, proxy

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, graceful: bool = True) -> int | None:
        if self.alive() and graceful:
            try:
                self.proxy.with_timeout(STOP_GRACE_S).terminate()
            except Exception:
                pass
            try:
                self.proc.wait(STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                pass
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


class Launcher:
    def __init__(self, run_dir: str | os.PathLike | None = None, node: Node | None = None):
        self.run_dir = Path(run_dir) if run_dir else Path(tempfile.mkdtemp(prefix="mupif-run-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.node = node
        self.apps: list[AppProcess] = []

    def start(self, kind: str, name: str | None = None, args: list[str] | tuple[str, ...] = (),
              start_timeout: float = 120.0, env: dict[str, str] | None = None, python: str | None = None,
              **proxy_options: Any) -> AppProxy:
        node = self.node or default_node()
        self.node = node
        module = module_for(kind)
        name = name or f"{kind}-{os.getpid()}-{len(self.apps)}"
        log_path = self.run_dir / f"{name}.log"
        endpoints = node.endpoints
        cmd = [python or sys.executable, "-m", module, "--name", name, "--namespace", node.namespace]
        for e in endpoints:
            cmd += ["--connect", e]
        cmd += list(args)
        child_env = dict(os.environ)
        child_env["PYTHONPATH"] = os.pathsep.join([str(_REPO_ROOT)] + [p for p in child_env.get("PYTHONPATH", "").split(os.pathsep) if p])
        child_env.pop("MUPIF_LITE_LISTEN", None)
        for var, _ in ENV_VARS.values():  # the workflow's own credentials, not the environment's: a workflow
            child_env.pop(var, None)      # that is its own local router admits its apps without any
        child_env.update(node.config.credentials.client_env())
        child_env.setdefault("ZENOH_RUNTIME", LOCAL_ZENOH_RUNTIME)  # one session per app: one Zenoh worker thread
        child_env.update(env or {})
        with open(log_path, "ab") as logf:
            proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=child_env, preexec_fn=_die_with_parent)
        proxy = AppProxy(name, node, log_path=str(log_path), **proxy_options)
        app = AppProcess(kind, name, proc, log_path, proxy)
        self.apps.append(app)
        try:
            node.wait_for_app(name, timeout=start_timeout, is_alive=app.alive)
        except AppDied as exc:
            app.stop(graceful=False)
            raise AppDied(f"{exc} (exit code {proc.returncode}); log {log_path}:\n{_tail(log_path)}") from None
        except BaseException:
            app.stop(graceful=False)
            raise
        return proxy

    def process(self, proxy_or_name: AppProxy | str) -> AppProcess:
        name = proxy_or_name if isinstance(proxy_or_name, str) else proxy_or_name.name
        return next(a for a in self.apps if a.name == name)

    def stop_all(self) -> None:
        for app in reversed(self.apps):
            app.stop()
        if self.apps:
            remove_orphan_segments(min_age_s=0.0)
        self.apps.clear()

    def __enter__(self) -> "Launcher":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop_all()


@contextmanager
def launch(kind: str, name: str | None = None, args: list[str] | tuple[str, ...] = (),
           run_dir: str | os.PathLike | None = None, **options: Any) -> Iterator[AppProxy]:
    """Start one app process and yield its proxy; the process is stopped when the block ends."""
    with Launcher(run_dir) as launcher:
        yield launcher.start(kind, name=name, args=args, **options)
