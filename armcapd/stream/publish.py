"""The publisher: an XPUB socket with a last-value cache of ``meta``.

Messages are ``[topic, msgpack map]``. Every subscription message that covers ``meta`` (a
subscription to ``meta`` or to everything) is answered at once with the cached ``meta``, so a
late subscriber has it before its first pose, with no sleeps. The socket takes only the
subscriptions the publisher grants (XPUB_MANUAL): a topic of :data:`messages.TOPICS` or a
prefix of one (the empty one too); any other matches nothing we send and is refused, counted
(:attr:`Publisher.refused`); the matching of messages to subscribers works on those few
prefixes only however many a subscriber sends. libzmq itself keeps a record of every
subscription a peer sends until that peer goes (~1 kB each for random ones, taken in the
socket's thread: 100,000 of them held 95 MB and stalled the loop for seconds), so a peer past
REFUSED_PER_PEER refused subscriptions is disconnected (its connection shut down, found by the
message's source fd; :attr:`Publisher.dropped` counts them) and the inbound queue per peer is
short (SUB_HWM): what one connection can make the daemon hold is bounded. At most POLL_MAX
subscription messages are read per :meth:`Publisher.poll`, so a flood is spread between blocks. The prefixes granted are
tracked (XPUB passes their unsubscriptions once nobody holds them, a disconnect included), so
a topic nobody wants need not be packed (:meth:`Publisher.wanted`). Send queues are bounded (SNDHWM):
a subscriber that stops reading loses messages (it sees the gap in ``seq``); publishing never
blocks. Connected subscribers are counted from the socket's monitor events. A non-loopback
endpoint needs CURVE (``curve``, :mod:`armcapd.stream.security`).
"""

from __future__ import annotations

import logging
import os
import socket

import zmq
from zmq.utils.monitor import parse_monitor_message

from armcapd.errors import ArmcapError

from . import messages
from .security import secure

log = logging.getLogger("armcapd.stream")

#: the subscriptions granted: every prefix of every topic (b"" is everything)
GRANTED = frozenset(t[:k] for t in messages.TOPICS for k in range(len(t) + 1))
#: subscription messages read per poll at most
POLL_MAX = 200
#: subscription messages queued per peer before libzmq stops reading its connection
SUB_HWM = 100
#: refused subscriptions one connection may send; past them it is disconnected (a client
#: subscribes to a few topics: this many that name none is a flood)
REFUSED_PER_PEER = 100
#: the per-block calls' flags as plain ints (pyzmq's enums cost a Python call at each ``|``/``&``)
_NOBLOCK, _MORE = int(zmq.NOBLOCK), int(zmq.NOBLOCK | zmq.SNDMORE)
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)


class StreamError(ArmcapError):
    """A socket could not be bound (address in use, bad endpoint); names the endpoint."""


def bind(sock, endpoint: str, what: str, curve=None):
    """Bind ``sock`` (with CURVE if ``curve`` covers ``endpoint``; refused for a non-local one
    without); returns the CurveServer the socket uses (release it on close) or None. On failure
    the socket is closed."""
    try:
        used = secure(sock, endpoint, curve, what)
    except ArmcapError:
        sock.close(linger=0)
        raise
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as e:
        sock.close(linger=0)
        if used is not None:
            used.release()
        raise StreamError(f"cannot bind the {what} socket to {endpoint}: {e}") from None
    if used is not None:
        log.info("%s socket %s: CURVE, %s", what, endpoint,
                 f"clients with a key in {used.clients_dir}" if used.clients_dir
                 else "any client that has the server's public key")
    return used


