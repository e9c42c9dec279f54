"""Certificates for mutual TLS between the services and the router: one CA per deployment, one EC P-256 key and
certificate per identity, whose common name is the identity the router's access control knows it by.

    python -m services.certs --out DIR [--identity NAME]... [--days 365]

writes ``DIR/ca.pem`` (and ``DIR/ca.key``, kept by whoever issues certificates) and, per identity,
``DIR/<identity>.pem`` and ``DIR/<identity>.key``. Without ``--identity`` it issues every identity of the stack
(`IDENTITIES`). The router's and the CSMS's certificates are valid for ``localhost`` and ``127.0.0.1``; every one
is valid from one hour before it was issued (clock skew) for ``--days`` days. Keys are written readable by their
owner only.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.ownership import CONTAINER_USER, give_to, parse_owner

__all__ = ["IDENTITIES", "ROUTER", "CertificateSet", "issue"]

ROUTER = "router"
IDENTITIES = (ROUTER, "dso_feed", "simulator", "cpo_agent", "csms")
SERVERS = (ROUTER, "csms")
"""Identities that serve on a host name: the zenoh router, and the CSMS for its wss:// charge points."""
"""Every identity of the stack: the router, the three services and the OCPP gateway (CSMS)."""
VALID_DAYS = 365

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


class CertificateSet:
    """The files of one deployment's certificates in a folder."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    @property
    def ca(self) -> Path:
        """The CA certificate every link trusts."""
        return self.folder / "ca.pem"

    def certificate(self, identity: str) -> Path:
        """The certificate of ``identity`` (PEM)."""
        return self.folder / f"{identity}.pem"

    def key(self, identity: str) -> Path:
        """The private key of ``identity`` (PEM, PKCS#8)."""
        return self.folder / f"{identity}.key"

    def missing(self, identities: Sequence[str]) -> list[Path]:
        """Files the given identities need that are not there."""
        paths = [self.ca] + [p for i in identities for p in (self.certificate(i), self.key(i))]
        return [path for path in paths if not path.is_file()]


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    path.touch(mode=0o600, exist_ok=True)
    os.chmod(path, 0o600)
    path.write_bytes(data)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def issue(folder: Path, identities: Sequence[str] = IDENTITIES, *, days: int = VALID_DAYS) -> CertificateSet:
    """Write a CA (unless ``folder`` has one) and a key and certificate per identity; returns the set."""
    if days < 1:
        raise ValueError(f"days must be >= 1, got {days}")
    folder.mkdir(parents=True, exist_ok=True)
    certs = CertificateSet(folder)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(hours=1), now + dt.timedelta(days=days)
    ca_key_path = folder / "ca.key"
    if certs.ca.is_file() and ca_key_path.is_file():
        ca_cert = x509.load_pem_x509_certificate(certs.ca.read_bytes())
        loaded = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        if not isinstance(loaded, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{ca_key_path} is not an EC key")
        ca_key = loaded
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_cert = (
            x509.CertificateBuilder()
            .subject_name(_name("v2g-pi-td3 deployment CA"))
            .issuer_name(_name("v2g-pi-td3 deployment CA"))
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(ca_key_path, ca_key)
        certs.ca.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    for identity in identities:
        key = ec.generate_private_key(ec.SECP256R1())
        # Every certificate names its identity as a DNS name too: rustls (zenoh's TLS) requires a SAN.
        names: list[x509.GeneralName] = [x509.DNSName(identity.replace("_", "-"))]
        if identity in SERVERS:
            names += [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(identity))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(certs.key(identity), key)
        certs.certificate(identity).write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return certs


@app.command()
def main(
    out: Annotated[Path, typer.Option(help="folder for ca.pem and <identity>.pem/.key")],
    identity: Annotated[list[str] | None, typer.Option(help="identity to issue (repeatable); default: all")] = None,
    days: Annotated[int, typer.Option(help="validity in days")] = VALID_DAYS,
    owner: Annotated[
        str | None,
        typer.Option(
            help=f"UID[:GID] to own the certificates and keys (not ca.key), e.g. {CONTAINER_USER} for the compose "
            "stack's containers; needs root or that user"
        ),
    ] = None,
) -> None:
    """Issue a deployment's CA (once) and certificates for its identities."""
    names = tuple(identity) if identity else IDENTITIES
    try:
        to = parse_owner(owner) if owner is not None else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--owner") from None
    certs = issue(out, names, days=days)
    if to is not None:  # ca.key stays with whoever issues certificates
        give_to([certs.ca, *(p for name in names for p in (certs.certificate(name), certs.key(name)))], to)
    typer.echo(f"certificates for {', '.join(names)} in {out} (CA {out / 'ca.pem'}, valid {days} days)")


if __name__ == "__main__":
    app()
