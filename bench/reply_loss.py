"""The load bench's rare lost reply: the load bench with Zenoh's own log from every process, and its first calls fast.

    python3 -m bench.reply_loss --runs 6 [--seconds 30] [--clients 50] [--processes 5] [--rust-log F] [--keep DIR]
    python3 -m bench.reply_loss --first-calls 200 [--threads 10]

Once in about 8 full-suite runs, ``tests/distributed/test_bench_load.py`` saw a few calls (3 of 192 026) end in
``AppDied: ... the app is gone (no reply from ...)`` while the echo app went on serving: the query's reply channel
closed with no reply in it. The first form runs the load bench ``--runs`` times (fresh processes each) and prints per
run the calls, calls/s, the lost calls, any other errors, the box's load, and the Zenoh warnings and errors of the
run's processes (router, echo app, clients) but the benign one (a client closing while the final messages of
answered queries are still on their way). That is how the cause showed: in 1 of 31 runs (6.1 M calls) one call
was lost, 1.6 ms after the load phase began, and its client process logged
``Route query with unknown scope 1! Send final reply.`` Each of the 10 threads of a client process declares its
proxy's querier on its first call, all at once; Zenoh 1.10.2 gives the key expression one id per session, and a
query sent with that id before the routing core has the other thread's declaration of it is routed nowhere and
ends with no reply. ``transport.Node.querier_lock`` declares queriers one at a time.

The second form (``--first-calls``) does just those first calls, in seconds: per round a fresh client node,
``--threads`` proxies, a barrier, three tiny calls each. On a loaded box (load 10-11) it lost 30 calls in 3 of 11
runs of 200 rounds before the lock (each with that log line) and none in 11 runs after it; at load 4-5 neither lost
any (2026-12-25, mupif_lite/transport.py before and after, alternating). A closed link would look different:
every call of that process in flight and after it fails until the session reconnects (a client's TCP link killed
with ``ss -K`` in a bare Zenoh run: 347 calls lost within 10 ms), not a few calls at the start.

Zenoh logs only when a process calls ``zenoh.init_log_from_env_or``; a ``sitecustomize`` in a temporary directory
put first on ``PYTHONPATH`` does that in every process the bench starts (the launcher keeps ``PYTHONPATH``), and
sends the process's fd 1 and 2 (Rust's log goes to fd 1) to ``<dir>/<pid>.log`` while Python's ``sys.stdout``
keeps the original fd 1, so the client processes' JSON results stay clean. One line of JSON per run at the end.
Zenoh logs a closed link at debug level only (``--rust-log``).

The first form starts by printing what a reply carries as the querier receives it (a router and two client
sessions in this process, the transport's config): with Zenoh 1.10.2 a reply takes its query's congestion control
and express flag; ``Query.reply``'s ``congestion_control`` is ignored with a DeprecationWarning and its ``express``
silently. So the server's replies are BLOCK like the proxy's queries, and not express.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from importlib.metadata import version

SITECUSTOMIZE = '''\
import os, sys
try:
    _cmd = open("/proc/self/cmdline", "rb").read().replace(b"\\0", b" ").decode("utf-8", "replace")
except OSError:
    _cmd = ""
if "mupif_lite" in _cmd:
    _log = open(os.path.join({logdir!r}, f"{{os.getpid()}}.log"), "w")
    _log.write(_cmd + "\\n")
    _log.flush()
    _stdout = os.dup(1)
    os.dup2(_log.fileno(), 1)
    os.dup2(_log.fileno(), 2)
    sys.stdout = open(_stdout, "w", buffering=1)
    import zenoh
    zenoh.init_log_from_env_or("warn")  # $RUST_LOG first (--rust-log)
'''
# a client closing its session while the final messages of already answered queries are still on their way
BENIGN = ("Received ResponseFinal for unknown Request",)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LEVEL = re.compile(r"\b(WARN|ERROR)\b\s+(.*)")  # the lines the table counts (--rust-log may log more)


def zenoh_warnings(logdir: str) -> collections.Counter:
    """Zenoh's warnings and errors in the run's logs, numbers stripped so alike messages count together."""
    found: collections.Counter = collections.Counter()
    for name in sorted(os.listdir(logdir)):
        with open(os.path.join(logdir, name), errors="replace") as f:
            for line in f:
                m = _LEVEL.search(_ANSI.sub("", line))
                if m and not any(b in m.group(2) for b in BENIGN):
                    found[re.sub(r"\d+", "N", m.group(2))[:200]] += 1
    return found


def _name(enum_value: object) -> str:
    return str(enum_value).rsplit(".", 1)[-1]  # Zenoh's enums have no .name


def reply_qos_probe() -> list[str]:
    """What (congestion control, express) the querier sees on a reply, for the reply options the server uses."""
    import threading
    import warnings

    import zenoh

    from mupif_lite.transport import TransportConfig, free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(TransportConfig(mode="router", listen=[endpoint]).to_zenoh())
    served = zenoh.open(TransportConfig(mode="client", connect=[endpoint]).to_zenoh())
    caller = zenoh.open(TransportConfig(mode="client", connect=[endpoint]).to_zenoh())
    queryable = served.declare_queryable("reply-loss/probe")
    deprecations: list[str] = []

    def serve() -> None:
        while True:
            try:
                query = queryable.recv()
            except zenoh.ZError:
                return
            options = {"express": True} if query.payload.to_bytes() == b"express" else \
                {"congestion_control": zenoh.CongestionControl.DROP}
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                query.reply(query.key_expr, b"x", **options)
            deprecations.extend(str(w.message) for w in caught)
            query.drop()
    threading.Thread(target=serve, daemon=True).start()
    time.sleep(0.3)  # the queryable's declaration reaches the router
    lines = []
    for cc in (zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP):
        for asked in ("express", "drop"):
            got = [(_name(r.ok.congestion_control), r.ok.express) for r in
                   caller.get("reply-loss/probe", payload=asked.encode(), congestion_control=cc,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0) if r.ok is not None]
            lines.append(f"query {_name(cc)}, reply asks {'express=True' if asked == 'express' else 'DROP'}: "
                         f"received (congestion control, express) {got}")
    lines += sorted(set(deprecations))
    for session in (caller, served, router):
        session.close()
    return lines


def first_calls(rounds: int, threads: int) -> dict:
    """The load bench's first calls, fast: per round a fresh client node, ``threads`` threads with a proxy each, a
    barrier, then three tiny calls each (all proxies declare their querier at once); lost calls and Zenoh's
    "unknown scope" errors counted (Zenoh's log at error level goes to this process's stdout)."""
    import threading

    from mupif_lite.echo_app import EchoApp
    from mupif_lite.errors import AppDied
    from mupif_lite.server import serve
    from mupif_lite.transport import AppProxy, Node, TransportConfig, free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Node(TransportConfig(mode="router", listen=[endpoint]), "reply-loss")
    app_node = Node(TransportConfig(mode="client", connect=[endpoint]), "reply-loss")
    app = EchoApp()
    app.initialize(rows=2)
    server = serve(app, "echo", app_node)
    def call_at_once(node: Node, barrier: threading.Barrier, outcomes: list[int]) -> None:
        proxy = AppProxy("echo", node, timeout=10.0)
        barrier.wait()
        for _ in range(3):
            try:
                proxy.getCriticalTimeStep()
                outcomes.append(0)
            except AppDied:
                outcomes.append(1)

    lost = calls = 0
    for _ in range(rounds):
        node = Node(TransportConfig(mode="client", connect=[endpoint]), "reply-loss")
        node.wait_for_app("echo", 10.0)
        barrier = threading.Barrier(threads)
        outcomes: list[int] = []
        workers = [threading.Thread(target=call_at_once, args=(node, barrier, outcomes)) for _ in range(threads)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        lost, calls = lost + sum(outcomes), calls + len(outcomes)
        node.close()
    server.close()
    for n in (app_node, router):
        n.close()
    return {"rounds": rounds, "threads": threads, "calls": calls, "lost": lost}


def one_run(index: int, args: argparse.Namespace, keep: str | None) -> dict:
    work = tempfile.mkdtemp(prefix="reply-loss-")
    logdir = os.path.join(work, "logs")
    site = os.path.join(work, "site")
    os.makedirs(logdir)
    os.makedirs(site)
    with open(os.path.join(site, "sitecustomize.py"), "w") as f:
        f.write(SITECUSTOMIZE.format(logdir=logdir))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([site] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["RUST_LOG"] = args.rust_log
    out_json = os.path.join(work, "load.json")
    with open("/proc/loadavg") as f:
        load_before = f.read().split()[0]
    cmd = [sys.executable, "-m", "mupif_lite.cli", "bench", "load", "--clients", str(args.clients),
           "--seconds", str(args.seconds), "--processes", str(args.processes), "--json", out_json]
    try:  # the bench bounds itself (10 s per call, clients killed at seconds + 90); this is the last resort
        proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True,
                              timeout=args.seconds + 240)
    except subprocess.TimeoutExpired as exc:
        proc = subprocess.CompletedProcess(cmd, -9, "", f"killed after {exc.timeout:.0f} s")
    with open("/proc/loadavg") as f:
        load_after = f.read().split()[0]
    row: dict = {"run": index, "exit": proc.returncode, "load": f"{load_before}-{load_after}"}
    try:
        with open(out_json) as f:
            load = json.load(f)["rows"][-1]
        lost = sum(n for kind, n in load["error_kinds"].items() if "no reply" in kind)
        row.update(calls=load["calls"], calls_per_s=round(load["calls_per_s"]), lost=lost,
                   other_errors=load["errors"] - lost, error_kinds=load["error_kinds"])
    except (OSError, ValueError, KeyError) as exc:
        row.update(calls=0, calls_per_s=0, lost=0, other_errors=1, error_kinds={f"no result: {exc}": 1},
                   stderr=proc.stderr[-500:])
    row["zenoh_warnings"] = dict(zenoh_warnings(logdir))
    if keep:
        shutil.copytree(logdir, os.path.join(keep, f"run-{index}"), dirs_exist_ok=True)
    shutil.rmtree(work, ignore_errors=True)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=6)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--processes", type=int, default=5)
    p.add_argument("--rust-log", default="warn",
                   help="Zenoh's log filter in every process (RUST_LOG syntax; default %(default)s). A closed link "
                        "and a query routed to no queryable are logged at debug only, e.g. "
                        "warn,zenoh::net::routing::dispatcher::queries=debug (about four lines per call: short runs)")
    p.add_argument("--keep", help="copy every run's per-process logs to DIR/run-<i>")
    p.add_argument("--first-calls", type=int, metavar="ROUNDS",
                   help="instead of the load bench: ROUNDS of --threads proxies on a fresh node calling at once")
    p.add_argument("--threads", type=int, default=10, help="proxies per round of --first-calls")
    args = p.parse_args(argv)
    if args.first_calls:
        import zenoh
        zenoh.init_log_from_env_or("error")
        result = first_calls(args.first_calls, args.threads)
        sys.stdout.flush()
        print(json.dumps(result), flush=True)
        return 1 if result["lost"] else 0
    print(f"zenoh {version('eclipse-zenoh')}: what a reply carries")
    for line in reply_qos_probe():
        print("   ", line)
    print()
    rows = []
    print("run | calls | calls/s | lost (no reply) | other errors | load before-after | zenoh warnings")
    print("--- | --- | --- | --- | --- | --- | ---")
    for i in range(1, args.runs + 1):
        r = one_run(i, args, args.keep)
        rows.append(r)
        print(f"{i} | {r['calls']} | {r['calls_per_s']} | {r['lost']} | {r['other_errors']} | {r['load']} | "
              f"{sum(r['zenoh_warnings'].values())}", flush=True)
        for text, n in r["zenoh_warnings"].items():
            print(f"    x{n}: {text}")
    total, lost = sum(r["calls"] for r in rows), sum(r["lost"] for r in rows)
    print(f"\n{lost} of {total} calls lost their reply in {sum(1 for r in rows if r['lost'])} of {len(rows)} runs")
    for r in rows:
        print(json.dumps(r))
    return 1 if lost or any(r["other_errors"] for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
