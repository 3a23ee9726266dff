"""The Application API (MuPIF's method names) and the metadata an app declares.

A subclass declares what it returns and accepts in ``fields_out``, ``fields_in``, ``properties_out``,
``properties_in`` and implements the ``_``-prefixed hooks. The public methods check every request
against the declaration (so an unknown id gets an error naming what is accepted) and keep the
execution status. The same object serves in-process and, through :mod:`mupif_lite.transport`, remotely.
"""
from __future__ import annotations

import time as _time
import traceback
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from .errors import InvalidInput, UnknownQuantity
from .field import Field
from .property import Property
from .quantities import quantity
from .timestep import TimeStep


class ExecutionStatus(str, Enum):
    """An app's life: created -> initialized -> running (solveStep) -> finished (terminate), or failed.

    >>> ExecutionStatus("running") is ExecutionStatus.RUNNING
    True
    """

    CREATED = "created"
    INITIALIZED = "initialized"
    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"


@dataclass(frozen=True)
class QuantitySpec:
    """One field or property an app returns or accepts; unit and kind come from the quantity registry.

    >>> QuantitySpec("stress", "gauss", "Cauchy stress").to_dict()
    {'name': 'stress', 'location': 'gauss', 'unit': 'Pa', 'kind': 'voigt', 'description': 'Cauchy stress'}
    """

    name: str
    location: str = "node"
    description: str = ""

    @property
    def unit(self) -> str:
        return quantity(self.name).unit

    @property
    def kind(self) -> str:
        return quantity(self.name).kind

    def to_dict(self) -> dict[str, str]:
        return {"name": self.name, "location": self.location, "unit": self.unit, "kind": self.kind,
                "description": self.description}


@dataclass
class Metadata:
    """What :meth:`Application.getMetadata` returns: identity, status, the declared quantities and more.

    >>> md = Metadata("echo", "test app", "0.1", "created", fields_out=[QuantitySpec("stress", "gauss").to_dict()],
    ...               fields_in=[], properties_out=[], properties_in=[])
    >>> md.names("fields_out")
    ['stress']
    >>> Metadata.from_dict(md.to_dict()) == md
    True
    """

    name: str
    description: str
    version: str
    status: str
    fields_out: list[dict[str, str]]
    fields_in: list[dict[str, str]]
    properties_out: list[dict[str, str]]
    properties_in: list[dict[str, str]]
    objects: list[Any] = field(default_factory=list)  # sub-objects (RVE scenes, node sets) selectable by objectID
    extra: dict[str, Any] = field(default_factory=dict)
    last_error: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Metadata":
        return cls(**d)

    def names(self, group: str) -> list[str]:
        return [q["name"] for q in getattr(self, group)]


def _names(specs: list[QuantitySpec]) -> list[str]:
    return [s.name for s in specs]


_ACCEPTED: dict[tuple[type, str], tuple[list, int, frozenset[str]]] = {}   # see Application._accepted


# Declared by the base class for every app (the subclass lists need not repeat them).
COMPUTE_TIME = QuantitySpec("compute_time", "global", "cumulative wall time spent inside solveStep, s")
STATE_ACTION = QuantitySpec("state_action", "global", "'snapshot' | 'restore' | 'drop' the state of objectID "
                            "(in memory; restore keeps the snapshot, so it can be restored again)")
COMPUTE_CLOCK = QuantitySpec("compute_clock", "global", "the host's boot id, under which the app's busy intervals "
                             "(perf_counter seconds) compare with a caller's; asking starts their record")
BUSY_KEPT = 4096       # busy intervals kept between two takes; beyond, the oldest go and the report says how many
STATE_ACTIONS = ("snapshot", "restore", "drop")
STATE = QuantitySpec("state", "global", "objectID's whole state as a plain tree (dicts, lists, arrays, scalars): "
                     "getProperty to checkpoint it, setProperty to restore it (the in-memory snapshot is the same tree)")


