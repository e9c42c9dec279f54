"""Certificates for the deployment's links, each with one purpose.

- zenoh, mutual TLS between the services and the router, under the deployment CA (``ca.pem``): the router's
  certificate serves (serverAuth, valid for ``router``, ``router2``, ``localhost`` and ``127.0.0.1``), every service's
  identity only connects (clientAuth, valid for its own name), and so does ``router_link``, what a router of a mesh
  presents to the routers it connects to. Its common name is the identity the router's
  access control knows it by. A service's key therefore cannot serve as a router: clients verify the router's
  purpose and name (rustls; ``verify_name_on_connect``).
- OCPP, the CSMS's ``wss://`` server for charge points, under a CA of its own (``ocpp_ca.pem``, what charge
  points trust): `CSMS_SERVER` (serverAuth, valid for ``csms``, ``localhost`` and ``127.0.0.1``). A zenoh client
  trusts only the deployment CA, so not even this key can stand in for the router.

    python -m services.certs --out DIR [--identity NAME]... [--days 365] [--ca-dir DIR-ca] [--owner UID:GID]

writes ``DIR/ca.pem``, ``DIR/ocpp_ca.pem`` and, per identity, ``DIR/<identity>.pem`` and ``DIR/<identity>.key``.
The two CA keys are kept apart, in ``--ca-dir`` (default: ``DIR-ca`` beside ``DIR``), with whoever issues
certificates: nothing that a service mounts holds them. Without ``--identity`` it issues every identity of the
stack (`IDENTITIES` and `CSMS_SERVER`). Every certificate is valid from one hour before it was issued (clock skew)
for ``--days`` days. Keys are written readable by their owner only.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.ownership import CONTAINER_USER, give_to, parse_owner

__all__ = [
    "API_SERVER",
    "CSMS_SERVER",
    "IDENTITIES",
    "PER_SITE",
    "ROUTER",
    "ROUTER_LINK",
    "VTN_SERVER",
    "CertificateSet",
    "default_ca_dir",
    "issue",
    "site_identity",
]  # fmt: skip

ROUTER = "router"
ROUTER_LINK = "router_link"
"""What a router presents when it connects to another router of a mesh (clientAuth): a purpose of its own, so
that the access control knows a peered router's link from a service and from a router's serving certificate."""
IDENTITIES = (ROUTER, ROUTER_LINK, "dso_feed", "simulator", "cpo_agent", "csms")
"""Every zenoh identity of the stack: the router (serving, and linking to its peers), the three services and
the OCPP gateway (CSMS)."""
CSMS_SERVER = "csms_wss"
"""The CSMS's server certificate for charge points (``wss://``), under the OCPP CA."""
API_SERVER = "cpo_agent_https"
"""The agent's API server certificate (``https://``, wherever it listens beyond loopback), under the deployment
CA: an operator's browser or script trusts ca.pem."""
VTN_SERVER = "vtn_https"
"""The DSO's VTN server certificate (OpenADR 3 over ``https://``). The DSO's own: issued in a folder of its own
under a CA of its own (the launcher's ``<out>/openadr/``), never under the CPO's deployment CA."""
ALL_IDENTITIES = (*IDENTITIES, CSMS_SERVER, API_SERVER)
PER_SITE = ("simulator",)
"""Services that run once per site in a stack of many sites: each site's process has an identity of its own,
``simulator@<site>`` (`site_identity`), which the access control keeps to that site's keys."""
SITE_IDENTITY = re.compile(r"^(?P<service>[a-z_]+)@(?P<site>[A-Za-z0-9_-]{1,48})$")


def site_identity(service: str, site: str) -> str:
    """The identity of one site's process of a per-site service (``simulator@site2``)."""
    return f"{service}@{site}"


def known_identity(identity: str) -> bool:
    """One of `ALL_IDENTITIES`, or a per-site service's identity of a site (``simulator@site2``)."""
    match = SITE_IDENTITY.match(identity)
    return identity in (*ALL_IDENTITIES, VTN_SERVER) or (match is not None and match["service"] in PER_SITE)


VALID_DAYS = 365
LOOPBACK_NAMES: list[x509.GeneralName] = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


class CertificateSet:
    """The files of one deployment's certificates in a folder."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    @property
    def ca(self) -> Path:
        """The deployment CA every zenoh link trusts."""
        return self.folder / "ca.pem"

    @property
    def ocpp_ca(self) -> Path:
        """The CA charge points trust for the CSMS's ``wss://`` (its `CSMS_SERVER` certificate)."""
        return self.folder / "ocpp_ca.pem"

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


