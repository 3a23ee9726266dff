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

Output arrays (:meth:`ShmArena.output_array`) are chunks an app writes its results into: once
published (:meth:`ShmArena.publish`: read-only, never written again) they are *lent*, not copied
(:meth:`ShmArena.lend`): each hand-out gets a ticket, a header-only chunk that carries the hand-off state
above, and the reference ``{"seg", "off": ticket, "len", "gen", "at": offset of the data}``. Any number of
tickets may lend one output chunk at a time; the chunk returns to the free list once the app has dropped
every array on it and every ticket is back (returned, its holder dead, or never picked up in time), so a
view a caller holds never changes: an app that produces a new version writes a new output array.

Zenoh's own segments (``*.zenoh``) are cleaned too: ownership is read from ``/proc/<pid>/maps``; a
process removes the segments it maps when it shuts down, and a launcher removes segments no live
process maps after one of its children died (a SIGKILL leaves them behind).
"""
from __future__ import annotations

import atexit
import bisect
import collections
import ctypes
import functools
import glob
import hashlib
import itertools
import math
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
_REF_KEYS = ({"seg", "off", "len", "gen"}, {"seg", "off", "len", "gen", "at"})
_SEGMENT_NAME = re.compile(r"mupif-lite-(\d+)-[0-9a-f]{16}\.shm")
CHUNK_HEADER = 64
CHUNK_ALIGN = 4096
FILL_WORD = 8            # offset of the int32 "payload complete" word in a chunk's header
FILL_FAILED = -1         # the fill word of a chunk whose sender failed to write it
FILL_WAIT_S = 120.0      # a receiver gives up on a chunk whose live sender has not filled it by then
_FILL_POLL_S = 0.1       # how often a waiting receiver checks that the sender is still alive
HOLDER_RECHECK_S = 1.0   # a sender's routine collection asks again whether a holder lives only after this long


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


def _signal_reaches(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def pid_alive(pid: int) -> bool:
    """True while process ``pid`` runs. A zombie counts as dead: a process that died stays a zombie until
    its parent (often the very caller waiting on it) reaps it, and it holds nothing any more."""
    if not _signal_reaches(pid):
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except FileNotFoundError:
        return False  # it went between the signal and the read
    except (OSError, IndexError):
        return True  # no /proc: trust the signal


process_running = pid_alive  # the name the fill wait and the proxies use


class ShmArena:
    """The sending side: chunks of one mapped segment, first fit, freed chunks merged.

    >>> arena = ShmArena(1 << 20)
    >>> ref, view = arena.alloc(1000)
    >>> view[:3] = b"abc"; ref["len"]
    1000
    >>> arena.alloc(2 << 20) is None        # larger than the arena: the caller sends inline
    True

    An output array is written once, published, then lent to any number of receivers without a copy:

    >>> out = arena.output_array((1000,)); out[:] = 7.0
    >>> arena.publish(out) is out, out.flags.writeable
    (True, False)
    >>> ref = arena.lend(out); sorted(ref), ref["len"]
    (['at', 'gen', 'len', 'off', 'seg'], 8000)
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
        self._base = ctypes.addressof(ctypes.c_char.from_buffer(self._mm))
        self._words = np.frombuffer(self._mm, dtype=np.int64)  # the chunks' state words, read in one gather
        self._next_deadline = float("inf")  # the earliest pick-up deadline of a chunk handed out
        self._free: list[list[int]] = [[0, self.size]]     # [offset, size], sorted by offset
        self._out: dict[int, tuple[int, int, float]] = {}  # offset -> (size, gen, unpicked-by deadline)
        self._filling: set[int] = set()                    # offsets of deferred chunks not yet written
        self._abandoned: set[int] = set()                  # of those, the ones to take back once written
        # output chunks: offset -> [size, tickets out, dropped by the app, published]; their offsets, sorted
        self._outputs: dict[int, list] = {}
        self._output_starts: list[int] = []
        self._tickets: dict[int, int] = {}                 # ticket offset -> the output chunk it lends
        # holder pid -> when it was last found alive: a receiver keeps the arrays of a setup call (a mesh) for
        # good, and asking /proc about it at every send cost two file reads per call
        self._holders_seen: dict[int, float] = {}
        self._dropped: collections.deque[int] = collections.deque()  # output chunks whose arrays are all gone
        self._gen = itertools.count(1)
        self._lock = threading.Lock()
        self.sent = 0
        self.lent = 0
        # a process that exits without closing its node leaves no file (a forked child leaves its parent's alone)
        atexit.register(_unlink_at_exit, self.path, os.getpid())

    def alloc(self, nbytes: int, expires_s: float | None = None, deferred: bool = False) -> tuple | None:
        """A chunk for ``nbytes`` of payload: ``(ref, writable view)``, or None when the arena is full.
        ``expires_s``: a chunk not picked up by then is taken back (a reply whose caller stopped waiting).

        ``deferred``: the message may be sent before the payload is written; the result is then ``(ref,
        view, done)`` and ``done(complete)`` must be called once the view is written (a receiver waits for
        it), ``done(False)`` when writing it failed (the receiver gets a CodecError)."""
        need = _chunk_bytes(nbytes)
        with self._lock:
            self._reclaim()  # first: reusing returned chunks keeps to pages already touched (a fresh page faults)
            off = self._take(need)
            if off is None:          # full: are the holders of what is out still alive, now
                self._reclaim(fresh=True)
                off = self._take(need)
            if off is None:
                return None
            gen = self._hand_out(off, need, expires_s, deferred)
            if deferred:
                self._filling.add(off)
            self.sent += 1
        start = off + CHUNK_HEADER
        ref, view = {"seg": self.name, "off": off, "len": nbytes, "gen": gen}, memoryview(self._mm)[start:start + nbytes]
        return (ref, view, functools.partial(self._filled, off, gen)) if deferred else (ref, view)

    def _hand_out(self, off: int, need: int, expires_s: float | None, deferred: bool) -> int:
        gen = next(self._gen)
        store32(self._mm, off + FILL_WORD, 0 if deferred else _fill_mark(gen))
        _store_state(self._mm, off, gen)
        deadline = time.monotonic() + expires_s if expires_s is not None else float("inf")
        self._out[off] = (need, gen, deadline)
        self._next_deadline = min(self._next_deadline, deadline)
        return gen

    def output_array(self, shape: int | tuple[int, ...], dtype: Any = np.float64) -> np.ndarray | None:
        """A writable array in the arena for values the process will send, or None when the arena is
        full. Once published (:meth:`publish`) it is sent by reference (:meth:`lend`); its chunk returns to the
        arena when every array on it is gone and no receiver holds it."""
        dtype = np.dtype(dtype)
        shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(n) for n in shape)
        if any(n < 0 for n in shape):
            raise ValueError(f"output_array: negative dimension in shape {shape}")
        nbytes = math.prod(shape) * dtype.itemsize
        need = _chunk_bytes(nbytes)
        with self._lock:
            self._reclaim()
            off = self._take(need)
            if off is None:
                self._reclaim(fresh=True)
                off = self._take(need)
            if off is None:
                return None
            self._outputs[off] = [need, 0, False, False]
            bisect.insort(self._output_starts, off)
        root = np.frombuffer(self._mm, dtype=np.uint8, count=nbytes, offset=off + CHUNK_HEADER)
        weakref.finalize(root, self._dropped.append, off)  # every view's base is root: it goes with the last one
        return root.view(dtype).reshape(shape)

    def publish(self, a: np.ndarray) -> np.ndarray:
        """Make ``a`` read-only for good; if it lies in an output array it may be lent from now on (the
        process promises not to write that chunk again)."""
        a.flags.writeable = False
        with self._lock:
            off = self._output_of(_address(a) - self._base, a.nbytes)
            if off is not None:
                self._outputs[off][3] = True
        return a

    def lend(self, a: np.ndarray, expires_s: float | None = None) -> dict[str, Any] | None:
        """A reference that lets a receiver map ``a`` where it is, or None if ``a`` is not (a contiguous,
        read-only part of) a published output array or no ticket is free. ``expires_s`` as in :meth:`alloc`."""
        if a.flags.writeable or not a.flags.c_contiguous:
            return None
        at = _address(a) - self._base
        with self._lock:
            self._drain_dropped()
            if len(self._out) >= self._reclaim_at:  # tickets come back by themselves; collect them now and then
                self._reclaim()
            off = self._output_of(at, a.nbytes)
            if off is None or not self._outputs[off][3]:
                return None
            ticket = self._take(CHUNK_ALIGN, from_top=True)  # tickets at the top, outputs and payloads below
            if ticket is None:
                return None
            gen = self._hand_out(ticket, CHUNK_ALIGN, expires_s, False)
            self._tickets[ticket] = off
            self._outputs[off][1] += 1
            self.lent += 1
        return {"seg": self.name, "off": ticket, "len": a.nbytes, "gen": gen, "at": at}

    _reclaim_at = 64

    def _output_of(self, at: int, nbytes: int) -> int | None:
        """The output chunk that holds all of the ``nbytes`` at offset ``at``, if any (under the lock)."""
        if not 0 <= at < self.size or not self._output_starts:
            return None
        i = bisect.bisect_right(self._output_starts, at) - 1
        if i < 0:
            return None
        off = self._output_starts[i]
        return off if at + nbytes <= off + self._outputs[off][0] else None

    def output_bytes(self) -> int:
        """Bytes in output chunks (held by the process's arrays or by receivers), after collecting returns."""
        with self._lock:
            self._reclaim(fresh=True)
            return sum(entry[0] for entry in self._outputs.values())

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
        """Bytes in chunks and tickets not yet returned by receivers (after collecting the returned ones)."""
        with self._lock:
            self._reclaim(fresh=True)
            return sum(size for size, _, _ in self._out.values())

    def _take(self, need: int, from_top: bool = False) -> int | None:
        for block in (reversed(self._free) if from_top else self._free):
            if block[1] >= need:
                off = block[0] + block[1] - need if from_top else block[0]
                if not from_top:
                    block[0] += need
                block[1] -= need
                if block[1] == 0:
                    self._free.remove(block)
                return off
        return None

    def _reclaim(self, fresh: bool = False) -> None:
        """Take back the chunks receivers returned, those held by dead processes and those never picked up in
        time. A holder is asked whether it lives once per pass when it was not found alive within
        HOLDER_RECHECK_S (``fresh``: always; a full arena and the byte counts ask afresh). Many state words are
        read in one gather (each an aligned 8-byte load): a pass over thousands of held chunks costs a fraction
        of a millisecond."""
        self._drain_dropped()
        offs = list(self._out)
        if len(offs) > 32:
            states = self._words[np.array(offs, dtype=np.int64) >> 3].tolist()
        else:
            states = [_load_state(self._mm, off) for off in offs]
        now = time.monotonic()
        expiry = now > self._next_deadline  # rare: a chunk was not picked up in time; look at every unclaimed one
        if expiry:
            self._next_deadline = float("inf")
        alive: dict[int, bool] = {}
        seen, recheck = self._holders_seen, now - HOLDER_RECHECK_S
        for off, state in zip(offs, states):
            if state > 0 and not expiry:
                continue
            if off in self._filling:  # its sender is still writing it, whatever the receiver did
                continue
            if state < 0:
                holder = alive.get(state)
                if holder is None:
                    holder = not fresh and seen.get(state, -math.inf) > recheck
                    if not holder:
                        holder = pid_alive(-state)
                        if holder:
                            seen[state] = now
                        else:
                            seen.pop(state, None)
                    alive[state] = holder
                if not holder:
                    self._release(off)
            elif state == 0:
                self._release(off)
            else:
                _, gen, deadline = self._out[off]
                if state == gen and now > deadline:
                    self._release(off)
                elif state == gen:
                    self._next_deadline = min(self._next_deadline, deadline)
        self._reclaim_at = 2 * len(self._out) + 64

    def _drain_dropped(self) -> None:
        while self._dropped:
            off = self._dropped.popleft()
            entry = self._outputs[off]
            entry[2] = True
            if entry[1] == 0:
                self._free_output(off)

    def _free_output(self, off: int) -> None:
        size = self._outputs.pop(off)[0]
        self._output_starts.remove(off)
        self._give_back(off, size)

    def _release(self, off: int) -> None:
        size, _, _ = self._out.pop(off)
        _store_state(self._mm, off, 0)
        self._give_back(off, size)
        lent = self._tickets.pop(off, None)
        if lent is not None:
            entry = self._outputs[lent]
            entry[1] -= 1
            if entry[1] == 0 and entry[2]:
                self._free_output(lent)

    def _give_back(self, off: int, size: int) -> None:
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
        self._words = np.empty(0, dtype=np.int64)  # its export of the mapping would keep it open
        try:
            self._mm.close()
        except BufferError:  # a view is still alive; the mapping goes with the process
            pass


