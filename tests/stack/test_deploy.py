"""The compose stack's structure (there is no Docker engine here to run it): services, images, environment,
ports, healthchecks, start order, and that each container runs the local launcher's command."""

import json
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml
import zenoh  # noqa: F401 - the version below is the installed package's

from stack.local import SERVICE_COMMANDS, SERVICE_SETTINGS

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
PREFIXES = {name: cls.model_config["env_prefix"] for name, cls in SERVICE_SETTINGS.items()}


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())["services"]


def test_router_is_the_zenoh_image_of_the_python_package_version(compose):
    router = compose["router"]
    assert router["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    assert router["command"] == ["-c", "/etc/zenoh/router.json5"] and router["healthcheck"]["test"]


def test_the_router_image_runs_the_generated_mtls_and_access_control_configuration(compose):
    from services.router import COMPOSE_CONFIG, COMPOSE_CONFIGS, compose_config_text

    for k, path in enumerate(COMPOSE_CONFIGS, start=1):
        assert path.read_text() == compose_config_text(k), "run python -m services.router --write-compose-config"
    second = json.loads(COMPOSE_CONFIGS[1].read_text().split("\n", 1)[1])
    assert second["connect"]["endpoints"] == ["tls/router:7447"]  # router2 joins router: a mesh of two
    assert second["transport"]["link"]["tls"]["connect_certificate"] == "/certs/router_link.pem"
    assert "./zenoh-router-2.json5:/etc/zenoh/router.json5:ro" in compose["router2"]["volumes"]
    assert {"mesh-relay"} <= {rule["id"] for rule in second["access_control"]["rules"]}
    conf = json.loads(COMPOSE_CONFIG.read_text().split("\n", 1)[1])
    assert conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert conf["access_control"]["default_permission"] == "deny"
    assert conf["plugins"]["rest"]["http_port"].startswith("127.0.0.1:")  # healthcheck only, inside the container
    assert "./zenoh-router.json5:/etc/zenoh/router.json5:ro" in compose["router"]["volumes"]


OCPP_FILES = {
    "csms": ("csms_wss.pem", "csms_wss.key"), "simulator": ("ocpp_ca.pem",),
    "router2": ("router_link.pem", "router_link.key"), "cpo_agent": ("cpo_agent_https.pem", "cpo_agent_https.key"),
}  # fmt: skip
"""Beyond its zenoh identity: the CSMS's wss:// certificate, the OCPP CA the emulated charge points trust, the
certificate router2 links to router with, the agent's API certificate (it listens beyond loopback: HTTPS)."""


@pytest.mark.parametrize("service", ["router", "router2", "dso_feed", "cpo_agent", "csms", "simulator"])
def test_each_container_mounts_only_the_ca_and_its_own_certificate_read_only(compose, service):
    mounts = [volume.split("  #")[0] for volume in compose[service]["volumes"] if "certs/" in volume]
    identity = "router" if service == "router2" else service
    names = ("ca.pem", f"{identity}.pem", f"{identity}.key", *OCPP_FILES.get(service, ()))
    assert sorted(mounts) == sorted(f"./certs/{name}:/certs/{name}:ro" for name in names)
    assert not any("certs-ca" in volume or ".key:/certs/ca" in volume for volume in compose[service]["volumes"])


LIBRARY_VARIABLES = {"PGPASSFILE"}
"""Variables a library reads, not a setting: libpq's password file (the records database)."""


@pytest.mark.parametrize("service", ["dso_feed", "cpo_agent", "csms", "simulator"])
def test_services_run_the_launcher_command_with_known_settings(compose, service):
    spec = compose[service]
    assert spec["command"] == SERVICE_COMMANDS[service]
    assert spec["build"]["dockerfile"] == "deploy/Dockerfile"
    environment = spec["environment"]
    mesh = {"tls/router:7447", "tls/router2:7447"}  # the nearest router first, the other as its fall-back
    routers = environment[f"{PREFIXES[service]}ROUTER"].split(",")
    assert len(routers) == 2 and set(routers) == mesh
    assert environment[f"{PREFIXES[service]}CERTS"] == "/certs"
    fields = set(SERVICE_SETTINGS[service].model_fields)
    environment = {k: v for k, v in environment.items() if k not in LIBRARY_VARIABLES}
    for name in environment:
        assert name.startswith(PREFIXES[service]), name
        assert name.removeprefix(PREFIXES[service]).lower() in fields, f"{name} is not a setting of {service}"
    SERVICE_SETTINGS[service](**{k.removeprefix(PREFIXES[service]).lower(): v for k, v in environment.items()})
    check = spec["healthcheck"]["test"]
    assert check[:4] == ["CMD", "python", "-m", "services.health"]


def test_start_order_is_gated_by_health(compose):
    order = {"router2": ["router"], "dso_feed": ["router"], "cpo_agent": ["dso_feed", "router2", "postgres"],
             "csms": ["cpo_agent", "postgres"], "simulator": ["csms"]}  # fmt: skip
    for service, dependencies in order.items():
        assert compose[service]["depends_on"] == {key: {"condition": "service_healthy"} for key in dependencies}
    assert compose["cpo_agent"]["environment"]["CPO_AGENT_HTTP_HOST"] == "0.0.0.0"  # hence over HTTPS
    assert "127.0.0.1:8000:8000" in compose["cpo_agent"]["ports"]
    check = compose["cpo_agent"]["healthcheck"]["test"]
    assert "https://127.0.0.1:8000/health" in check and check[check.index("--certs") + 1] == "/certs"


def test_the_chargers_are_reached_through_the_csms_gateway(compose):
    simulator, agent, csms = compose["simulator"]["environment"], compose["cpo_agent"]["environment"], compose["csms"]
    assert simulator["SIM_CHARGERS_VIA"] == "ocpp" and agent["CPO_AGENT_CHARGERS_VIA"] == "ocpp"
    assert simulator["SIM_CSMS_URL"] == f"wss://csms:{csms['environment']['CSMS_CSMS_PORT']}/ocpp"
    assert csms["ports"] == ["127.0.0.1:9000:9000"]  # loopback of the host unless an operator opens it
    assert "./charge_points/registry.json:/charge_points/registry.json:ro" in csms["volumes"]
    assert "./charge_points/site.json:/charge_points/site.json:ro" in compose["simulator"]["volumes"]


def test_dockerfile_installs_the_cpu_torch_wheel_and_copies_every_package():
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    assert "download.pytorch.org/whl/cpu torch==2.13.0" in dockerfile
    for package in ("simulator", "dso_feed", "cpo_agent", "services"):
        assert f"COPY {package} {package}" in dockerfile


def test_prometheus_scrapes_every_service_on_its_metrics_port(compose):
    config = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    targets = {job["job_name"]: job["static_configs"][0]["targets"] for job in config["scrape_configs"]}
    assert targets == {
        "cpo_agent": ["cpo_agent:8000"],
        "dso_feed": ["dso_feed:9101"],
        "simulator": ["simulator:9102"],
        "csms": ["csms:9103"],
    }
    assert compose["csms"]["environment"]["CSMS_METRICS_PORT"] == "9103"
    assert compose["dso_feed"]["environment"]["DSO_FEED_METRICS_PORT"] == "9101"
    assert compose["simulator"]["environment"]["SIM_METRICS_PORT"] == "9102"
    agent = next(job for job in config["scrape_configs"] if job["job_name"] == "cpo_agent")
    assert agent["scheme"] == "https" and agent["tls_config"]["ca_file"] == "/etc/prometheus/ca.pem"
    assert agent["authorization"] == {"type": "Bearer", "credentials_file": "/etc/prometheus/viewer.token"}
    prometheus = compose["prometheus"]
    assert "./prometheus.yml:/etc/prometheus/prometheus.yml:ro" in prometheus["volumes"]
    mounted = [v.split("  #")[0] for v in prometheus["volumes"]]
    assert {"./certs/ca.pem:/etc/prometheus/ca.pem:ro", "./api/viewer.token:/etc/prometheus/viewer.token:ro"} <= set(
        mounted
    )
    assert prometheus["ports"] == ["127.0.0.1:9090:9090"]


def test_the_containers_user_is_the_one_the_docs_issue_the_secrets_for(compose):
    """Keys and credentials are 0600: the image's user, the router's user and the documented --owner agree."""
    import re

    from services.ownership import CONTAINER_GID, CONTAINER_UID, CONTAINER_USER

    dockerfile = (DEPLOY / "Dockerfile").read_text()
    assert f"useradd --uid {CONTAINER_UID} --gid {CONTAINER_GID}" in dockerfile
    assert dockerfile.rstrip().splitlines()[-1] == "USER stack"
    assert compose["router"]["user"] == CONTAINER_USER
    readme = (DEPLOY / "README.md").read_text()
    for command in ("services.certs --out deploy/certs", "services.charge_points --out deploy/charge_points"):
        line = next(line for line in readme.splitlines() if command in line)
        assert re.search(rf"--owner {CONTAINER_USER}\b", line), line


def test_compose_replays_the_demos_day(compose):
    """The feed and the simulator replay the same scenario as `make demo` (the stack's declared defaults)."""
    from stack.local import StackConfig

    demo = StackConfig()
    for service, prefix in (("dso_feed", "DSO_FEED_"), ("simulator", "SIM_")):
        environment = compose[service]["environment"]
        assert int(environment[f"{prefix}SEED"]) == demo.seed
        assert int(environment[f"{prefix}SCENARIO_INDEX"]) == demo.replay_index


def test_owner_hands_the_issued_files_to_a_uid_and_keeps_their_modes(tmp_path):
    import os
    import stat

    from typer.testing import CliRunner

    from services import certs, charge_points

    me = f"{os.getuid()}:{os.getgid()}"  # a uid this process may hand files to, root or not
    result = CliRunner().invoke(certs.app, ["--out", str(tmp_path / "certs"), "--owner", me])
    assert result.exit_code == 0, result.output
    charge_points.main(["--out", str(tmp_path / "cp"), "--chargers", "3", "--owner", me])
    for path in [*(tmp_path / "certs").iterdir(), *(tmp_path / "cp").iterdir()]:
        assert (path.stat().st_uid, path.stat().st_gid) == (os.getuid(), os.getgid())
        if path.suffix in (".key", ".json"):
            assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    bad = CliRunner().invoke(certs.app, ["--out", str(tmp_path / "x"), "--owner", "stack"])
    assert bad.exit_code == 2 and "UID[:GID]" in bad.output
    if os.getuid() == 0:  # as root, as CI runs: a real hand-over to the containers' uid
        from services.ownership import CONTAINER_UID

        charge_points.main(["--out", str(tmp_path / "c2"), "--chargers", "1", "--owner", str(CONTAINER_UID)])
        assert {p.stat().st_uid for p in (tmp_path / "c2").iterdir()} == {CONTAINER_UID}


def test_the_records_live_in_postgresql_behind_a_password_file_and_the_simulator_keeps_its_progress(compose):
    from services.ownership import CONTAINER_USER

    db = compose["postgres"]
    assert db["image"].startswith("postgres:") and db["user"] == CONTAINER_USER
    assert "ports" not in db  # only the stack's own network reaches it
    assert db["environment"]["POSTGRES_PASSWORD_FILE"] == "/run/records/password"
    assert "--auth-host=scram-sha-256" in db["environment"]["POSTGRES_INITDB_ARGS"]
    assert "./records/password:/run/records/password:ro" in db["volumes"]
    assert db["healthcheck"]["test"][:2] == ["CMD", "pg_isready"]
    for service, prefix in (("csms", "CSMS_"), ("cpo_agent", "CPO_AGENT_")):
        environment = compose[service]["environment"]
        url = environment[f"{prefix}DATABASE_URL"]
        assert url == "postgresql+psycopg://cpo@postgres:5432/records" and ":" not in url.split("//")[1].split("@")[0]
        assert environment["PGPASSFILE"] == "/run/records/pgpass"
        assert "./records/pgpass:/run/records/pgpass:ro" in compose[service]["volumes"]
    for service in ("router", "dso_feed", "simulator", "prometheus"):  # no one else holds the password
        assert not any("records/" in volume for volume in compose[service].get("volumes", []))
    simulator = compose["simulator"]
    assert simulator["environment"]["SIM_STATE_FILE"] == "/state/simulator_state.json"
    assert any(volume.startswith("simulator_state:/state") for volume in simulator["volumes"])
    assert "chown stack:stack /state" in (DEPLOY / "Dockerfile").read_text()
    readme = (DEPLOY / "README.md").read_text()
    assert f"services.records issue-secrets --out deploy/records --owner {CONTAINER_USER}" in readme


def test_issue_secrets_writes_a_password_and_a_pgpass_only_their_owner_reads(tmp_path):
    import stat

    from typer.testing import CliRunner

    from services.records.__main__ import app

    result = CliRunner().invoke(app, ["issue-secrets", "--out", str(tmp_path / "records")])
    assert result.exit_code == 0, result.output
    password = (tmp_path / "records" / "password").read_text().strip()
    assert len(password) >= 24
    assert (tmp_path / "records" / "pgpass").read_text() == f"postgres:5432:records:cpo:{password}\n"
    for name in ("password", "pgpass"):
        assert stat.S_IMODE((tmp_path / "records" / name).stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "records" / "data").stat().st_mode) == 0o700


