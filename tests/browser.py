"""Headless Debian chromium driven over the DevTools protocol (REFERENCE.md's recipe): open the rerun web viewer,
wait until the wasm app has the recording, collect console errors, take a screenshot."""

from __future__ import annotations

import io
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field

import websocket  # websocket-client

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
READY = ("(() => { try { return !!window._handle && !window._handle.has_panicked() "
         "&& window._handle.save_recording().length > 0; } catch (e) { return false; } })()")
PANICKED = "(() => { try { return !!window._handle && window._handle.has_panicked(); } catch (e) { return false; } })()"


@dataclass
class PageResult:
    ready: bool
    seconds: float
    errors: list[str] = field(default_factory=list)  # console errors and uncaught exceptions
    screenshot_png: bytes = b""


class Chromium:
    """One headless chromium with its own profile; every request is answered in order over one page's socket."""

    def __init__(self) -> None:
        self.profile = tempfile.mkdtemp(prefix="cooplift-chromium-")
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
             "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--window-size=1400,900",
             "--no-first-run", "--no-default-browser-check", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            start_new_session=True)
        self.port = self._devtools_port()
        # one answer may wait long: the page's JS thread, busy loading the viewer's wasm on a software renderer,
        # answered no Runtime.evaluate for over 30 s beside a CPU hog; the wait is bounded by open_viewer's timeout
        self.ws = websocket.create_connection(self._page_socket(), timeout=150)
        self.ids = itertools.count(1)
        self.events: list[dict] = []

    def _devtools_port(self) -> int:
        """Chromium says where DevTools listens on its stderr (port 0: a free one, no collision)."""
        for line in self.proc.stderr:
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                return int(m.group(1))
        raise RuntimeError(f"chromium exited ({self.proc.wait()}) without starting DevTools")

    def _page_socket(self) -> str:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t["type"] == "page"]
        return pages[0]["webSocketDebuggerUrl"]

    def call(self, method: str, **params) -> dict:
        """Send one command and return its result; events that come before it are kept in self.events."""
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]
            self.events.append(msg)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def open_viewer(self, url: str, timeout_s: float = 150.0) -> PageResult:
        """Load url and wait until the viewer holds data (or panics, or time runs out)."""
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.call("Log.enable")
        # ~13,000 console.debug lines would each cross the socket: that slows loading from ~6 s to ~45 s
        self.call("Page.addScriptToEvaluateOnNewDocument", source="console.debug = () => {};")
        t0 = time.monotonic()
        self.call("Page.navigate", url=url)
        ready = False
        while time.monotonic() - t0 < timeout_s:
            if self.evaluate(READY):
                ready = True
                break
            if self.evaluate(PANICKED):
                break
            time.sleep(0.25)  # polling the page: the condition waited on is the app holding data
        seconds = time.monotonic() - t0
        if ready:
            time.sleep(2.0)  # let the first frames with the data render before the screenshot (visual only)
        shot = self.call("Page.captureScreenshot", format="png")["data"]
        import base64

        return PageResult(ready, seconds, self.errors(), base64.b64decode(shot))

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("method") == "Runtime.exceptionThrown":
                out.append("exception: " + p["exceptionDetails"].get("text", "") + " " +
                           str(p["exceptionDetails"].get("exception", {}).get("description", "")))
            elif e.get("method") == "Runtime.consoleAPICalled" and p.get("type") == "error":
                out.append("console.error: " + " ".join(str(a.get("value", a.get("description", "")))
                                                         for a in p.get("args", [])))
            elif e.get("method") == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(f"log: {p['entry'].get('text', '')} {p['entry'].get('url', '')}")
        return out

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.proc.stderr.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def pixel_spread(png: bytes) -> float:
    """Standard deviation of the screenshot's grey levels (0-255): a blank or loading page is nearly uniform."""
    import matplotlib.image as mpimg
    import numpy as np

    img = mpimg.imread(io.BytesIO(png), format="png")[..., :3]
    return float(np.std(img.mean(axis=2)) * 255.0)
