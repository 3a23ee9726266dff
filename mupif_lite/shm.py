"""Clean-up of Zenoh shared-memory segments (``/dev/shm/*.zenoh``), which Zenoh leaves behind on exit.

Zenoh names segments with random ids, so ownership is read from ``/proc/<pid>/maps``: a process
removes the segments it maps when it shuts down, and a launcher removes segments no live process maps
after one of its children died (a SIGKILL leaves them behind).
"""
from __future__ import annotations

import glob
import os
import time

SHM_GLOB = "/dev/shm/*.zenoh"


def mapped_segments(pid: int | str = "self") -> set[str]:
    """Zenoh segments mapped by one process (empty if it is gone)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            return {line.split(maxsplit=5)[5].strip() for line in f
                    if line.count(" ") >= 5 and line.rstrip().endswith(".zenoh") and "/dev/shm/" in line}
    except (FileNotFoundError, ProcessLookupError, PermissionError, IndexError):
        return set()


def remove_segments(paths: set[str]) -> int:
    n = 0
    for p in paths:
        p = p.replace(" (deleted)", "")
        try:
            os.unlink(p)
            n += 1
        except FileNotFoundError:
            pass
    return n


def remove_own_segments() -> int:
    """Unlink the segments this process maps (call at shutdown; mappings stay valid until exit)."""
    return remove_segments(mapped_segments())


def remove_orphan_segments(min_age_s: float = 1.0) -> int:
    """Unlink Zenoh segments that no live process maps and that are older than ``min_age_s``."""
    live: set[str] = set()
    for maps in glob.glob("/proc/[0-9]*/maps"):
        live |= mapped_segments(maps.split("/")[2])
    now = time.time()
    orphans = set()
    for p in glob.glob(SHM_GLOB):
        try:
            if p not in live and now - os.stat(p).st_mtime > min_age_s:
                orphans.add(p)
        except FileNotFoundError:
            pass
    return remove_segments(orphans)