def test_the_dsos_vtn_is_a_service_of_the_openadr_profile_and_its_override_makes_the_agent_its_ven(compose, tmp_path):
    vtn = compose["vtn"]
    assert vtn["profiles"] == ["openadr"] and vtn["command"] == SERVICE_COMMANDS["vtn"]
    fields = set(SERVICE_SETTINGS["vtn"].model_fields)
    assert all(k.startswith("VTN_") and k.removeprefix("VTN_").lower() in fields for k in vtn["environment"])
    SERVICE_SETTINGS["vtn"](**{k.removeprefix("VTN_").lower(): v for k, v in vtn["environment"].items()})
    assert vtn["healthcheck"]["test"][:4] == ["CMD", "python", "-m", "services.health"]
    assert "127.0.0.1:8443:8443" in vtn["ports"]  # published on the host's loopback only
    override = yaml.safe_load((DEPLOY / "docker-compose.openadr.yml").read_text())["services"]
    agent = override["cpo_agent"]["environment"]
    SERVICE_SETTINGS["cpo_agent"](**{k.removeprefix("CPO_AGENT_").lower(): v for k, v in agent.items()})
    assert agent["CPO_AGENT_DSO_INTERFACE"] == "openadr3" and override["simulator"]["environment"]["SIM_DSO_FEED"]
    # What the compose files mount is what python -m stack.openadr writes (the CA key kept apart).
    from stack import openadr

    files = openadr.prepare(tmp_path / "openadr", sites=["site1"], vtn_url="https://vtn:8443", insecure=False,
                            ca_as="/openadr/ca.pem")  # fmt: skip
    mounted = {v.split(":")[0].removeprefix("./openadr/") for v in vtn["volumes"] if v.startswith("./openadr/")}
    mounted |= {v.split(":")[0].removeprefix("./openadr/") for v in override["cpo_agent"]["volumes"]}
    assert mounted <= {p.name for p in files.folder.iterdir()} and not any(m.endswith("-ca") for m in mounted)
    assert json.loads(files.ven.read_text())["ca"] == "/openadr/ca.pem"
