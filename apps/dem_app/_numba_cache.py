"""numba's on-disk cache (``cache=True``) is invalidated only when the source file of the cached function
itself changes, not when a kernel it calls (in another module) does: a stale compiled step loop would run
old physics. So the cache folder is keyed by a hash of every module of this package that holds compiled
kernels; any edit to one of them starts a fresh cache. Each of those modules imports this one first.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba

_KERNEL_MODULES = ("kernels.py", "bond_kernels.py", "facet_kernels.py", "steploop.py", "parallel_step.py", "packing.py")


def _kernel_cache_dir() -> str:
    here = Path(__file__).resolve().parent
    h = hashlib.blake2b(digest_size=8)
    for name in _KERNEL_MODULES:
        path = here / name
        if path.exists():
            h.update(path.read_bytes())
    base = Path(os.environ.get("MUPIF_LITE_NUMBA_CACHE", Path.home() / ".cache" / "mupif-lite" / "numba"))
    return str(base / h.hexdigest())


def _use_kernel_keyed_cache() -> None:
    if not os.environ.get("NUMBA_CACHE_DIR"):  # a cache folder the user chose is respected
        numba.config.CACHE_DIR = _kernel_cache_dir()


_use_kernel_keyed_cache()
