"""The ``mupif-lite`` command.

    mupif-lite router [--listen tcp/127.0.0.1:7447] [--users F | --mtls ...]   a Zenoh router for apps and
                                                         workflows (off loopback: with authentication)
    mupif-lite serve KIND [--name N] [app options]       serve an app (fem, dem, echo) in this process
    mupif-lite ps [--connect EP] [--all]                 live apps in the namespace (or every namespace)
    mupif-lite run [--debug] WORKFLOW [args]             a workflow script or a built-in scene
        [--cluster tcp://SCHED:8786] [--connect tcp/ROUTER:7447]   ... with its apps placed by Dask
                   [--checkpoint-every N] [--resume DIR]  (checkpoint / resume: mupif_lite.checkpoint)
    mupif-lite dask-worker --scheduler ADDR --offer fem,dem [--resources dem=4] [--connect ...]
    mupif-lite bench transport|fem|dem|scene|farm|load|checkpoint [--json FILE]  benchmarks, each printing a table
    mupif-lite fem check|run DECK ... / mupif-lite dem ...  app tools

App kinds and tools are reached through :mod:`mupif_lite.registry` by module name, in a child process,
so this module imports no app.
"""
from __future__ import annotations

import argparse
import os
import re
import runpy
import secrets
import signal
import sys
import time
import traceback
from pathlib import Path

from .registry import APP_KINDS, SCENES, TOOL_MODULES, is_available, module_for
from .security import add_options as add_credential_options

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def _forward(module: str, argv: list[str]) -> int:
    """Become ``python -m module argv`` (exec, not a child): signals such as SIGTERM then reach the app
    itself, and no process is left behind when this one is stopped."""
    if not is_available(module):
        print(f"mupif-lite: {module} is not installed in this environment", file=sys.stderr)
        return 2
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, "-m", module, *argv])
    return 0  # not reached


def cmd_router(args: argparse.Namespace) -> int:
    from .errors import InvalidInput
    from .security import Credentials, require_auth_off_loopback
    from .transport import Node, TransportConfig, config_from_env, namespace_from_env
    env = config_from_env(default_mode="router")
    listen = args.listen or env.listen or [DEFAULT_ROUTER_LISTEN]
    try:
        creds = Credentials.from_args(args)
        creds.check("router")
        require_auth_off_loopback(listen, creds, insecure=args.insecure)
    except InvalidInput as exc:
        print(f"mupif-lite router: {exc}", file=sys.stderr)
        return 2
    node = Node(TransportConfig(mode="router", listen=listen, connect=args.connect or env.connect,
                                lease_ms=env.lease_ms, credentials=creds), args.namespace or namespace_from_env())
    auth = ", ".join(a for a, on in (("users", creds.users_file), ("mutual TLS", creds.mtls)) if on) or "none"
    print(f"mupif-lite router listening on {', '.join(node.config.listen)} (authentication: {auth}); Ctrl-C stops",
          flush=True)
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    try:
        while not stop["flag"]:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
    return 0


def cmd_serve(args: argparse.Namespace, rest: list[str]) -> int:
    module = module_for(args.kind)
    argv = ["--namespace", args.namespace, *rest] if args.namespace else list(rest)
    if args.name:
        argv = ["--name", args.name, *argv]
    return _forward(module, argv)


def cmd_ps(args: argparse.Namespace) -> int:
    """Live apps of the namespace (``--all``: of every namespace, as ``namespace/name``); the router is
    ``--connect`` or $MUPIF_LITE_CONNECT, credentials from the options or the environment."""
    from .errors import MupifError
    from .security import Credentials
    from .transport import Node, TransportConfig, config_from_env, namespace_from_env
    namespace = args.namespace or namespace_from_env()
    connect = args.connect or config_from_env().connect or [DEFAULT_ROUTER_LISTEN]
    try:
        node = Node(TransportConfig(mode="client", connect=connect, credentials=Credentials.from_args(args)), namespace)
    except MupifError as exc:
        print(f"mupif-lite ps: {exc}", file=sys.stderr)
        return 1
    try:
        names = node.all_apps(timeout=args.timeout) if args.all else node.alive_apps(timeout=args.timeout)
    finally:
        node.close()
    if not names:
        print("no live apps" + ("" if args.all else f" in namespace {namespace!r}"))
    for n in names:
        print(n)
    return 0