class Publisher:
    """XPUB bound to ``endpoint`` (tcp or ipc); ``hwm``: messages queued per subscriber;
    ``curve``: the daemon's :class:`~armcapd.stream.security.CurveServer` or None."""

    def __init__(self, endpoint: str, hwm: int = 10000, meta: dict | None = None, context=None,
                 curve=None):
        self.context = context or zmq.Context.instance()
        self.endpoint = endpoint
        sock = self.context.socket(zmq.XPUB)
        sock.setsockopt(zmq.SNDHWM, hwm)
        sock.setsockopt(zmq.RCVHWM, SUB_HWM)
        sock.setsockopt(zmq.XPUB_VERBOSE, 1)   # every subscription message, repeats too
        sock.setsockopt(zmq.XPUB_MANUAL, 1)    # a subscription holds only once granted
        sock.setsockopt(zmq.LINGER, 0)
        self._monitor = sock.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED
                                                | zmq.EVENT_CLOSED)
        try:
            self._curve = bind(sock, endpoint, "stream", curve)
        except ArmcapError:
            self._monitor.close(linger=0)
            raise
        self.sock = sock
        self.subscribers = 0
        self.meta_served = 0     # subscriptions answered with the cached meta
        self.refused = 0         # subscriptions refused (not a topic's prefix)
        self.dropped = 0         # connections shut down for sending too many of those
        self._strikes: dict[int, int] = {}   # connection fd -> its refused subscriptions
        #: granted prefix -> subscriptions minus unsubscriptions seen (in manual mode XPUB
        #: passes each peer's own, and a disconnect's once nobody holds the prefix any more)
        self._prefixes: dict[bytes, int] = {}
        self._wanted: dict[bytes, bool] = {}
        self._meta: bytes | None = None
        if meta is not None:
            self.set_meta(meta)

    @property
    def last_endpoint(self) -> str:
        """The bound address (with the port chosen when bound to ``tcp://host:*``)."""
        return self.sock.getsockopt_string(zmq.LAST_ENDPOINT)

    def set_meta(self, meta: dict):
        """Replace the cached ``meta`` and send it to everyone subscribed now."""
        self._meta = messages.packb(meta)
        self.send(messages.META, self._meta)

    def send(self, topic: bytes, body: bytes):
        """One message; never blocks (XPUB drops it for a subscriber whose queue is full)."""
        self.sock.send_multipart((topic, body), zmq.NOBLOCK)

    def send_many(self, topic: bytes, bodies):
        """Messages of one topic, in order."""
        send, more, last = self.sock.send, _MORE, _NOBLOCK
        for body in bodies:
            send(topic, more)
            send(body, last)

    @property
    def held(self) -> int:
        """Distinct subscription prefixes held now (at most ``len(GRANTED)``)."""
        return len(self._prefixes)

    def wanted(self, topic: bytes) -> bool:
        """Whether some subscriber's subscription covers ``topic``."""
        w = self._wanted.get(topic)
        if w is None:
            w = self._wanted[topic] = any(topic.startswith(p) for p in self._prefixes)
        return w

    def poll(self):
        """Serve subscription messages and monitor events that are waiting; never blocks."""
        sock, events, pollin = self.sock, _EVENTS, _POLLIN
        for _ in range(POLL_MAX):   # (the events first: an empty receive's zmq.Again costs ~10 us)
            if not sock.getsockopt(events) & pollin:
                break
            frame = sock.recv(zmq.NOBLOCK, copy=False)
            msg = frame.bytes
            kind, prefix = msg[:1], msg[1:]
            if kind not in (b"\x00", b"\x01"):
                continue         # not a subscription message: XPUB passes it on, nothing to do
            if prefix not in GRANTED:
                if kind == b"\x01":                # (a refused one's unsubscription: not again)
                    self.refused += 1
                    self._strike(frame)
                continue
            if kind == b"\x01":
                sock.setsockopt(zmq.SUBSCRIBE, prefix)    # for the peer it came from
                self._prefixes[prefix] = self._prefixes.get(prefix, 0) + 1
                self._wanted.clear()
                if messages.META.startswith(prefix) and self._meta is not None:
                    self.send(messages.META, self._meta)
                    self.meta_served += 1
            else:
                sock.setsockopt(zmq.UNSUBSCRIBE, prefix)
                n = self._prefixes.pop(prefix, 0) - 1
                if n > 0:
                    self._prefixes[prefix] = n
                self._wanted.clear()
        while self._monitor.getsockopt(events) & pollin:
            ev = parse_monitor_message(self._monitor.recv_multipart())
            if ev["event"] == zmq.EVENT_ACCEPTED:
                self.subscribers += 1
                self._strikes.pop(ev["value"], None)      # a new connection on a reused fd
            elif ev["event"] in (zmq.EVENT_DISCONNECTED, zmq.EVENT_CLOSED):
                self.subscribers = max(0, self.subscribers - (ev["event"] == zmq.EVENT_DISCONNECTED))
                self._strikes.pop(ev["value"], None)

    def _strike(self, frame):
        """Count a refused subscription against its connection; shut the connection down past
        REFUSED_PER_PEER (libzmq then drops the peer and everything it held for it)."""
        fd = frame.get(zmq.SRCFD)
        if fd < 0:
            return
        n = self._strikes.get(fd, 0) + 1
        if n <= REFUSED_PER_PEER:
            self._strikes[fd] = n
            return
        self._strikes.pop(fd, None)
        try:
            with socket.socket(fileno=os.dup(fd)) as s:
                s.shutdown(socket.SHUT_RDWR)
        except OSError:
            return               # already gone
        self.dropped += 1
        log.warning("a subscriber sent over %d subscriptions to no topic: disconnected (%d so far)",
                    REFUSED_PER_PEER, self.dropped)

    def close(self, linger_ms: int = 0):
        """Close; messages still queued are sent for up to ``linger_ms`` (while the context lives)."""
        self.sock.disable_monitor()
        self._monitor.close(linger=0)
        self.sock.close(linger=linger_ms)
        if self._curve is not None:
            self._curve.release()
            self._curve = None
