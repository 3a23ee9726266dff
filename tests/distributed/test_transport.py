"""The Application API across real processes over real Zenoh (the echo test app)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from mupif_lite import (AppDied, CallTimeout, Field, InstabilityError, InvalidInput, Mesh, Property, TimeStep,
                        UnknownQuantity)
from mupif_lite.call_frames import CALL_MAGIC, OK_MAGIC, call_frame, parse_reply, reply_frame
from mupif_lite.codec import decode, encode
from mupif_lite.frames import ARGS_MAGIC, REQUEST_MAGIC, decode_value, encode_value, request_frame
from mupif_lite.launch import launch
from mupif_lite.transport import rpc_key


def test_every_api_method_through_the_proxy(echo):
    meta = echo.getMetadata()
    assert meta.name == "echo" and meta.status == "initialized"
    assert "displacement" in meta.names("fields_out") and "time_step" in meta.names("properties_in")
    assert meta.fields_out[0]["unit"] == "m"
    echo.solveStep(TimeStep(1, 0.1, 0.1))
    echo.finishStep(TimeStep(1, 0.1, 0.1))
    assert echo.getMetadata().status == "running"
    f = echo.getField("displacement", 0.1)
    assert f.values.shape == (4, 3) and f.values.dtype == np.float64 and f.unit == "m"
    np.testing.assert_array_equal(f.values, np.arange(12.0).reshape(4, 3))
    stress = Field("stress", np.random.rand(8, 6), "gauss", time=0.1, meta={"mode": "add"})
    echo.setField(stress)
    back = echo.getField("stress", 0.1)
    np.testing.assert_array_equal(back.values, stress.values)
    assert back.location.value == "gauss" and back.meta == {"mode": "add"} and back.unit == "Pa"
    echo.setProperty(Property("time_step", 0.25))
    p = echo.getProperty("time_step", 0.0)
    assert p.value == 0.25 and p.unit == "s"
    assert echo.getCriticalTimeStep() == 0.5


def test_unknown_field_names_what_is_accepted(echo):
    with pytest.raises(UnknownQuantity, match="returns: displacement, stress, external_force"):
        echo.getField("velocity", 0.0)
    with pytest.raises(InvalidInput, match="unknown parameters"):
        echo.initialize(bogus=1)


def test_field_of_64_MB_round_trips_through_shared_memory(run, echo):
    node = run.node
    sent, received, fallbacks = node.shm_sent, node.shm_received, node.shm_fallbacks
    values = np.random.rand(64 * 1024 * 1024 // 24, 3)
    echo.setField(Field("displacement", values))
    back = echo.getField("displacement", 0.0)
    assert back.values.nbytes >= 64 * 1e6
    np.testing.assert_array_equal(back.values, values)
    # both ways through shared memory, none fell back to bytes; the received array is a read-only view
    assert (node.shm_sent - sent, node.shm_received - received, node.shm_fallbacks - fallbacks) == (1, 1, 0)
    assert not back.values.flags.writeable and not back.values.flags.owndata
    del back


def test_batch_with_array_arguments_gets_its_large_reply_through_shared_memory_once(run, echo):
    """A call with array arguments (the codec path) whose reply travels through shared memory: the reply's
    chunk is claimed once (a second decode of the same reply failed with 'chunk ... is not the one sent')."""
    node = run.node
    values = np.random.rand(512 * 1024 // 24 + 1, 3)             # > SHM_REPLY_MIN (256 KB) both ways
    for _ in range(3):
        received, fallbacks = node.shm_received, node.shm_fallbacks
        out = echo.batch([("setField", Field("displacement", values)), ("getField", "displacement", 0.0)])
        np.testing.assert_array_equal(out[1].values, values)
        assert (node.shm_received - received, node.shm_fallbacks - fallbacks) == (1, 0)
        del out


@pytest.mark.parametrize("offset, shared", [(-4096, False), (4096, True)])
@pytest.mark.parametrize("way", ["request", "reply"])
def test_fields_from_the_shm_thresholds_up_go_through_shared_memory(run, echo, way, offset, shared):
    """SHM_PAYLOAD_MIN for requests (64 KB), SHM_REPLY_MIN for replies (256 KB; MUPIF_LITE_SHM_MIN and
    MUPIF_LITE_SHM_REPLY_MIN override them; bench.shm_threshold): a field 4 KB below goes inline as a call
    frame, one 4 KB above through the arena; the values bit for bit either way."""
    from mupif_lite.transport import SHM_PAYLOAD_MIN, SHM_REPLY_MIN
    node = run.node
    values = np.random.default_rng(abs(offset)).random((((SHM_PAYLOAD_MIN if way == "request" else SHM_REPLY_MIN)
                                                         + offset) // 24, 3))
    sent, received = node.shm_sent, node.shm_received
    echo.setField(Field("displacement", values))
    back = echo.getField("displacement", 0.0)
    assert back.values.tobytes() == values.tobytes()
    counted = node.shm_sent - sent if way == "request" else node.shm_received - received
    assert counted == (1 if shared else 0)
    del back



def test_a_burst_of_fields_around_the_shm_thresholds_keeps_the_app_reachable(run, echo):
    """Fields just below and above both thresholds, back to back: every call answered, bit for bit. With all of
    Zenoh's runtimes on one worker (rx with tx; transport.LOCAL_ZENOH_RUNTIME before 2026-12-24 night) such a
    burst on a loaded box lost the app: from one call on, every call ended at once with no reply (now tx keeps its
    own pool; bench/zenoh_runtime_burst.py compares the layouts)."""
    from mupif_lite.transport import SHM_PAYLOAD_MIN, SHM_REPLY_MIN
    sizes = [SHM_PAYLOAD_MIN - 4096, SHM_PAYLOAD_MIN + 4096, SHM_REPLY_MIN - 4096, SHM_REPLY_MIN + 4096]
    for i in range(15):
        for nbytes in sizes:
            values = np.random.default_rng(i).random((nbytes // 24, 3))
            echo.setField(Field("displacement", values))
            back = echo.getField("displacement", 0.0)
            assert back.values.tobytes() == values.tobytes(), (i, nbytes)
            del back

def test_mesh_is_sent_once_then_by_hash(echo):
    mesh = Mesh(np.random.rand(5, 3), [("tetra", [[0, 1, 2, 3], [1, 2, 3, 4]])])
    echo.setField(Field("external_force", np.ones((5, 3)), mesh=mesh))
    assert mesh.content_hash in echo._app_has
    first = echo.getField("external_force", 0.0)
    second = echo.getField("external_force", 0.0)
    assert first.mesh.content_hash == mesh.content_hash
    assert second.mesh is first.mesh  # resolved from the proxy's cache, not resent
    small = encode({"ok": second}, known_meshes={mesh.content_hash})
    assert len(small) < len(encode({"ok": second}))


def test_exception_inside_the_app_arrives_typed(run):
    app = run.start("echo", name=f"echo-fail-{os.getpid()}")
    app.initialize(fail_at_step=3)
    app.solveStep(TimeStep(2, 2.0, 1.0))
    with pytest.raises(InstabilityError, match="NaN in displacement at step 3") as info:
        app.solveStep(TimeStep(3, 3.0, 1.0))
    assert "Traceback" in info.value.remote_traceback
    assert app.getMetadata().status == "failed"  # and it still answers


def test_a_failure_in_the_work_after_a_reply_leaves_the_app_serving(run):
    """The server calls the app's work_ahead after each reply; one that raises is logged and the app answers
    the next calls (the work only moves earlier what the next call would do)."""
    app = run.start("echo", name=f"echo-ahead-{os.getpid()}")
    app.initialize(fail_ahead=True)
    for n in (1, 2):
        app.solveStep(TimeStep(n, float(n), 1.0))
        assert app.getMetadata().extra["steps_done"] == n
    log = (run.run_dir / f"echo-ahead-{os.getpid()}.log").read_text()
    assert log.count("work ahead after solveStep failed: RuntimeError: echo: requested failure") == 2


def test_call_slower_than_its_timeout_raises(run):
    app = run.start("echo", name=f"echo-slow-{os.getpid()}")
    app.initialize(sleep_in_solve=True)
    t0 = time.monotonic()
    with pytest.raises(CallTimeout, match="no reply within 0.3 s"):
        app.with_timeout(0.3).solveStep(TimeStep(1, 1.5, 1.5))
    assert time.monotonic() - t0 < 1.3
    assert app.getCriticalTimeStep() == 0.5  # served after the slow call finished


def test_sigkill_during_solve_step_raises_app_died_within_1s(run):
    app = run.start("echo", name=f"echo-kill-{os.getpid()}")
    app.initialize(sleep_in_solve=True)
    proc = run.process(app).proc
    threading.Timer(0.3, lambda: os.kill(proc.pid, signal.SIGKILL)).start()
    t0 = time.monotonic()
    with pytest.raises(AppDied, match="is gone.*log") as info:
        app.solveStep(TimeStep(1, 30.0, 30.0))
    assert time.monotonic() - t0 < 0.3 + 1.0
    assert str(run.process(app).log_path) in str(info.value)


def test_malformed_messages_get_error_replies_and_the_app_keeps_serving(run, echo):
    session = run.node.session
    key = rpc_key(run.node.namespace, echo.name)
    good_call = call_frame("batch", "", [[["setField", [Field("displacement", np.zeros((2, 3)))], {}]]], {}, [])
    garbage = [b"", b"hello", b"MPL1\xff\xff\xff\xff", encode({"method": "solveStep"}),
               encode({"method": "__class__", "args": [], "kwargs": {}, "meshes": []}),
               encode({"method": "getField", "args": [1, 2, 3, 4, 5], "kwargs": {}, "meshes": []}),
               # tiny frames (mupif_lite.frames): truncated, unknown method index, bad token, a reply frame as request
               REQUEST_MAGIC, REQUEST_MAGIC + b"\xff", REQUEST_MAGIC + b"\x00abc", REQUEST_MAGIC + b"\x00" + b"\xff" * 16,
               encode_value(0.5), ARGS_MAGIC + b"\x00\x00[[],{}", ARGS_MAGIC + b"\x04\x00[[1, 2, 3, 4, 5], {}, []]",
               ARGS_MAGIC + b"\x00\x00" + b"[" * 100000, ARGS_MAGIC + b"\x05\x00[[\"nope\", 0.0, 0], {}, []]",
               # call frames (mupif_lite.call_frames): truncated, a bad tag, a reply frame as request, a field of the
               # wrong shape, buffers in a shared-memory segment that is not ours
               CALL_MAGIC + b"\x00", good_call[:-8], good_call[:11] + b"q" + good_call[12:], reply_frame([1.0]),
               call_frame("setField", "", [Field("displacement", np.zeros((2, 3)))], {}, []).replace(b"\x03\x00", b"\x02\x00", 1),
               call_frame("setField", "", [Field("displacement", np.zeros((2, 3)))], {}, [],
                          shm=lambda n: ({"seg": "mupif-lite-1-x", "off": 0, "len": n, "gen": 1}, bytearray(n)))]
    for payload in garbage:
        replies = [r for r in session.get(key, payload=payload or None, timeout=5.0)]
        assert len(replies) == 1 and replies[0].ok is not None
        reply = decode(replies[0].ok.payload.to_bytes())
        assert set(reply) == {"error"} and reply["error"]["type"] in ("CodecError", "InvalidInput", "TypeError",
                                                                             "UnknownQuantity")
    assert echo.getCriticalTimeStep() == 0.5
    # a well-formed frame gets a reply frame with the value
    replies = list(session.get(key, payload=request_frame("getCriticalTimeStep", ""), timeout=5.0))
    assert len(replies) == 1 and decode_value(replies[0].ok.payload.to_bytes()) == 0.5


def test_array_calls_and_batches_travel_as_call_frames(run, echo):
    """A batch of arrays, fields and time steps goes out as a call frame and its reply comes back as one
    (no codec on either side) with the values bit for bit; a batch with a mesh the app does not hold goes
    through the codec once, and then by reference."""
    session = run.node.session
    key = rpc_key(run.node.namespace, echo.name)
    x = np.random.default_rng(3).random((100, 3))
    batch = [["setField", [Field("displacement", x, meta={"mode": "replace"}, time=0.5)], {}],
             ["solveStep", [TimeStep(1, 0.5, 0.5)], {}], ["getField", ["displacement", 0.5], {}]]
    replies = list(session.get(key, payload=call_frame("batch", "", [batch], {}, []), timeout=5.0))
    got = replies[0].ok.payload.to_bytes()
    assert got[:4] == OK_MAGIC
    none, none2, field = parse_reply(got)
    assert none is None and none2 is None and field.values.tobytes() == x.tobytes() and field.meta == {"mode": "replace"}
    mesh = Mesh(np.random.default_rng(4).random((4, 3)), [("tetra", [[0, 1, 2, 3]])])
    on_mesh = Field("displacement", x[:4], mesh=mesh)
    assert echo.batch([("setField", on_mesh), ("getField", "displacement", 0.0)])[1].mesh.content_hash == mesh.content_hash
    assert mesh.content_hash in echo._app_has
    assert call_frame("setField", "", [on_mesh], {}, [], echo._app_has) is not None  # the next call: a frame


def _zenoh_threads(pid: int) -> set[str]:
    names = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            names.add(open(f"/proc/{pid}/task/{task}/comm").read().strip())
        except OSError:  # a thread that ended meanwhile
            pass
    return {n for n in names if n.split("-")[0] in ("app", "acc", "net", "rx", "tx")}


def test_launched_apps_run_one_zenoh_worker_and_tx_apart_unless_the_user_says_otherwise(run, monkeypatch):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    app = run.start("echo", name=f"echo-rt-{os.getpid()}")
    assert app.ping() > 0  # serving: its runtime is up
    threads = _zenoh_threads(run.process(app).proc.pid)  # app-1...: its blocking pool, when used
    assert "app-0" in threads and not any(n.startswith(("acc-", "net-", "rx-")) for n in threads), threads
    assert any(n.startswith("tx-") for n in threads), threads  # tx not on the one worker (LOCAL_ZENOH_RUNTIME)
    own = run.start("echo", name=f"echo-rt-own-{os.getpid()}", env={"ZENOH_RUNTIME": "()"})  # Zenoh's own pools
    assert own.ping() > 0
    assert {"app-0", "rx-0", "tx-0"} <= _zenoh_threads(run.process(own).proc.pid)
    big = Field("displacement", np.arange(3e5).reshape(-1, 3))  # fragmented inline and through shared memory
    for proxy in (app, own):
        proxy.setField(big)
        assert np.array_equal(proxy.getField("displacement", 0.0).values, big.values)
        proxy.terminate()


def test_app_that_fails_to_start_reports_its_log(tmp_path):
    with pytest.raises(AppDied, match="(?s)exited before it started serving.*bogus"):
        with launch("echo", name="echo-bad", args=["--bogus"], run_dir=tmp_path):
            pass


def test_no_orphans_when_the_workflow_process_is_killed(tmp_path):
    script = tmp_path / "wf.py"
    script.write_text(textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.getcwd()!r})
        from mupif_lite.launch import Launcher
        run = Launcher({str(tmp_path)!r})
        run.start("echo", name="echo-orphan-{os.getpid()}")
        print(run.apps[0].proc.pid, flush=True)
        time.sleep(60)
    """))
    wf = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(wf.stdout.readline())
    wf.kill()
    wf.wait()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the app outlived its workflow process")


