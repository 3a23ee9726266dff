"""The chunk state word of mupif_lite.shm is read and written whole across processes: a reader never sees a
value that no one wrote (struct.pack_into zero-fills before writing, and a reader taking that 0 for
"returned" reused a reply chunk its caller was still reading: `mupif-lite bench load --large-every 1`
gave 1-3 such errors per 40 000 shared-memory replies before, 0 in 109 000 after)."""
from __future__ import annotations

import mmap
import os
import time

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
