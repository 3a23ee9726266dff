"""Property: a named value that is not a field (an energy, a time step, a material parameter, an RVE tangent)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidInput
from .quantities import quantity


@dataclass(eq=False)
class Property:
    """A value that is not a field; the unit defaults to the quantity's, array shapes are checked.

    >>> p = Property("kinetic_energy", 2.5, time=1.0)
    >>> p.unit, float(p)
    ('J', 2.5)
    >>> import numpy as np
    >>> Property("rve_tangent", np.eye(6)).value.shape
    (6, 6)
    """

    quantity: str
    value: Any  # float, int, str, bool, list or numpy array
    unit: str | None = None
    time: float = 0.0

    def __post_init__(self) -> None:
        q = quantity(self.quantity)
        if self.unit is None:
            self.unit = q.unit
        if isinstance(self.value, np.ndarray) and q.component_shape not in (None, ()):
            if self.value.shape[-len(q.component_shape):] != q.component_shape:
                raise InvalidInput(f"Property {self.quantity!r}: a {q.kind} needs shape (..., {q.component_shape}), got {self.value.shape}")

    def __float__(self) -> float:
        return float(self.value)
