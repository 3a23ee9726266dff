"""Access control: who may join a router (Zenoh user/password, TLS, mutual TLS) and Dask's TLS settings.

A router reachable off loopback must authenticate its clients: a user/password dictionary
(``--users FILE``, lines ``user:password``) and/or mutual TLS (``--mtls`` with ``--tls-ca/--tls-cert/
--tls-key`` on ``tls/`` endpoints). Server-side TLS alone encrypts but admits any client, so it does not
count. Clients (apps, workflows, ``ps``) take their credentials from the environment or the matching
options -- a password only ever from a file, never from a command line that ``ps`` shows:

=========================  ==========================  =============================================
environment                option                      meaning
=========================  ==========================  =============================================
MUPIF_LITE_USER            --user                      user name presented to the router
MUPIF_LITE_PASSWORD_FILE   --password-file             file holding that user's password (one line)
MUPIF_LITE_USERS_FILE      --users (router)            user:password dictionary of who may connect
MUPIF_LITE_TLS_CA          --tls-ca                    CA certificate that signed the peer's certificate
MUPIF_LITE_TLS_CERT        --tls-cert                  this process's certificate (router: its server
                                                       certificate; client: its mTLS client certificate)
MUPIF_LITE_TLS_KEY         --tls-key                   the private key of that certificate
MUPIF_LITE_MTLS=1          --mtls                      mutual TLS: the router requires client certificates
=========================  ==========================  =============================================

The same three certificate files give Dask its TLS settings (:func:`dask_security`).

>>> creds = Credentials(user="alice", password_file=None)
>>> creds.check("client")
Traceback (most recent call last):
...
mupif_lite.errors.InvalidInput: MUPIF_LITE_USER (--user) is set but MUPIF_LITE_PASSWORD_FILE (--password-file) is not: give the file holding alice's password
>>> require_auth_off_loopback(["tcp/127.0.0.1:7447"], Credentials(), insecure=False)   # loopback: fine
"""
from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

from .errors import InvalidInput

ENV_VARS = {  # Credentials field -> (environment variable, command-line option)
    "user": ("MUPIF_LITE_USER", "--user"),
    "password_file": ("MUPIF_LITE_PASSWORD_FILE", "--password-file"),
    "users_file": ("MUPIF_LITE_USERS_FILE", "--users"),
    "tls_ca": ("MUPIF_LITE_TLS_CA", "--tls-ca"),
    "tls_cert": ("MUPIF_LITE_TLS_CERT", "--tls-cert"),
    "tls_key": ("MUPIF_LITE_TLS_KEY", "--tls-key"),
    "mtls": ("MUPIF_LITE_MTLS", "--mtls"),
}
_LOOPBACK_HOSTS = re.compile(r"(localhost|127(\.\d{1,3}){3}|\[?::1\]?)")


def _name(field_name: str) -> str:
    env, option = ENV_VARS[field_name]
    return f"{env} ({option})"


