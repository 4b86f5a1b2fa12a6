"""A small client of the daemon's stream.

    from armcapd.client import subscribe
    with subscribe() as sub:                     # tcp://127.0.0.1:5555, topic pose
        for p in sub.poses(timeout=1.0):         # dicts (the pose map), or as_array=True
            print(p["seq"], p["elbow_deg"])
        print(sub.lost, "samples lost")

``lost`` counts the samples missing from ``seq`` (a slow reader's dropped messages, a
sequence gap); a ``seq`` that goes back means the daemon was restarted (``restarts``).

A daemon serving other machines uses CURVE: pass ``keys`` (a directory holding the server's
public key ``server.key`` and this client's keypair ``client.key_secret``, as
``armcapd keys generate`` writes them, or a :class:`~armcapd.stream.security.ClientKeys`).
With missing or wrong keys nothing is received (ZeroMQ drops the connection in the handshake).
"""

from __future__ import annotations

import time

import zmq

from armcapd.endpoints import DEFAULT_PUB
from armcapd.errors import ArmcapError

from . import messages
from .security import client_keys



class Subscriber:
    """A SUB socket on ``endpoint`` for ``topics`` (names or bytes); always takes ``meta`` too,
    subscribed last, so that every message of ``topics`` sent after ``meta`` arrived is delivered.

    ``rcvhwm``: messages queued on this side before ZeroMQ drops (and ``lost`` rises);
    ``keys``: CURVE keys for a daemon that uses them (a keys directory or ClientKeys).
    """

    def __init__(self, endpoint: str | None = None, topics=("pose",), rcvhwm: int = 100000,
                 context=None, keys=None):
        wanted = {t.encode() if isinstance(t, str) else bytes(t) for t in topics} - {messages.META}
        unknown = wanted - set(messages.TOPICS)
        if unknown:
            raise ArmcapError(f"unknown topic(s) {', '.join(sorted(t.decode() for t in unknown))} "
                              f"(known: {', '.join(t.decode() for t in messages.TOPICS)})")
        curve = client_keys(keys)
        self.context = context or zmq.Context.instance()
        self.endpoint = endpoint or DEFAULT_PUB
        sock = self.context.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, rcvhwm)
        if curve is not None:
            curve.apply(sock)
        sock.connect(self.endpoint)
        # after connect, subscriptions go out in this order (before it, in the trie's): meta
        # last, so the publisher has the others when it answers meta
        for t in sorted(wanted) + [messages.META]:
            sock.setsockopt(zmq.SUBSCRIBE, t)
        self.sock = sock
        self.meta: dict | None = None
        self.last_seq: int | None = None
        self.received = 0
        self.lost = 0
        self.restarts = 0

    def recv(self, timeout: float | None = None) -> tuple[str, dict] | None:
        """The next message as (topic, map), or None if none came within ``timeout`` s."""
        if timeout is not None and not self.sock.poll(int(timeout * 1000)):
            return None
        topic, body = self.sock.recv_multipart()
        m = messages.unpackb(body)
        if topic == messages.META:
            self.meta = m
        elif topic == messages.POSE:
            self._count(m["seq"])
        return topic.decode(), m

    def _count(self, seq: int):
        last = self.last_seq
        if last is not None:
            if seq > last + 1:
                self.lost += seq - last - 1
            elif seq <= last:
                self.restarts += 1
        self.last_seq = seq
        self.received += 1

    def messages(self, topic: str | None = None, timeout: float | None = None):
        """(topic, map) pairs (only ``topic``'s, if given) until ``timeout`` s pass without one."""
        while (got := self.recv(timeout)) is not None:
            if topic is None or got[0] == topic:
                yield got

    def poses(self, timeout: float | None = None, as_array: bool = False):
        """Pose maps, or float64 rows in the pose.py layout (``as_array``), until ``timeout``
        s pass without one."""
        if as_array:
            from . import arrays   # numpy: loaded by the programs that want arrays only
            for _, m in self.messages("pose", timeout):
                yield arrays.pose_row(m)
        else:
            yield from (m for _, m in self.messages("pose", timeout))

    def wait_meta(self, timeout: float = 1.0) -> dict | None:
        """The stream's ``meta`` (sent to every new subscriber at once), or None."""
        deadline = time.monotonic() + timeout
        while self.meta is None and (left := deadline - time.monotonic()) > 0:
            self.recv(left)
        return self.meta

    def close(self):
        self.sock.close(linger=0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def subscribe(endpoint: str | None = None, topics=("pose",), **kw) -> Subscriber:
    """A :class:`Subscriber` on the daemon's stream (default ``tcp://127.0.0.1:5555``);
    ``keys=DIR`` for a daemon that uses CURVE."""
    return Subscriber(endpoint, topics, **kw)
