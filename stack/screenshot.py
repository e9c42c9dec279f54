"""A screenshot of the live dashboard, as the README shows it: start the local stack on the demo's day at a
watchable pace, open the agent's page in headless Chromium once the day is under way, and save the page.

    python -m stack.screenshot --out docs/figures/dashboard.png
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Annotated

import typer

from services.keys import ChargersVia
from stack.browser import HeadlessChromium
from stack.local import LocalStack, StackConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


@app.command()
def main(
    out: Annotated[Path, typer.Option(help="PNG to write")] = Path("docs/figures/dashboard.png"),
    step: Annotated[int, typer.Option(help="take it once the agent has decided this step")] = 60,
    step_seconds: Annotated[float, typer.Option(help="wall seconds per simulated step")] = 0.15,
    http_port: Annotated[int, typer.Option(help="agent HTTP port on 127.0.0.1")] = 8010,
    router_port: Annotated[int, typer.Option(help="router port on 127.0.0.1")] = 7460,
    csms_port: Annotated[int, typer.Option(help="CSMS gateway port on 127.0.0.1")] = 9010,
) -> None:
    """Run the demo's day (through OCPP, as the demo) and photograph the dashboard mid-day."""
    with tempfile.TemporaryDirectory() as work:
        config = StackConfig(
            out=Path(work), scenario_index=1, step_seconds=step_seconds, http_port=http_port, router_port=router_port,
            chargers_via=ChargersVia.OCPP, csms_port=csms_port,
        )  # fmt: skip
        with LocalStack(config) as stack, HeadlessChromium() as browser:
            stack.start_all()
            browser.log_in(stack.url("/"), stack.api_tokens["viewer"])
            browser.navigate(stack.url("/"), settle_s=1.0)
            deadline = time.monotonic() + 300
            while int(browser.evaluate("document.getElementById('step').textContent") or -1) < step:
                if time.monotonic() > deadline:
                    typer.echo(f"error: the dashboard did not reach step {step} within 300 s", err=True)
                    raise typer.Exit(1)
                browser.wait(0.5)
            browser.wait(1.0)
            browser.screenshot(out)
            foreign = [url for url in browser.requested if not url.startswith(stack.url(""))]
    typer.echo(f"wrote {out}" + (f"; requests to other hosts: {foreign}" if foreign else ""))


if __name__ == "__main__":
    app()
