"""Certificates and the router's access control, without processes (the stack tests exercise them live)."""

import datetime as dt
import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from services import acl, certs
from services.keys import Keys
from services.router import RouterSettings, router_config
from services.settings import SiteSettings

KEYS = Keys("34bus", "site1")


def test_issue_writes_a_ca_and_one_p256_certificate_per_identity_named_by_it(tmp_path):
    issued = certs.issue(tmp_path, days=30)
    ca = x509.load_pem_x509_certificate(issued.ca.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for identity in certs.IDENTITIES:
        cert = x509.load_pem_x509_certificate(issued.certificate(identity).read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == identity
        assert cert.issuer == ca.subject and cert.public_key().curve.name == "secp256r1"
        cert.verify_directly_issued_by(ca)
        lifetime = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert lifetime == dt.timedelta(days=30, hours=1)
        assert stat.S_IMODE(issued.key(identity).stat().st_mode) == 0o600
    router = x509.load_pem_x509_certificate(issued.certificate("router").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "router"} <= set(names.get_values_for_type(x509.DNSName))
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert issued.missing(certs.IDENTITIES) == []


def test_a_later_identity_is_issued_by_the_same_ca(tmp_path):
    first = certs.issue(tmp_path, ["dso_feed"])
    ca_before = first.ca.read_bytes()
    certs.issue(tmp_path, ["csms"])
    ca = x509.load_pem_x509_certificate(first.ca.read_bytes())
    assert first.ca.read_bytes() == ca_before
    x509.load_pem_x509_certificate(first.certificate("csms").read_bytes()).verify_directly_issued_by(ca)


@pytest.mark.parametrize(
    ("identity", "prefix"),
    [
        ("dso_feed", "dso/34bus/"),
        ("simulator", "sim/site1/"),
        ("cpo_agent", "cpo/site1/setpoints"),
        ("csms", "cpo/site1/csms/"),
    ],
)
def test_each_identity_publishes_only_under_its_own_prefix_and_holds_only_its_own_token(identity, prefix):
    grants = [g for g in acl.grants(KEYS) if g.identity == identity]
    assert {g.key_expr for g in grants if g.action == "publish"} and all(
        g.key_expr.startswith(prefix) for g in grants if g.action in ("publish", "serve")
    )
    assert [g.key_expr for g in grants if g.action == "liveliness_token"] == [f"alive/site1/{identity}"]
    assert not any("*" in g.key_expr for g in grants)  # no wildcard grants


def test_every_consumed_key_has_exactly_one_publisher():
    grants = acl.grants(KEYS)
    publishers = {}
    for grant in grants:
        if grant.action == "publish":
            publishers.setdefault(grant.key_expr, []).append(grant.identity)
    assert all(len(owners) == 1 for owners in publishers.values())
    consumed = {g.key_expr for g in grants if g.action == "subscribe"}
    assert consumed <= set(publishers)


def test_the_router_configuration_denies_by_default_with_subjects_by_common_name(tmp_path):
    issued = certs.issue(tmp_path)
    conf = router_config(RouterSettings(listen="tls/127.0.0.1:7447", certs=issued.folder))
    control = conf["access_control"]
    assert control["enabled"] and control["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in control["subjects"]} == {
        name: [name] for name in ("cpo_agent", "csms", "dso_feed", "simulator")
    }
    rule_ids = {rule["id"] for rule in control["rules"]}
    assert all(set(policy["rules"]) <= rule_ids for policy in control["policies"])
    assert conf["transport"]["link"]["tls"]["enable_mtls"] and conf["transport"]["link"]["protocols"] == ["tls"]
    assert "access_control" not in router_config(RouterSettings(listen="tcp/127.0.0.1:7447", insecure=True))


def test_the_matrix_lists_every_grant():
    table = acl.matrix_markdown(KEYS)
    assert table.startswith("| key expression | cpo_agent | csms | dso_feed | simulator |")
    assert "| `cpo/site1/setpoints` | publish, subscribe | subscribe | — | subscribe |" in table
    assert "| `cpo/site1/csms/evs` | subscribe | publish | — | — |" in table


@pytest.mark.parametrize(
    ("values", "error"),
    [
        ({"router": "tcp/127.0.0.1:7447"}, "not tls/"),
        ({"router": "tls/127.0.0.1:7447", "insecure": True}, "needs a tcp/"),
    ],
)
def test_a_link_that_is_not_what_it_says_is_refused(values, error):
    with pytest.raises(ValueError, match=error):
        SiteSettings(**values)


def test_missing_certificates_are_named(tmp_path):
    settings = SiteSettings(router="tls/127.0.0.1:7447")
    with pytest.raises(FileNotFoundError, match="set CERTS"):
        settings.tls()
    certs.issue(tmp_path, ["router"])
    with pytest.raises(FileNotFoundError, match=r"dso_feed\.pem is missing"):
        type("Feed", (SiteSettings,), {"identity": "dso_feed"})(router="tls/127.0.0.1:7447", certs=tmp_path).tls()


def test_each_certificate_has_one_purpose_and_the_ca_keys_stay_out_of_the_folder(tmp_path):
    from cryptography.x509.oid import ExtendedKeyUsageOID

    issued = certs.issue(tmp_path / "certs")
    zenoh_ca = x509.load_pem_x509_certificate(issued.ca.read_bytes())
    ocpp_ca = x509.load_pem_x509_certificate(issued.ocpp_ca.read_bytes())
    assert zenoh_ca.subject != ocpp_ca.subject

    def usage(identity):
        cert = x509.load_pem_x509_certificate(issued.certificate(identity).read_bytes())
        return list(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value), cert

    assert usage("router")[0] == [ExtendedKeyUsageOID.SERVER_AUTH]
    for identity in ("dso_feed", "simulator", "cpo_agent", "csms"):
        eku, cert = usage(identity)
        assert eku == [ExtendedKeyUsageOID.CLIENT_AUTH], identity
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert names.get_values_for_type(x509.IPAddress) == [], identity  # valid for no address to serve on
    eku, wss = usage(certs.CSMS_SERVER)
    assert eku == [ExtendedKeyUsageOID.SERVER_AUTH]
    wss.verify_directly_issued_by(ocpp_ca)  # the charge points' CA, not the zenoh deployment's
    with pytest.raises(ValueError):
        wss.verify_directly_issued_by(zenoh_ca)
    assert not list(issued.folder.glob("*ca.key")) and not list(issued.folder.glob("ocpp_ca.key"))
    keys = certs.default_ca_dir(issued.folder)
    assert keys == tmp_path / "certs-ca"
    assert sorted(p.name for p in keys.iterdir()) == ["ca.key", "ocpp_ca.key"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in keys.iterdir())
    assert stat.S_IMODE(keys.stat().st_mode) == 0o700
