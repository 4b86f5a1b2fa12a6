"""The publisher: an XPUB socket with a last-value cache of ``meta``.

Messages are ``[topic, msgpack map]``. Every subscription message that covers ``meta`` (a
subscription to ``meta`` or to everything) is answered at once with the cached ``meta``, so a
late subscriber has it before its first pose, with no sleeps. The socket takes only the
subscriptions the publisher grants (XPUB_MANUAL): a topic of :data:`messages.TOPICS` or a
prefix of one (the empty one too); any other matches nothing we send and is refused, counted
(:attr:`Publisher.refused`); the matching of messages to subscribers works on those few
prefixes only however many a subscriber sends. libzmq itself keeps a record of every
subscription a peer sends until that peer goes (~1 kB each for random ones, taken in the
socket's thread: 100,000 of them held 95 MB and stalled the loop for seconds), and takes them in
whenever the loop touches the socket, all of them in one call from a peer that sends faster
than that. So a connection is dropped (shut down and its unread bytes discarded;
:attr:`Publisher.dropped` counts them) past REFUSED_PER_PEER refused subscriptions, found by the
message's source fd, or by a watcher thread (:meth:`Publisher._watch`, the GIL free while libzmq
works) when it has over QUEUED_MAX bytes unread; the inbound queue per peer is short (SUB_HWM).
Measured (100,000 random ones from one peer that reconnects and sends them again): the daemon
grew 1-5 MB and answered control within 35 ms. A :meth:`Publisher.poll` spends at most
POLL_BUDGET_S on subscription messages, so a flood is spread between blocks. The prefixes
granted are tracked (XPUB passes their unsubscriptions once nobody holds them, a disconnect
included), so a topic nobody wants need not be packed (:meth:`Publisher.wanted`). Send queues
are bounded (SNDHWM): a subscriber that stops reading loses messages (it sees the gap in
``seq``); publishing never blocks. Connected subscribers are counted from the socket's monitor
events (read by the watcher). A non-loopback endpoint needs CURVE (``curve``,
:mod:`armcapd.stream.security`).
"""

from __future__ import annotations

import logging
import os
import socket
import termios
import threading
import time
from array import array
from fcntl import ioctl

import zmq
from zmq import zmq_poll
from zmq.utils.monitor import parse_monitor_message

from armcapd.errors import ArmcapError

from . import messages
from .security import secure

log = logging.getLogger("armcapd.stream")

