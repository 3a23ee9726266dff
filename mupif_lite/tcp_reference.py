"""The plain-socket reference of the transport benchmark: the same request -> tobytes -> frombuffer
pattern over loopback TCP, in a separate process (``python -m mupif_lite.tcp_reference PORT``).

Protocol: 1 byte op + 8 byte length + payload. ``g`` (get n bytes): reply n bytes; ``s`` (set): receive
the payload, reply 8 bytes; ``p`` (ping): reply 8 bytes; ``q``: quit.
"""
from __future__ import annotations

import socket
import struct
import sys

import numpy as np


def recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionError("peer closed")
        got += k
    return buf


def serve(port: int) -> None:
    with socket.create_server(("127.0.0.1", port)) as srv:
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        arrays: dict[int, np.ndarray] = {}
        with conn:
            while True:
                head = recv_exact(conn, 9)
                op, n = head[:1], struct.unpack("<Q", head[1:])[0]
                if op == b"g":
                    a = arrays.get(n)
                    if a is None:
                        a = arrays[n] = np.random.rand(n // 8)
                    conn.sendall(struct.pack("<Q", a.nbytes) + a.tobytes())
                elif op == b"s":
                    a = np.frombuffer(recv_exact(conn, n), dtype=np.float64)
                    conn.sendall(struct.pack("<Q", a.size))
                elif op == b"p":
                    conn.sendall(b"\0" * 8)
                else:
                    return


class Client:
    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def get(self, nbytes: int) -> np.ndarray:
        self.sock.sendall(b"g" + struct.pack("<Q", nbytes))
        n = struct.unpack("<Q", recv_exact(self.sock, 8))[0]
        return np.frombuffer(recv_exact(self.sock, n), dtype=np.float64)

    def set(self, a: np.ndarray) -> None:
        self.sock.sendall(b"s" + struct.pack("<Q", a.nbytes) + a.tobytes())
        recv_exact(self.sock, 8)

    def ping(self) -> None:
        self.sock.sendall(b"p" + struct.pack("<Q", 0))
        recv_exact(self.sock, 8)

    def close(self) -> None:
        try:
            self.sock.sendall(b"q" + struct.pack("<Q", 0))
        finally:
            self.sock.close()


if __name__ == "__main__":
    serve(int(sys.argv[1]))