def default_ca_dir(folder: Path) -> Path:
    """Where the CA keys of a certificate folder are kept by default: ``<folder>-ca`` beside it."""
    folder = Path(folder)
    return folder.with_name(folder.name + "-ca")


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    path.touch(mode=0o600, exist_ok=True)
    os.chmod(path, 0o600)
    path.write_bytes(data)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _authority(
    certificate: Path, key_path: Path, common_name: str, start: dt.datetime, end: dt.datetime
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A CA: the one whose certificate and key exist, or a new one written to both paths."""
    if certificate.is_file() and key_path.is_file():
        loaded = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(loaded, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_path} is not an EC key")
        return x509.load_pem_x509_certificate(certificate.read_bytes()), loaded
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(_name(common_name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    key_path.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(key_path.parent, 0o700)
    _write_key(key_path, key)
    certificate.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert, key


def general_name(name: str) -> x509.GeneralName:
    """An IP address as such, anything else as a DNS name."""
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def purpose(
    identity: str, *, router_names: Sequence[str] = ()
) -> tuple[list[x509.ObjectIdentifier], list[x509.GeneralName]]:
    """The extended key usage and the names of an identity's certificate (see the module doc); the router's
    also ``router_names``, the names and addresses other hosts reach it by (a mesh across hosts)."""
    # rustls requires a SAN: the identity as a host name (simulator@site2 -> simulator-site2)
    own: list[x509.GeneralName] = [x509.DNSName(identity.replace("_", "-").replace("@", "-"))]
    if identity == ROUTER:  # router2: the compose stack's second router of the mesh
        extra = [general_name(name) for name in router_names]
        return [ExtendedKeyUsageOID.SERVER_AUTH], [*own, x509.DNSName("router2"), *LOOPBACK_NAMES, *extra]
    if identity == CSMS_SERVER:
        return [ExtendedKeyUsageOID.SERVER_AUTH], [x509.DNSName("csms"), *LOOPBACK_NAMES]
    if identity == VTN_SERVER:  # vtn: the compose service's name
        return [ExtendedKeyUsageOID.SERVER_AUTH], [x509.DNSName("vtn"), *LOOPBACK_NAMES]
    if identity == API_SERVER:  # cpo_agent: the compose service's name, by which Prometheus scrapes it
        extra = [general_name(name) for name in router_names]
        names = [x509.DNSName("cpo_agent"), x509.DNSName("cpo-agent"), *LOOPBACK_NAMES, *extra]
        return [ExtendedKeyUsageOID.SERVER_AUTH], names
    return [ExtendedKeyUsageOID.CLIENT_AUTH], own


def issue(
    folder: Path,
    identities: Sequence[str] = ALL_IDENTITIES,
    *,
    days: int = VALID_DAYS,
    ca_dir: Path | None = None,
    router_names: Sequence[str] = (),
) -> CertificateSet:
    """Write the two CAs (unless ``folder`` and ``ca_dir`` hold them) and a key and certificate per identity;
    returns the set. The CA keys go to ``ca_dir`` (default `default_ca_dir`), never into ``folder``."""
    if days < 1:
        raise ValueError(f"days must be >= 1, got {days}")
    unknown = sorted(identity for identity in set(identities) if not known_identity(identity))
    if unknown:
        raise ValueError(f"unknown identities {unknown}; choose from {', '.join(ALL_IDENTITIES)} or simulator@<site>")
    folder.mkdir(parents=True, exist_ok=True)
    keys = Path(ca_dir) if ca_dir is not None else default_ca_dir(folder)
    certs = CertificateSet(folder)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(hours=1), now + dt.timedelta(days=days)
    legacy = folder / "ca.key"  # the layout before the CA keys moved out of the folder
    if legacy.is_file() and not (keys / "ca.key").is_file():
        keys.mkdir(parents=True, exist_ok=True)
        legacy.rename(keys / "ca.key")
    authorities = {
        "zenoh": _authority(certs.ca, keys / "ca.key", "v2g-pi-td3 deployment CA", start, end),
        "ocpp": _authority(certs.ocpp_ca, keys / "ocpp_ca.key", "v2g-pi-td3 OCPP CA", start, end),
    }
    for identity in identities:
        ca_cert, ca_key = authorities["ocpp" if identity == CSMS_SERVER else "zenoh"]
        usages, names = purpose(identity, router_names=router_names)
        key = ec.generate_private_key(ec.SECP256R1())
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
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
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
    ca_dir: Annotated[
        Path | None, typer.Option(help="where the CA keys are kept (default: <out>-ca); never mount it")
    ] = None,
    router_name: Annotated[
        list[str] | None,
        typer.Option(
            help="another name or IP address the router (or the agent's API) is reached by (repeatable; a mesh or "
            "an API across hosts)"
        ),
    ] = None,
    owner: Annotated[
        str | None,
        typer.Option(
            help=f"UID[:GID] to own the certificates and keys (not ca.key), e.g. {CONTAINER_USER} for the compose "
            "stack's containers; needs root or that user"
        ),
    ] = None,
) -> None:
    """Issue a deployment's CA (once) and certificates for its identities."""
    names = tuple(identity) if identity else ALL_IDENTITIES
    try:
        to = parse_owner(owner) if owner is not None else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--owner") from None
    try:
        certs = issue(out, names, days=days, ca_dir=ca_dir, router_names=tuple(router_name or ()))
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--identity") from None
    if to is not None:  # the CA keys stay with whoever issues certificates
        paths = [certs.ca, certs.ocpp_ca, *(p for name in names for p in (certs.certificate(name), certs.key(name)))]
        give_to(paths, to)
    keys = ca_dir or default_ca_dir(out)
    typer.echo(
        f"certificates for {', '.join(names)} in {out} (CAs {certs.ca.name}, {certs.ocpp_ca.name}; their keys in "
        f"{keys}, valid {days} days)"
    )


if __name__ == "__main__":
    app()