def cmd_run(args: argparse.Namespace, rest: list[str]) -> int:
    """Run a workflow; an error ends it with one line on stderr (what failed, at which step, the app's log
    for an app that died) and exit status 1; ``--debug`` prints the traceback first."""
    target = args.workflow
    if args.namespace:
        os.environ["MUPIF_LITE_NAMESPACE"] = args.namespace
    elif not os.environ.get("MUPIF_LITE_NAMESPACE"):  # a namespace of its own: runs sharing a router never meet
        os.environ["MUPIF_LITE_NAMESPACE"] = run_namespace(target)
    if os.environ.get("MUPIF_LITE_CONNECT"):
        print(f"mupif-lite run {target}: namespace {os.environ['MUPIF_LITE_NAMESPACE']} on "
              f"{os.environ['MUPIF_LITE_CONNECT']}", file=sys.stderr, flush=True)
    if target not in SCENES and not Path(target).is_file():
        print(f"mupif-lite run: {target!r} is neither a workflow file nor a built-in scene ({', '.join(SCENES)})",
              file=sys.stderr)
        return 2
    from . import checkpoint
    try:   # --checkpoint-every N, --resume DIR: options of the Workflow base's step loop, not of the scene
        rest = checkpoint.take_run_options(target, rest)
    except checkpoint.CheckpointError as exc:
        print(f"mupif-lite run {target}: {exc}", file=sys.stderr)
        return 2
    sys.argv = [target, *rest]
    try:
        if target in SCENES:
            runpy.run_module(SCENES[target], run_name="__main__", alter_sys=True)
        else:
            runpy.run_path(target, run_name="__main__")
    except KeyboardInterrupt:
        print(f"mupif-lite run {target}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every failure of a run ends in one line (the traceback on --debug)
        if args.debug:
            traceback.print_exc()
        print(run_error_line(target, exc, hint=not args.debug), file=sys.stderr)
        return 1
    return 0


def run_namespace(target: str) -> str:
    """``mupif/<scene or script stem>-<6 hex>``: the default namespace of one run.

    >>> import re; bool(re.fullmatch(r"mupif/my_flow-[0-9a-f]{6}", run_namespace("dir/my flow.py")))
    True
    """
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(target).stem if target.endswith(".py") else target)
    return f"mupif/{stem}-{secrets.token_hex(3)}"


def run_error_line(target: str, exc: BaseException, hint: bool = True) -> str:
    """``mupif-lite run T: step N (t = X s): Type: message`` -- the step is the TimeStep held by the innermost
    frame of the failure that has one (a workflow's loop variable or its solveStep argument). Errors that
    are not mupif_lite's (a bug rather than a failed app or a refused input) also name where they arose."""
    from .errors import MupifError
    where, ts = "", failing_time_step(exc)
    if ts is not None:
        where = f"step {ts.number} (t = {ts.time:.6g} s): "
    line = f"mupif-lite run {target}: {where}{type(exc).__name__}: {exc}"
    if not isinstance(exc, MupifError):
        frame = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
        line += "".join(f" [at {f.filename}:{f.lineno}]" for f in frame)
        if hint:
            line += "; --debug shows the traceback"
    return line


def failing_time_step(exc: BaseException):
    """The TimeStep local of the innermost traceback frame that holds one (None if no frame does)."""
    from .timestep import TimeStep
    found, tb = None, exc.__traceback__
    while tb is not None:
        steps = [v for v in tb.tb_frame.f_locals.values() if isinstance(v, TimeStep)]
        if steps:
            found = steps[0]
        tb = tb.tb_next
    return found


def cmd_bench(args: argparse.Namespace, rest: list[str]) -> int:
    if args.what == "transport":
        from .bench_transport import main as bench_transport
        return bench_transport(rest)
    return _forward(TOOL_MODULES[args.what], ["bench", *rest])


def _split_run(argv: list[str]) -> tuple[list[str], list[str]] | None:
    """For ``[--namespace NS] run [run options] WORKFLOW ARGS``: (everything up to WORKFLOW, ARGS); else None."""
    k = 0
    while k < len(argv) and argv[k].startswith("-"):
        k += 2 if argv[k] == "--namespace" else 1
    if argv[k:k + 1] != ["run"]:
        return None
    j = next((i for i in range(k + 1, len(argv)) if not argv[i].startswith("-")), None)
    return None if j is None else (argv[:j + 1], argv[j + 1:])


RUN_ENV_OPTIONS = {"--cluster": "MUPIF_LITE_CLUSTER", "--connect": "MUPIF_LITE_CONNECT"}


