"""The layer contracts of `.importlinter` (run by `make lint`): every module sits in exactly one layer, and a
forbidden import or an import cycle breaks a contract."""

import ast
import configparser
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / ".importlinter"
PACKAGES = ("simulator", "cpo_agent", "services", "dso_feed", "stack", "benchmarks")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
# Top-level folders from the top down: an import between two of them runs from left to right only.
FOLDER_ORDER = ("benchmarks", "stack", "dso_feed", "cpo_agent", "simulator", "services")
# The old command names, kept for one release (they run the new module by name, `services.deprecated`).
MOVED = {
    "simulator.demo": "simulator.physics.demo",
    "cpo_agent.train": "cpo_agent.algorithms.train",
    "cpo_agent.evaluate": "cpo_agent.algorithms.evaluate",
    "cpo_agent.sb3_baselines": "cpo_agent.algorithms.sb3_baselines",
    "cpo_agent.seeds": "cpo_agent.reports.seeds",
    "cpo_agent.stress": "cpo_agent.reports.stress",
    "cpo_agent.combine": "cpo_agent.reports.combine",
    "cpo_agent.generalization": "cpo_agent.reports.generalization",
    "cpo_agent.curves": "cpo_agent.reports.curves",
    "cpo_agent.scale_plots": "cpo_agent.reports.scale_plots",
    "services.launch": "stack.launch",
    "services.screenshot": "stack.screenshot",
}


def layers() -> list[list[str]]:
    parser = configparser.ConfigParser()
    parser.read(CONFIG)
    lines = parser["importlinter:contract:layers"]["layers"].split("\n")
    return [[name.strip() for name in line.split("|")] for line in lines if line.strip()]


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def layer_of(module: str) -> list[str]:
    return [folder for line in layers() for folder in line if module == folder or module.startswith(folder + ".")]


def test_every_module_is_in_exactly_one_layer_folder():
    for module, path in sorted(project_modules().items()):
        found = layer_of(module)
        if module in MOVED:
            assert len(found) <= 1 and f'run_moved("{module}", "{MOVED[module]}")' in path.read_text(), module
        elif not found:  # a package's own __init__ above its layer folders: a docstring and no import
            assert module in PACKAGES[:2], f"{module} is in no layer folder of .importlinter"
            tree = ast.parse(path.read_text())
            assert not [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)], f"{module} imports"
        else:
            assert len(found) == 1, f"{module} is in layers {found}"


def test_the_contracts_name_folders_not_modules():
    for line in layers():
        for folder in line:
            assert (ROOT / folder.replace(".", "/") / "__init__.py").is_file(), f"{folder} is not a folder"


def test_no_import_runs_from_a_lower_top_level_folder_to_a_higher_one():
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    arrows = set()
    for importer in graph.modules:
        for imported in graph.find_modules_directly_imported_by(importer):
            source, target = importer.split(".")[0], imported.split(".")[0]
            if source != target:
                arrows.add((source, target))
    upward = {(s, t) for s, t in arrows if FOLDER_ORDER.index(s) > FOLDER_ORDER.index(t)}
    assert not upward, upward
    assert ("stack", "cpo_agent") in arrows and ("cpo_agent", "simulator") in arrows  # the graph was read


@pytest.mark.parametrize(("old", "new"), sorted(MOVED.items()))
def test_an_old_command_name_runs_the_new_module_with_a_deprecation_line(old, new, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [old, "--help"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_module(old, run_name="__main__", alter_sys=True)
    assert exit_.value.code in (0, None)
    out = capsys.readouterr()
    assert f"`python -m {old}` is now `python -m {new}`" in out.err
    assert "usage" in out.out.lower()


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


LAYERS = "Layers run one way"


@pytest.mark.parametrize(
    ("module", "line", "broken"),
    [
        ("simulator/physics/feeders.py", "import services.codec", LAYERS),
        ("services/codec.py", "import simulator.physics.feeders", LAYERS),
        ("cpo_agent/algorithms/td3.py", "import services.zenoh_session", "The algorithms and their reports do not"),
        ("cpo_agent/algorithms/td3.py", "import cpo_agent.reports.seeds", LAYERS),
        ("cpo_agent/reports/seeds.py", "import cpo_agent.service.controller", LAYERS),
        ("dso_feed/feed.py", "import stack.local", LAYERS),
        ("dso_feed/feed.py", "import cpo_agent.service.controller", "Service applications do not import each other"),
        ("simulator/physics/feeders.py", "import simulator.physics.power_flow", "No import cycle"),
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


# The tests' folder of each layer folder: the service applications share one, benchmarks are the stack's.
TESTS_OF_LAYER = {
    "benchmarks": "stack",
    "stack": "stack",
    "dso_feed": "applications",
    "simulator.service": "applications",
    "cpo_agent.service": "applications",
    "cpo_agent.csms": "applications",
    "cpo_agent.reports": "reports",
    "cpo_agent.algorithms": "algorithms",
    "simulator.physics": "physics",
    "services": "transport",
}


def test_the_tests_mirror_the_layers():
    tests = ROOT / "tests"
    assert {p.name for p in tests.glob("*.py")} == {"__init__.py", "conftest.py"}
    folders = {p.name for p in tests.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert {folder for line in layers() for folder in line} == set(TESTS_OF_LAYER)
    assert folders == set(TESTS_OF_LAYER.values())


MAX_FILE_LINES = 450
MAX_FUNCTION_LINES = 80
"""The house's rooms (the OCPP house issue): a module a newcomer reads in one sitting, a function on a page."""


def test_no_module_of_the_product_is_over_450_lines_and_no_function_over_80():
    import ast

    too_long = []
    for package in ("cpo_agent", "simulator", "services", "dso_feed", "stack", "benchmarks"):
        for path in sorted((ROOT / package).rglob("*.py")):
            text = path.read_text()
            if len(text.splitlines()) > MAX_FILE_LINES:
                too_long.append(f"{path.relative_to(ROOT)}: {len(text.splitlines())} lines")
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    lines = (node.end_lineno or node.lineno) - node.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        too_long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {lines} lines")
    assert too_long == []
