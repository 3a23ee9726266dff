"""Certificates for tests: a throw-away CA and certificates it signs (the `cryptography` package, test extra).

    from certs import make_ca, make_cert
    ca = make_ca(tmp_path)                                    # Pki(ca=..., cert=..., key=...) of the CA
    router = make_cert(ca, tmp_path, "router", ips=["10.77.3.1"])   # server and client use, SAN = the IPs
    client = make_cert(ca, tmp_path, "client")                # a client certificate (mTLS), same CA

Every certificate carries both serverAuth and clientAuth, so one pair serves a Zenoh router, a mutual-TLS
client and Dask (whose TLS is always mutual). EC P-256 keys in PKCS#8 PEM, valid for one day.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> ca = make_ca(d)
>>> pem = make_cert(ca, d, "host", ips=["127.0.0.1"], dns=["localhost"])
>>> open(pem.cert).read().startswith("-----BEGIN CERTIFICATE-----"), pem.ca == ca.cert
(True, True)
"""
from __future__ import annotations

import datetime
import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class Pki:
    """PEM file paths: the CA certificate, this certificate and its private key."""

    ca: str
    cert: str
    key: str


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def _builder(subject: str, issuer: x509.Name, key: ec.EllipticCurvePrivateKey) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.timezone.utc)
    return (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
            .issuer_name(issuer).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1)))


def make_ca(directory: str | Path, name: str = "mupif-lite test CA") -> Pki:
    """A self-signed CA in ``directory`` (``ca.pem``, ``ca.key``)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (_builder(name, subject, key)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    (directory / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(key, directory / "ca.key")
    return Pki(ca=str(directory / "ca.pem"), cert=str(directory / "ca.pem"), key=str(directory / "ca.key"))


def make_cert(ca: Pki, directory: str | Path, name: str, ips: Sequence[str] = (), dns: Sequence[str] = ()) -> Pki:
    """A certificate for ``name`` signed by ``ca`` (``<name>.pem``, ``<name>.key``); SAN = ``ips`` + ``dns``
    (+ ``name`` itself as a DNS name)."""
    directory = Path(directory)
    ca_cert = x509.load_pem_x509_certificate(Path(ca.cert).read_bytes())
    ca_key = serialization.load_pem_private_key(Path(ca.key).read_bytes(), password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    san = [x509.IPAddress(ipaddress.ip_address(ip)) for ip in ips] + [x509.DNSName(d) for d in (*dns, name)]
    cert = (_builder(name, ca_cert.subject, key)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    (directory / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(key, directory / f"{name}.key")
    return Pki(ca=ca.cert, cert=str(directory / f"{name}.pem"), key=str(directory / f"{name}.key"))
