"""The layer contracts of `.importlinter` (run by `make lint`): every module sits in exactly one layer, and a
forbidden import or an import cycle breaks a contract."""

import ast
import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / ".importlinter"
PACKAGES = ("simulator", "cpo_agent", "services", "dso_feed", "benchmarks")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
STACK_MODULES = ("services.launch", "services.stack", "services.browser", "services.screenshot")


def contracts() -> configparser.ConfigParser:
    parser = configparser.ConfigParser()
    parser.read(CONFIG)
    return parser


def listed(section: str, option: str) -> set[str]:
    return set(contracts()[f"importlinter:contract:{section}"][option].split())


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def layer_of(module: str) -> list[str]:
    services = listed("services", "source_modules")
    layers = {
        "physics": listed("physics", "source_modules"),
        "transport": listed("transport", "source_modules"),
        "algorithms": listed("algorithms", "source_modules"),
    }
    found = [name for name, members in layers.items() if module in members]
    if any(module == s or module.startswith(s + ".") for s in services):
        found.append("services")
    if module in STACK_MODULES or module.split(".")[0] == "benchmarks":
        found.append("stack")
    return found


def test_every_module_is_in_exactly_one_layer():
    packages = {"simulator", "cpo_agent", "services", "dso_feed", "benchmarks"}
    for module, path in sorted(project_modules().items()):
        if module in packages:
            tree = ast.parse(path.read_text())
            assert not [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)], f"{module} imports"
            continue
        assert len(layer_of(module)) == 1, f"{module} is in layers {layer_of(module)}; list it in .importlinter"


def lint(tree: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(tree / ".importlinter"), "--no-cache"],
        cwd=tree,
        env={"PYTHONPATH": str(tree), "PATH": ""},
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture
def tree(tmp_path):
    """A copy of the project's packages and contracts, to break."""
    for package in PACKAGES:
        shutil.copytree(
            ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__", "*.pt", "*.zip")
        )
    shutil.copy(CONFIG, tmp_path / ".importlinter")
    return tmp_path


def test_the_copy_keeps_every_contract(tree):
    result = lint(tree)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize(
    ("module", "line", "broken"),
    [
        ("simulator/feeders.py", "import services.codec", "The physics library imports no other package"),
        ("services/codec.py", "import simulator.feeders", "The transport layer imports no other package"),
        ("cpo_agent/td3.py", "import services.zenoh_session", "The algorithms import only the physics library"),
        ("dso_feed/feed.py", "import services.stack", "Service applications import libraries and transport"),
        ("dso_feed/feed.py", "import cpo_agent.service.controller", "Service applications do not import each other"),
        ("simulator/feeders.py", "import simulator.power_flow", "No import cycle"),
    ],
)
def test_a_forbidden_import_breaks_its_contract(tree, module, line, broken):
    path = tree / module
    path.write_text(path.read_text() + f"\n{line}  # noqa: E402\n")
    result = lint(tree)
    assert result.returncode == 1, result.stdout + result.stderr
    verdicts = [line for line in result.stdout.splitlines() if line.endswith((" KEPT", " BROKEN"))]
    named = [line for line in verdicts if line.startswith(broken)]
    assert len(named) == 1 and named[0].endswith(" BROKEN"), result.stdout


def test_the_pre_commit_hooks_run_what_make_lint_runs():
    import yaml

    hooks = yaml.safe_load((ROOT / ".pre-commit-config.yaml").read_text())["repos"][0]["hooks"]
    entries = {hook["entry"].removeprefix(".venv/bin/") for hook in hooks}
    lint = (ROOT / "Makefile").read_text().split("\nlint:", 1)[1].split("\n\n", 1)[0]
    # make lint names the whole tree (" ."), a hook the files of the commit
    commands = {
        line.strip().removeprefix("$(BIN)/").removesuffix(" .") for line in lint.splitlines()[1:] if line.strip()
    }
    assert entries == commands
