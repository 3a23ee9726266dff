"""Session-wide hygiene: the test process's Zenoh node is closed at the end and no Zenoh shared-memory
segment made during the run is left in /dev/shm."""
import glob

import pytest


@pytest.fixture(scope="session", autouse=True)
def no_leftover_shm_segments():
    before = set(glob.glob("/dev/shm/*.zenoh"))
    yield
    from mupif_lite.shm import remove_orphan_segments
    from mupif_lite.transport import close_default_node
    close_default_node()
    remove_orphan_segments(min_age_s=0.0)
    left = set(glob.glob("/dev/shm/*.zenoh")) - before
    assert not left, f"Zenoh SHM segments left behind: {sorted(left)}"
