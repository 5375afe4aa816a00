"""Headless Chromium driven over the Chrome DevTools protocol: open a page, screenshot it, collect its errors.

Used by `tests/test_view.py` (the 3-D page renders and logs no errors) and `benchmarks/pictures.py`
(the README's screenshot). Chromium comes from Debian's packages (``make system``); the protocol is
spoken over a WebSocket with the `websockets` package's synchronous client.

    with HeadlessChromium() as browser:
        page = browser.open(Path("pick.html").resolve().as_uri(), ready="window.Plotly !== undefined")
        png = page.screenshot()
        assert not page.errors()
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

# Chromium started as root in a closed network: no sandbox (root), no GPU, and nothing that phones home
# (without the background-networking flags its connections are refused and logged).
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
                  "--no-first-run", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--disable-extensions", "--disable-default-apps", "--mute-audio",
                  "--hide-scrollbars", "--remote-debugging-port=0", "--remote-allow-origins=*")
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


class BrowserError(RuntimeError):
    """Chromium could not be started, or a page did not get ready in time."""


def find_chromium() -> str | None:
    """The Chromium executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class BrowserConfig:
    """Timeouts and the window of the headless browser."""

    width_px: int = 1100
    height_px: int = 800
    start_timeout_s: float = 30.0
    load_timeout_s: float = 60.0
    settle_s: float = 0.5


class HeadlessChromium:
    """A headless Chromium process with a fresh profile; a context manager that ends it."""

    def __init__(self, config: BrowserConfig = BrowserConfig(), executable: str | None = None):
        self.config = config
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise BrowserError("chromium not found on PATH (make system installs it)")
        self.profile = Path(tempfile.mkdtemp(prefix="binpick-chromium-"))
        self.log = (self.profile / "chromium.log").open("wb")
        self.process = subprocess.Popen(
            [self.executable, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
             f"--window-size={config.width_px},{config.height_px}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT)
        self.port = self._wait_for_port()

    def _wait_for_port(self) -> int:
        marker = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + self.config.start_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise BrowserError(f"chromium exited with status {self.process.returncode}: "
                                   f"{(self.profile / 'chromium.log').read_text(errors='replace')[-800:]}")
            if marker.exists():
                lines = marker.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)
        raise BrowserError(f"chromium did not open its DevTools port within {self.config.start_timeout_s:g} s")

    def open(self, url: str, ready: str = "document.readyState === 'complete'") -> "Page":
        """A new tab at `url`, returned once the JavaScript expression `ready` holds."""
        request = urllib.request.Request(f"http://127.0.0.1:{self.port}/json/new?about:blank", method="PUT")
        with urllib.request.urlopen(request, timeout=self.config.start_timeout_s) as response:
            target = json.loads(response.read())
        page = Page(target["webSocketDebuggerUrl"], self.config)
        page.load(url, ready)
        return page

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "HeadlessChromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Page:
    """One tab, spoken to over the DevTools protocol; keeps every event it receives."""

    def __init__(self, websocket_url: str, config: BrowserConfig):
        from websockets.sync.client import connect

        self.config = config
        self._stack = ExitStack()
        self.socket = self._stack.enter_context(connect(websocket_url, max_size=None,
                                                        open_timeout=config.start_timeout_s))
        self.events: list[dict] = []
        self._next_id = 0

    def send(self, method: str, timeout_s: float | None = None, **params) -> dict:
        """Call a protocol method and return its result (events that arrive meanwhile are kept)."""
        self._next_id += 1
        self.socket.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        deadline = time.monotonic() + (timeout_s or self.config.load_timeout_s)
        while True:
            message = json.loads(self.socket.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise BrowserError(f"{method}: {message['error'].get('message')}")
                return message.get("result", {})
            self.events.append(message)

    def evaluate(self, expression: str, await_promise: bool = False):
        result = self.send("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=await_promise)
        return result.get("result", {}).get("value")

    def load(self, url: str, ready: str) -> None:
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.send(f"{domain}.enable")
        self.send("Emulation.setDeviceMetricsOverride", width=self.config.width_px, height=self.config.height_px,
                  deviceScaleFactor=1, mobile=False)
        self.send("Page.navigate", url=url)
        deadline = time.monotonic() + self.config.load_timeout_s
        while not self.evaluate(f"document.readyState === 'complete' && Boolean({ready})"):
            if time.monotonic() > deadline:
                raise BrowserError(f"{url}: not ready ({ready}) within {self.config.load_timeout_s:g} s")
            time.sleep(0.1)
        # two animation frames, then a moment: WebGL has drawn
        self.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))", await_promise=True)
        time.sleep(self.config.settle_s)

    def screenshot(self) -> bytes:
        """The viewport as PNG bytes."""
        return base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])

    def errors(self) -> list[str]:
        """Uncaught exceptions, console errors and error log entries, as text."""
        found = []
        for event in self.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.exceptionThrown":
                details = params.get("exceptionDetails", {})
                found.append(details.get("exception", {}).get("description") or details.get("text", "exception"))
            elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                found.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", [])))
            elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
                found.append(params["entry"].get("text", ""))
        return found

    def requests(self) -> list[str]:
        """URLs the page asked for."""
        return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]

    def close(self) -> None:
        self._stack.close()
