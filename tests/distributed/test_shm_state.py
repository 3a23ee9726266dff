"""The shared-memory arena across processes: the chunk state word is read and written whole (a reader never sees a
value that no one wrote (struct.pack_into zero-fills before writing, and a reader taking that 0 for
"returned" reused a reply chunk its caller was still reading: `mupif-lite bench load --large-every 1`
gave 1-3 such errors per 40 000 shared-memory replies before, 0 in 109 000 after)."""
from __future__ import annotations

import mmap
import subprocess
import sys
import os
import time
from pathlib import Path

from mupif_lite.shm import _load_state, _store_state


def test_a_reader_in_another_process_sees_only_written_state_values(tmp_path):
    path = "/dev/shm/mupif-lite-state-test-%d" % os.getpid()
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o600)
    try:
        os.ftruncate(fd, 8192)
        mm = mmap.mmap(fd, 8192)
    finally:
        os.close(fd)
        os.unlink(path)
    off, values = 4096, (1243, -28795)          # a generation and a "picked up by pid" marker
    _store_state(mm, off, values[0])
    stop_at = time.time() + 1.0
    writer = os.fork()
    if writer == 0:
        try:
            while time.time() < stop_at:
                _store_state(mm, off, values[1])
                _store_state(mm, off, values[0])
        finally:
            os._exit(0)
    seen: dict[int, int] = {}
    while time.time() < stop_at:
        v = _load_state(mm, off)
        seen[v] = seen.get(v, 0) + 1
    os.waitpid(writer, 0)
    assert set(seen) <= set(values), {v: n for v, n in seen.items() if v not in values}
    assert len(seen) == 2                       # both were seen: the writer really ran alongside


def test_an_arena_of_a_process_that_exits_without_closing_it_leaves_no_file():
    """A process that makes an arena and exits normally without closing its node: the file is unlinked at exit."""
    code = ("import sys; from mupif_lite.shm import ShmArena; a = ShmArena(1 << 20); "
            "a.alloc(1000); print(a.path); sys.stdout.flush()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2])))
    assert out.returncode == 0, out.stderr
    path = out.stdout.strip()
    assert path.startswith("/dev/shm/mupif-lite-") and not os.path.exists(path)
