"""How a workflow obtains its apps: as processes over Zenoh (default) or in the same process.

    with AppSet(mode="process") as apps:        # or mode="inprocess" for tests and debugging
        fem = apps.get("fem")
        dem = apps.get("dem", args=["--backend", "yade"])

Only the way the app objects are obtained differs: an in-process app is wrapped in a
:class:`LocalProxy` that sends every argument and result through the same frames as the wire, so the
workflow sees the same types, copies and errors either way. In-process apps are built by the kind's
``__main__`` module (``make_app(args)`` / ``add_arguments(parser)``), found through the registry by name.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import time
from concurrent.futures import Future
from typing import Any

from .api import Application, Metadata
from .call_frames import call_frame, parse_call, parse_reply, reply_frame
from .codec import decode, encode
from .frames import encode_value
from .errors import InvalidInput
from .launch import Launcher
from .proxy_api import ApplicationCalls
from .registry import module_for
from .server import base_parser

MODES = ("process", "inprocess", "dask")


def default_mode() -> str:
    """``"dask"`` when ``MUPIF_LITE_CLUSTER`` names a scheduler (``mupif-lite run --cluster``), else ``"process"``."""
    return "dask" if os.environ.get("MUPIF_LITE_CLUSTER") else "process"


class LocalProxy(ApplicationCalls):
    """An in-process app behind the proxy interface; arguments and results cross the same frames as the wire's
    (:mod:`mupif_lite.call_frames`: arrays arrive as read-only copies, as from a process), the codec for what a
    frame does not carry (a mesh: the codec sends it in full), so that apps and workflow see the same values,
    types and copies in both layouts.

    >>> import numpy as np
    >>> from mupif_lite import Field
    >>> from mupif_lite.echo_app import EchoApp
    >>> echo = LocalProxy(EchoApp(), "echo-0")
    >>> sent = np.ones((2, 3))
    >>> echo.setField(Field("displacement", sent))
    >>> back = echo.getField("displacement", 0.0)
    >>> back.values is sent, np.array_equal(back.values, sent)    # a copy, as over the wire
    (False, True)
    >>> echo.call_async("getCriticalTimeStep").result()
    0.5
    """

    def __init__(self, app: Application, name: str):
        self._app = app
        self.name = name

    def _invoke(self, method: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        frame = call_frame(method, "", list(args), kwargs, [])
        if frame is not None:
            _, _, args, kwargs, _ = parse_call(frame)
        else:
            args, kwargs = decode(encode([list(args), kwargs]), copy=True)
        result = getattr(self._app, method)(*args, **kwargs)
        if isinstance(result, Metadata):
            return result
        if encode_value(result) is not None:  # None, bool, int, float: as the server replies them
            return result
        out = reply_frame(result)
        return parse_reply(out) if out is not None else decode(encode(result), copy=True)

    def with_timeout(self, seconds: float) -> "LocalProxy":
        return self

    def _run_batch(self, entries: list[list]) -> list[Any]:
        return [self._invoke(method, tuple(args), kwargs) for method, args, kwargs in entries]

    def ping(self) -> float:
        return time.time()

    def call_async(self, method: str, *args: Any, **kwargs: Any) -> Future:
        """Runs the call at once (an in-process app has no other thread) and returns its Future."""
        future: Future = Future()
        try:
            future.set_result(self._bound(method)(*args, **kwargs))
        except Exception as exc:
            future.set_exception(exc)
        return future


def create_local_app(kind: str, args: list[str] | tuple[str, ...] = ()) -> Application:
    """Build an app of ``kind`` in this process from the same options its process would get."""
    module = module_for(kind)
    spec = importlib.util.find_spec(module)
    main = importlib.import_module(module + ".__main__" if spec and spec.submodule_search_locations else module)
    parser = base_parser(f"{kind} app")
    if hasattr(main, "add_arguments"):
        main.add_arguments(parser)
    return main.make_app(parser.parse_args(list(args)))


class AppSet:
    """The apps of one workflow, started by kind; ``close`` (or the end of the ``with``) stops them all.

    ``mode="process"`` starts each app as a process behind a Zenoh proxy; ``"inprocess"`` builds it here
    behind a :class:`LocalProxy` (same calls, same codec round trip); ``"dask"`` asks a Dask cluster
    (``scheduler=ADDR``) for them (:mod:`mupif_lite.placement`; ``get`` then takes ``worker=``, ``host=``,
    ``resources=``):

    >>> with AppSet(mode="inprocess") as apps:
    ...     echo = apps.get("echo")
    ...     echo.initialize(rows=1)
    ...     echo.getField("displacement", 0.0).values
    array([[0., 1., 2.]])
    """

    def __init__(self, mode: str = "process", run_dir: str | os.PathLike | None = None, scheduler: Any = None,
                 **placement_options: Any):
        if mode not in MODES:
            raise ValueError(f"AppSet.mode: expected one of {MODES}, got {mode!r}")
        self.mode = mode
        self.launcher = Launcher(run_dir) if mode == "process" else None
        self.placement = None
        if mode == "dask":
            from .placement import DaskPlacement
            self.placement = DaskPlacement(scheduler, **placement_options)
        self.local: list[LocalProxy] = []

    @property
    def run_dir(self):
        return self.launcher.run_dir if self.launcher else None

    def get(self, kind: str, name: str | None = None, args: list[str] | tuple[str, ...] = (), **options: Any):
        if self.launcher is not None:
            return self.launcher.start(kind, name=name, args=args, **options)
        if self.placement is not None:
            return self.placement.start(kind, name=name, args=args, **options)
        proxy = LocalProxy(create_local_app(kind, args), name or f"{kind}-{len(self.local)}")
        self.local.append(proxy)
        return proxy

    def capacity(self, kind: str, resource: str | None = None) -> int | None:
        """Dask mode: how many ``kind`` apps asking for one ``resource`` slot fit the cluster (None otherwise)."""
        return self.placement.capacity(kind, resource) if self.placement is not None else None

    def log(self, name: str, tail: int = 40) -> str:
        """The last ``tail`` lines of app ``name``'s log (a placed app's through Dask)."""
        if self.placement is not None:
            return self.placement.log(name, tail)
        if self.launcher is not None:
            from .launch import _tail
            return _tail(self.launcher.process(name).log_path, tail)
        raise InvalidInput("AppSet.log: in-process apps have no log of their own")

    def close(self) -> None:
        if self.launcher is not None:
            self.launcher.stop_all()
        if self.placement is not None:
            self.placement.close()
        for proxy in self.local:
            try:
                proxy._app.terminate()
            except Exception:
                pass
        self.local.clear()

    def __enter__(self) -> "AppSet":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
