"""Lexical layer of OOFEM text input: logical lines, tokens, and typed attribute lookup in a record.

One record per line, ``#`` lines are comments, a trailing ``\\`` continues the line, ``@include "file"``
inserts a file, everything outside double quotes is lower-cased, and an attribute is the first token
equal to its name (OOFEM's reader). Values: int, real, arrays ``size v1 .. vsize``, range lists
``{1 7 (10 20)}``. Every error names the source, the line and the record.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput

_REQUIRED = object()


@dataclass
class Record:
    tokens: list[str]
    line: int
    source: str
    used: set[int] = field(default_factory=set)

    @property
    def keyword(self) -> str:
        return self.tokens[0]

    def where(self) -> str:
        return f"{self.source}:{self.line}: record '{self.keyword}'"

    def error(self, msg: str) -> InvalidInput:
        return InvalidInput(f"{self.where()}: {msg}")

    def record_id(self) -> int:
        self.used.add(1)
        if len(self.tokens) < 2:
            raise self.error("expected an id after the keyword")
        return self._int(1, "id")

    def _find(self, name: str) -> int | None:
        for i, t in enumerate(self.tokens[1:], start=1):
            if t == name:
                self.used.add(i)
                return i
        return None

    def has(self, name: str) -> bool:
        return name in self.tokens[1:]

    def _tok(self, i: int, what: str) -> str:
        if i >= len(self.tokens):
            raise self.error(f"{what}: the record ends where a value was expected")
        self.used.add(i)
        return self.tokens[i]

    def _int(self, i: int, what: str) -> int:
        t = self._tok(i, what)
        try:
            return int(t)
        except ValueError:
            try:
                v = float(t)
            except ValueError:
                v = float("nan")
            if v.is_integer():
                return int(v)
            raise self.error(f"{what}: expected an integer, got {t!r}") from None

    def _real(self, i: int, what: str) -> float:
        t = self._tok(i, what)
        try:
            return float(t)
        except ValueError:
            raise self.error(f"{what}: expected a real number, got {t!r}") from None

    def int(self, name: str, default: Any = _REQUIRED) -> int:
        i = self._find(name)
        if i is None:
            if default is _REQUIRED:
                raise self.error(f"attribute '{name}' (an integer) is required")
            return default
        return self._int(i + 1, f"attribute '{name}'")

    def real(self, name: str, default: Any = _REQUIRED) -> float:
        i = self._find(name)
        if i is None:
            if default is _REQUIRED:
                raise self.error(f"attribute '{name}' (a real number) is required")
            return default
        return self._real(i + 1, f"attribute '{name}'")

    def int_array(self, name: str, default: Any = _REQUIRED) -> np.ndarray:
        return self._array(name, default, self._int, "integer")

    def real_array(self, name: str, default: Any = _REQUIRED) -> np.ndarray:
        return self._array(name, default, self._real, "real")

    def _array(self, name: str, default: Any, reader, kind: str) -> np.ndarray:
        i = self._find(name)
        if i is None:
            if default is _REQUIRED:
                raise self.error(f"attribute '{name}' ({kind} array: size then values) is required")
            return default
        what = f"attribute '{name}' ({kind} array: size then values)"
        n = self._int(i + 1, what)
        if n < 0:
            raise self.error(f"{what}: negative size {n}")
        return np.array([reader(i + 2 + k, what) for k in range(n)])

    def range_list(self, name: str) -> list[int]:
        i = self._find(name)
        if i is None:
            return []
        what = f"attribute '{name}' (range list like {{1 7 (10 20)}})"
        if self._tok(i + 1, what) != "{":
            raise self.error(f"{what}: expected '{{', got {self.tokens[i + 1]!r}")
        out, j = [], i + 2
        while True:
            t = self._tok(j, what)
            if t == "}":
                return out
            if t == "(":
                a, b = self._int(j + 1, what), self._int(j + 2, what)
                if self._tok(j + 3, what) != ")":
                    raise self.error(f"{what}: expected ')' after the range ({a} {b}")
                out.extend(range(a, b + 1))
                j += 4
            else:
                out.append(self._int(j, what))
                j += 1

    def unread(self) -> list[str]:
        return [t for i, t in enumerate(self.tokens) if i > 0 and i not in self.used]


# ---- lexing -----------------------------------------------------------------------------------------
def tokenize(line: str) -> list[str]:
    """Split a record into tokens; quoted strings keep their case and quotes; braces split off."""
    tokens, cur, depth, i = [], "", 0, 0

    def flush() -> None:
        nonlocal cur
        if cur:
            tokens.append(cur.lower())
            cur = ""

    while i < len(line):
        c = line[i]
        if c == '"':
            flush()
            j = line.find('"', i + 1)
            if j < 0:
                j = len(line)
            tokens.append(line[i:j + 1])
            i = j + 1
            continue
        if c.isspace():
            flush()
        elif c in "{};" or (depth > 0 and c in "()"):
            flush()
            tokens.append(c)
            depth += {"{": 1, "}": -1}.get(c, 0)
        else:
            cur += c
        i += 1
    flush()
    return tokens


def logical_lines(text: str, source: str, base_dir: str, depth: int = 0) -> list[tuple[str, int, str]]:
    """(line, line number, source) of every non-comment, non-blank logical line."""
    if depth > 10:
        raise InvalidInput(f"{source}: @include nested more than 10 deep")
    raw = text.splitlines()
    out, i = [], 0
    while i < len(raw):
        start, line = i + 1, raw[i]
        while line.rstrip().endswith("\\") and i + 1 < len(raw):
            i += 1
            line = line.rstrip()[:-1] + " " + raw[i]
        i += 1
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.lower().startswith("@include"):
            name = stripped[len("@include"):].strip().strip('"')
            path = name if os.path.isabs(name) else os.path.join(base_dir, name)
            try:
                with open(path) as fh:
                    inc = fh.read()
            except OSError as exc:
                raise InvalidInput(f"{source}:{start}: @include {name!r}: {exc}") from exc
            out.extend(logical_lines(inc, path, os.path.dirname(path), depth + 1))
            continue
        out.append((line, start, source))
    return out
