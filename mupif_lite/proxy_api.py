"""The Application API as seen from a workflow: one set of methods shared by the remote proxy
(:class:`mupif_lite.transport.AppProxy`) and the in-process one (:class:`mupif_lite.workflow.LocalProxy`),
so both have exactly the same signatures. Subclasses implement :meth:`_invoke`, :meth:`_run_batch` and
:meth:`call_async`."""
from __future__ import annotations

import inspect
from concurrent.futures import Future
from typing import Any, Callable

from .api import Metadata
from .codec import CodecError, check_encodable
from .errors import InvalidInput
from .field import Field
from .property import Property
from .timestep import TimeStep

API_METHODS = ("initialize", "solveStep", "finishStep", "getField", "setField", "getProperty", "setProperty",
               "getCriticalTimeStep", "getMetadata", "terminate")
CONTROL_METHODS = ("ping", "batch")


def batch_entries(calls: list[tuple] | tuple) -> list[list]:
    """``[(method, *args[, {keyword: value}]), ...]`` -> ``[[method, [args], {kwargs}], ...]``.

    A trailing dict is taken as the keyword arguments (no API method takes a dict positionally), so
    ``("initialize", {"rows": 3})`` batches ``initialize(rows=3)``.

    >>> batch_entries([("solveStep", 1), ("initialize", {"rows": 3})])
    [['solveStep', [1], {}], ['initialize', [], {'rows': 3}]]
    """
    if not isinstance(calls, (list, tuple)):
        raise InvalidInput(f"batch: expected a list of (method, *args[, kwargs]) tuples, got {type(calls).__name__}")
    entries = []
    for i, call in enumerate(calls):
        if not isinstance(call, (list, tuple)) or not call or not isinstance(call[0], str):
            raise InvalidInput(f"batch: call {i} must be a (method, *args[, kwargs]) tuple, got {str(call)[:80]}")
        if call[0] not in API_METHODS:
            raise InvalidInput(f"batch: {call[0]!r} is not an API method; the API has: {', '.join(API_METHODS)}")
        args, kwargs = list(call[1:]), {}
        if args and isinstance(args[-1], dict):
            kwargs = args.pop()
            if not all(isinstance(k, str) for k in kwargs):
                raise InvalidInput(f"batch: call {i} ({call[0]}): keyword names must be str")
        entries.append([call[0], args, kwargs])
    return entries


def batch_results(entries: list[list], results: list[Any]) -> list[Any]:
    """A batch's results as the calls return them (getMetadata's dict as :class:`Metadata`)."""
    return [Metadata.from_dict(r) if m == "getMetadata" and isinstance(r, dict) else r
            for (m, _, _), r in zip(entries, results)]


def unsendable_argument(method: str, args: list, kwargs: dict[str, Any]) -> str:
    """Which argument of ``method(*args, **kwargs)`` the codec refuses, for the caller's error ("" if none alone).

    >>> unsendable_argument("initialize", [], {"rows": 3, "opts": {"$nd": 0}})
    "keyword argument 'opts'"
    >>> unsendable_argument("batch", [[["getField", ["displacement", 0.0], {}], ["setField", [object()], {}]]], {})
    'batch call 1 (setField), argument 0 (field)'
    """
    if method == "batch" and len(args) == 1 and type(args[0]) is list:
        for i, entry in enumerate(args[0]):
            if type(entry) is list and len(entry) == 3 and type(entry[1]) is list and type(entry[2]) is dict:
                where = unsendable_argument(str(entry[0]), entry[1], entry[2])
                if where:
                    return f"batch call {i} ({entry[0]}), {where}"
    fn = getattr(ApplicationCalls, method, None)
    names = [n for n, q in inspect.signature(fn).parameters.items() if n != "self" and q.kind in
             (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD)] if callable(fn) else []
    for i, a in enumerate(args):
        try:
            check_encodable(a)
        except CodecError:
            return f"argument {i} ({names[i]})" if i < len(names) else f"argument {i}"
    for k, v in kwargs.items():
        if type(k) is not str or k[:1] == "$":
            return f"keyword {k!r}"
        try:
            check_encodable(v)
        except CodecError:
            return f"keyword argument {k!r}"
    return ""


class Finished:
    """A call that has run already, held for its ``result()`` (what :meth:`ApplicationCalls.start` gives
    in-process: there is no other side to compute meanwhile).

    >>> Finished(divmod, 7, 2).result()
    (3, 1)
    """

    def __init__(self, fn: Callable[..., Any], *args: Any):
        self._value: Any = None
        self._error: BaseException | None = None
        try:
            self._value = fn(*args)
        except Exception as exc:
            self._error = exc

    def result(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._value


class ApplicationCalls:
    def _invoke(self, method: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        raise NotImplementedError

    def _run_batch(self, entries: list[list]) -> list[Any]:
        raise NotImplementedError

    def call_async(self, method: str, *args: Any, **kwargs: Any) -> Future:
        """Start ``method(*args, **kwargs)`` (an API method, ``batch`` or ``ping``) and return a Future."""
        raise NotImplementedError

    def start(self, method: str, *args: Any) -> Any:
        """Send ``method(*args)`` (an API method or ``batch``) now; ``.result()`` of what it returns waits for the
        reply (the call's result, or its error raised). Here: the call runs at once (a remote proxy sends it and
        returns while the app computes)."""
        return Finished(self._bound(method), *args)

    def _bound(self, method: str) -> Callable[..., Any]:
        if method not in API_METHODS and method not in CONTROL_METHODS:
            raise InvalidInput(f"unknown method {method!r}; the API has: {', '.join(API_METHODS + CONTROL_METHODS)}")
        return getattr(self, method)

    def batch(self, calls: list[tuple]) -> list[Any]:
        """Several API calls in one round trip, run in order; the first error is raised (the calls
        before it have run). ``calls``: ``[("initialize", {"rows": 3}), ("setField", field),
        ("solveStep", ts), ("getField", "displacement", t)]`` (a trailing dict holds keyword arguments)."""
        entries = batch_entries(calls)
        return batch_results(entries, self._run_batch(entries))

    def initialize(self, **params: Any) -> None:
        return self._invoke("initialize", (), params)

    def solveStep(self, tstep: TimeStep) -> None:
        return self._invoke("solveStep", (tstep,), {})

    def finishStep(self, tstep: TimeStep) -> None:
        return self._invoke("finishStep", (tstep,), {})

    def getField(self, fieldID: str, time: float, objectID: int | str = 0) -> Field:
        return self._invoke("getField", (fieldID, time, objectID), {})

    def setField(self, field: Field, objectID: int | str = 0) -> None:
        return self._invoke("setField", (field, objectID), {})

    def getProperty(self, propID: str, time: float, objectID: int | str = 0) -> Property:
        return self._invoke("getProperty", (propID, time, objectID), {})

    def setProperty(self, prop: Property, objectID: int | str = 0) -> None:
        return self._invoke("setProperty", (prop, objectID), {})

    def getCriticalTimeStep(self) -> float:
        return self._invoke("getCriticalTimeStep", (), {})

    def getMetadata(self) -> Metadata:
        meta = self._invoke("getMetadata", (), {})
        return meta if isinstance(meta, Metadata) else Metadata.from_dict(meta)

    def terminate(self) -> None:
        return self._invoke("terminate", (), {})
