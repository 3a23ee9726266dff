"""Shared memory for large payloads, and clean-up of segments left in ``/dev/shm``.

A process that sends large messages owns one :class:`ShmArena`: a sparse file
``/dev/shm/mupif-lite-<pid>-<random>.shm`` mapped once. A message's array buffers are written into a
chunk of it (the one copy of the send) and the Zenoh message carries only the header and a reference
``{"seg", "off", "len", "gen"}``. The receiver maps the segment once (:class:`ShmMaps`) and decodes
read-only arrays that are views on the chunk (no copy); the chunk returns to the sender's arena when
the last of those arrays is freed.

Each chunk starts with a 64-byte header whose first int64 is the hand-off state, written by one side
at a time (8-byte aligned writes are atomic): the sender writes ``gen`` (> 0, sent, not picked up),
the receiver ``-pid`` at pick-up (held) and ``0`` when its arrays are gone (free). The int32 after it
says whether the payload is complete: a sender may send the message first and copy the payload while
it travels (:meth:`ShmArena.alloc` with ``deferred``); it stores ``gen & 0x7fffffff`` there when the
copy is done and wakes the receiver, who waits for that word (a futex, :mod:`mupif_lite.futex`) before
it hands out any array. A chunk being filled is never reused, whatever its state. The sender also
reclaims chunks held by dead processes and chunks it abandons (a call whose app died), so a killed
receiver cannot exhaust the arena; a full arena makes the sender fall back to inline bytes, it never
blocks.

Zenoh's own segments (``*.zenoh``) are cleaned too: ownership is read from ``/proc/<pid>/maps``; a
process removes the segments it maps when it shuts down, and a launcher removes segments no live
process maps after one of its children died (a SIGKILL leaves them behind).
"""
from __future__ import annotations

import atexit
import ctypes
import functools
import glob
import hashlib
import itertools
import mmap
import os
import re
import secrets
import threading
import time
import weakref
from typing import Any

import numpy as np

from .errors import CodecError
from .futex import load32, store32, wait_while, wake

SHM_DIR = "/dev/shm"
SHM_GLOBS = (f"{SHM_DIR}/*.zenoh", f"{SHM_DIR}/mupif-lite-*.shm")
SHM_GLOB = SHM_GLOBS[0]
_SEGMENT_NAME = re.compile(r"mupif-lite-(\d+)-[0-9a-f]{16}\.shm")
CHUNK_HEADER = 64
CHUNK_ALIGN = 4096
FILL_WORD = 8            # offset of the int32 "payload complete" word in a chunk's header
FILL_FAILED = -1         # the fill word of a chunk whose sender failed to write it
FILL_WAIT_S = 120.0      # a receiver gives up on a chunk whose live sender has not filled it by then
_FILL_POLL_S = 0.1       # how often a waiting receiver checks that the sender is still alive


def _fill_mark(gen: int) -> int:
    return gen & 0x7FFFFFFF or 1


def _load_state(mm: mmap.mmap, off: int) -> int:
    """A chunk's state word in one aligned 8-byte load (another process may be writing it)."""
    return ctypes.c_int64.from_buffer(mm, off).value


def _store_state(mm: mmap.mmap, off: int, value: int) -> None:
    """One aligned 8-byte store. Not ``struct.pack_into``: it zero-fills the word before writing the value
    byte by byte, and a reader in another process that sees that 0 takes the chunk for returned (measured:
    35 201 zeros in 1.1 M reads against a writer alternating two non-zero values; none with this store;
    found by ``mupif-lite bench load``: a reply chunk reused while its caller was still reading it)."""
    ctypes.c_int64.from_buffer(mm, off).value = value


class ShmSenderDied(CodecError):
    """The process that sent a message died before it wrote the message's shared-memory payload."""


class ShmUnavailable(CodecError):
    """A message refers to a shared-memory segment this process cannot open (another host, container
    or user): the sender should resend the payload inline."""


