"""Tiny frames: the two messages most calls of a coupled run are made of, packed with ``struct`` instead of
the codec's JSON header (:mod:`mupif_lite.codec`), so that a tiny call runs a few dozen bytecodes on each
side instead of a JSON round trip of a nested header.

Request without arguments (``getCriticalTimeStep()``, ``getMetadata()``, ``terminate()``, ``ping()``)::

    b"MPLr" | uint8 method index in CALL_METHODS | shm token (ASCII, 0 or 16 bytes)

It carries no mesh hashes: a reply to it sends any mesh in full (no argument-free method returns one).

Request whose arguments are plain JSON (str, int, bool, None, finite floats, lists and str-keyed dicts of
them, no key starting with ``$``: those are the codec's tags, refused on both sides;
``getField("displacement", 0.1, 0)``, ``getProperty(...)``, ``initialize(rows=3)``)::

    b"MPLa" | uint8 method index | uint8 token length (0 or 16) | shm token | UTF-8 JSON [args, kwargs, meshes]

``meshes``: the hashes the caller holds, as in the codec's request.

Reply whose value is None, a bool, an int that fits int64 or a float (every ``set*``, ``solveStep``,
``finishStep``, ``initialize``, ``getCriticalTimeStep``, ``ping``): the transport's ``{"ok": value}``::

    b"MPLv" | b"n"                      None
    b"MPLv" | b"t" or b"f"              True, False
    b"MPLv" | b"i" | int64 (LE)         int
    b"MPLv" | b"d" | float64 (LE)       float (nan and inf too)

Calls with arrays, Fields, time steps and batches travel as call frames (:mod:`mupif_lite.call_frames`);
errors and what neither carries go through the codec. A frame of the wrong length or with an unknown tag or
method raises :class:`CodecError`, never another exception.

>>> decode_value(encode_value(0.5)), decode_value(encode_value(None)), decode_value(encode_value(-3))
(0.5, None, -3)
>>> parse_request(request_frame("getCriticalTimeStep", ""))
('getCriticalTimeStep', '')
>>> parse_args_request(args_request_frame("getField", "", ["displacement", 0.1, 0], {}, []))
('getField', '', ['displacement', 0.1, 0], {}, [])
"""
from __future__ import annotations

import struct

from .codec import is_plain, json_bytes, json_value, reserved_key, reserved_key_error
from .errors import CodecError
from .proxy_api import API_METHODS, CONTROL_METHODS

REQUEST_MAGIC = b"MPLr"
ARGS_MAGIC = b"MPLa"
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


def args_request_frame(method: str, shm_token: str, args: list, kwargs: dict, meshes: list[str]) -> bytes | None:
    """The frame of ``method(*args, **kwargs)``, or None when an argument needs the codec (arrays, objects,
    tuples, non-finite floats) or the method is unknown (the codec's request gets the server's error)."""
    index = _METHOD_INDEX.get(method)
    if index is None or not (is_plain(args) and is_plain(kwargs)):
        return None
    token = shm_token.encode("ascii")
    return b"".join((ARGS_MAGIC, bytes((index, len(token))), token, json_bytes([args, kwargs, meshes])))


def parse_args_request(data: bytes) -> tuple[str, str, list, dict, list[str]]:
    """``(method, shm token, args, kwargs, meshes)`` of an arguments frame (``data`` starts with
    :data:`ARGS_MAGIC`)."""
    if len(data) < 6:
        raise CodecError(f"arguments frame: shorter than its 6-byte prefix ({len(data)} bytes)")
    index, token_len = data[4], data[5]
    if index >= len(CALL_METHODS):
        raise CodecError(f"arguments frame: method index {index} out of range (0..{len(CALL_METHODS) - 1})")
    if token_len not in _TOKEN_LENGTHS or len(data) < 6 + token_len:
        raise CodecError(f"arguments frame: shm token length {token_len} (expected 0 or 16) or frame too short")
    token = data[6:6 + token_len]
    if token and not token.isalnum():
        raise CodecError("arguments frame: shm token must be ASCII letters and digits")
    try:
        text = data[6 + token_len:].decode("utf-8")
        body = json_value(text)
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError, JSONDecodeError, ints over 4300 digits
        raise CodecError(f"arguments frame: not valid UTF-8 JSON: {exc}") from None
    if type(body) is not list or len(body) != 3 or type(body[0]) is not list or type(body[1]) is not dict \
            or type(body[2]) is not list or not all(type(h) is str for h in body[2]):
        raise CodecError("arguments frame: expected [args (list), kwargs (dict), meshes (list of str)]")
    if "$" in text:  # a sender of ours never frames a '$' key (is_plain); the codec refuses it with this message
        key = reserved_key(body)
        if key is not None:
            raise CodecError(f"arguments frame: {reserved_key_error(key)}")
    return CALL_METHODS[index], token.decode("ascii"), body[0], body[1], body[2]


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
