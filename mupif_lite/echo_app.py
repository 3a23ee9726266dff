"""A small real app for transport tests and benchmarks: it keeps the fields it is given, returns
fields of a requested size, sleeps in ``solveStep`` for ``tstep.dt`` seconds when asked to, and raises
on request. ``python -m mupif_lite.echo_app`` serves it."""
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

    def _initialize(self, rows: int = 0, sleep_in_solve: bool = False, fail_at_step: int | None = None,
                    **unknown: Any) -> None:
        if unknown:
            raise InvalidInput(f"echo.initialize: unknown parameters {sorted(unknown)}; accepted: rows, sleep_in_solve, fail_at_step")
        self.sleep_in_solve = bool(sleep_in_solve)
        self.fail_at_step = fail_at_step
        if rows:
            self.fields["displacement"] = Field("displacement", np.arange(rows * 3, dtype=float).reshape(rows, 3))

    def _solve_step(self, tstep: TimeStep) -> None:
        if self.sleep_in_solve:
            time.sleep(tstep.dt)
        if self.fail_at_step is not None and tstep.number == self.fail_at_step:
            raise InstabilityError(f"echo: NaN in displacement at step {tstep.number} (requested failure)")
        self.steps_done += 1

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
