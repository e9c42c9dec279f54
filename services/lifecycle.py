"""Clean shutdown and logging for the service processes."""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import prometheus_client
from pydantic import ValidationError
from pydantic_settings import BaseSettings

S = TypeVar("S", bound=BaseSettings)


class PortInUseError(RuntimeError):
    """A port this service must listen on is taken; the message names it and the setting that changes it."""


def require_free_port(host: str, port: int, *, setting: str) -> None:
    """Raise `PortInUseError` at once when ``host:port`` cannot be bound (another process holds it), instead
    of starting without the server that needs it."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn and zenoh bind
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise PortInUseError(
                f"port {port} on {host} is in use ({exc.strerror}); set {setting} to another port"
            ) from None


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
    """Log lines with time, service name and level."""
    logging.basicConfig(
        level=level.upper(), format=f"%(asctime)s {service} %(levelname)s %(message)s", datefmt="%H:%M:%S"
    )
    if logging.getLogger().level > logging.DEBUG:
        # The ocpp library logs every frame and websockets every connection at INFO: only at DEBUG here.
        for chatty in ("ocpp", "websockets"):
            logging.getLogger(chatty).setLevel(logging.WARNING)
    return logging.getLogger(service)


def load_settings(settings_class: type[S]) -> S:
    """The service's settings from its environment; a bad value ends the process with one clear line."""
    try:
        return settings_class()
    except ValidationError as exc:
        prefix = settings_class.model_config.get("env_prefix", "")
        problems = "; ".join(
            f"{prefix}{'_'.join(str(p) for p in error['loc']).upper()}: {error['msg']}" for error in exc.errors()
        )
        print(f"invalid configuration: {problems}", file=sys.stderr)
        sys.exit(2)


def serve_metrics(registry: Any, *, host: str, port: int, setting: str) -> Any:
    """Serve ``registry`` in Prometheus text format at http://host:port/metrics from a daemon thread (port 0:
    none); returns the server to ``shutdown()``, or None."""
    if port == 0:
        return None
    require_free_port(host, port, setting=setting)
    server, _thread = prometheus_client.start_http_server(port, addr=host, registry=registry)
    logging.getLogger("services").info("metrics on http://%s:%d/metrics", host, port)
    return server


def run_service(
    settings_class: type[S],
    name: str,
    run: Callable[[S, threading.Event], object],
    *,
    fatal: tuple[type[Exception], ...] = (),
) -> None:
    """The entry point every service shares: settings from the environment, logging, then ``run`` until SIGINT
    or SIGTERM; an error of a ``fatal`` type ends the process with one logged line and exit code 2."""
    settings = load_settings(settings_class)
    log = configure_logging(getattr(settings, "log_level", "INFO"), name)
    warn = getattr(settings, "warn_if_insecure", None)
    if warn is not None:
        warn(log)
    errors: tuple[type[Exception], ...] = (FileNotFoundError, PortInUseError, *fatal)
    try:
        run(settings, stop_on_signals())
    except errors as exc:
        log.error("%s", exc)
        sys.exit(2)