#: the subscriptions granted: every prefix of every topic (b"" is everything)
GRANTED = frozenset(t[:k] for t in messages.TOPICS for k in range(len(t) + 1))
#: time one poll may spend on subscription messages, s: a flood is read as fast as libzmq takes
#: it in (10-20 us a message in the socket's thread, most of it libzmq's record of it), so its
#: sender is dropped within a poll or two of its arrival
POLL_BUDGET_S = 0.003
#: subscription messages queued per peer before libzmq stops reading its connection (libzmq
#: takes in what a peer sends as fast as the loop touches the socket: a short queue keeps a
#: flood's intake between two polls short)
SUB_HWM = 10
#: bytes waiting unread on one connection that mark a peer sending faster than libzmq takes
#: subscriptions in (a subscriber sends some tens of bytes), looked at every WATCH_S (a look
#: costs ~0.2 ms of CPU, mostly the thread's wake-up: 0.35 % of a core)
QUEUED_MAX = 1 << 13
WATCH_S = 0.05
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
        self._ready = [(sock, zmq.POLLIN)]
        #: what getsockname() of a connection accepted on the endpoint gives: its ipc path or
        #: its tcp port
        where = self.last_endpoint.split("://", 1)[1]
        if self.last_endpoint.startswith("ipc://"):
            self._local = b"\0" + where[1:].encode() if where.startswith("@") else where
        else:
            self._local = int(where.rsplit(":", 1)[1]) if ":" in where else None
        self.subscribers = 0
        self.meta_served = 0     # subscriptions answered with the cached meta
        self.refused = 0         # subscriptions refused (not a topic's prefix)
        self.dropped = 0         # connections shut down for flooding (refused ones, or too fast)
        #: fd of each connection accepted now (the monitor's events) -> its refused subscriptions
        self._conns: dict[int, int] = {}
        self._shut: set[int] = set()   # fds dropped whose disconnection the monitor has not told
        #: granted prefix -> subscriptions minus unsubscriptions seen (in manual mode XPUB
        #: passes each peer's own, and a disconnect's once nobody holds the prefix any more)
        self._prefixes: dict[bytes, int] = {}
        self._wanted: dict[bytes, bool] = {}
        self._meta: bytes | None = None
        self._drop_lock = threading.Lock()
        self._stop = threading.Event()
        self._watcher = threading.Thread(target=self._watch, name="armcapd-xpub-watch", daemon=True)
        self._watcher.start()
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
        """Serve the subscription messages waiting, for POLL_BUDGET_S at most; never blocks."""
        sock, ready = self.sock, self._ready
        clock, read = time.perf_counter, 0
        deadline = clock() + POLL_BUDGET_S
        while zmq_poll(ready, 0):   # (not recv: an empty one's zmq.Again costs ~10 us)
            read += 1
            if not read & 63 and clock() > deadline:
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

    def _events(self):
        """The monitor's events waiting (the watcher thread's): connections accepted and gone."""
        monitor = self._monitor
        while monitor.getsockopt(_EVENTS) & _POLLIN:
            ev = parse_monitor_message(monitor.recv_multipart())
            fd = int(ev["value"])     # (pyzmq gives an Event: its hash is not the int's)
            with self._drop_lock:
                if ev["event"] == zmq.EVENT_ACCEPTED:
                    self.subscribers += 1
                    self._conns.setdefault(fd, 0)   # (the loop may have seen it first)
                elif ev["event"] in (zmq.EVENT_DISCONNECTED, zmq.EVENT_CLOSED):
                    self.subscribers = max(0, self.subscribers
                                           - (ev["event"] == zmq.EVENT_DISCONNECTED))
                    if fd in self._shut:   # (what the fd holds now is a later connection)
                        self._shut.discard(fd)
                    else:
                        self._conns.pop(fd, None)

    def _strike(self, frame):
        """Count a refused subscription against its connection; drop it past REFUSED_PER_PEER.
        Only a connection of this socket's counts: a message of a connection gone carries an
        fd that may be another socket's now."""
        fd = frame.get(zmq.SRCFD)
        if fd < 0:
            return               # inproc: no fd
        with self._drop_lock:
            n = self._conns.get(fd)
            if n is None:        # gone, or accepted since the watcher last looked
                if not self._ours(fd):
                    return
                n = self._conns[fd] = 0
            if n < REFUSED_PER_PEER:
                self._conns[fd] = n + 1
                return
        self._drop(fd, f"sent over {REFUSED_PER_PEER} subscriptions to no topic")

    def _ours(self, fd: int) -> bool:
        """Whether ``fd`` is now a connection accepted on this socket's endpoint."""
        try:
            with socket.socket(fileno=os.dup(fd)) as s:
                if s.family == socket.AF_UNIX:
                    return s.getsockname() == self._local
                return (s.family in (socket.AF_INET, socket.AF_INET6)
                        and s.getsockname()[1] == self._local)
        except OSError:
            return False

    def _drop(self, fd: int, why: str):
        """Shut the connection ``fd`` down and discard what its peer had sent that libzmq had
        not read yet (libzmq reads on to the end of a closed connection's data; its engine errors
        out on a stream cut short and drops the peer with everything it held for it)."""
        with self._drop_lock:
            if self._conns.pop(fd, None) is None:
                return           # gone meanwhile, or dropped already
            try:
                with socket.socket(fileno=os.dup(fd)) as s:
                    s.shutdown(socket.SHUT_RDWR)
                    s.setblocking(False)
                    while s.recv(1 << 16):
                        pass
            except BlockingIOError:
                pass             # all read
            except OSError:
                return           # already gone
            self._shut.add(fd)
            self.dropped += 1
        log.warning("a subscriber %s: disconnected (%d so far)", why, self.dropped)

    def _watch(self):
        """The watcher thread: the monitor's events as they come (the connections accepted now,
        whatever the loop is doing), and every WATCH_S a look at each connection's bytes
        waiting. A peer with over QUEUED_MAX waiting sends faster than libzmq takes its
        subscriptions in, and libzmq then takes them all in one call of the loop's (its record of
        each; the loop held up, the GIL free): dropped from here, where the loop cannot."""
        nbytes = array("i", [0])
        ready, wait_ms = [(self._monitor, zmq.POLLIN)], int(WATCH_S * 1000)
        look = time.monotonic()
        while not self._stop.is_set():
            try:
                if zmq_poll(ready, wait_ms):
                    self._events()
            except zmq.ZMQError:
                return           # the context was destroyed under it (a caller that never closed)
            if time.monotonic() < look:
                continue
            look = time.monotonic() + WATCH_S
            for fd in tuple(self._conns):
                try:
                    ioctl(fd, termios.FIONREAD, nbytes)
                except OSError:
                    continue     # gone
                if nbytes[0] > QUEUED_MAX:
                    self._drop(fd, f"kept over {QUEUED_MAX} bytes unread")

    def close(self, linger_ms: int = 0):
        """Close; messages still queued are sent for up to ``linger_ms`` (while the context lives)."""
        self._stop.set()
        self._watcher.join()
        self.sock.disable_monitor()
        self._monitor.close(linger=0)
        self.sock.close(linger=linger_ms)
        if self._curve is not None:
            self._curve.release()
            self._curve = None
