"""``python -m dso_feed.vtn``: the DSO's OpenADR 3 VTN over HTTPS (plain HTTP only insecure, said at start)."""

from __future__ import annotations

import logging
import sys

import uvicorn

from services.lifecycle import handle_arguments, require_free_port

from .app import Vtn, build_app
from .clients import Clients
from .config import VtnSettings
from .store import open_store

log = logging.getLogger("dso_feed.vtn")


def main() -> None:
    handle_arguments(VtnSettings, command="python -m dso_feed.vtn", summary=__doc__ or "")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = VtnSettings()
    if (settings.tls_cert is None or settings.tls_key is None) and not settings.insecure:
        print("no TLS certificate: set VTN_TLS_CERT and VTN_TLS_KEY, or VTN_INSECURE=true", file=sys.stderr)
        sys.exit(2)
    if not settings.clients.is_file():
        print(f"no clients file {settings.clients}: python -m dso_feed.vtn.clients --file FILE add ...",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)
    if settings.insecure:
        log.warning("INSECURE MODE: the VTN serves plain HTTP")
    require_free_port(settings.host, settings.port, setting="VTN_PORT")
    vtn = Vtn(open_store(settings.database_url), Clients(settings.clients, token_ttl_s=settings.token_ttl_s),
              check_two_days=settings.check_two_days)  # fmt: skip
    cert, key = (None, None) if settings.insecure else (str(settings.tls_cert), str(settings.tls_key))
    # A client's keep-alive connection must not hold up SIGTERM (the VEN keeps one open between its polls).
    uvicorn.run(build_app(vtn), host=settings.host, port=settings.port, log_level="warning", ssl_certfile=cert,
                ssl_keyfile=key, timeout_graceful_shutdown=1)  # fmt: skip


if __name__ == "__main__":
    main()
