"""Open a page in headless Chromium and report how it rendered (for the report page tests).

Not a test module. :class:`Browser` starts ``chromium`` with a fresh profile and the DevTools
protocol on a port the browser picks itself (read back from ``DevToolsActivePort``), drives one
page over a websocket (the ``websockets`` test dependency) and returns a :class:`Rendered`:
the screenshot, every image's load state and every console error, uncaught exception and
failed load the browser logged.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.conftest import start_process

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--remote-debugging-port=0", "--window-size=1200,900",
)


def chromium_path() -> str | None:
    """The Chromium executable on this machine, or ``None``."""
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class Rendered:
    """What a page looked like once loaded."""

    screenshot_png: bytes
    images: list[dict[str, Any]]
    """Per ``<img>``: ``src`` (first 40 characters), ``complete``, ``width`` (natural)."""
    errors: list[str] = field(default_factory=list)
    """Console errors, uncaught exceptions and failed loads, as the browser logged them."""
    text_length: int = 0

    @property
    def broken_images(self) -> list[dict[str, Any]]:
        """Images that did not load."""
        return [i for i in self.images if not i["complete"] or i["width"] == 0]


class Browser:
    """One headless Chromium with one page; a context manager (the browser is always stopped).

    Raises:
        RuntimeError: Chromium did not start or did not answer within ``timeout_s``.
    """

    def __init__(self, executable: str, *, timeout_s: float = 30.0) -> None:
        self.timeout_s = timeout_s
        self._profile = Path(tempfile.mkdtemp(prefix="convoy-chromium-"))
        # Its own session: Chromium starts helper processes, stopped with it as a group.
        self._proc = start_process(
            [executable, *CHROMIUM_FLAGS, f"--user-data-dir={self._profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self._ws: Any = None
        self._stack = contextlib.ExitStack()
        self._next_id = 0
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        from websockets.sync.client import connect

        active = self._profile / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout_s
        while not (active.exists() and active.read_text().count("\n") >= 1):
            if self._proc.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self._proc.returncode}")
            if time.monotonic() > deadline:
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(active.read_text().splitlines()[0])
        page = None
        while page is None:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list",
                                        timeout=5) as reply:
                page = next((t for t in json.load(reply) if t.get("type") == "page"), None)
            if page is None:
                if time.monotonic() > deadline:
                    raise RuntimeError("chromium opened no page")
                time.sleep(0.1)
        self._ws = self._stack.enter_context(connect(
            page["webSocketDebuggerUrl"], max_size=64 * 1024 * 1024, open_timeout=10))
        for method in ("Page.enable", "Runtime.enable", "Log.enable"):
            self._call(method)

    def _call(self, method: str, events: list[dict[str, Any]] | None = None,
              **params: Any) -> dict[str, Any]:
        """Send one command and wait for its answer; events on the way go to ``events``."""
        self._next_id += 1
        call_id = self._next_id
        self._ws.send(json.dumps({"id": call_id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while True:
            message = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if message.get("id") == call_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return dict(message.get("result", {}))
            if events is not None and "method" in message:
                events.append(message)

    def _wait_event(self, name: str, events: list[dict[str, Any]]) -> None:
        if any(e["method"] == name for e in events):
            return
        deadline = time.monotonic() + self.timeout_s
        while True:
            message = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if "method" in message:
                events.append(message)
                if message["method"] == name:
                    return

    def render(self, url: str) -> Rendered:
        """Load ``url``, wait for its load event, take a screenshot of the viewport."""
        events: list[dict[str, Any]] = []
        self._call("Page.navigate", events, url=url)
        self._wait_event("Page.loadEventFired", events)
        probe = self._call("Runtime.evaluate", events, returnByValue=True, expression=(
            "JSON.stringify({images: Array.from(document.images).map(i => ({src: "
            "i.getAttribute('src').slice(0, 40), complete: i.complete, width: i.naturalWidth})),"
            " text: document.body ? document.body.innerText.length : 0})"))
        shot = self._call("Page.captureScreenshot", events, format="png")
        # Errors logged while the page settles (a late failed load) arrive as events too.
        with contextlib.suppress(TimeoutError):
            while True:
                events.append(json.loads(self._ws.recv(timeout=0.3)))
        data = json.loads(probe["result"]["value"])
        return Rendered(base64.b64decode(shot["data"]), data["images"], _errors(events),
                        int(data["text"]))

    def close(self) -> None:
        """Stop the browser (and every process it started) and remove its profile."""
        with contextlib.suppress(Exception):
            self._stack.close()
        self._ws = None
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._proc.pid, signal.SIGTERM)
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait(timeout=5)
        # Helpers of the browser share its process group; none may outlive the test.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self._proc.pid, signal.SIGKILL)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _errors(events: list[dict[str, Any]]) -> list[str]:
    out = []
    for e in events:
        p = e.get("params", {})
        if e["method"] == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            out.append("console: " + " ".join(str(a.get("value", a.get("description", "")))
                                              for a in p.get("args", [])))
        elif e["method"] == "Runtime.exceptionThrown":
            details = p.get("exceptionDetails", {})
            out.append("exception: " + str(details.get("exception", {}).get("description",
                                                                             details.get("text"))))
        elif e["method"] == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            entry = p["entry"]
            out.append(f"log ({entry.get('source')}): {entry.get('text')} {entry.get('url', '')}")
    return out


def looks_blank(png: bytes) -> bool:
    """Whether a screenshot is (almost) one colour: under 1 % of pixels differ from the most
    common one, or fewer than 16 colours in all."""
    import io

    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    colours = image.getcolors(maxcolors=1 << 24) or []
    total = image.width * image.height
    top = max((n for n, _ in colours), default=total)
    return len(colours) < 16 or (total - top) < 0.01 * total
