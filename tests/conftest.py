"""Session-wide hygiene: the test process's Zenoh node is closed at the end, segments of dead processes
are removed, and no shared-memory segment (ours or Zenoh's) made during the run is still held by a process this
test run started (a leaked app)."""
import os

import pytest


def _descends_from_us(pid: str) -> bool:
    me = os.getpid()
    while pid not in ("0", "1"):
        try:
            with open(f"/proc/{pid}/stat") as f:
                pid = f.read().rsplit(")", 1)[1].split()[1]
        except OSError:
            return False
        if int(pid) == me:
            return True
    return False


@pytest.fixture(scope="session", autouse=True)
def no_leftover_shm_segments():
    from mupif_lite.shm import all_segments
    before = all_segments()
    yield
    from mupif_lite.shm import mapped_segments, remove_orphan_segments
    from mupif_lite.transport import close_default_node
    close_default_node()
    remove_orphan_segments(min_age_s=0.0)
    left = all_segments() - before
    holders = {pid for pid in os.listdir("/proc") if pid.isdigit() and mapped_segments(pid) & left}
    leaked = sorted(pid for pid in holders if _descends_from_us(pid))
    assert not leaked, f"processes started by the tests still hold shared-memory segments: pids {leaked}"
