"""The Application base class: request checks against the declared metadata, and the execution status."""
from __future__ import annotations

import numpy as np
import pytest

from mupif_lite import (Application, ExecutionStatus, Field, InstabilityError, InvalidInput, Metadata, Property,
                        QuantitySpec, TimeStep, UnknownQuantity)
from mupif_lite import codec


class SpringApp(Application):
    """One linear spring per node: u = f / k; the smallest app that exercises every hook."""

    app_name = "spring"
    fields_out = [QuantitySpec("displacement"), QuantitySpec("velocity")]
    fields_in = [QuantitySpec("external_force")]
    properties_out = [QuantitySpec("strain_energy", "global")]
    properties_in = [QuantitySpec("time_step", "global")]

    def _initialize(self, stiffness: float = 1.0, n: int = 2) -> None:
        if stiffness <= 0:
            raise InvalidInput(f"spring.initialize: stiffness must be > 0, got {stiffness}")
        self.k = stiffness
        self.force = np.zeros((n, 3))
        self.u = np.zeros((n, 3))
        self.u_old = np.zeros((n, 3))
        self.dt = 1.0

    def _solve_step(self, tstep: TimeStep) -> None:
        if tstep.dt <= 0:
            raise InvalidInput(f"spring.solveStep: dt must be > 0, got {tstep.dt}")
        if not np.isfinite(self.force).all():
            raise InstabilityError("spring.solveStep: the force is not finite")
        self.u_old, self.u = self.u, self.force / self.k

    def _get_field(self, fieldID, time, objectID):
        values = self.u if fieldID == "displacement" else (self.u - self.u_old) / self.dt
        return Field(fieldID, values, time=time)

    def _set_field(self, field, objectID):
        self.force = np.array(field.values)

    def _get_property(self, propID, time, objectID):
        return Property(propID, 0.5 * self.k * float(np.sum(self.u ** 2)), time=time)

    def _set_property(self, prop, objectID):
        self.dt = float(prop.value)


def test_unknown_field_id_lists_the_accepted_ones():
    app = SpringApp()
    app.initialize()
    with pytest.raises(UnknownQuantity, match=r"'stress' is not one it returns; it returns: displacement, velocity") as e:
        app.getField("stress", 0.0)
    assert isinstance(e.value, InvalidInput) and isinstance(e.value, KeyError)
    assert "'" not in str(e.value)[:1]  # not KeyError's quoted repr
    with pytest.raises(UnknownQuantity, match="it accepts: external_force"):
        app.setField(Field("displacement", np.zeros((2, 3))))
    with pytest.raises(UnknownQuantity, match="it returns: strain_energy"):
        app.getProperty("kinetic_energy", 0.0)
    with pytest.raises(UnknownQuantity, match="it accepts: time_step"):
        app.setProperty(Property("porosity", 0.4))


def test_wrong_argument_types_are_rejected():
    app = SpringApp()
    app.initialize()
    with pytest.raises(InvalidInput, match="expected a TimeStep, got float"):
        app.solveStep(1.0)
    with pytest.raises(InvalidInput, match="expected a Field, got ndarray"):
        app.setField(np.zeros((2, 3)))
    with pytest.raises(InvalidInput, match="expected a Property, got float"):
        app.setProperty(0.1)


def test_a_round_of_calls_and_the_status_transitions():
    app = SpringApp()
    assert app.status is ExecutionStatus.CREATED
    app.initialize(stiffness=2.0)
    assert app.status is ExecutionStatus.INITIALIZED
    app.setField(Field("external_force", np.array([[2.0, 0, 0], [0, 4.0, 0]])))
    app.setProperty(Property("time_step", 0.5))
    ts = TimeStep(1, 0.5, 0.5, 1.0)
    app.solveStep(ts)
    assert app.status is ExecutionStatus.RUNNING
    app.finishStep(ts)
    np.testing.assert_array_equal(app.getField("displacement", ts.time).values, [[1, 0, 0], [0, 2, 0]])
    np.testing.assert_array_equal(app.getField("velocity", ts.time).values, [[2, 0, 0], [0, 4, 0]])
    assert float(app.getProperty("strain_energy", ts.time)) == pytest.approx(0.5 * 2.0 * 5.0)
    assert app.getMetadata().status == "running"
    app.terminate()
    assert app.status is ExecutionStatus.FINISHED


def test_a_solver_failure_marks_the_app_failed_and_keeps_the_error():
    app = SpringApp()
    app.initialize()
    app.setField(Field("external_force", np.full((2, 3), np.nan)))
    with pytest.raises(InstabilityError, match="not finite"):
        app.solveStep(TimeStep(1, 1.0, 1.0))
    assert app.status is ExecutionStatus.FAILED
    meta = app.getMetadata()
    assert meta.status == "failed" and meta.last_error.endswith("InstabilityError: spring.solveStep: the force is not finite")
    app.terminate()
    assert app.status is ExecutionStatus.FAILED  # terminating does not hide a failure


def test_a_refused_request_is_not_a_failure():
    app = SpringApp()
    with pytest.raises(InvalidInput, match="stiffness must be > 0"):
        app.initialize(stiffness=-1.0)
    assert app.status is ExecutionStatus.CREATED and app.last_error == ""
    app.initialize()
    with pytest.raises(InvalidInput, match="dt must be > 0"):
        app.solveStep(TimeStep(1, 0.0, -1.0))
    assert app.status is not ExecutionStatus.FAILED and app.last_error == ""
    app.solveStep(TimeStep(1, 1.0, 1.0))  # the app still works
    assert app.status is ExecutionStatus.RUNNING


def test_base_initialize_rejects_parameters():
    class Bare(Application):
        app_name = "bare"

    with pytest.raises(InvalidInput, match=r"bare.initialize: takes no parameters, got \['x'\]"):
        Bare().initialize(x=1)


def test_metadata_lists_units_and_survives_the_codec():
    meta = SpringApp().getMetadata()
    assert meta.names("fields_out") == ["displacement", "velocity"]
    assert meta.fields_in[0] == {"name": "external_force", "location": "node", "unit": "N", "kind": "vector",
                                 "description": ""}
    back = Metadata.from_dict(codec.decode(codec.encode(meta)))
    assert back == meta


def test_a_local_proxy_batches_keyword_arguments_and_runs_a_batch_asynchronously():
    from mupif_lite.workflow import LocalProxy
    proxy = LocalProxy(SpringApp(), "spring")
    force = Field("external_force", np.full((3, 3), 4.0))
    results = proxy.batch([("initialize", {"stiffness": 2.0, "n": 3}), ("setField", force),
                           ("solveStep", TimeStep(1, 1.0, 1.0)), ("getField", "displacement", 1.0)])
    assert results[:3] == [None, None, None]
    np.testing.assert_array_equal(results[3].values, np.full((3, 3), 2.0))  # u = f / k = 4 / 2
    future = proxy.call_async("batch", [("getProperty", "strain_energy", 1.0), ("getMetadata",)])
    energy, meta = future.result(timeout=5)
    assert energy.value == 0.5 * 2.0 * 9 * 2.0 ** 2 and isinstance(meta, Metadata) and meta.status == "running"
    with pytest.raises(InvalidInput, match="stiffness must be > 0"):  # keyword arguments reach the app
        proxy.batch([("initialize", {"stiffness": -1.0})])
    with pytest.raises(InvalidInput, match="'bogus' is not an API method"):
        proxy.batch([("bogus",)])
    with pytest.raises(InvalidInput, match="unknown method 'bogus'"):
        proxy.call_async("bogus").result(timeout=5)
