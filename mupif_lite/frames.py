"""Tiny frames: the two messages most calls of a coupled run are made of, packed with ``struct`` instead of
the codec's JSON header (:mod:`mupif_lite.codec`), so that a tiny call runs a few dozen bytecodes on each
side instead of a JSON round trip of a nested header.

Request without arguments (``getCriticalTimeStep()``, ``getMetadata()``, ``terminate()``, ``ping()``)::

    b"MPLr" | uint8 method index in CALL_METHODS | shm token (ASCII, 0 or 16 bytes)

It carries no mesh hashes: a reply to it sends any mesh in full (no argument-free method returns one).

Reply whose value is None, a bool, an int that fits int64 or a float (every ``set*``, ``solveStep``,
``finishStep``, ``initialize``, ``getCriticalTimeStep``, ``ping``): the transport's ``{"ok": value}``::

    b"MPLv" | b"n"                      None
    b"MPLv" | b"t" or b"f"              True, False
    b"MPLv" | b"i" | int64 (LE)         int
    b"MPLv" | b"d" | float64 (LE)       float (nan and inf too)

Everything else (arguments, arrays, objects, errors) goes through the codec. A frame of the wrong length
or with an unknown tag or method raises :class:`CodecError`, never another exception.

>>> decode_value(encode_value(0.5)), decode_value(encode_value(None)), decode_value(encode_value(-3))
(0.5, None, -3)
>>> parse_request(request_frame("getCriticalTimeStep", ""))
('getCriticalTimeStep', '')
"""
from __future__ import annotations

import struct

from .errors import CodecError
from .proxy_api import API_METHODS, CONTROL_METHODS

REQUEST_MAGIC = b"MPLr"
VALUE_MAGIC = b"MPLv"
CALL_METHODS = API_METHODS + CONTROL_METHODS
_METHOD_INDEX = {m: i for i, m in enumerate(CALL_METHODS)}
_TOKEN_LENGTHS = (0, 16)
_INT64 = struct.Struct("<q")
_FLOAT64 = struct.Struct("<d")
_NONE, _TRUE, _FALSE = VALUE_MAGIC + b"n", VALUE_MAGIC + b"t", VALUE_MAGIC + b"f"
_INT_PREFIX, _FLOAT_PREFIX = VALUE_MAGIC + b"i", VALUE_MAGIC + b"d"
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def request_frame(method: str, shm_token: str) -> bytes:
    """The frame of ``method()`` from a caller whose shared-memory token is ``shm_token`` ("" for none)."""
    if method not in _METHOD_INDEX:
        raise CodecError(f"request frame: unknown method {method!r}")
    token = shm_token.encode("ascii")
    if len(token) not in _TOKEN_LENGTHS:
        raise CodecError(f"request frame: shm token must have 0 or 16 characters, got {len(token)}")
    return REQUEST_MAGIC + bytes((_METHOD_INDEX[method],)) + token


def parse_request(data: bytes) -> tuple[str, str]:
    """``(method, shm token)`` of a request frame (``data`` starts with :data:`REQUEST_MAGIC`)."""
    if len(data) - 5 not in _TOKEN_LENGTHS:
        raise CodecError(f"request frame: expected 5 or 21 bytes, got {len(data)}")
    index = data[4]
    if index >= len(CALL_METHODS):
        raise CodecError(f"request frame: method index {index} out of range (0..{len(CALL_METHODS) - 1})")
    token = data[5:]
    if not token.isalnum() and token:
        raise CodecError("request frame: shm token must be ASCII letters and digits")
    return CALL_METHODS[index], token.decode("ascii")


def encode_value(value: object) -> bytes | None:
    """The reply frame of ``{"ok": value}``, or None when ``value`` needs the codec."""
    t = type(value)
    if t is float:
        return _FLOAT_PREFIX + _FLOAT64.pack(value)
    if value is None:
        return _NONE
    if t is bool:
        return _TRUE if value else _FALSE
    if t is int and _INT64_MIN <= value <= _INT64_MAX:
        return _INT_PREFIX + _INT64.pack(value)
    return None


def decode_value(data: bytes) -> object:
    """The value of a reply frame (``data`` starts with :data:`VALUE_MAGIC`)."""
    n = len(data)
    if n == 13:
        tag = data[4]
        if tag == 100:  # b"d"
            return _FLOAT64.unpack_from(data, 5)[0]
        if tag == 105:  # b"i"
            return _INT64.unpack_from(data, 5)[0]
    elif n == 5:
        if data == _NONE:
            return None
        if data == _TRUE:
            return True
        if data == _FALSE:
            return False
    raise CodecError(f"reply frame: unknown tag or wrong length ({n} bytes, starting {bytes(data[:6])!r})")
