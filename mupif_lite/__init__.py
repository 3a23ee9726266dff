"""mupif_lite: simulation codes as processes behind one Application API, coupled over Eclipse Zenoh.

The framework layer: it knows nothing of FEM or DEM. Apps (``apps.*``) and workflows (``workflows.*``)
import it; it imports neither.
"""
from .errors import (
    MupifError, CodecError, AppDied, CallTimeout, RemoteError, UnknownQuantity, InvalidInput,
    InstabilityError, AppNotFound,
)
from .quantities import Quantity, register_quantity, quantity, quantities
from .timestep import TimeStep
from .mesh import Mesh
from .field import Field, Location
from .property import Property
from .api import Application, Metadata, QuantitySpec, ExecutionStatus

__all__ = [
    "MupifError", "CodecError", "AppDied", "CallTimeout", "RemoteError", "UnknownQuantity",
    "InvalidInput", "InstabilityError", "AppNotFound",
    "Quantity", "register_quantity", "quantity", "quantities",
    "TimeStep", "Mesh", "Field", "Location", "Property",
    "Application", "Metadata", "QuantitySpec", "ExecutionStatus",
]