def _take_cluster_options(argv: list[str]) -> list[str]:
    """``run``'s own ``--cluster ADDR`` / ``--connect ENDPOINT`` (anywhere after WORKFLOW) become the
    environment of the run (the AppSet places apps by Dask, the workflow joins that router)."""
    rest, i = [], 0
    while i < len(argv):
        opt, eq, value = argv[i].partition("=")
        if opt in RUN_ENV_OPTIONS:
            if not eq:
                if i + 1 >= len(argv):
                    raise SystemExit(f"mupif-lite run: {opt} needs a value")
                value, i = argv[i + 1], i + 1
            os.environ[RUN_ENV_OPTIONS[opt]] = value
            os.environ.setdefault("MUPIF_LITE_LEASE_MS", "2000")   # multi-host: a lost peer seen after 2 s
        else:
            rest.append(argv[i])
        i += 1
    return rest


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="mupif-lite", description="mupif_lite: solvers behind one API over Zenoh")
    p.add_argument("--namespace", help="Zenoh key prefix (default $MUPIF_LITE_NAMESPACE, else 'mupif'; "
                   "`run`: a new one per run, mupif/<scene>-<id>)")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("router", help="run a Zenoh router", description="Run a Zenoh router (Ctrl-C stops it).")
    r.add_argument("--listen", action="append", help=f"endpoint (repeatable, default {DEFAULT_ROUTER_LISTEN})")
    r.add_argument("--connect", action="append", help="other routers to join (multi-host; default $MUPIF_LITE_CONNECT)")
    add_credential_options(r, router=True)

    s = sub.add_parser("serve", help="serve an app", description="Serve an app of KIND; other options go to the app "
                       "(see `mupif-lite serve KIND --help`).", add_help=False)
    s.add_argument("kind", choices=sorted(APP_KINDS))
    s.add_argument("--name")

    ps = sub.add_parser("ps", help="list live apps", description="List the live apps of the namespace.")
    ps.add_argument("--connect", action="append",
                    help=f"router endpoint (default $MUPIF_LITE_CONNECT, else {DEFAULT_ROUTER_LISTEN})")
    ps.add_argument("--timeout", type=float, default=1.0)
    ps.add_argument("--all", action="store_true", help="apps of every namespace on the router (namespace/name)")
    ps.add_argument("--namespace", default=argparse.SUPPRESS, help="as `mupif-lite --namespace NS ps`")
    add_credential_options(ps)

    ru = sub.add_parser("run", help="run a workflow", description="Run a workflow script or a built-in scene "
                        f"({', '.join(SCENES)}); the arguments after WORKFLOW go to it (`mupif-lite run demo --help`). A failed run "
                        "ends with one line: the step, the error, the log of an app that died; exit status 1. Run options (taken "
                        "here, anywhere after WORKFLOW): --checkpoint-every N (one HDF5 checkpoint in the run folder every N "
                        "coupling steps; needs the scene's --out DIR) and --resume DIR (continue DIR's run from its last "
                        "checkpoint with the arguments it was started with).")
    ru.add_argument("workflow")
    ru.add_argument("--debug", action="store_true", help="on an error, print the Python traceback before the "
                    "one-line summary (taken by `run` also after WORKFLOW, never passed to the workflow)")

    b = sub.add_parser("bench", help="benchmarks", description="Benchmarks; each prints a table and writes "
                       "{rows, metrics} JSON with --json FILE. Options after WHAT go to the benchmark.")
    b.add_argument("what", choices=("transport", *TOOL_MODULES))

    sub.add_parser("dask-worker", help="a Dask worker that starts apps (see `mupif-lite dask-worker --help`)",
                   add_help=False)
    for kind in TOOL_MODULES:
        sub.add_parser(kind, help=f"the {kind} tools; `bench {kind}` is its benchmark (forwarded to python -m "
                                  f"{TOOL_MODULES[kind]})", add_help=False)

    if argv[:1] == ["dask-worker"]:
        from .dask_worker import main as dask_worker
        return dask_worker(argv[1:])
    if argv and argv[0] in TOOL_MODULES:
        return _forward(TOOL_MODULES[argv[0]], argv[1:])
    if len(argv) >= 2 and argv[0] == "bench" and argv[1] in ("transport", *TOOL_MODULES):
        return cmd_bench(argparse.Namespace(what=argv[1]), argv[2:])  # the benchmark's own --help
    if argv[:1] == ["serve"] and (len(argv) == 1 or argv[1] in ("-h", "--help")):
        s.print_help()
        return 0
    run_split = _split_run(argv)
    if run_split is not None:                 # `run [--debug] WORKFLOW ARGS`: ARGS (and their --help) are the workflow's
        head, workflow_args = run_split
        args = p.parse_args(head)
        args.debug = args.debug or "--debug" in workflow_args
        return cmd_run(args, _take_cluster_options([a for a in workflow_args if a != "--debug"]))
    args, rest = p.parse_known_args(argv)
    if args.cmd == "router":
        return cmd_router(args)
    if args.cmd == "serve":
        return cmd_serve(args, rest)
    if args.cmd == "ps":
        return cmd_ps(args)
    if args.cmd == "run":
        return cmd_run(args, rest)
    if args.cmd == "bench":
        return cmd_bench(args, rest)
    p.error(f"unknown command {args.cmd}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