def host_boot_id() -> str:
    """This boot of this host (Linux's random boot id): processes that share it share the perf_counter clock
    (CLOCK_MONOTONIC); "" where there is none, which matches no other."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return ""


class Application:
    """Base class of every app. Subclasses set the four spec lists and implement the ``_`` hooks.

    >>> class Clock(Application):
    ...     app_name = "clock"
    ...     properties_out = [QuantitySpec("time_step", "global")]
    ...     def _solve_step(self, tstep):
    ...         self.dt = tstep.dt
    ...     def _get_property(self, propID, time, objectID):
    ...         return Property("time_step", self.dt, time=time)
    >>> app = Clock()
    >>> app.initialize()
    >>> app.solveStep(TimeStep(1, 0.5, 0.5))
    >>> app.getProperty("time_step", 0.5).value, app.status.value
    (0.5, 'running')

    Every request is checked against the declaration, and a refused one names what is accepted:

    >>> app.getField("stress", 0.5)
    Traceback (most recent call last):
    ...
    mupif_lite.errors.UnknownQuantity: clock.getField: 'stress' is not one it returns; it returns: nothing
    >>> app.initialize(mesh="box")
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: clock.initialize: takes no parameters, got ['mesh']
    >>> app.terminate()
    >>> app.getMetadata().status
    'finished'

    Every app returns ``getProperty("compute_time")``: the cumulative wall time of its solveStep calls,
    measured here, so a workflow can split its own wall time into app compute and everything else.
    An app that implements ``_snapshot_state`` / ``_restore_state`` accepts
    ``setProperty(Property("state_action", "snapshot" | "restore" | "drop"), objectID)``: an in-memory
    copy of that object's state to roll back to (an implicit coupling iterates a step from the same start),
    and has the quantity ``state``: ``getProperty("state", t, objectID)`` returns the same snapshot (a plain
    tree of dicts, lists, arrays and scalars: the codec's types, so it crosses the wire and goes into an HDF5
    checkpoint as it is) and ``setProperty(Property("state", tree), objectID)`` restores it, also in a fresh
    app initialised as the first one was (a checkpoint resumed in new processes).

    Output values an app returns from getField are best written into :meth:`output_array` and then
    published (:meth:`publish`): served on a host with shared memory, getField then hands the caller a read-only view
    of them without any copy (in-process, or without shared memory, they are ordinary arrays).
    """

    app_name: str = "application"
    description: str = ""
    version: str = "0.1"
    fields_out: list[QuantitySpec] = []
    fields_in: list[QuantitySpec] = []
    properties_out: list[QuantitySpec] = []
    properties_in: list[QuantitySpec] = []

    def __init__(self) -> None:
        self.status = ExecutionStatus.CREATED
        self.last_error = ""
        self.compute_time = 0.0
        self._busy: list[tuple[float, float]] | None = None     # (start, end) of each compute, once asked for
        self._busy_dropped = 0                                  # the oldest of them dropped since the last take
        self._snapshots: dict[Any, Any] = {}
        self._arrays: Any = None  # where output_array allocates (the server's node), None: ordinary arrays

    # --- output arrays -------------------------------------------------------------------------------
    def use_output_arrays(self, source: Any) -> None:
        """Allocate :meth:`output_array` from ``source`` (an object with ``output_array(shape, dtype)`` and
        ``publish(a)``; the server passes its node, whose shared-memory arena lends published arrays)."""
        self._arrays = source

    def output_array(self, shape: int | tuple[int, ...], dtype: Any = float) -> Any:
        """A new writable array for values this app will return; in the app's shared-memory arena when it is
        served with one (else an ordinary ``numpy.empty``). Write it, then :meth:`publish` it.

        >>> app = Application(); u = app.output_array((2, 3)); u[:] = 1.0
        >>> app.publish(u).flags.writeable
        False
        """
        a = self._arrays.output_array(shape, dtype) if getattr(self, "_arrays", None) is not None else None
        return np.empty(shape, dtype) if a is None else a

    def publish(self, a: Any) -> Any:
        """Make ``a`` read-only and return it. A published output array is lent to callers by reference:
        **never write it again** (a caller may hold it; its view must not change) — write the next version
        into a new :meth:`output_array` (its memory is reused once no caller holds the old one and the app
        has dropped it)."""
        if getattr(self, "_arrays", None) is not None:
            return self._arrays.publish(a)
        a.flags.writeable = False
        return a

    # --- the API -----------------------------------------------------------------------------------
    def initialize(self, **params: Any) -> None:
        self._run(self._initialize, **params)
        self.status = ExecutionStatus.INITIALIZED

    def solveStep(self, tstep: TimeStep) -> None:
        if not isinstance(tstep, TimeStep):
            raise InvalidInput(f"solveStep: expected a TimeStep, got {type(tstep).__name__}")
        previous, self.status = self.status, ExecutionStatus.RUNNING
        start = _time.perf_counter()
        try:
            self._run(self._solve_step, tstep)
        except InvalidInput:
            self.status = previous
            raise
        finally:
            self.count_compute(start)

    def count_compute(self, start: float) -> None:
        """Count the compute from ``start`` (perf_counter) until now in compute_time and the busy intervals."""
        end = _time.perf_counter()
        self.compute_time += end - start
        if self._busy is not None:
            if len(self._busy) >= BUSY_KEPT:
                del self._busy[0]
                self._busy_dropped += 1
            self._busy.append((start, end))

    def busy_report(self) -> dict[str, Any]:
        """The busy intervals since the last report, ``{"busy": (k, 2) perf_counter seconds}``, with
        ``"busy_dropped"``: how many older ones did not fit in ``BUSY_KEPT`` (only when some did not); ``{}`` when
        nobody asked for the ``compute_clock``. An app puts it beside compute_time in what it returns every step.

        >>> app = Application(); app.getProperty("compute_clock", 0.0).value["boot_id"] == host_boot_id()
        True
        >>> app.count_compute(_time.perf_counter()); app.busy_report()["busy"].shape, app.busy_report()["busy"].shape
        ((1, 2), (0, 2))
        >>> for _ in range(BUSY_KEPT + 3):
        ...     app.count_compute(_time.perf_counter())
        >>> report = app.busy_report(); report["busy"].shape, report["busy_dropped"]
        ((4096, 2), 3)
        """
        if self._busy is None:
            return {}
        report: dict[str, Any] = {"busy": np.array(self._busy, float).reshape(-1, 2)}
        if self._busy_dropped:
            report["busy_dropped"] = self._busy_dropped
        self._busy, self._busy_dropped = [], 0
        return report

    def work_ahead(self) -> None:
        """Work the next call will need, done at once: the server calls it after each reply, so it runs while the
        reply travels and the caller works (:meth:`_work_ahead`, which returns True when it did something); it
        counts as compute."""
        start = _time.perf_counter()
        if self._work_ahead():
            self.count_compute(start)

    def _work_ahead(self) -> bool:
        return False

    def finishStep(self, tstep: TimeStep) -> None:
        self._run(self._finish_step, tstep)

    def getField(self, fieldID: str, time: float, objectID: int | str = 0) -> Field:
        self._check(fieldID, self.fields_out, "getField", "returns")
        return self._get_field(fieldID, float(time), objectID)

    def setField(self, field: Field, objectID: int | str = 0) -> None:
        if not isinstance(field, Field):
            raise InvalidInput(f"setField: expected a Field, got {type(field).__name__}")
        self._check(field.quantity, self.fields_in, "setField", "accepts")
        self._set_field(field, objectID)

    def getProperty(self, propID: str, time: float, objectID: int | str = 0) -> Property:
        self._check(propID, self.properties_out, "getProperty", "returns")
        if propID == COMPUTE_TIME.name:
            return Property(propID, float(self.compute_time), time=float(time))
        if propID == COMPUTE_CLOCK.name:
            if self._busy is None:
                self._busy = []
            return Property(propID, {"boot_id": host_boot_id()}, time=float(time))
        if propID == STATE.name:
            return Property(propID, self._snapshot_state(objectID), time=float(time))
        return self._get_property(propID, float(time), objectID)

    def setProperty(self, prop: Property, objectID: int | str = 0) -> None:
        if not isinstance(prop, Property):
            raise InvalidInput(f"setProperty: expected a Property, got {type(prop).__name__}")
        self._check(prop.quantity, self.properties_in, "setProperty", "accepts")
        if prop.quantity == STATE_ACTION.name:
            self._state_action(str(prop.value), objectID)
            return
        if prop.quantity == STATE.name:
            if not isinstance(prop.value, dict):
                raise InvalidInput(f"{self.app_name}.setProperty(state): expected the tree getProperty('state') "
                                   f"returns (a dict), got {type(prop.value).__name__}")
            self._restore_state(objectID, prop.value)
            return
        self._set_property(prop, objectID)

    @property
    def supports_state(self) -> bool:
        """True when the app can snapshot and restore an object's state (it overrides both hooks)."""
        cls = type(self)
        return (cls._snapshot_state is not Application._snapshot_state
                and cls._restore_state is not Application._restore_state)

    def _properties_out(self) -> list[QuantitySpec]:
        return [*self.properties_out, COMPUTE_TIME, COMPUTE_CLOCK, *([STATE] if self.supports_state else [])]

    def _properties_in(self) -> list[QuantitySpec]:
        return [*self.properties_in, STATE_ACTION, STATE] if self.supports_state else list(self.properties_in)

    def _state_action(self, action: str, objectID: int | str) -> None:
        key = str(objectID)
        if action == "snapshot":
            self._snapshots[key] = self._snapshot_state(objectID)
        elif action == "restore":
            if key not in self._snapshots:
                raise InvalidInput(f"{self.app_name}.setProperty(state_action='restore'): no snapshot of objectID "
                                   f"{objectID!r}; take one with state_action='snapshot' first")
            self._restore_state(objectID, self._snapshots[key])
        elif action == "drop":
            self._snapshots.pop(key, None)
        else:
            raise InvalidInput(f"{self.app_name}.setProperty(state_action): {action!r} is not one of {STATE_ACTIONS}")

    def getCriticalTimeStep(self) -> float:
        return float(self._critical_time_step())

    def getMetadata(self) -> Metadata:
        return Metadata(
            name=self.app_name, description=self.description, version=self.version,
            status=self.status.value,
            fields_out=[s.to_dict() for s in self.fields_out], fields_in=[s.to_dict() for s in self.fields_in],
            properties_out=[s.to_dict() for s in self._properties_out()],
            properties_in=[s.to_dict() for s in self._properties_in()],
            objects=list(self._objects()), extra=self._extra_metadata(), last_error=self.last_error,
        )

    def terminate(self) -> None:
        self._snapshots.clear()
        self._terminate()
        if self.status is not ExecutionStatus.FAILED:
            self.status = ExecutionStatus.FINISHED

    # --- hooks for subclasses ------------------------------------------------------------------------
    def _initialize(self, **params: Any) -> None:
        if params:
            raise InvalidInput(f"{self.app_name}.initialize: takes no parameters, got {sorted(params)}")

    def _solve_step(self, tstep: TimeStep) -> None:
        raise NotImplementedError(f"{self.app_name} does not implement solveStep")

    def _finish_step(self, tstep: TimeStep) -> None:
        pass

    def _get_field(self, fieldID: str, time: float, objectID: int | str) -> Field:
        raise NotImplementedError

    def _set_field(self, field: Field, objectID: int | str) -> None:
        raise NotImplementedError

    def _get_property(self, propID: str, time: float, objectID: int | str) -> Property:
        raise NotImplementedError

    def _set_property(self, prop: Property, objectID: int | str) -> None:
        raise NotImplementedError

    def _critical_time_step(self) -> float:
        return float("inf")

    def _snapshot_state(self, objectID: int | str) -> dict[str, Any]:
        """A copy of objectID's state as a plain tree (dicts with str keys, lists, numpy arrays, scalars,
        None): kept in memory by state_action 'snapshot', returned by getProperty('state'). Override
        together with _restore_state, which gets the same tree back (arrays possibly read-only: copy)."""
        raise NotImplementedError

    def _restore_state(self, objectID: int | str, snapshot: Any) -> None:
        raise NotImplementedError

    def _objects(self) -> list[Any]:
        return [0]

    def _extra_metadata(self) -> dict[str, Any]:
        return {}

    def _terminate(self) -> None:
        pass

    # --- helpers -------------------------------------------------------------------------------------
    def _check(self, qid: str, base: list[QuantitySpec], call: str, verb: str) -> None:
        """``qid`` is one ``call`` accepts: declared in ``base`` (the class's list; for properties plus the
        base class's own), or an UnknownQuantity naming those accepted."""
        if qid not in self._accepted(call, base):
            accepted = ", ".join(_names(self._declared(call, base))) or "nothing"
            raise UnknownQuantity(f"{self.app_name}.{call}: {qid!r} is not one it {verb}; it {verb}: {accepted}")

    def _accepted(self, call: str, base: list[QuantitySpec]) -> frozenset[str]:
        """The ids ``call`` accepts, built once per class and call (again when its list ``base`` changes), not
        a list of names per request."""
        key = (type(self), call)
        hit = _ACCEPTED.get(key)
        if hit is None or hit[0] is not base or hit[1] != len(base):
            _ACCEPTED[key] = hit = (base, len(base), frozenset(_names(self._declared(call, base))))
        return hit[2]

    def _declared(self, call: str, base: list[QuantitySpec]) -> list[QuantitySpec]:
        """What ``call`` accepts: the class's list ``base``, for properties with the base class's own."""
        if call == "getProperty":
            return self._properties_out()
        return self._properties_in() if call == "setProperty" else base

    def _run(self, fn, *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except InvalidInput:
            raise  # a refused request leaves the state as it was
        except Exception as exc:
            self.status = ExecutionStatus.FAILED
            self.last_error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            raise
