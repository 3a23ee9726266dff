"""Shared-memory replies whose payload is copied after the message is sent (``codec.encode_deferred``): the
receiver waits for the copy, across real processes; a sender that dies or fails before the copy gives the
receiver an error instead of a hang or garbage; a chunk being filled is never handed out again; and over real
Zenoh a caller holding fields from earlier getFields still reads their own values after later calls."""
from __future__ import annotations

import glob
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mupif_lite import AppDied, Field
from mupif_lite.codec import decode, encode_deferred
from mupif_lite.errors import CodecError
from mupif_lite.launch import Launcher
from mupif_lite.shm import FILL_WORD, ShmArena, ShmMaps, ShmSenderDied, _store_state
from mupif_lite.futex import load32

_ROOT = str(Path(__file__).resolve().parents[2])
# the sender: encodes a 1 MB array into a deferred chunk, prints the message (hex), then on each stdin line:
# "fill" copies the payload and marks it done, "die" exits without either
_SENDER = """
import os, sys, numpy as np
from mupif_lite.codec import encode_deferred
from mupif_lite.shm import ShmArena
arena = ShmArena(4 << 20)
message, fill = encode_deferred({"a": np.arange(131072, dtype=np.float64)}, shm=lambda n: arena.alloc(n, None, True))
print(arena.path, message.hex(), flush=True)
for line in sys.stdin:
    if line.strip() == "fill":
        fill()
    elif line.strip() == "die":
        os._exit(1)  # no fill, no atexit: a SIGKILL between the reply and the copy
    print("ok", flush=True)
arena.close()
"""


def _sender() -> tuple[subprocess.Popen, str, bytes]:
    proc = subprocess.Popen([sys.executable, "-c", _SENDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=_ROOT))
    path, message = proc.stdout.readline().split()
    return proc, path, bytes.fromhex(message)


def _decode_in_thread(message: bytes, maps: ShmMaps) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            out["value"] = decode(message, shm=maps.resolve)
        except Exception as exc:  # reported to the test through out
            out["error"] = exc
        out["at"] = time.monotonic()
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def _tell(proc: subprocess.Popen, what: str) -> None:
    proc.stdin.write(what + "\n")
    proc.stdin.flush()


def test_the_receiver_of_a_deferred_chunk_waits_for_the_senders_copy():
    proc, path, message = _sender()
    maps = ShmMaps()
    try:
        thread, out = _decode_in_thread(message, maps)
        thread.join(0.5)
        assert thread.is_alive() and not out   # the payload is not written yet: no array handed out
        filled_at = time.monotonic()
        _tell(proc, "fill")
        thread.join(10)
        assert "error" not in out, out.get("error")
        a = out["value"]["a"]
        np.testing.assert_array_equal(a, np.arange(131072, dtype=np.float64))
        assert not a.flags.writeable and out["at"] >= filled_at
        del a, out["value"]
        assert proc.stdout.readline().strip() == "ok"
    finally:
        proc.stdin.close()
        assert proc.wait(10) == 0
    assert not os.path.exists(path)


def test_a_sender_that_dies_before_the_copy_gives_an_error_not_a_hang():
    proc, path, message = _sender()
    maps = ShmMaps()
    try:
        thread, out = _decode_in_thread(message, maps)
        thread.join(0.3)
        assert thread.is_alive()
        died_at = time.monotonic()
        _tell(proc, "die")
        proc.wait(10)
        thread.join(10)
        assert isinstance(out.get("error"), ShmSenderDied) and "died" in str(out["error"])
        # noticed within a few of the receiver's 0.1 s liveness checks (measured ~0.1 s), not the 120 s bound
        assert out["at"] - died_at < 2.0
    finally:
        if os.path.exists(path):  # os._exit skipped the sender's own clean-up
            os.unlink(path)


def test_a_sender_whose_copy_fails_marks_the_chunk_failed():
    arena, maps = ShmArena(1 << 20), ShmMaps()
    try:
        ref, view, done = arena.alloc(4096, None, deferred=True)
        message_ref = dict(ref)
        thread_out: dict = {}

        def claim() -> None:
            try:
                maps.resolve(message_ref)
            except CodecError as exc:
                thread_out["error"] = exc
        t = threading.Thread(target=claim)
        t.start()
        t.join(0.2)
        assert t.is_alive()
        done(False)
        t.join(5)
        assert "failed while copying" in str(thread_out["error"]) and not isinstance(thread_out["error"], ShmSenderDied)
        assert arena.in_use() == 0              # the receiver let go, the sender took it back
    finally:
        arena.close()


def test_a_chunk_being_filled_is_not_handed_out_again_even_when_its_receiver_let_go():
    arena = ShmArena(1 << 20)
    try:
        ref, view, done = arena.alloc(100_000, None, deferred=True)
        assert load32(arena._mm, ref["off"] + FILL_WORD) == 0
        _store_state(arena._mm, ref["off"], 0)          # as a receiver that gave up on it
        other, _ = arena.alloc(100_000)
        assert other["off"] != ref["off"]               # still being written: not reused
        done(True)
        _store_state(arena._mm, other["off"], 0)
        again, _ = arena.alloc(100_000)
        assert again["off"] == ref["off"]               # written and free: the lowest chunk first
    finally:
        arena.close()