@pytest.mark.parametrize("mode", ["inprocess", "process"])
def test_a_workflow_cannot_tell_local_from_remote(mode, tmp_path):
    from mupif_lite.workflow import AppSet
    with AppSet(mode, run_dir=tmp_path) as apps:
        app = apps.get("echo", name=f"echo-{mode}-{os.getpid()}")
        app.initialize(rows=3)
        f = app.getField("displacement", 0.0)
        assert not f.values.flags.writeable or mode == "inprocess"
        np.testing.assert_array_equal(f.values, np.arange(9.0).reshape(3, 3))
        with pytest.raises(UnknownQuantity, match="it returns: displacement"):
            app.getField("velocity", 0.0)
        with pytest.raises(InstabilityError):
            app.initialize(fail_at_step=1)
            app.solveStep(TimeStep(1, 1.0, 1.0))
        assert app.getMetadata().status == "failed"


def test_batch_runs_several_calls_in_one_round_trip(echo):
    f = Field("external_force", np.full((2, 3), 7.0))
    results = echo.batch([("setField", f), ("solveStep", TimeStep(5, 5.0, 1.0)), ("getField", "external_force", 5.0)])
    assert results[0] is None and results[1] is None
    np.testing.assert_array_equal(results[2].values, f.values)
    with pytest.raises(UnknownQuantity):
        echo.batch([("getField", "velocity", 0.0)])


