"""The control socket (ROUTER) and its client (REQ).

A request is a msgpack map ``{"cmd": NAME, ...arguments}``; the reply is a map with ``ok``
(true, and the command's results) or ``ok: false`` and ``error`` (a sentence). The commands and
their arguments are :data:`COMMANDS`, the one table the daemon (a handler per command) and
``armcapd ctl`` (a subcommand per command) are built from. A malformed request gets an error
reply; it never stops the daemon. The server is a ROUTER answering each request by its
sender's identity, never blocking: a peer that sends garbage, hangs up or never reads its
reply costs no other client its reply (a REP socket can be left waiting on such a peer).
Requests over MAX_REQUEST_BYTES are answered with an error unread; a message over
MAX_MESSAGE_BYTES drops its connection. With CURVE (a non-loopback endpoint, see
:mod:`armcapd.stream.security`) the client gives its keys (``request(..., keys=DIR)``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import zmq

from armcapd.errors import ArmcapError

from . import messages
from .publish import bind
from .security import client_keys

log = logging.getLogger("armcapd.control")

_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)   # plain ints: no enum arithmetic per poll

#: the largest request the daemon reads, bytes (a larger one is refused before unpacking)
MAX_REQUEST_BYTES = 64 * 1024
#: a connection sending a larger message is dropped by ZeroMQ before it is held, bytes
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: strings from a request are cut to this many characters in the log
LOG_CHARS = 200


def short(text) -> str:
    """``text`` for the log: cut to LOG_CHARS characters."""
    text = str(text)
    return text if len(text) <= LOG_CHARS else f"{text[:LOG_CHARS]}... ({len(text)} characters)"


@dataclass(frozen=True)
class Arg:
    """A request's argument: its key and type; ``required`` (else it may be left out);
    ``path``: a file name, which ``armcapd ctl`` sends absolute; ``help``: one line."""

    name: str
    type: type = str
    required: bool = True
    path: bool = False
    help: str = ""


@dataclass(frozen=True)
class Command:
    """A control command: ``name`` (the request's ``cmd``; ``armcapd ctl`` spells it with
    ``-`` for ``_``), a help line, its arguments."""

    name: str
    help: str
    args: tuple[Arg, ...] = ()

    @property
    def cli_name(self) -> str:
        return self.name.replace("_", "-")


#: the control commands, by request name
COMMANDS = {c.name: c for c in (
    Command("status", "the daemon's status"),
    Command("tare", "tare now (hold the arm still)"),
    Command("reset_position", "zero the position and velocity"),
    Command("load_calibration", "load CAL.json into the daemon", (Arg("path", path=True, help="the CAL.json (a regular file of at most 1 MB)"),)),
    Command("record_start", "start recording to FILE", (Arg("file", path=True, help="the new .armcap recording (its folder must exist; never overwritten)"),)),
    Command("record_stop", "stop recording"),
    Command("marker", "put a labelled marker into the recording", (Arg("label", help="the marker's text (cut to 200 characters in the log)"),)),
    Command("trial_start", "start a trial: the marker trial-start:LABEL (LABEL optional)",
            (Arg("label", required=False, help="the trial's name (optional)"),)),
    Command("trial_stop", "end the trial: the marker trial-stop"),
    Command("shutdown", "stop the daemon"),
)}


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
    spec = COMMANDS[cmd].args
    for a in spec:
        if (a.required or a.name in args) and not isinstance(args.get(a.name), a.type):
            raise ControlError(f"needs {a.name!r} ({a.type.__name__}), got {args.get(a.name)!r}")
    extra = set(args) - {a.name for a in spec}
    if extra:
        raise ControlError(f"unknown argument(s) {', '.join(sorted(map(str, extra)))}")
    return cmd, args


class ControlServer:
    """ROUTER bound to ``endpoint`` (for REQ clients); ``handler(cmd, **args) -> dict`` runs a checked request;
    ``curve``: the daemon's :class:`~armcapd.stream.security.CurveServer` or None."""

    def __init__(self, endpoint: str, handler, context=None, curve=None):
        self.context = context or zmq.Context.instance()
        sock = self.context.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        self._curve = bind(sock, endpoint, "control", curve)
        self.sock = sock
        self.handler = handler

    @property
    def last_endpoint(self) -> str:
        return self.sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def poll(self):
        """Answer every request waiting now; never blocks."""
        sock = self.sock
        while sock.getsockopt(_EVENTS) & _POLLIN:
            frames = sock.recv_multipart(zmq.NOBLOCK)
            try:                    # REQ's envelope: identity, empty delimiter, the request
                split = frames.index(b"", 1)
            except ValueError:
                continue            # not a REQ peer: nobody to answer
            reply = messages.packb(self._answer(frames[split + 1:]))
            try:
                sock.send_multipart([*frames[:split + 1], reply], zmq.NOBLOCK)
            except zmq.Again:
                pass                # a peer that does not read its replies loses them

    def _answer(self, frames) -> dict:
        try:
            if len(frames) != 1:
                raise ControlError(f"expected one frame, got {len(frames)}")
            if len(frames[0]) > MAX_REQUEST_BYTES:
                raise ControlError(f"request of {len(frames[0])} bytes, over the {MAX_REQUEST_BYTES} allowed")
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
