"""A small real app for transport tests and benchmarks: it keeps the fields it is given, returns
fields of a requested size, sleeps in ``solveStep`` for ``tstep.dt`` seconds when asked to, raises
on request, and with ``advance`` produces a new version of its displacement in every ``solveStep`` (in an
output array: getField lends it without a copy). ``python -m mupif_lite.echo_app`` serves it."""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from .api import Application, QuantitySpec
from .errors import InstabilityError, InvalidInput
from .field import Field
from .property import Property
from .server import app_main
from .timestep import TimeStep


class EchoApp(Application):
    """Stores what it is given and returns it (``python -m mupif_lite.echo_app`` serves it).

    >>> app = EchoApp()
    >>> app.initialize(rows=2)
    >>> app.getField("displacement", 0.0).values
    array([[0., 1., 2.],
           [3., 4., 5.]])
    >>> app.getProperty("kinetic_energy", 0.0).value     # the sum of the squared values, for checks
    55.0

    With ``advance``, each solveStep writes displacement + dt into a new output array (the old version,
    which a caller may hold, is never written again):

    >>> app.initialize(rows=2, advance=True)
    >>> old = app.getField("displacement", 0.0).values
    >>> app.solveStep(TimeStep(1, 0.5, 0.5)); app.getField("displacement", 0.5).values[0]
    array([0.5, 1.5, 2.5])
    >>> old[0], old.flags.writeable
    (array([0., 1., 2.]), False)
    """

    app_name = "echo"
    description = "stores fields and properties, returns fields of a requested size; for tests and benchmarks"
    fields_out = [QuantitySpec("displacement", "node"), QuantitySpec("stress", "gauss"),
                  QuantitySpec("external_force", "node")]
    fields_in = [QuantitySpec("displacement", "node"), QuantitySpec("stress", "gauss"),
                 QuantitySpec("external_force", "node")]
    properties_out = [QuantitySpec("kinetic_energy", "global"), QuantitySpec("time_step", "global")]
    properties_in = [QuantitySpec("time_step", "global")]

    def __init__(self) -> None:
        super().__init__()
        self.fields: dict[str, Field] = {}
        self.sleep_in_solve = False
        self.fail_at_step: int | None = None
        self.steps_done = 0
        self.dt = 1.0
        self.advance = False
        self.fail_ahead = False
        self.ahead_due = False

    def _initialize(self, rows: int = 0, sleep_in_solve: bool = False, fail_at_step: int | None = None,
                    advance: bool = False, fail_ahead: bool = False, **unknown: Any) -> None:
        if unknown:
            raise InvalidInput(f"echo.initialize: unknown parameters {sorted(unknown)}; "
                               "accepted: rows, sleep_in_solve, fail_at_step, advance, fail_ahead")
        self.fail_ahead = bool(fail_ahead)
        self.sleep_in_solve = bool(sleep_in_solve)
        self.fail_at_step = fail_at_step
        self.advance = bool(advance)
        if rows:
            values = self.output_array((rows, 3))
            values[:] = np.arange(rows * 3, dtype=float).reshape(rows, 3)
            self.fields["displacement"] = Field("displacement", self.publish(values))

    def _solve_step(self, tstep: TimeStep) -> None:
        if self.sleep_in_solve:
            time.sleep(tstep.dt)
        if self.fail_at_step is not None and tstep.number == self.fail_at_step:
            raise InstabilityError(f"echo: NaN in displacement at step {tstep.number} (requested failure)")
        u = self.fields.get("displacement")
        if self.advance and u is not None:  # a new version, never the one a caller may hold
            values = self.output_array(u.values.shape, u.values.dtype)
            np.add(u.values, tstep.dt, out=values)
            self.fields["displacement"] = Field("displacement", self.publish(values), u.location, u.unit, tstep.time)
        self.steps_done += 1
        self.ahead_due = self.fail_ahead

    def _work_ahead(self) -> bool:
        if self.ahead_due:         # after a solveStep's reply (fail_ahead): a failure outside any call
            self.ahead_due = False
            raise RuntimeError("echo: requested failure in work ahead")
        return False

    def _get_field(self, fieldID: str, time: float, objectID: int | str) -> Field:
        if fieldID not in self.fields:
            raise InvalidInput(f"echo.getField: no {fieldID!r} stored yet; stored: {sorted(self.fields)}")
        return self.fields[fieldID]

    def _set_field(self, field: Field, objectID: int | str) -> None:
        self.fields[field.quantity] = field

    def _get_property(self, propID: str, time: float, objectID: int | str) -> Property:
        if propID == "kinetic_energy":
            f = self.fields.get("displacement")
            return Property("kinetic_energy", 0.0 if f is None else float(np.sum(np.asarray(f.values) ** 2)), time=time)
        return Property("time_step", self.dt, time=time)

    def _set_property(self, prop: Property, objectID: int | str) -> None:
        self.dt = float(prop.value)

    def _critical_time_step(self) -> float:
        return 0.5

    def _extra_metadata(self) -> dict[str, Any]:
        return {"steps_done": self.steps_done}


def make_app(args: Any) -> EchoApp:
    return EchoApp()


if __name__ == "__main__":
    raise SystemExit(app_main(make_app, kind="echo"))
