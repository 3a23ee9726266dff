"""Fixtures of the tests that talk to app processes: a launcher per test module and an echo app on it."""
import os

import pytest

from mupif_lite.launch import Launcher


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A Launcher for the module's app processes (all stopped when the module is done)."""
    with Launcher(tmp_path_factory.mktemp("run")) as launcher:
        yield launcher


@pytest.fixture(scope="module")
def echo(run, request):
    """An initialised echo app (4 rows), named after the test module so that modules never share one."""
    app = run.start("echo", name=f"echo-{request.module.__name__.rsplit('.', 1)[-1]}-{os.getpid()}")
    app.initialize(rows=4)
    return app
