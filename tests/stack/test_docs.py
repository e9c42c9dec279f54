"""The docs site (`make docs`): the generated reference holds every command, setting, route, table and metric the
code has (read from other sources than the generator's where there are any: the OpenAPI document, the documents'
own `python -m` mentions), and the built site renders in headless Chromium without asking another host."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from stack.browser import HeadlessChromium
from stack.reference import ROOT, commands, reference_app, registries, write
from tests.stack.test_cli import documented_modules

pytestmark = pytest.mark.stack


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    write(out)
    return {path.stem: path.read_text() for path in out.glob("*.md")}


def test_the_reference_holds_every_command_setting_route_table_and_metric(reference):
    from services.records import metadata
    from stack.config import SERVICE_SETTINGS

    assert set(documented_modules()) <= set(commands())  # every command the documents name is a command here
    headings = set(re.findall(r"^## `python -m ([\w.]+)`$", reference["commands"], re.M))
    assert headings == set(commands())
    assert "usage" in reference["commands"].lower() and "(no help)" not in reference["commands"]
    from dso_feed.vtn.config import VtnSettings

    for settings_class in (*SERVICE_SETTINGS.values(), VtnSettings):
        prefix = settings_class.model_config.get("env_prefix", "")
        for name in settings_class.model_fields:
            assert f"`{prefix}{name.upper()}`" in reference["settings"], (prefix, name)
    for path, operations in reference_app().openapi()["paths"].items():
        for method in operations:
            assert f"| {method.upper()} | `{path}` |" in reference["api"], (method, path)
    for table in metadata.sorted_tables:
        assert f"## `{table.name}`" in reference["database"]
        for column in table.columns:
            assert f"| `{column.name}` |" in reference["database"], (table.name, column.name)
    for service, registry in registries().items():
        for family in registry.collect():
            assert f"| `{family.name}` |" in reference["metrics"], (service, family.name)
    assert "`cpo/site1/setpoints`" in reference["keys"] and "simulator" in reference["keys"]


def test_the_site_builds_strict_and_renders_offline_in_a_real_browser(tmp_path):
    env = os.environ | {"NO_MKDOCS_2_WARNING": "1"}
    subprocess.run([sys.executable, "-m", "stack.reference", "--out", str(ROOT / "docs" / "reference")], check=True,
                   cwd=ROOT, capture_output=True, timeout=600)  # fmt: skip
    built = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert built.returncode == 0, built.stderr[-3000:]
    site = tmp_path / "site"
    library = (site / "library-api.html").read_text()  # mkdocstrings rendered the library's docstrings
    assert "doc-class" in library and "VoltageShield" in library and "FeederError" in library
    with HeadlessChromium() as browser:
        browser.navigate((site / "index.html").as_uri(), settle_s=1.5)
        title = browser.evaluate("document.querySelector('h1').firstChild.textContent")
        links = browser.evaluate("[...document.querySelectorAll('nav a')].length")
        home = list(browser.requested)
        browser.navigate((site / "reference" / "api.html").as_uri(), settle_s=1.5)
        rows = browser.evaluate("document.querySelectorAll('table tbody tr').length")
        shot = browser.screenshot(tmp_path / "api.png")
        requested = home + list(browser.requested)
    assert title == "V2G PI-TD3" and links > 10
    assert rows >= 20 and Path(shot).stat().st_size > 10_000
    assert requested and all(url.startswith(("file://", "data:", "blob:")) for url in requested), requested


def test_the_readmes_two_commands_are_the_makefiles_and_it_stays_short():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Two commands", 1)[1].split("```")[1]
    commands = [line.split("#")[0].strip() for line in block.splitlines()[1:] if line.strip()]
    assert commands == ["make demo", "make test"]
    for target in ("demo", "test", "docs"):
        dry = subprocess.run(["make", "-n", target], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert dry.returncode == 0, (target, dry.stderr)
    assert "mkdocs build --strict" in subprocess.run(["make", "-n", "test"], cwd=ROOT, capture_output=True,
                                                     text=True, timeout=60).stdout  # fmt: skip
    assert len(readme.splitlines()) <= 150
    linked = re.findall(r"\]\((docs/[^)#]+)\)", readme)
    assert linked and all((ROOT / path).is_file() for path in linked), linked