def test_batch_carries_keyword_arguments_and_runs_through_call_async(run):
    app = run.start("echo", name=f"echo-batch-{os.getpid()}")
    _, f, meta = app.batch([("initialize", {"rows": 2}), ("getField", "displacement", 0.0), ("getMetadata",)])
    np.testing.assert_array_equal(f.values, np.arange(6.0).reshape(2, 3))  # rows=2 reached the app
    assert meta.status == "initialized"
    with pytest.raises(InvalidInput, match="unknown parameters"):
        app.batch([("initialize", {"bogus": 1})])
    f, steps = app.call_async("batch", [("initialize", {"rows": 1}), ("getField", "displacement", 0.0)]).result(timeout=10)
    assert f is None and steps.values.shape == (1, 3)
    assert app.call_async("initialize", rows=3).result(timeout=10) is None
    assert app.getField("displacement", 0.0).values.shape == (3, 3)


def test_calls_to_several_apps_run_concurrently(run):
    apps = [run.start("echo", name=f"echo-par{i}-{os.getpid()}") for i in range(3)]
    for a in apps:
        a.initialize(sleep_in_solve=True)
    t0 = time.monotonic()
    futures = [a.call_async("solveStep", TimeStep(1, 0.5, 0.5)) for a in apps]
    for fut in futures:
        assert fut.result(timeout=10) is None
    assert time.monotonic() - t0 < 1.2  # three 0.5 s solves overlap instead of taking 1.5 s


