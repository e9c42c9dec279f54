"""Headless Chromium driven over the DevTools protocol: load a page, read its DOM, take a screenshot, and
record every URL it requested (a control-room page must request nothing from any host but its own).

Needs Debian's ``chromium`` (``apt-get install -y chromium``; `.ci/run` installs it when missing).
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from types import TracebackType
from typing import Any

from websockets.sync.client import ClientConnection, connect

__all__ = ["BrowserError", "HeadlessChromium", "chromium_path"]


class BrowserError(RuntimeError):
    """Chromium is missing, did not start, or a page did not do what was asked."""


def chromium_path() -> str | None:
    """The Chromium executable on PATH, if any."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class HeadlessChromium:
    """One headless Chromium with one page, as a context manager."""

    def __init__(self, *, width: int = 1400, height: int = 1000) -> None:
        executable = chromium_path()
        if executable is None:
            raise BrowserError("chromium is not installed (apt-get install -y chromium)")
        self.port = _free_port()
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-")
        self._process = subprocess.Popen(
            [
                executable,
                "--headless=new",
                "--no-sandbox",  # CI runs as root
                "--disable-gpu",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                f"--remote-debugging-port={self.port}",
                f"--user-data-dir={self._profile.name}",
                f"--window-size={width},{height}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self._ids = itertools.count(1)
        self.requested: list[str] = []
        """Every URL the page requested since the last `navigate`."""
        self._socket = self._connect_page()

    def _connect_page(self) -> ClientConnection:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=2) as response:
                    pages = [t for t in json.loads(response.read()) if t.get("type") == "page"]
                if pages:
                    self._connection = connect(pages[0]["webSocketDebuggerUrl"], max_size=64 << 20)
                    ws = self._connection.__enter__()
                    self._socket = ws
                    self.call("Page.enable")
                    self.call("Network.enable")
                    self.call("Runtime.enable")
                    return ws
            except OSError:
                pass
            time.sleep(0.2)
        self.close()
        raise BrowserError("chromium's DevTools endpoint did not come up within 30 s")

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one DevTools command and return its result (events seen meanwhile are recorded)."""
        ident = next(self._ids)
        self._socket.send(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            message = json.loads(self._socket.recv(timeout=30))
            if message.get("method") == "Network.requestWillBeSent":
                self.requested.append(message["params"]["request"]["url"])
            if message.get("id") == ident:
                if "error" in message:
                    raise BrowserError(f"{method}: {message['error']}")
                result: dict[str, Any] = message.get("result", {})
                return result

    def navigate(self, url: str, *, settle_s: float = 1.0) -> None:
        """Open ``url`` and wait until the document is complete (plus ``settle_s`` for scripts)."""
        self.requested.clear()
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + 30
        while self.evaluate("document.readyState") != "complete":
            if time.monotonic() > deadline:
                raise BrowserError(f"{url} did not finish loading within 30 s")
            time.sleep(0.1)
        self.wait(settle_s)

    def log_in(self, base_url: str, token: str) -> None:
        """Log in to the agent's dashboard as a person does: its login form, the token typed in, submitted (the
        server keeps it in an HttpOnly cookie for the pages after)."""
        self.navigate(base_url.rstrip("/") + "/", settle_s=0.2)
        self.evaluate(f"document.getElementById('token').value = {json.dumps(token)}; document.forms[0].submit(); 1")
        deadline = time.monotonic() + 30
        while self.evaluate("document.getElementById('token') !== null || document.readyState !== 'complete'"):
            if time.monotonic() > deadline:
                raise BrowserError(f"the login at {base_url} did not lead to the dashboard within 30 s")
            time.sleep(0.1)

    def wait(self, seconds: float) -> None:
        """Let the page run for ``seconds``, recording its requests."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.evaluate("1")
            time.sleep(0.05)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise BrowserError(f"{expression}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        """A PNG of the whole page."""
        data = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        """Stop Chromium and remove its profile."""
        connection = getattr(self, "_connection", None)
        if connection is not None:
            connection.__exit__(None, None, None)
        self._process.terminate()
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()
        # Chromium's helper processes may still write into the profile for a moment after the browser exits
        # (seen as "Directory not empty" under a loaded machine): try again, then leave what they still hold.
        for _ in range(10):
            try:
                self._profile.cleanup()
                return
            except OSError:
                time.sleep(0.2)
        shutil.rmtree(self._profile.name, ignore_errors=True)

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()
