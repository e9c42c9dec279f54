"""Every command that README.md, docs/ and deploy/README.md name answers ``--help`` from any folder: exit 0, a
usage line, and nothing on stderr but warnings. The list is read from the documents themselves, so a command
added to the docs is checked without editing this file."""

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCUMENTS = [ROOT / "README.md", ROOT / "deploy" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_OURS = {"pip", "pytest"}
SERVICES = {"dso_feed", "simulator.service", "cpo_agent.service", "cpo_agent.csms", "services.router"}


def documented_modules() -> list[str]:
    found = set()
    for document in DOCUMENTS:
        found.update(re.findall(r"python -m ([a-z_][a-z0-9_.]*[a-z0-9_])", document.read_text()))
    return sorted(found - NOT_OURS)


def test_the_documents_name_the_commands_this_test_expects():
    modules = documented_modules()
    assert set(modules) >= SERVICES, SERVICES - set(modules)
    assert {"stack.launch", "cpo_agent.algorithms.train", "cpo_agent.algorithms.evaluate", "benchmarks.ocpp"} <= set(
        modules
    )


def help_of(module: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    # No variables of the services' own: --help must not need a valid configuration.
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("DSO_FEED_", "SIM_", "CPO_AGENT_", "CSMS_", "ROUTER_"))
    }
    return subprocess.run(
        [sys.executable, "-m", module, "--help"], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


HELP_OF_EACH = """
import contextlib, io, json, runpy, sys
results = {}
for module in sys.argv[1:]:
    out, err = io.StringIO(), io.StringIO()
    sys.argv = [module, "--help"]
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
        except SystemExit as exit:
            code = exit.code if isinstance(exit.code, int) else (0 if exit.code is None else 1)
        except BaseException:
            import traceback
            traceback.print_exc()
            code = 1
    results[module] = {"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()}
print(json.dumps(results))
"""


def help_of_family(modules: list[str], cwd: Path) -> dict[str, subprocess.CompletedProcess[str]]:
    """``--help`` of several modules of one family in one interpreter (their imports paid once), each as
    ``python -m MODULE --help`` runs it (`runpy`, its exit code, its own stdout and stderr)."""
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("DSO_FEED_", "SIM_", "CPO_AGENT_", "CSMS_", "ROUTER_"))
    }
    run = subprocess.run(
        [sys.executable, "-c", HELP_OF_EACH, *modules], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads(run.stdout.strip().splitlines()[-1])
    return {
        m: subprocess.CompletedProcess([m, "--help"], r["returncode"], r["stdout"], r["stderr"])
        for m, r in results.items()
    }


@pytest.mark.stack
def test_every_documented_command_answers_help_from_another_folder(tmp_path):
    """The services' --help each in its own process, as an operator calls it (their help reads the settings'
    attribute docstrings from the module's source, which runpy's __main__ does not name); every other command in
    one interpreter per family (its top-level folder: benchmarks, cpo_agent, ...), two processes at a time."""
    modules = documented_modules()
    families: dict[str, list[str]] = {}
    for module in modules:
        if module not in SERVICES:
            families.setdefault(module.split(".")[0], []).append(module)
    results: dict[str, subprocess.CompletedProcess[str]] = {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for found in pool.map(lambda family: help_of_family(family, tmp_path), families.values()):
            results |= found
        results |= dict(zip(SERVICES, pool.map(lambda m: help_of(m, tmp_path), SERVICES), strict=True))
    assert set(results) == set(modules)
    failures = {m: (r.returncode, r.stderr[-400:]) for m, r in results.items() if r.returncode != 0}
    assert not failures, failures
    for module, result in results.items():
        assert "usage" in result.stdout.lower(), (module, result.stdout[:200])
        assert "Traceback" not in result.stderr, (module, result.stderr[-400:])
    for service in SERVICES:  # the services document their environment variables, one line each
        assert "Configured by environment variables" in results[service].stdout, service
    assert "Endpoint the router listens on" in results["services.router"].stdout  # a field's doc line
    assert list(tmp_path.iterdir()) == [], "a --help wrote files"


@pytest.mark.stack
def test_a_service_refuses_arguments_it_does_not_take(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "dso_feed", "--feeder", "34bus"], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 2 and "DSO_FEED_" in result.stderr and "--help" in result.stderr


@pytest.mark.stack
def test_the_routers_configuration_error_names_its_variables(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROUTER_")}
    result = subprocess.run(
        [sys.executable, "-m", "services.router"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert result.returncode == 2
    assert "ROUTER_CERTS" in result.stderr and "ROUTER_INSECURE=true" in result.stderr
    assert "ROUTER_:" not in result.stderr


@pytest.mark.stack
def test_the_launchers_help_shows_whole_option_names_on_80_columns(tmp_path):
    env = {**os.environ, "COLUMNS": "80"}
    result = subprocess.run(
        [sys.executable, "-m", "stack.launch", "--help"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert result.returncode == 0
    for option in ("--simulator-metrics-port", "--external-charge-points", "--csms-metrics-port"):
        assert option in result.stdout, option
    assert "…" not in result.stdout


def test_highs_prints_no_banner_in_an_oracle_or_mpc_run(tmp_path):
    code = "from cpo_agent.algorithms.oracle import quiet_highs; quiet_highs(); quiet_highs(); print('ok')"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout == "ok\n", result.stdout


def test_the_readmes_demo_table_has_the_columns_the_demo_prints():
    from cpo_agent.algorithms.evaluation import Evaluation, markdown_table

    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("What `make demo` printed") :]
    header = next(line for line in section.splitlines() if line.startswith("| Algorithm"))
    printed = markdown_table([Evaluation("x", [dict.fromkeys(("step_time_s", *_metric_keys()), 0.0)], None)])
    assert header == printed.splitlines()[0]
    assert "(online, OCPP)" in section.split("## ")[0]


def _metric_keys():
    from cpo_agent.algorithms.evaluation import METRICS

    return [key for key, _, _ in METRICS]


@pytest.mark.stack
def test_the_ocpp_benchmark_survives_a_day_too_short_for_any_ev(tmp_path):
    """The first ~20 steps of its day have no EV, so nothing is steered: None, not a crash on an empty array."""
    out = tmp_path / "ocpp.json"
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.ocpp", "--steps", "4", "--case", "34bus:150", "--json", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    rows = json.loads(out.read_text())["results"]
    assert [(r["link"].split(" ")[0], r["records"]) for r in rows] == [
        ("wss://", True),
        ("ws://", True),
        ("wss://", False),
    ]
    assert all(r["steered_steps"] == 0 and r["p99_ms"] is None for r in rows)
    assert "use --steps 40 or more" in result.stdout


def test_the_launchers_options_are_the_stack_config_declared_once():
    """Every `StackConfig` and `LaunchOptions` field is a launcher option of the same name, default and help, and
    the launcher has no other: one declaration."""
    import dataclasses

    import typer.main

    from stack import launch
    from stack.local import StackConfig, field_docs

    options = {p.name: p for p in typer.main.get_command(launch.app).params}
    docs = field_docs(StackConfig)
    demo = StackConfig()
    for field in dataclasses.fields(StackConfig):
        if field.name in ("extra", "chargers_given"):  # the launcher fills these from its own options
            assert field.name not in options
            continue
        if field.name == "days":  # one day, or --realtime: until stopped (days=0)
            assert "days" not in options and demo.days == 1 and "realtime" in options
            continue
        assert field.name in options, f"--{field.name.replace('_', '-')} is missing"
        assert docs[field.name] in (options[field.name].help or ""), field.name
        default, value = options[field.name].default, getattr(demo, field.name)
        if field.name == "step_seconds":  # None: the stack's default, or 1 s with external charge points
            assert default is None and value == 0.0
        elif field.name == "chargers":  # 0: the feeder's default, which the config resolves
            assert default == 0 and value == 150 and StackConfig(feeder="123bus").chargers == 500
        elif isinstance(value, tuple):
            assert default == ",".join(map(str, value)), field.name
        else:
            assert default == value, (field.name, default, value)
    own = launch.LaunchOptions()
    for field in dataclasses.fields(launch.LaunchOptions):
        assert options[field.name].default == getattr(own, field.name), field.name
        assert field_docs(launch.LaunchOptions)[field.name] in (options[field.name].help or ""), field.name
    declared = {f.name for f in dataclasses.fields(StackConfig)} | {f.name for f in dataclasses.fields(own)}
    assert set(options) <= declared


def test_a_charger_count_left_out_is_the_feeders_default_wherever_it_is_left_out():
    """The shipped policies' sizes: 150 on 34bus, 500 on 123bus, for one site, for --sites parts, for training."""
    from cpo_agent.algorithms.train import TrainArgs
    from stack.local import StackConfig

    assert StackConfig(feeder="123bus").chargers == 500 and StackConfig().chargers == 150
    mixed = StackConfig(sites="34bus:4,123bus:1")
    assert [s.chargers for s in mixed.site_specs] == [150] * 4 + [500]
    assert [s.chargers for s in StackConfig(sites="34bus:1,123bus:1", chargers=20).site_specs] == [20, 20]
    assert StackConfig(sites="123bus:1").chargers == 500
    assert TrainArgs(algo="td3", out=Path("unused"), feeder="123bus").chargers == 500
