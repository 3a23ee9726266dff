"""The plain-socket references of the transport benchmark, over loopback TCP in a separate process
(``python -m mupif_lite.tcp_reference PORT``).

Two ways a user would move an array through a socket:

* best: ``sendall(memoryview(a))`` (no copy in Python) and ``recv_into`` a reused, preallocated array;
* naive: ``sendall(header + a.tobytes())`` (two extra copies) and a new ``bytearray`` per receive.

Protocol: 1 byte op + 8 byte length. ``g`` / ``G`` (get n bytes, best / naive): reply 8-byte length +
n bytes; ``n`` (get a new version, best): the server first writes ``previous + 1.0`` into its other array
of that size (two arrays in turn, as a solver producing a result), then replies as ``g``; ``s`` / ``S``
(set): the n payload bytes follow, reply 8 bytes; ``p`` (ping): reply 8 bytes; ``q``: quit.
"""
from __future__ import annotations

import socket
import struct
import sys

import numpy as np

_HEAD = struct.Struct("<cQ")
_LEN = struct.Struct("<Q")


def recv_into(sock: socket.socket, buf: memoryview) -> None:
    got, n = 0, len(buf)
    while got < n:
        k = sock.recv_into(buf[got:], n - got)
        if k == 0:
            raise ConnectionError("peer closed")
        got += k


def recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)
    recv_into(sock, memoryview(buf))
    return buf


class _Buffers:
    """Preallocated float64 arrays, one per size, reused by every receive of that size."""

    def __init__(self) -> None:
        self._by_size: dict[int, np.ndarray] = {}

    def get(self, nbytes: int) -> np.ndarray:
        a = self._by_size.get(nbytes)
        if a is None:
            a = self._by_size[nbytes] = np.empty(nbytes // 8)
        return a


def serve(port: int) -> None:
    with socket.create_server(("127.0.0.1", port)) as srv:
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sources: dict[int, np.ndarray] = {}
        versions: dict[int, list[np.ndarray]] = {}  # two arrays per size: the last version, the next one
        sinks = _Buffers()
        with conn:
            while True:
                head = recv_exact(conn, _HEAD.size)
                op, n = _HEAD.unpack(head)
                if op in b"gG":
                    a = sources.get(n)
                    if a is None:
                        a = sources[n] = np.random.rand(n // 8)
                    if op == b"g":
                        conn.sendall(_LEN.pack(a.nbytes))
                        conn.sendall(memoryview(a))
                    else:
                        conn.sendall(_LEN.pack(a.nbytes) + a.tobytes())
                elif op == b"n":
                    pair = versions.get(n)
                    if pair is None:
                        pair = versions[n] = [np.random.rand(n // 8), np.empty(n // 8)]
                    np.add(pair[0], 1.0, out=pair[1])
                    pair.reverse()
                    conn.sendall(_LEN.pack(n))
                    conn.sendall(memoryview(pair[0]))
                elif op == b"s":
                    a = sinks.get(n)
                    recv_into(conn, memoryview(a).cast("B"))
                    conn.sendall(_LEN.pack(a.size))
                elif op == b"S":
                    a = np.frombuffer(recv_exact(conn, n), dtype=np.float64)
                    conn.sendall(_LEN.pack(a.size))
                elif op == b"p":
                    conn.sendall(b"\0" * 8)
                else:
                    return


class Client:
    """The client side of both references: ``get``/``set`` are the best plain version,
    ``get_naive``/``set_naive`` the naive one (start the server first).

    >>> import subprocess, sys, time
    >>> from mupif_lite.transport import free_tcp_port
    >>> port = free_tcp_port()
    >>> server = subprocess.Popen([sys.executable, "-m", "mupif_lite.tcp_reference", str(port)])
    >>> for _ in range(100):
    ...     try:
    ...         client = Client(port); break
    ...     except ConnectionRefusedError:
    ...         time.sleep(0.05)
    >>> bool((client.get(800) == client.get_naive(800)).all()), client.set(np.ones(100))
    (True, None)
    >>> first = client.get_new(800).copy(); bool((client.get_new(800) == first + 1.0).all()), client.close()
    (True, None)
    >>> server.wait(5)
    0
    """

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sinks = _Buffers()
        self._len = bytearray(8)

    def get(self, nbytes: int) -> np.ndarray:
        self.sock.sendall(_HEAD.pack(b"g", nbytes))
        return self._receive()

    def _receive(self) -> np.ndarray:
        recv_into(self.sock, memoryview(self._len))
        a = self._sinks.get(_LEN.unpack(self._len)[0])
        recv_into(self.sock, memoryview(a).cast("B"))
        return a

    def get_new(self, nbytes: int) -> np.ndarray:
        """``get`` of a version the server writes just before sending it."""
        self.sock.sendall(_HEAD.pack(b"n", nbytes))
        return self._receive()

    def set(self, a: np.ndarray) -> None:
        self.sock.sendall(_HEAD.pack(b"s", a.nbytes))
        self.sock.sendall(memoryview(a).cast("B"))
        recv_into(self.sock, memoryview(self._len))

    def get_naive(self, nbytes: int) -> np.ndarray:
        self.sock.sendall(_HEAD.pack(b"G", nbytes))
        n = _LEN.unpack(recv_exact(self.sock, 8))[0]
        return np.frombuffer(recv_exact(self.sock, n), dtype=np.float64)

    def set_naive(self, a: np.ndarray) -> None:
        self.sock.sendall(_HEAD.pack(b"S", a.nbytes) + a.tobytes())
        recv_exact(self.sock, 8)

    def ping(self) -> None:
        self.sock.sendall(_HEAD.pack(b"p", 0))
        recv_into(self.sock, memoryview(self._len))

    def close(self) -> None:
        try:
            self.sock.sendall(_HEAD.pack(b"q", 0))
        finally:
            self.sock.close()


if __name__ == "__main__":
    serve(int(sys.argv[1]))
