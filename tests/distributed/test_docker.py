"""docker/: no container engine runs here, so the compose file and the Dockerfiles are checked against what
they call: every service's command is a verb of `mupif-lite --help` (or `dask scheduler`) with options
that verb accepts, the router would start with its command (authentication off loopback), secrets are
declared and mounted where the commands and environment look for them, and the images install extras
that pyproject.toml defines. The same entrypoints run as plain processes in network-namespace hosts in
test_access.py, test_topology.py and test_dask_hosts.py."""
from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from mupif_lite.cli import RUN_ENV_OPTIONS
from mupif_lite.security import Credentials, require_auth_off_loopback

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
CLI = [sys.executable, "-m", "mupif_lite.cli"]
WORKER_COMMAND = ["mupif-lite", "dask-worker", "--scheduler", "tcp://scheduler:8786", "--offer", "fem,dem",
                  "--resources", "dem=4", "--connect", "tcp/router:7447"]   # the interface of the dask helper


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _help(argv: list[str]) -> str:
    out = subprocess.run(argv + ["--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"{argv} --help failed: {out.stderr}"
    return out.stdout


def _options(cmd: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in cmd if a.startswith("--")]


def test_compose_has_router_scheduler_two_workers_and_a_workflow(compose):
    services = compose["services"]
    assert {"router", "scheduler", "worker1", "worker2", "workflow"} <= set(services)
    assert services["worker1"]["command"] == WORKER_COMMAND and services["worker2"]["command"] == WORKER_COMMAND
    assert services["scheduler"]["command"][:2] == ["dask", "scheduler"]
    run = services["workflow"]["command"]
    assert run[:3] == ["mupif-lite", "run", "uniaxial-strain"]
    assert run[run.index("--cluster") + 1] == "tcp://scheduler:8786" and run[run.index("--connect") + 1] == "tcp/router:7447"
    for svc in services.values():
        for ref in re.findall(r"(?:tcp://|tcp/)([a-z0-9-]+):\d+", " ".join(svc["command"])):
            assert ref in services or ref == "0.0.0.0", f"{svc['command']} refers to {ref}, not a service"


def test_every_command_is_a_verb_with_options_the_cli_accepts(compose):
    verbs = re.search(r"\{([a-z,-]+)\}", _help(CLI)).group(1).split(",")
    for name, svc in compose["services"].items():
        cmd = svc["command"]
        assert isinstance(cmd, list) and all(isinstance(a, str) for a in cmd), f"{name}: command must be a list of str"
        if cmd[0] == "dask":
            pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")
            accepted = _help(["dask", cmd[1]])
        else:
            assert cmd[0] == "mupif-lite", f"{name}: command {cmd[0]!r} is neither mupif-lite nor dask"
            assert cmd[1] in verbs, f"{name}: verb {cmd[1]!r} is not in `mupif-lite --help` ({verbs})"
            accepted = _help(CLI + [cmd[1]])
            if cmd[1] == "run":   # run's own options, then the scene's
                accepted += " " + " ".join(RUN_ENV_OPTIONS) + " " + _help(CLI + ["run", cmd[2]])
        for opt in _options(cmd):
            assert re.search(rf"{re.escape(opt)}\b", accepted), f"{name}: {opt} is not an option of {cmd[:2]}"


def test_the_router_command_would_start_and_every_secret_is_declared_and_mounted(compose):
    services, declared = compose["services"], set(compose["secrets"])
    router = services["router"]["command"]
    listen = router[router.index("--listen") + 1]
    users = router[router.index("--users") + 1]
    # what `mupif-lite router` checks before it starts: off loopback, with a users dictionary -> fine
    require_auth_off_loopback([listen], Credentials(users_file=users), insecure=False)
    assert "--insecure" not in router
    for name, svc in services.items():
        mounted = set(svc.get("secrets", []))
        assert mounted <= declared, f"{name}: secrets {mounted - declared} are not declared"
        paths = [a for a in svc["command"] if a.startswith("/run/secrets/")]
        paths += [v for v in svc.get("environment", {}).values() if str(v).startswith("/run/secrets/")]
        for p in paths:
            assert p.rsplit("/", 1)[1] in mounted, f"{name}: {p} is not mounted (its secrets: {sorted(mounted)})"
        env = svc.get("environment", {})
        assert env.get("MUPIF_LITE_USER") and env.get("MUPIF_LITE_PASSWORD_FILE"), f"{name}: no router credentials"
        assert not any("password" in a.lower() and not a.startswith(("--password-file", "/run/secrets/"))
                       for a in svc["command"]), f"{name}: a password on the command line"
    for secret in compose["secrets"].values():
        assert secret["file"].startswith("./secrets/")
    assert "secrets/" in (DOCKER / ".gitignore").read_text()   # generated per deployment, never committed


@pytest.mark.parametrize("dockerfile", ["Dockerfile", "Dockerfile.yade"])
def test_dockerfiles_copy_existing_sources_and_install_defined_extras(dockerfile):
    text = (DOCKER / dockerfile).read_text()
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    extras_defined = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    installs = re.findall(r'pip install [^\n]*-e "\.\[([a-z,]+)\]"', text)
    assert installs, f"{dockerfile}: no editable pip install of the project with extras"
    for extras in installs:
        assert set(extras.split(",")) <= extras_defined, f"{dockerfile}: extras {extras} not all in pyproject.toml"
    assert "cluster" in installs[0].split(",")
    for src in re.findall(r"^COPY (.+) \S+$", text, re.M):
        for path in src.split():
            assert (REPO / path).exists(), f"{dockerfile}: COPY {path} does not exist"
    if dockerfile == "Dockerfile.yade":
        assert "python3-yade" in text and "python -m apps.dem_app.yade_backend.env setup" in text
        assert (REPO / "apps/dem_app/yade_backend/env.py").exists()