@dataclass(frozen=True)
class Credentials:
    """What this process presents to (client) or demands from (router) the other end of a Zenoh link.

    >>> Credentials.from_env({"MUPIF_LITE_USER": "alice", "MUPIF_LITE_MTLS": "1"})
    Credentials(user='alice', password_file=None, users_file=None, tls_ca=None, tls_cert=None, tls_key=None, mtls=True)
    >>> Credentials(user="alice", password_file="/run/secrets/pw").to_env()
    {'MUPIF_LITE_USER': 'alice', 'MUPIF_LITE_PASSWORD_FILE': '/run/secrets/pw'}
    """

    user: str | None = None
    password_file: str | None = None
    users_file: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    mtls: bool = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Credentials":
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {f: environ.get(env) or None for f, (env, _) in ENV_VARS.items() if f != "mtls"}
        values["mtls"] = environ.get("MUPIF_LITE_MTLS", "").strip().lower() in ("1", "true", "yes", "on")
        return cls(**values)

    @classmethod
    def from_args(cls, args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> "Credentials":
        """The options of :func:`add_options` over the environment (an option given wins)."""
        base = cls.from_env(environ)
        given = {f.name: getattr(args, f.name) for f in fields(cls) if getattr(args, f.name, None)}
        return replace(base, **given)

    def to_env(self) -> dict[str, str]:
        """The environment that gives a child process the same credentials (file paths, never a password)."""
        out = {ENV_VARS[f.name][0]: str(getattr(self, f.name)) for f in fields(self)
               if f.name != "mtls" and getattr(self, f.name)}
        if self.mtls:
            out["MUPIF_LITE_MTLS"] = "1"
        return out

    def client_env(self) -> dict[str, str]:
        """:meth:`to_env` for a process that connects as a client (no users dictionary)."""
        env = self.to_env()
        env.pop(ENV_VARS["users_file"][0], None)
        return env

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    def authenticates_clients(self) -> bool:
        """True when a router with these credentials admits only clients that prove who they are."""
        return bool(self.users_file) or (self.mtls and bool(self.tls_ca))

    def check(self, mode: str) -> None:
        """Raise InvalidInput naming the variable/option when the credentials are incomplete or unreadable."""
        if self.user and not self.password_file:
            raise InvalidInput(f"{_name('user')} is set but {_name('password_file')} is not: give the file "
                               f"holding {self.user}'s password")
        if self.password_file and not self.user:
            raise InvalidInput(f"{_name('password_file')} is set but {_name('user')} is not: give the user name")
        if self.users_file and mode == "client":
            raise InvalidInput(f"{_name('users_file')} is the dictionary of a router; a client gives "
                               f"{_name('user')} and {_name('password_file')}")
        if bool(self.tls_cert) != bool(self.tls_key):
            have, missing = ("tls_cert", "tls_key") if self.tls_cert else ("tls_key", "tls_cert")
            raise InvalidInput(f"{_name(have)} is set but {_name(missing)} is not: a certificate needs its key")
        if self.mtls and not (self.tls_ca and self.tls_cert):
            raise InvalidInput(f"{_name('mtls')} needs {_name('tls_ca')} (to check the other side's certificate) "
                               f"and {_name('tls_cert')} / {_name('tls_key')} (this side's)")
        for f in ("password_file", "users_file", "tls_ca", "tls_cert", "tls_key"):
            path = getattr(self, f)
            if path and not os.access(path, os.R_OK):
                raise InvalidInput(f"{_name(f)}: cannot read {path!r}")

    def password(self) -> str | None:
        if not self.password_file:
            return None
        with open(self.password_file, encoding="utf-8") as fh:
            text = fh.read().rstrip("\r\n")
        if not text:
            raise InvalidInput(f"{_name('password_file')}: {self.password_file!r} is empty")
        return text

    def apply(self, config: Any, mode: str) -> None:
        """Write these credentials into a ``zenoh.Config`` for a session of ``mode``."""
        self.check(mode)

        def put(key: str, value: Any) -> None:
            config.insert_json5(key, json.dumps(value))
        if self.user:
            put("transport/auth/usrpwd/user", self.user)
            put("transport/auth/usrpwd/password", self.password())
        if self.users_file:
            put("transport/auth/usrpwd/dictionary_file", self.users_file)
        tls = "transport/link/tls/"
        if self.tls_ca:
            put(tls + "root_ca_certificate", self.tls_ca)
        if self.tls_cert:
            if mode != "client":  # a router's or peer's certificate for the links it accepts
                put(tls + "listen_certificate", self.tls_cert)
                put(tls + "listen_private_key", self.tls_key)
            put(tls + "connect_certificate", self.tls_cert)  # presented when it connects (mTLS)
            put(tls + "connect_private_key", self.tls_key)
        if self.mtls or (mode == "client" and self.tls_cert):
            put(tls + "enable_mtls", True)


def is_loopback_endpoint(endpoint: str) -> bool:
    """``tcp/127.0.0.1:7447`` -> True; ``tcp/0.0.0.0:7447``, ``tls/10.1.2.3:7447`` -> False.

    >>> [is_loopback_endpoint(e) for e in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/0.0.0.0:1", "tls/h:1")]
    [True, True, False, False]
    """
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    _, _, address = locator.partition("/")
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return bool(_LOOPBACK_HOSTS.fullmatch(host))


def require_auth_off_loopback(listen: list[str], creds: Credentials, insecure: bool) -> None:
    """Refuse a router that listens off loopback without authenticating its clients (unless ``insecure``)."""
    tls_endpoints = [e for e in listen if e.startswith(("tls/", "quic/"))]
    if tls_endpoints and not (creds.tls_cert and creds.tls_key):
        raise InvalidInput(f"--listen {', '.join(tls_endpoints)}: a TLS endpoint needs {_name('tls_cert')} "
                           f"and {_name('tls_key')} (the router's certificate and key)")
    if creds.mtls and not tls_endpoints:
        raise InvalidInput(f"{_name('mtls')}: mutual TLS needs a tls/ endpoint in --listen "
                           f"(got {', '.join(listen)})")
    exposed = [e for e in listen if not is_loopback_endpoint(e)]
    if not exposed or insecure or creds.authenticates_clients():
        return
    tls_note = (" (TLS without --mtls encrypts the link but admits any client)" if creds.tls_cert else "")
    raise InvalidInput(
        f"router --listen {', '.join(exposed)}: off loopback a router must authenticate its clients{tls_note}. "
        f"Give {_name('users_file')}: a file of user:password lines (clients then set {_name('user')} and "
        f"{_name('password_file')}), and/or mutual TLS: tls/ endpoints with {_name('tls_ca')}, {_name('tls_cert')}, "
        f"{_name('tls_key')} and {_name('mtls')}; or --insecure to admit anyone who can reach the port")


def add_options(parser: argparse.ArgumentParser, router: bool = False) -> None:
    """The credential options (each defaults to its environment variable, see the module docstring)."""
    g = parser.add_argument_group("access control (defaults: the MUPIF_LITE_* environment variables)")
    if router:
        g.add_argument("--users", dest="users_file", metavar="FILE",
                       help="user:password dictionary of the clients admitted ($MUPIF_LITE_USERS_FILE)")
        g.add_argument("--insecure", action="store_true",
                       help="listen off loopback without authentication (anyone who reaches the port gets in)")
    g.add_argument("--user", help="user name presented to the router ($MUPIF_LITE_USER)")
    g.add_argument("--password-file", metavar="FILE",
                   help="file holding the password of --user ($MUPIF_LITE_PASSWORD_FILE; never a password on "
                        "the command line)")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate ($MUPIF_LITE_TLS_CA)")
    g.add_argument("--tls-cert", metavar="PEM", help="this process's certificate ($MUPIF_LITE_TLS_CERT)")
    g.add_argument("--tls-key", metavar="PEM", help="its private key ($MUPIF_LITE_TLS_KEY)")
    g.add_argument("--mtls", action="store_true", default=None,
                   help="mutual TLS: the router requires client certificates ($MUPIF_LITE_MTLS=1)")


def dask_security(ca: str | None, cert: str | None, key: str | None, require_encryption: bool = True):
    """``distributed.Security`` for a scheduler, its workers and clients from the same PEM files as Zenoh's
    TLS; None when no file is given (plain TCP). Dask's TLS is always mutual: every side presents ``cert``.

    >>> dask_security(None, None, None) is None
    True
    """
    given = {"tls_ca": ca, "tls_cert": cert, "tls_key": key}
    if not any(given.values()):
        return None
    missing = [_name(k) for k, v in given.items() if not v]
    if missing:
        raise InvalidInput(f"Dask TLS needs the CA, the certificate and its key; missing {', '.join(missing)}")
    for k, path in given.items():
        if not os.access(path, os.R_OK):
            raise InvalidInput(f"{_name(k)}: cannot read {path!r}")
    from distributed import Security  # optional: the `cluster` extra
    return Security(tls_ca_file=ca, tls_client_cert=cert, tls_client_key=key,
                    tls_scheduler_cert=cert, tls_scheduler_key=key, tls_worker_cert=cert, tls_worker_key=key,
                    require_encryption=require_encryption)


def dask_security_from_env(environ: Mapping[str, str] | None = None):
    """:func:`dask_security` from MUPIF_LITE_TLS_CA / _CERT / _KEY (None when none is set)."""
    creds = Credentials.from_env(environ)
    return dask_security(creds.tls_ca, creds.tls_cert, creds.tls_key)
