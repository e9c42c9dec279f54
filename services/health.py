"""Container healthchecks: exit 0 when a service is alive, 1 otherwise.

python -m services.health --token alive/site1/dso_feed --router tls/router:7447 --certs /certs --identity dso_feed
python -m services.health --http https://127.0.0.1:8000/health --certs /certs   (HTTPS: trusts <certs>/ca.pem)
"""

from __future__ import annotations

import ssl
import sys
import urllib.error
import urllib.request
from pathlib import Path
from typing import Annotated

import typer
import zenoh

from services.zenoh_session import TlsFiles, ZenohSession

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


@app.command()
def main(
    token: Annotated[str | None, typer.Option(help="liveliness key expression to look for")] = None,
    router: Annotated[str, typer.Option(help="zenoh router endpoint")] = "tls/127.0.0.1:7447",
    certs: Annotated[
        Path | None, typer.Option(help="folder of services.certs (its ca.pem: what an https:// URL is trusted by)")
    ] = None,
    identity: Annotated[str, typer.Option(help="whose certificate to present")] = "dso_feed",
    http: Annotated[str | None, typer.Option(help="URL that must answer 200")] = None,
    timeout_s: Annotated[float, typer.Option(help="give up after")] = 3.0,
) -> None:
    """Exit 0 when the service is alive (liveliness token or HTTP 200), 1 otherwise."""
    if http is not None:
        context = ssl.create_default_context(cafile=str(certs / "ca.pem")) if certs is not None else None
        try:
            with urllib.request.urlopen(http, timeout=timeout_s, context=context) as response:
                sys.exit(0 if response.status == 200 else 1)
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            sys.exit(1)
    if token is None:
        raise typer.BadParameter("give --token or --http")
    try:
        tls = TlsFiles.of(certs, identity) if certs is not None else None
        with ZenohSession(router, retry_forever=False, tls=tls) as session:
            alive = session.alive(token, timeout_s=timeout_s)
    except zenoh.ZError:
        alive = False
    sys.exit(0 if alive else 1)


if __name__ == "__main__":
    app()
