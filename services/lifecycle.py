"""Clean shutdown and logging for the service processes."""

from __future__ import annotations

import logging
import math
import os
import re
import signal
import socket
import sys
import threading
import time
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


SHUTDOWN_DEADLINE_S = 8.0
"""How long a service may take to close after SIGINT or SIGTERM before it exits regardless: nothing its peers did
may hold it (a zenoh router's close after refused TLS handshakes, a half-open websocket, a peer that vanished).
Longer than the system of record's own close (`services.records.store`: at most 5 s to write what is queued), so
no fact is cut off while it is being written; shorter than the 10 s a container runtime grants before SIGKILL.
`stack.local.LocalStack.stop` waits twice as long before it kills."""
EXIT_FORCED = 3
"""Exit status of a service that did not close within `SHUTDOWN_DEADLINE_S` (it logged which deadline passed)."""


def exit_after(deadline_s: float) -> None:
    """End the process ``deadline_s`` from now, whatever it is doing: a daemon thread logs and exits, and, should
    the interpreter be too far into its own shutdown to run that thread, SIGALRM (its default action ends the
    process) two seconds later."""

    def force() -> None:
        time.sleep(deadline_s)
        logging.getLogger("services").error(
            "did not close within %.0f s of the stop signal; exiting now (status %d)", deadline_s, EXIT_FORCED
        )
        for handler in logging.getLogger().handlers:
            handler.flush()
        os._exit(EXIT_FORCED)

    threading.Thread(target=force, name="exit-deadline", daemon=True).start()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(math.ceil(deadline_s) + 2)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM; service loops poll it between steps and then close their session. The
    first signal also starts the exit deadline (`exit_after`); a later one changes nothing (Ctrl-C reaches a
    service and then its launcher's SIGTERM: the deadline stays the first one's)."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            return
        logging.getLogger("services").info("received %s, shutting down", signal.Signals(signum).name)
        stop.set()
        exit_after(SHUTDOWN_DEADLINE_S)  # read at the signal, so a test may shorten it

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


SECRET = re.compile(r"(?i)(authorization:?\s*(?:basic|bearer)\s+|password[\"']?\s*[:=]\s*[\"']?)[^\s\"',}]+")
"""An HTTP Authorization value or a password in a log line (websockets logs request headers at DEBUG)."""


class RedactSecrets(logging.Filter):
    """Replaces every `SECRET` in a record's final message by ``<redacted>``, at any level, from any library."""

    def filter(self, record: logging.LogRecord) -> bool:
        """Always keep the record; redact it first."""
        message = record.getMessage()
        redacted = SECRET.sub(r"\1<redacted>", message)
        if redacted != message:
            record.msg, record.args = redacted, None
        return True


CONTROL = re.compile(r"[\x00-\x08\x0a-\x1f\x7f-\x9f\u2028\u2029]")
"""Characters that could end or rewrite a log line (newline, carriage return, escape sequences, Unicode line
separators); a tab stays."""


class EscapeControl(logging.Filter):
    """Writes every `CONTROL` character of a record's final message as an escape (a newline as backslash-n), so that
    text from outside (a charge point's vendorName, a frame) cannot forge a log line; a traceback, added by the
    formatter afterwards, keeps its lines."""

    def filter(self, record: logging.LogRecord) -> bool:
        """Always keep the record; escape it first."""
        message = record.getMessage()
        escaped = CONTROL.sub(lambda match: match.group().encode("unicode_escape").decode("ascii"), message)
        if escaped != message:
            record.msg, record.args = escaped, None
        return True


def configure_logging(level: str, service: str) -> logging.Logger:
    """Log lines with time, service name and level; secrets redacted (`RedactSecrets`) and control characters
    escaped (`EscapeControl`) at every level."""
    logging.basicConfig(
        level=level.upper(), format=f"%(asctime)s {service} %(levelname)s %(message)s", datefmt="%H:%M:%S"
    )
    for handler in logging.getLogger().handlers:
        handler.addFilter(RedactSecrets())
        handler.addFilter(EscapeControl())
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
        # A field's error names its variable; a check across fields (empty loc) names its variables itself.
        problems = "; ".join(
            f"{prefix}{'_'.join(str(p) for p in error['loc']).upper()}: {error['msg']}"
            if error["loc"]
            else error["msg"].removeprefix("Value error, ")
            for error in exc.errors()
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


def settings_help(settings_class: type[BaseSettings], *, command: str, summary: str = "") -> str:
    """What ``command --help`` prints: the service is configured by environment variables, one line each with its
    default and its doc line (from the settings class, so the help cannot drift from what the service reads)."""
    prefix = settings_class.model_config.get("env_prefix", "")
    lines = [f"usage: {command}", ""]
    if summary:
        lines += [summary, ""]
    lines += [f"Configured by environment variables ({prefix}*), no command-line options:", ""]
    for field_name, info in settings_class.model_fields.items():
        default = "required" if info.is_required() else f"default {info.get_default(call_default_factory=True)!r}"
        lines.append(f"  {prefix}{field_name.upper()}  ({default})")
        if info.description:
            lines.append(f"      {' '.join(info.description.split())}")
    return "\n".join(lines) + "\n"


def handle_arguments(settings_class: type[BaseSettings], *, command: str, summary: str = "") -> None:
    """``--help``/``-h`` prints `settings_help` and exits 0; any other argument ends the process with exit code 2
    and says where the settings come from (a service takes none, so a typo is not silently ignored)."""
    arguments = sys.argv[1:]
    if not arguments:
        return
    if arguments[0] in ("-h", "--help"):
        print(settings_help(settings_class, command=command, summary=summary), end="")
        sys.exit(0)
    prefix = settings_class.model_config.get("env_prefix", "")
    print(
        f"{command}: unexpected argument {arguments[0]!r}; set {prefix}* environment variables instead "
        f"(see {command} --help)",
        file=sys.stderr,
    )
    sys.exit(2)


def run_service(
    settings_class: type[S],
    name: str,
    run: Callable[[S, threading.Event], object],
    *,
    fatal: tuple[type[Exception], ...] = (),
    command: str | None = None,
) -> None:
    """The entry point every service shares: ``--help`` (`handle_arguments`), settings from the environment,
    logging, then ``run`` until SIGINT or SIGTERM; an error of a ``fatal`` type ends the process with one logged
    line and exit code 2."""
    module_doc = sys.modules[run.__module__].__doc__ or ""
    summary = module_doc.strip().split("\n\n", 1)[0]  # the service module's first paragraph says what it does
    handle_arguments(settings_class, command=command or f"python -m {name}", summary=summary)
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
