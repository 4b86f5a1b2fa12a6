"""The control socket (REP) and its client.

A request is a msgpack map ``{"cmd": NAME, ...arguments}``; the reply is a map with ``ok``
(true, and the command's results) or ``ok: false`` and ``error`` (a sentence). Commands:
``status``, ``tare``, ``reset_position``, ``load_calibration`` (``path``), ``record_start``
(``file``), ``record_stop``, ``marker`` (``label``), ``trial_start`` (optional ``label``: the
marker ``trial-start:LABEL``, or ``trial-start``), ``trial_stop`` (the marker ``trial-stop``),
``shutdown``. A malformed request gets an
error reply; it never stops the daemon. With CURVE (a non-loopback endpoint, see
:mod:`armcapd.stream.security`) the client gives its keys (``request(..., keys=DIR)``).
"""

from __future__ import annotations

import logging

import zmq

from armcapd.errors import ArmcapError

from . import messages
from .publish import bind
from .security import client_keys

log = logging.getLogger("armcapd.control")

#: command -> its required arguments (name, type)
COMMANDS = {
    "status": {},
    "tare": {},
    "reset_position": {},
    "load_calibration": {"path": str},
    "record_start": {"file": str},
    "record_stop": {},
    "marker": {"label": str},
    "trial_start": {},
    "trial_stop": {},
    "shutdown": {},
}
#: command -> its optional arguments (name, type)
OPTIONAL = {"trial_start": {"label": str}}


class ControlError(ArmcapError):
    """A control request that failed, or a daemon that did not answer."""


def check_request(req: dict) -> tuple[str, dict]:
    """(cmd, arguments) of a well-formed request; raises ControlError saying what is wrong."""
    cmd = req.get("cmd")
    if not isinstance(cmd, str):
        raise ControlError(f"request without a \"cmd\" string (known: {', '.join(COMMANDS)})")
    if cmd not in COMMANDS:
        raise ControlError(f"unknown command {cmd!r} (known: {', '.join(COMMANDS)})")
    args = {k: v for k, v in req.items() if k != "cmd"}
    for name, typ in COMMANDS[cmd].items():
        if not isinstance(args.get(name), typ):
            raise ControlError(f"{cmd}: needs {name!r} ({typ.__name__}), got {args.get(name)!r}")
    for name, typ in OPTIONAL.get(cmd, {}).items():
        if name in args and not isinstance(args[name], typ):
            raise ControlError(f"{cmd}: {name!r} must be a {typ.__name__}, got {args[name]!r}")
    extra = set(args) - set(COMMANDS[cmd]) - set(OPTIONAL.get(cmd, {}))
    if extra:
        raise ControlError(f"{cmd}: unknown argument(s) {', '.join(sorted(map(str, extra)))}")
    return cmd, args


class ControlServer:
    """REP bound to ``endpoint``; ``handler(cmd, **args) -> dict`` runs a checked request;
    ``curve``: the daemon's :class:`~armcapd.stream.security.CurveServer` or None."""

    def __init__(self, endpoint: str, handler, context=None, curve=None):
        self.context = context or zmq.Context.instance()
        sock = self.context.socket(zmq.REP)
        sock.setsockopt(zmq.LINGER, 0)
        self._curve = bind(sock, endpoint, "control", curve)
        self.sock = sock
        self.handler = handler

    @property
    def last_endpoint(self) -> str:
        return self.sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def poll(self):
        """Answer every request waiting now; never blocks."""
        sock = self.sock
        while sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            frames = sock.recv_multipart()
            sock.send(messages.packb(self._answer(frames)))

    def _answer(self, frames) -> dict:
        try:
            if len(frames) != 1:
                raise ControlError(f"expected one frame, got {len(frames)}")
            try:
                req = messages.unpackb(frames[0])
            except ValueError as e:
                raise ControlError(str(e)) from None
            cmd, args = check_request(req)
            return {"ok": True, **(self.handler(cmd, **args) or {})}
        except ArmcapError as e:
            return {"ok": False, "error": str(e)}
        except Exception as e:  # a bug in a handler must not stop acquisition
            log.exception("control request failed")
            return {"ok": False, "error": f"internal error: {type(e).__name__}: {e}"}

    def close(self):
        self.sock.close(linger=0)
        if self._curve is not None:
            self._curve.release()
            self._curve = None


def request(endpoint: str, cmd: str, timeout: float = 5.0, context=None, keys=None, **args) -> dict:
    """Send one request and return the reply map (``ok`` true); raises ControlError when the
    daemon answers with an error or does not answer within ``timeout`` seconds. ``keys``: for
    a CURVE daemon, a :class:`~armcapd.stream.security.ClientKeys` or a keys directory."""
    curve = client_keys(keys)
    ctx = context or zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    try:
        if curve is not None:
            curve.apply(sock)
        sock.connect(endpoint)
        sock.send(messages.packb({"cmd": cmd, **args}))
        if not sock.poll(int(timeout * 1000)):
            hint = ("do the keys match the daemon's?" if curve is not None else
                    "is `armcapd run` running? does it use CURVE keys?")
            raise ControlError(f"no reply from the daemon at {endpoint} within {timeout:g} s ({hint})")
        reply = messages.unpackb(sock.recv())
    finally:
        sock.close(linger=0)
    if not reply.get("ok"):
        raise ControlError(f"{cmd}: {reply.get('error', 'failed')}")
    return reply
