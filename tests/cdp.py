"""Headless Chromium driven through the Chrome DevTools Protocol over a pipe
(``--remote-debugging-pipe``: requests on the browser's fd 3, replies on fd 4, each message JSON
ended by a NUL byte), so no debugging port is opened. It reaches nothing but loopback."""

from __future__ import annotations

import base64
import json
import os
import select
import shlex
import shutil
import subprocess
import tempfile
import time

FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
    "--disable-background-networking", "--disable-component-update", "--no-first-run",
    "--disable-extensions", "--disable-sync", "--mute-audio",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]


def chromium() -> str:
    """The chromium binary (installed by the project's test set-up, `make chromium`)."""
    path = shutil.which("chromium")
    assert path, "chromium is missing: `make chromium` installs Debian's (make test does)"
    return path


class Browser:
    """One headless Chromium with one page; :meth:`goto`, :meth:`js`, :meth:`screenshot`."""

    def __init__(self, width=1280, height=800):
        self._profile = tempfile.mkdtemp(prefix="armcapd-chromium-")
        to_r, self._to_w = os.pipe()       # we write requests; chromium reads them on fd 3
        self._from_r, from_w = os.pipe()   # chromium writes replies on fd 4; we read them
        cmd = [chromium(), *FLAGS, f"--window-size={width},{height}",
               f"--user-data-dir={self._profile}", "--remote-debugging-pipe", "about:blank"]
        self.proc = subprocess.Popen(["bash", "-c", f"exec {shlex.join(cmd)} 3<&{to_r} 4>&{from_w}"],
                                     pass_fds=(to_r, from_w), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        os.close(to_r)
        os.close(from_w)
        self._buf = b""
        self._id = 0
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"],
                                 flatten=True)["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Runtime.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride", session=True, width=width, height=height,
                  deviceScaleFactor=1, mobile=False)

    def call(self, method, session=False, timeout=30.0, **params):
        """Send one command (to the page when ``session``) and return its result."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._to_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]
            left = deadline - time.monotonic()
            assert left > 0, f"chromium did not answer {method} within {timeout} s"
            if select.select([self._from_r], [], [], left)[0]:
                chunk = os.read(self._from_r, 1 << 20)
                assert chunk, "chromium closed its pipe"
                self._buf += chunk

    def goto(self, url):
        self.call("Page.navigate", session=True, url=url)

    def js(self, expression):
        """The value of a JavaScript expression in the page (JSON-able)."""
        r = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression, timeout=30.0, every=0.1):
        """Poll ``expression`` until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                v = self.js(expression)
            except RuntimeError:
                v = None
            if v:
                return v
            assert time.monotonic() < deadline, f"the page never had {expression} within {timeout} s"
            time.sleep(every)

    def screenshot(self, path):
        data = self.call("Page.captureScreenshot", session=True, format="png")["data"]
        with open(path, "wb") as f:
            f.write(base64.b64decode(data))

    def close(self):
        try:
            self.call("Browser.close", timeout=5)
        except (AssertionError, RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_w)
        os.close(self._from_r)
        shutil.rmtree(self._profile, ignore_errors=True)
