"""Field: values of one quantity at the nodes, cells, Gauss points or particles of a discretisation."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from .errors import InvalidInput
from .mesh import Mesh
from .quantities import quantity


class Location(str, Enum):
    """Where a Field's rows live; a plain string is accepted wherever a Location is.

    >>> Location("gauss") is Location.GAUSS
    True
    """

    NODE = "node"          # one row per mesh point
    CELL = "cell"          # one row per cell (all blocks in order)
    GAUSS = "gauss"        # one row per Gauss point, cell-major: row = cell * n_gauss + q
    PARTICLE = "particle"  # one row per particle / body
    POINT = "point"        # one row per arbitrary point (e.g. interface points)
    GLOBAL = "global"      # a single row


@dataclass(eq=False)
class Field:
    """``values`` has shape (rows, *component_shape) where component_shape follows the quantity kind.

    ``indices`` (optional) names the rows: node / cell / particle ids of a subset, so that only what
    changed crosses the wire. ``meta`` holds small JSON values (e.g. ``{"mode": "add"}``).

    The unit defaults to the quantity's SI unit and the shape is checked against its kind:

    >>> import numpy as np
    >>> u = Field("displacement", np.zeros((4, 3)), Location.NODE, time=1.0)
    >>> u
    Field('displacement', node, shape=(4, 3), unit='m', time=1.0)
    >>> Field("displacement", np.zeros((4, 2)))
    Traceback (most recent call last):
    ...
    mupif_lite.errors.InvalidInput: Field 'displacement': a vector quantity needs values of shape (rows, 3)...

    A nodal field with its mesh interpolates at points inside it:

    >>> mesh = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [("tetra", [[0, 1, 2, 3]])])
    >>> phi = Field("porosity", np.array([0.1, 0.2, 0.3, 0.4]), mesh=mesh)
    >>> phi.evaluate(np.array([[0.25, 0.25, 0.25]]))
    array([0.25])
    """

    quantity: str
    values: np.ndarray
    location: Location = Location.NODE
    unit: str | None = None
    time: float = 0.0
    mesh: Mesh | None = None
    indices: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        q = quantity(self.quantity)
        if type(self.location) is not Location:  # conversions only where needed: a decoded Field has its types
            self.location = Location(self.location)
        if self.unit is None:
            self.unit = q.unit
        if type(self.values) is not np.ndarray:
            self.values = np.asarray(self.values)
        shape = q.component_shape
        if shape is not None and self.values.shape[1:] != shape:
            raise InvalidInput(
                f"Field {self.quantity!r}: a {q.kind} quantity needs values of shape (rows, {', '.join(map(str, shape))})"
                f"{'' if shape else ''}, got {self.values.shape}")
        if self.indices is not None:
            if type(self.indices) is not np.ndarray or self.indices.dtype != np.int64:
                self.indices = np.asarray(self.indices, dtype=np.int64)
            if self.indices.shape != (len(self.values),):
                raise InvalidInput(f"Field {self.quantity!r}: indices must have shape ({len(self.values)},), got {self.indices.shape}")

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """Interpolate a nodal field at arbitrary points of its mesh."""
        if self.mesh is None or self.location is not Location.NODE:
            raise InvalidInput(f"Field {self.quantity!r}: evaluate needs a nodal field with a mesh")
        if self.indices is not None:
            raise InvalidInput(f"Field {self.quantity!r}: evaluate needs values at all nodes, not a subset")
        return self.mesh.evaluate(self.values, points)

    def __repr__(self) -> str:
        return (f"Field({self.quantity!r}, {self.location.value}, shape={self.values.shape}, unit={self.unit!r}, "
                f"time={self.time})")