def _chunk_bytes(nbytes: int) -> int:
    return -(-(nbytes + CHUNK_HEADER) // CHUNK_ALIGN) * CHUNK_ALIGN


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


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
        if not (type(ref) is dict and ref.keys() in _REF_KEYS and type(ref["seg"]) is str
                and type(ref["off"]) is int and type(ref["len"]) is int
                and type(ref["gen"]) is int and type(ref.get("at", 0)) is int
                and min(ref["off"], ref["len"], ref["gen"], ref.get("at", 0)) >= 0):
            raise CodecError(f"shm: expected {{seg, off, len, gen[, at]}} with non-negative ints, got {str(ref)[:120]}")
        mm = self._maps.get(ref["seg"])      # a segment mapped before had its name checked then
        if mm is None:
            if not _SEGMENT_NAME.fullmatch(ref["seg"]):
                raise CodecError(f"shm: {ref['seg'][:80]!r} is not a mupif-lite segment name")
            mm = self._map(ref["seg"])
        off, n = ref["off"], ref["len"]
        at = ref.get("at", off + CHUNK_HEADER)  # a lent output array lies elsewhere; the chunk is its ticket
        if off % CHUNK_ALIGN or off + CHUNK_HEADER > len(mm) or at < CHUNK_HEADER or at + n > len(mm):
            raise CodecError(f"shm: chunk {off} ({n} bytes at {at}) does not fit segment {ref['seg']} ({len(mm)} bytes)")
        state = _load_state(mm, off)
        if state != ref["gen"] or state <= 0:
            raise CodecError(f"shm: chunk {off} of {ref['seg']} is not the one sent (state {state}, expected {ref['gen']})")
        _store_state(mm, off, -os.getpid())
        mark = _fill_mark(ref["gen"])
        if load32(mm, off + FILL_WORD) != mark:
            self._wait_filled(mm, ref, mark)
        region = np.frombuffer(mm, dtype=np.uint8, count=n, offset=at)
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
