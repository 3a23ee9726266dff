"""The Application API as seen from a workflow: one set of methods shared by the remote proxy
(:class:`mupif_lite.transport.AppProxy`) and the in-process one (:class:`mupif_lite.workflow.LocalProxy`),
so both have exactly the same signatures. Subclasses implement :meth:`_invoke`."""
from __future__ import annotations

from typing import Any

from .api import Metadata
from .field import Field
from .property import Property
from .timestep import TimeStep


class ApplicationCalls:
    def _invoke(self, method: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        raise NotImplementedError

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
