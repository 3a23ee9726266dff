"""Wait for a 32-bit word in shared memory to change, woken by another process: Linux futexes on a
``MAP_SHARED`` mapping (the kernel keys them by file and offset, so two processes that map the same
segment wait on the same futex). Where the syscall is not available the wait polls with short sleeps.

A waiter that misses a wake-up cannot hang: ``FUTEX_WAIT`` returns at once when the word no longer holds
the value it was told to wait on, and every wait is bounded by a timeout.

>>> import mmap
>>> mm = mmap.mmap(-1, 4096)
>>> store32(mm, 8, 7); load32(mm, 8), wait_while(mm, 8, 0, 0.01), wait_while(mm, 8, 7, 0.01)
(7, True, False)
>>> wake(mm, 8) >= 0
True
"""
from __future__ import annotations

import ctypes
import mmap
import os
import platform
import time

_SYS_FUTEX = {"x86_64": 202, "aarch64": 98}.get(platform.machine())
_FUTEX_WAIT, _FUTEX_WAKE = 0, 1
_WAKE_ALL = 0x7FFFFFFF
_POLL_S = 50e-6


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc_syscall():
    if _SYS_FUTEX is None or os.uname().sysname != "Linux":
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).syscall  # CDLL: the GIL is released during the call
    except (OSError, AttributeError):
        return None
    fn.restype = ctypes.c_long
    fn.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                   ctypes.c_int]
    return fn


_syscall = _libc_syscall()


def load32(mm: mmap.mmap, off: int) -> int:
    """One aligned 4-byte load of the word at ``off``."""
    return ctypes.c_int32.from_buffer(mm, off).value


def store32(mm: mmap.mmap, off: int, value: int) -> None:
    """One aligned 4-byte store (a reader in another process never sees a half-written word)."""
    ctypes.c_int32.from_buffer(mm, off).value = value


def wait_while(mm: mmap.mmap, off: int, value: int, timeout_s: float) -> bool:
    """Sleep while the word at ``off`` holds ``value``, at most ``timeout_s``; True when it changed."""
    word = ctypes.c_int32.from_buffer(mm, off)
    if word.value != value:
        return True
    if _syscall is not None:
        ts = _Timespec(int(timeout_s), int((timeout_s % 1.0) * 1e9))
        _syscall(_SYS_FUTEX, ctypes.addressof(word), _FUTEX_WAIT, value, ctypes.addressof(ts), None, 0)
        return word.value != value  # woken, timed out, interrupted or the word had already changed
    deadline = time.monotonic() + timeout_s
    while word.value == value and time.monotonic() < deadline:
        time.sleep(_POLL_S)
    return word.value != value


def wake(mm: mmap.mmap, off: int) -> int:
    """Wake every process waiting on the word at ``off`` (call after storing its new value); returns how
    many were woken (0 without the syscall: pollers see the store by themselves)."""
    if _syscall is None:
        return 0
    word = ctypes.c_int32.from_buffer(mm, off)
    return max(0, int(_syscall(_SYS_FUTEX, ctypes.addressof(word), _FUTEX_WAKE, _WAKE_ALL, None, None, 0)))
