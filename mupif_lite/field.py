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
        self.location = Location(self.location)
        if self.unit is None:
            self.unit = q.unit
        self.values = np.asarray(self.values)
        shape = q.component_shape
        if shape is not None and self.values.shape[1:] != shape:
            raise InvalidInput(
                f"Field {self.quantity!r}: a {q.kind} quantity needs values of shape (rows, {', '.join(map(str, shape))})"
                f"{'' if shape else ''}, got {self.values.shape}")
        if self.indices is not None:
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