def test_a_full_shm_arena_falls_back_to_plain_bytes_instead_of_blocking():
    from mupif_lite.codec import decode, encode
    from mupif_lite.shm import ShmMaps
    from mupif_lite.transport import Node, TransportConfig
    node = Node(TransportConfig(mode="peer", shm_pool_bytes=1 << 20))
    receiver = ShmMaps()
    try:
        block = {"a": np.ones(400 << 7)}                # 400 KB
        messages = [encode(block, shm=node.shm_alloc()) for _ in range(3)]
        assert [len(m) < 1000 for m in messages] == [True, True, False]  # the third did not fit: inline
        assert node.shm_sent == 2 and node.shm_fallbacks == 1
        held = [decode(m, shm=receiver.resolve)["a"] for m in messages]
        assert all((h == 1).all() for h in held) and receiver.received == 2
        assert len(encode(block, shm=node.shm_alloc())) > 1000  # still held by the receiver's arrays
        del held                                        # the receiver lets go: the chunks return
        assert len(encode(block, shm=node.shm_alloc())) < 1000
    finally:
        node.close()


def test_chunks_held_by_a_killed_receiver_are_taken_back(tmp_path):
    from mupif_lite.codec import encode
    from mupif_lite.shm import ShmArena
    arena = ShmArena(1 << 20)
    try:
        (tmp_path / "m").write_bytes(encode({"a": np.ones(100_000)}, shm=arena.alloc))
        holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from mupif_lite.codec import decode
            from mupif_lite.shm import ShmMaps
            held = decode(open({str(tmp_path / "m")!r}, "rb").read(), shm=ShmMaps().resolve)
            print(held["a"].sum(), flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
        assert float(holder.stdout.readline()) == 100_000.0
        assert arena.in_use() > 0                       # held by the live receiver
        holder.kill()
        holder.wait()
        assert arena.in_use() == 0                      # its holder is dead: the chunk is free again
    finally:
        arena.close()



def test_a_live_holder_is_asked_about_once_a_second_and_a_full_arena_asks_at_once(tmp_path, monkeypatch):
    """A receiver keeps a setup call's arrays for good: routine sends must not read /proc about it every time,
    yet a full arena takes back a dead holder's chunk at once."""
    from mupif_lite import shm
    from mupif_lite.codec import encode
    asked = []
    monkeypatch.setattr(shm, "pid_alive", lambda pid: asked.append(pid) or shm._signal_reaches(pid))
    arena = shm.ShmArena(1 << 20)
    try:
        (tmp_path / "m").write_bytes(encode({"a": np.ones(80_000)}, shm=arena.alloc))    # 640 KB, held
        holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
            import time
            from mupif_lite.codec import decode
            from mupif_lite.shm import ShmMaps
            held = decode(open({str(tmp_path / "m")!r}, "rb").read(), shm=ShmMaps().resolve)
            print(held["a"].sum(), flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
        assert float(holder.stdout.readline()) == 80_000.0
        for _ in range(20):                              # small sends: each collects returned chunks
            ref, _ = arena.alloc(1000)
            arena.abandon(ref)
        assert asked == [holder.pid]                     # once, not 20 times
        holder.kill()
        holder.wait()
        assert arena.alloc(600_000) is not None          # full without the dead holder's chunk: asked at once
    finally:
        arena.close()

def _own_dev_shm_python(tmp_path) -> str | None:
    """A python that runs in its own mount namespace with a fresh /dev/shm (as in another container),
    or None where that cannot be made (not root, no unshare)."""
    import shutil
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return None
    wrapper = tmp_path / "python-own-shm"
    wrapper.write_text("#!/bin/sh\nexec unshare -m sh -c 'mount -t tmpfs tmpfs /dev/shm && exec \"$0\" \"$@\"' "
                       f"{sys.executable} \"$@\"\n")
    wrapper.chmod(0o755)
    probe = subprocess.run([str(wrapper), "-c", "import os; print(os.stat('/dev/shm').st_dev)"],
                           capture_output=True, text=True)
    if probe.returncode != 0 or probe.stdout.strip() == str(os.stat("/dev/shm").st_dev):
        return None
    return str(wrapper)


def test_an_app_that_cannot_see_our_shared_memory_gets_fields_inline(run, tmp_path):
    python = _own_dev_shm_python(tmp_path)
    if python is None:
        pytest.skip("needs root and unshare to give the app its own /dev/shm")
    app = run.start("echo", name=f"echo-own-shm-{os.getpid()}", python=python)
    node = run.node
    received, fallbacks, in_use = node.shm_received, node.shm_fallbacks, node.shm_in_use()
    values = np.random.rand(100_000, 3)                 # 2.4 MB: would go through shared memory
    app.setField(Field("displacement", values))        # refused by the app (ShmUnavailable), resent inline
    back = app.getField("displacement", 0.0)           # the app's token differs: replied inline
    np.testing.assert_array_equal(back.values, values)
    assert app._shm_ok is False and node.shm_received == received and node.shm_fallbacks == fallbacks
    assert node.shm_in_use() == in_use                  # the refused chunk was taken back
