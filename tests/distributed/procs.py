"""What the tests ask of /proc about processes they started (Linux)."""
from __future__ import annotations

from pathlib import Path


def cmdline(pid: int | str) -> str:
    """The command line of ``pid``, arguments joined by spaces; "" when the process is gone."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""
