"""Clean shutdown and logging for the service processes."""

from __future__ import annotations

import logging
import signal
import threading


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM; service loops poll it between steps and then close their session."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("services").info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def configure_logging(level: str, service: str) -> logging.Logger:
    logging.basicConfig(
        level=level.upper(), format=f"%(asctime)s {service} %(levelname)s %(message)s", datefmt="%H:%M:%S"
    )
    return logging.getLogger(service)
