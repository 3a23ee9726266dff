"""App kinds the CLI and the launcher can start, by module name (no static import of apps here)."""
from __future__ import annotations

import importlib.util

from .errors import InvalidInput

APP_KINDS: dict[str, str] = {
    "fem": "apps.fem_app",
    "dem": "apps.dem_app",
    "echo": "mupif_lite.echo_app",  # a small test app: stores fields, sleeps, raises on request
}
TOOL_MODULES: dict[str, str] = {  # `mupif-lite <kind> ...` and `mupif-lite bench <kind>` forward here
    "fem": "apps.fem_app.cli",
    "dem": "apps.dem_app.cli",
    "scene": "workflows.scenes.cli",  # `mupif-lite bench scene NAME`: speed against error of a scene
    "farm": "workflows.rve_farm_bench",  # `mupif-lite bench farm`: RVE farm throughput, 1 and 2 workers
    "load": "mupif_lite.bench_load",  # `mupif-lite bench load`: 50 concurrent clients on one served app
    "checkpoint": "workflows.checkpoint_bench",  # `mupif-lite bench checkpoint`: checkpoint cost per scene
}
SCENES: dict[str, str] = {  # built-in workflows: `mupif-lite run NAME`
    "demo": "workflows.demo",
    "soil-tire": "workflows.scenes.soil_tire",
    "three-point-bending": "workflows.scenes.three_point_bending",
    "cantilever-impact": "workflows.scenes.cantilever_impact",
    "uniaxial-strain": "workflows.scenes.uniaxial_strain",
}


def module_for(kind: str) -> str:
    try:
        return APP_KINDS[kind]
    except KeyError:
        raise InvalidInput(f"unknown app kind {kind!r}; known kinds: {', '.join(sorted(APP_KINDS))}") from None


def register_kind(kind: str, module: str) -> None:
    APP_KINDS[kind] = module


def is_available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False
