"""mupif_lite.security without network namespaces: what goes into the Zenoh config, which routers may start,
clear errors for incomplete credentials, and Dask's TLS from the same certificate files (a real TLS cluster)."""
from __future__ import annotations

import json

import pytest
import zenoh

from mupif_lite.errors import InvalidInput
from mupif_lite.security import Credentials, dask_security, is_loopback_endpoint, require_auth_off_loopback
from mupif_lite.transport import TransportConfig


@pytest.fixture
def pem(tmp_path):
    from certs import make_ca, make_cert
    ca = make_ca(tmp_path)
    return make_cert(ca, tmp_path, "node", ips=["127.0.0.1"], dns=["localhost"])


def _config(creds: Credentials, mode: str) -> dict:
    cfg = TransportConfig(mode=mode, credentials=creds).to_zenoh()
    assert isinstance(cfg, zenoh.Config)
    return json.loads(str(cfg))


def test_user_password_and_tls_land_in_the_zenoh_config_keys(tmp_path, pem):
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    users = tmp_path / "users"
    users.write_text("alice:s3cret\n")
    client = _config(Credentials(user="alice", password_file=str(pw), tls_ca=pem.ca, tls_cert=pem.cert,
                                 tls_key=pem.key), "client")
    auth, tls = client["transport"]["auth"]["usrpwd"], client["transport"]["link"]["tls"]
    assert (auth["user"], auth["password"]) == ("alice", "s3cret")          # the file's line, newline stripped
    assert tls["root_ca_certificate"] == pem.ca
    assert (tls["connect_certificate"], tls["connect_private_key"], tls["enable_mtls"]) == (pem.cert, pem.key, True)
    assert tls["listen_certificate"] is None                                 # a client listens nowhere
    router = _config(Credentials(users_file=str(users), tls_ca=pem.ca, tls_cert=pem.cert, tls_key=pem.key,
                                 mtls=True), "router")
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(users)
    rtls = router["transport"]["link"]["tls"]
    assert (rtls["listen_certificate"], rtls["listen_private_key"], rtls["enable_mtls"]) == (pem.cert, pem.key, True)
    assert Credentials(user="alice", password_file=str(pw)).to_env() == {
        "MUPIF_LITE_USER": "alice", "MUPIF_LITE_PASSWORD_FILE": str(pw)}     # paths for children, never the password


@pytest.mark.parametrize("creds, message", [
    (Credentials(password_file="/x"), "MUPIF_LITE_PASSWORD_FILE (--password-file) is set but MUPIF_LITE_USER"),
    (Credentials(user="a", password_file="/nonexistent/pw"), "MUPIF_LITE_PASSWORD_FILE (--password-file): cannot read"),
    (Credentials(tls_cert="/x"), "MUPIF_LITE_TLS_CERT (--tls-cert) is set but MUPIF_LITE_TLS_KEY"),
    (Credentials(mtls=True), "MUPIF_LITE_MTLS (--mtls) needs MUPIF_LITE_TLS_CA"),
    (Credentials(users_file="/x"), "is the dictionary of a router"),
])
def test_incomplete_credentials_are_refused_naming_the_variable(creds, message):
    with pytest.raises(InvalidInput, match=message.replace("(", r"\(").replace(")", r"\)")):
        creds.check("client")


def test_empty_password_file_is_refused(tmp_path):
    pw = tmp_path / "pw"
    pw.write_text("\n")
    with pytest.raises(InvalidInput, match="is empty"):
        Credentials(user="a", password_file=str(pw)).apply(zenoh.Config(), "client")


def test_which_routers_may_start():
    assert is_loopback_endpoint("tcp/localhost:7447") and not is_loopback_endpoint("tcp/[::]:7447")
    require_auth_off_loopback(["tcp/127.0.0.1:7447"], Credentials(), insecure=False)
    require_auth_off_loopback(["tcp/0.0.0.0:7447"], Credentials(), insecure=True)
    require_auth_off_loopback(["tcp/0.0.0.0:7447"], Credentials(users_file="u"), insecure=False)
    require_auth_off_loopback(["tls/0.0.0.0:7447"], Credentials(tls_ca="c", tls_cert="c", tls_key="k", mtls=True),
                              insecure=False)
    with pytest.raises(InvalidInput, match="off loopback a router must authenticate its clients"):
        require_auth_off_loopback(["tcp/10.1.2.3:7447"], Credentials(), insecure=False)
    with pytest.raises(InvalidInput, match="TLS without --mtls encrypts the link but admits any client"):
        require_auth_off_loopback(["tls/10.1.2.3:7447"], Credentials(tls_cert="c", tls_key="k"), insecure=False)
    with pytest.raises(InvalidInput, match="a TLS endpoint needs MUPIF_LITE_TLS_CERT"):
        require_auth_off_loopback(["tls/127.0.0.1:7447"], Credentials(users_file="u"), insecure=False)
    with pytest.raises(InvalidInput, match="mutual TLS needs a tls/ endpoint"):
        require_auth_off_loopback(["tcp/127.0.0.1:7447"], Credentials(tls_ca="c", tls_cert="c", tls_key="k", mtls=True),
                                  insecure=False)


def test_dask_security_from_the_same_files_makes_a_tls_cluster_that_refuses_other_certificates(pem, tmp_path):
    distributed = pytest.importorskip("distributed", reason="the cluster extra (dask[distributed]) is not installed")
    with pytest.raises(InvalidInput, match="missing MUPIF_LITE_TLS_KEY"):
        dask_security(pem.ca, pem.cert, None)
    sec = dask_security(pem.ca, pem.cert, pem.key)
    assert sec.require_encryption and sec.tls_ca_file == pem.ca
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls://",
                                  host="127.0.0.1", security=sec, dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tls://")
        with distributed.Client(cluster.scheduler_address, security=sec, timeout="20s") as client:
            assert client.submit(sum, [1, 2, 3]).result(timeout=30) == 6
        from certs import make_ca, make_cert
        rogue = make_cert(make_ca(tmp_path / "rogue"), tmp_path / "rogue", "node", ips=["127.0.0.1"])
        with pytest.raises((OSError, TimeoutError)):   # trusts the scheduler, but its certificate is of another CA
            distributed.Client(cluster.scheduler_address, security=dask_security(pem.ca, rogue.cert, rogue.key),
                               timeout="3s")


def test_a_local_run_admits_its_apps_although_credentials_are_in_the_environment(tmp_path):
    """A workflow that is its own router on 127.0.0.1 has no users dictionary; its apps must not present the
    environment's user/password to it (Zenoh refuses a client with credentials a router does not expect)."""
    import os
    import subprocess
    import sys
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUPIF_LITE_CONNECT", "MUPIF_LITE_LISTEN")}
    env.update(MUPIF_LITE_USER="alice", MUPIF_LITE_PASSWORD_FILE=str(pw))
    script = ("from mupif_lite.workflow import AppSet\n"
              "with AppSet('process', run_dir=__import__('sys').argv[1]) as apps:\n"
              "    print(apps.get('echo', start_timeout=60).getCriticalTimeStep())\n")
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "run")], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "0.5", out.stderr[-2000:]