def _token() -> str:
    """Equal for two processes exactly when they can open each other's segments: same boot, same
    /dev/shm mount, same user."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        st = os.stat(SHM_DIR)
    except OSError:
        return ""
    return hashlib.sha1(f"{boot}:{st.st_dev}:{st.st_ino}:{os.getuid()}".encode()).hexdigest()[:16]


SHM_TOKEN = _token()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_running(pid: int) -> bool:
    """:func:`pid_alive` that takes a zombie for dead: an app that died stays a zombie until its launcher
    (often the very caller waiting on it) reaps it."""
    if not pid_alive(pid):
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return True  # no /proc: trust the signal


class ShmArena:
    """The sending side: chunks of one mapped segment, first fit, freed chunks merged.

    >>> arena = ShmArena(1 << 20)
    >>> ref, view = arena.alloc(1000)
    >>> view[:3] = b"abc"; ref["len"]
    1000
    >>> arena.alloc(2 << 20) is None        # larger than the arena: the caller sends inline
    True
    >>> arena.close()
    """

    def __init__(self, size: int):
        self.size = int(size)
        self.name = f"mupif-lite-{os.getpid()}-{secrets.token_hex(8)}.shm"
        self.path = os.path.join(SHM_DIR, self.name)
        fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.ftruncate(fd, self.size)  # sparse: pages are allocated when first written
            self._mm = mmap.mmap(fd, self.size)
        finally:
            os.close(fd)
        self._free: list[list[int]] = [[0, self.size]]     # [offset, size], sorted by offset
        self._out: dict[int, tuple[int, int, float]] = {}  # offset -> (size, gen, unpicked-by deadline)
        self._filling: set[int] = set()                    # offsets of deferred chunks not yet written
        self._abandoned: set[int] = set()                  # of those, the ones to take back once written
        self._gen = itertools.count(1)
        self._lock = threading.Lock()
        self.sent = 0
        # a process that exits without closing its node leaves no file (a forked child leaves its parent's alone)
        atexit.register(_unlink_at_exit, self.path, os.getpid())

    def alloc(self, nbytes: int, expires_s: float | None = None, deferred: bool = False) -> tuple | None:
        """A chunk for ``nbytes`` of payload: ``(ref, writable view)``, or None when the arena is full.
        ``expires_s``: a chunk not picked up by then is taken back (a reply whose caller stopped waiting).

        ``deferred``: the message may be sent before the payload is written; the result is then ``(ref,
        view, done)`` and ``done(complete)`` must be called once the view is written (a receiver waits for
        it), ``done(False)`` when writing it failed (the receiver gets a CodecError)."""
        need = -(-(nbytes + CHUNK_HEADER) // CHUNK_ALIGN) * CHUNK_ALIGN
        with self._lock:
            self._reclaim()  # first: reusing returned chunks keeps to pages already touched (a fresh page faults)
            off = self._take(need)
            if off is None:
                return None
            gen = next(self._gen)
            store32(self._mm, off + FILL_WORD, 0 if deferred else _fill_mark(gen))
            _store_state(self._mm, off, gen)
            self._out[off] = (need, gen, time.monotonic() + expires_s if expires_s is not None else float("inf"))
            if deferred:
                self._filling.add(off)
            self.sent += 1
        start = off + CHUNK_HEADER
        ref, view = {"seg": self.name, "off": off, "len": nbytes, "gen": gen}, memoryview(self._mm)[start:start + nbytes]
        return (ref, view, functools.partial(self._filled, off, gen)) if deferred else (ref, view)

    def _filled(self, off: int, gen: int, complete: bool = True) -> None:
        """The payload of a deferred chunk is written (or failed): tell its receiver (who may be waiting)."""
        store32(self._mm, off + FILL_WORD, _fill_mark(gen) if complete else FILL_FAILED)
        wake(self._mm, off + FILL_WORD)
        with self._lock:
            self._filling.discard(off)
            if off in self._abandoned:  # given up while it was written: take it back now, if still unclaimed
                self._abandoned.discard(off)
                self._abandon_unclaimed(off, gen)

    def abandon(self, ref: dict[str, Any]) -> None:
        """Take back a chunk whose receiver will never pick it up (it died, or refused the message)."""
        with self._lock:
            if ref["off"] in self._filling:  # never release a chunk its sender is still writing
                self._abandoned.add(ref["off"])
            else:
                self._abandon_unclaimed(ref["off"], ref["gen"])

    def _abandon_unclaimed(self, off: int, gen: int) -> None:
        entry = self._out.get(off)
        if entry is not None and entry[1] == gen and _load_state(self._mm, off) == gen:
            self._release(off)

    def in_use(self) -> int:
        """Bytes in chunks not yet returned (after collecting the returned ones)."""
        with self._lock:
            self._reclaim()
            return sum(size for size, _, _ in self._out.values())

    def _take(self, need: int) -> int | None:
        for block in self._free:
            if block[1] >= need:
                off = block[0]
                block[0] += need
                block[1] -= need
                if block[1] == 0:
                    self._free.remove(block)
                return off
        return None

    def _reclaim(self) -> None:
        now = time.monotonic()
        for off, (_, gen, deadline) in list(self._out.items()):
            if off in self._filling:  # its sender is still writing it, whatever the receiver did
                continue
            state = _load_state(self._mm, off)
            if state == 0 or (state < 0 and not pid_alive(-state)) or (state == gen and now > deadline):
                self._release(off)

    def _release(self, off: int) -> None:
        size, _, _ = self._out.pop(off)
        _store_state(self._mm, off, 0)
        self._free.append([off, size])
        self._free.sort()
        merged = [self._free[0]]
        for block in self._free[1:]:
            if merged[-1][0] + merged[-1][1] == block[0]:
                merged[-1][1] += block[1]
            else:
                merged.append(block)
        self._free = merged

    def close(self) -> None:
        _unlink_quietly(self.path)
        try:
            self._mm.close()
        except BufferError:  # a view is still alive; the mapping goes with the process
            pass


class ShmMaps:
    """The receiving side: segments mapped once, chunks turned into read-only regions.

    >>> arena, maps = ShmArena(1 << 20), ShmMaps()
    >>> ref, view = arena.alloc(4); view[:] = b"abcd"
    >>> region = maps.resolve(ref); bytes(region), region.flags.writeable
    (b'abcd', False)
    >>> del region; arena.in_use()            # the last view is gone: the chunk is back
    0
    >>> arena.close()
    """

    MAX_MAPPED = 64

    def __init__(self) -> None:
        self._maps: dict[str, mmap.mmap] = {}
        self._lock = threading.Lock()
        self.received = 0

    def resolve(self, ref: Any) -> np.ndarray:
        """The chunk ``ref`` names as a read-only uint8 array; the chunk is released when it (and every
        view of it) is freed."""
        if not (isinstance(ref, dict) and set(ref) == {"seg", "off", "len", "gen"} and isinstance(ref["seg"], str)
                and all(type(ref[k]) is int and ref[k] >= 0 for k in ("off", "len", "gen"))):
            raise CodecError(f"shm: expected {{seg, off, len, gen}} with non-negative ints, got {str(ref)[:120]}")
        if not _SEGMENT_NAME.fullmatch(ref["seg"]):
            raise CodecError(f"shm: {ref['seg'][:80]!r} is not a mupif-lite segment name")
        mm = self._map(ref["seg"])
        off, n = ref["off"], ref["len"]
        if off % CHUNK_ALIGN or off + CHUNK_HEADER + n > len(mm):
            raise CodecError(f"shm: chunk {off}+{n} does not fit segment {ref['seg']} ({len(mm)} bytes)")
        state = _load_state(mm, off)
        if state != ref["gen"] or state <= 0:
            raise CodecError(f"shm: chunk {off} of {ref['seg']} is not the one sent (state {state}, expected {ref['gen']})")
        _store_state(mm, off, -os.getpid())
        mark = _fill_mark(ref["gen"])
        if load32(mm, off + FILL_WORD) != mark:
            self._wait_filled(mm, ref, mark)
        region = np.frombuffer(mm, dtype=np.uint8, count=n, offset=off + CHUNK_HEADER)
        region.flags.writeable = False
        weakref.finalize(region, _store_state, mm, off, 0)
        self.received += 1
        return region

    @staticmethod
    def _wait_filled(mm: mmap.mmap, ref: dict[str, Any], mark: int) -> None:
        """Block until the sender has written the chunk's payload (it sent the message first)."""
        sender = int(_SEGMENT_NAME.fullmatch(ref["seg"]).group(1))
        word = ref["off"] + FILL_WORD
        deadline = time.monotonic() + FILL_WAIT_S
        while True:
            value = load32(mm, word)
            if value == mark:
                return
            error: type[CodecError] = CodecError
            if value == FILL_FAILED:
                problem = "was not written: its sender failed while copying the payload"
            elif value != 0:
                problem = f"holds a payload mark {value} of another message (expected 0 or {mark})"
            elif not process_running(sender):
                error, problem = ShmSenderDied, f"was never filled: its sender (pid {sender}) died"
            elif time.monotonic() > deadline:
                problem = f"was not filled within {FILL_WAIT_S:g} s by its sender (pid {sender})"
            else:
                wait_while(mm, word, 0, _FILL_POLL_S)
                continue
            _store_state(mm, ref["off"], 0)  # not ours to hold: the sender never reuses a chunk it is filling
            raise error(f"shm: chunk {ref['off']} of {ref['seg']} {problem}")

    def _map(self, name: str) -> mmap.mmap:
        with self._lock:
            mm = self._maps.get(name)
            if mm is not None:
                return mm
            try:
                fd = os.open(os.path.join(SHM_DIR, name), os.O_RDWR)
            except OSError as exc:
                raise ShmUnavailable(f"shm: cannot open segment {name}: {exc.strerror}") from None
            try:
                mm = mmap.mmap(fd, os.fstat(fd).st_size)
            finally:
                os.close(fd)
            if len(self._maps) >= self.MAX_MAPPED:  # a dropped mapping lives on while its arrays do
                self._maps.pop(next(iter(self._maps)))
            self._maps[name] = mm
            return mm