def test_a_chunk_abandoned_while_being_filled_comes_back_only_after_the_copy():
    arena = ShmArena(1 << 20)
    try:
        ref, view, done = arena.alloc(100_000, None, deferred=True)
        arena.abandon(ref)                              # e.g. the receiver died right after the reply
        other, _ = arena.alloc(100_000)
        assert other["off"] != ref["off"] and arena.in_use() == 2 * 102_400   # 100 000 + header, in 4 KB pages
        done(True)
        _store_state(arena._mm, other["off"], 0)
        assert arena.in_use() == 0                      # both back: the abandoned one once it was written
    finally:
        arena.close()


def test_a_header_that_fails_after_the_alloc_does_not_keep_the_chunk_forever():
    arena = ShmArena(1 << 20)
    try:
        import mupif_lite.codec as codec
        real = codec.json_bytes
        calls = []

        def failing(obj):
            calls.append(1)
            raise ValueError("header failure")
        codec.json_bytes = failing
        try:
            with pytest.raises(ValueError):
                encode_deferred({"a": np.ones(10_000)}, shm=lambda n: arena.alloc(n, 0.05, True))
        finally:
            codec.json_bytes = real
        time.sleep(0.1)
        # no message names it: no longer "being filled", so it comes back at its pick-up deadline (the server's
        # replies: 60 s) instead of never
        assert calls and arena.in_use() == 0
    finally:
        arena.close()


def test_held_fields_keep_their_values_while_later_getfields_reuse_the_arena(tmp_path):
    """Real processes over real Zenoh: each getField reply is copied after it is sent; a caller that keeps the
    fields of earlier calls must still read their values (a chunk a view points to is never overwritten), and
    the chunks come back once those fields are gone (the app keeps serving from a bounded arena)."""
    with Launcher(tmp_path / "run") as run:
        app = run.start("echo", name=f"echo-deferred-{os.getpid()}")
        node = run.node
        received, fallbacks = node.shm_received, node.shm_fallbacks
        held, expected = [], []
        for k in range(4):
            values = np.full((2 ** 20 // 24 * 8, 3), float(k))         # 8 MB, a different value per call
            app.setField(Field("displacement", values))
            held.append(app.getField("displacement", 0.0))
            expected.append(float(k))
        assert (node.shm_received - received, node.shm_fallbacks - fallbacks) == (4, 0)
        for field, value in zip(held, expected):
            assert not field.values.flags.writeable
            assert field.values.min() == field.values.max() == value
        del held, field
        for k in range(40):  # 40 x 8 MB through a 256 MB arena: only possible when returned chunks are reused
            back = app.getField("displacement", 0.0)
            assert back.values[0, 0] == 3.0
        assert node.shm_fallbacks - fallbacks == 0
        del back


def test_an_app_killed_between_reply_and_copy_is_reported_as_died(tmp_path):
    """The app replies, then dies before copying the payload: the caller, waiting for the copy, gets AppDied
    naming the call (without the app's 0.5 s pause a reply can die with the process: "the app is gone")."""
    code = ("import os, time, mupif_lite.codec as c\n"
            "real = c.encode_deferred\n"
            "def dying(*a, **k):\n"
            "    m, fill = real(*a, **k)\n"
            "    if fill is None: return m, None\n"
            "    def die(): time.sleep(0.5); os._exit(3)  # the reply is out, the caller waits for the copy\n"
            "    return m, die\n"
            "import mupif_lite.server as s; s.encode_deferred = dying\n"
            "from mupif_lite.echo_app import EchoApp\n"
            "import sys; raise SystemExit(s.app_main(lambda a: EchoApp(), kind='echo'))\n")
    script = tmp_path / "dying_echo.py"
    script.write_text(code)
    from mupif_lite.transport import AppProxy, default_node
    node = default_node()
    name = f"echo-dying-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, str(script), "--name", name, "--namespace", node.namespace,
                             *sum((["--connect", e] for e in node.endpoints), [])],
                            env=dict(os.environ, PYTHONPATH=_ROOT), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        node.wait_for_app(name, 60.0, is_alive=lambda: proc.poll() is None)
        app = AppProxy(name, node)
        app.setField(Field("displacement", np.ones((2 ** 20 // 24 * 2, 3))))
        t0 = time.monotonic()
        with pytest.raises(AppDied, match=r"\.getField: the app died while sending its reply"):
            app.getField("displacement", 0.0)
        assert time.monotonic() - t0 < 5.0
        assert proc.wait(10) == 3
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for path in glob.glob(f"/dev/shm/mupif-lite-{proc.pid}-*.shm"):  # os._exit skipped the app's clean-up
            os.unlink(path)


@pytest.mark.parametrize("ref", [{"seg": ["mupif-lite-1-0123456789abcdef.shm"], "off": 0, "len": 8, "gen": 1},
                                 {"seg": 7, "off": 0, "len": 8, "gen": 1},
                                 {"seg": "../etc/passwd", "off": 0, "len": 8, "gen": 1},
                                 {"seg": "mupif-lite-1-0123456789abcdef.shm", "off": -64, "len": 8, "gen": 1},
                                 {"seg": "mupif-lite-1-0123456789abcdef.shm", "off": 0, "len": 8}])
def test_a_malformed_shared_memory_reference_is_a_codec_error(ref):
    with pytest.raises(CodecError, match="shm: "):
        ShmMaps().resolve(ref)
