"""The view's HTTP server (stdlib, a thread per connection), on 127.0.0.1 only.

Routes: ``/`` the page (``static/index.html``, text/html), ``/view.js`` its script, ``/state``
one snapshot as JSON, ``/events`` the snapshots as Server-Sent Events at :data:`FPS` (the
daemon's 1 kHz decimated to what a screen shows). JSON has ``null`` where the stream has nan.
"""

from __future__ import annotations

import errno
import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

from armcapd import flags
from armcapd.errors import ArmcapError

from .feed import Feed

FPS = 30
HOST = "127.0.0.1"
STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/view.js": ("view.js", "text/javascript; charset=utf-8")}
#: the flag names the page shows (armcapd.flags)
FLAG_BITS = {name: bit for bit, name in flags.NAMES.items()}


def _finite(obj):
    """``obj`` with every non-finite float made None (JSON has no nan)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def state_json(feed: Feed) -> bytes:
    return json.dumps(_finite({**feed.snapshot(), "flag_bits": FLAG_BITS}),
                      default=str).encode()


class _Handler(BaseHTTPRequestHandler):
    server_version = "armcapd-view"
    feed: Feed   # set on the subclass made by ViewServer

    def log_message(self, fmt, *args):   # no line per request on stderr
        pass

    def do_GET(self):
        path = self.path.split("?", 1)[0]
        if path in STATIC:
            name, ctype = STATIC[path]
            self._send(200, ctype, (resources.files(__package__) / "static" / name).read_bytes())
        elif path == "/state":
            self._send(200, "application/json", state_json(self.feed))
        elif path == "/events":
            self._events()
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, code, ctype, body):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _events(self):
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        period = 1.0 / FPS
        next_at = time.monotonic()
        try:
            while not self.server.closing:
                self.wfile.write(b"data: " + state_json(self.feed) + b"\n\n")
                self.wfile.flush()
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
        except (BrokenPipeError, ConnectionResetError):
            pass   # the page went away


class ViewServer:
    """The feed on ``endpoint`` and the HTTP server on 127.0.0.1:``port`` (0: a free one);
    a taken port is an ArmcapError saying so."""

    def __init__(self, endpoint: str, port: int, keys=None, context=None):
        handler = type("Handler", (_Handler,), {})
        try:
            self.httpd = ThreadingHTTPServer((HOST, port), handler)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ArmcapError(f"view: port {port} on {HOST} is already in use (another "
                                  f"`armcapd view`?); choose another with --port") from None
            raise ArmcapError(f"view: cannot listen on {HOST}:{port}: {e.strerror}") from None
        self.httpd.daemon_threads = True
        self.httpd.closing = False
        self.feed = handler.feed = Feed(endpoint, keys=keys, context=context)

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.httpd.server_address[1]}/"

    def serve_forever(self):
        self.feed.start()
        self.httpd.serve_forever(poll_interval=0.2)

    def start(self):
        """Serve in a background thread (for tests and embedding)."""
        threading.Thread(target=self.serve_forever, name="armcapd-view-http", daemon=True).start()

    def close(self):
        self.httpd.closing = True
        self.httpd.shutdown()
        self.httpd.server_close()
        self.feed.stop()
        self.feed.join(2)