def _is_segment(path: str) -> bool:
    return os.path.dirname(path) == SHM_DIR and (path.endswith(".zenoh") or bool(_SEGMENT_NAME.fullmatch(os.path.basename(path))))


def mapped_segments(pid: int | str = "self") -> set[str]:
    """Shared-memory segments (Zenoh's and ours) mapped by one process (empty if it is gone)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            paths = {line.split(maxsplit=5)[5].strip().replace(" (deleted)", "") for line in f if line.count(" ") >= 5}
    except (FileNotFoundError, ProcessLookupError, PermissionError, IndexError):
        return set()
    return {p for p in paths if _is_segment(p)}


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _unlink_at_exit(path: str, creator: int) -> None:
    if os.getpid() == creator:
        _unlink_quietly(path)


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
    """Unlink the Zenoh segments this process maps and the arenas it made (call at shutdown; mappings
    stay valid until exit). Arenas of other processes that it maps as a receiver stay."""
    mine = f"mupif-lite-{os.getpid()}-"
    return remove_segments({p for p in mapped_segments() if p.endswith(".zenoh") or os.path.basename(p).startswith(mine)})


def all_segments() -> set[str]:
    return {p for pattern in SHM_GLOBS for p in glob.glob(pattern)}


def remove_orphan_segments(min_age_s: float = 1.0) -> int:
    """Unlink segments that no live process maps and that are older than ``min_age_s``."""
    live: set[str] = set()
    for maps in glob.glob("/proc/[0-9]*/maps"):
        live |= mapped_segments(maps.split("/")[2])
    now = time.time()
    orphans = set()
    for p in all_segments():
        owner = _SEGMENT_NAME.fullmatch(os.path.basename(p))
        if owner and pid_alive(int(owner.group(1))):
            continue  # an arena of a live process (it may be between creating and mapping it)
        try:
            if p not in live and now - os.stat(p).st_mtime > min_age_s:
                orphans.add(p)
        except FileNotFoundError:
            pass
    return remove_segments(orphans)
