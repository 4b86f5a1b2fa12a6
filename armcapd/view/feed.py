"""The view's side of the stream: a thread subscribed to the daemon's ``pose`` and ``status``.

It keeps the newest pose, the newest status and meta, and what the page needs to say at a
glance: whether the daemon answers (a message within :data:`GONE_S`), the flag bits seen
over the last :data:`FLAGS_WINDOW_S` (so that a saturation between two frames of the page is
not missed), restarts of the daemon. ZeroMQ reconnects by itself when a daemon comes back on the
endpoint; the daemon then sends its meta again.
"""

from __future__ import annotations

import threading
import time

from armcapd.stream.client import Subscriber

GONE_S = 2.5          # no message for this long: the daemon is taken as gone (status: every 1 s)
FLAGS_WINDOW_S = 1.0  # flag bits seen within this window are reported
POSE_KEYS = ("seq", "t", "elbow_deg", "upper", "fore", "shoulder", "elbow", "wrist", "flags")


class Feed(threading.Thread):
    """Subscribes to ``endpoint`` (``keys``: CURVE keys for a daemon that uses them) until
    :meth:`stop`; :meth:`snapshot` is the state the page draws."""

    def __init__(self, endpoint: str, keys=None, context=None):
        super().__init__(name="armcapd-view-feed", daemon=True)
        self.endpoint = endpoint
        self._sub = Subscriber(endpoint, topics=("pose", "status"), rcvhwm=20000, context=context,
                               keys=keys)
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._pose: dict | None = None
        self._status: dict | None = None
        self._links: dict | None = None
        self._last_msg = None        # time.monotonic() of the last message
        self._flags_seen: dict[int, float] = {}   # flags value -> when last seen
        self.poses = 0               # pose messages received
        self.restarts = 0            # the daemon started again (seq went back)

    def run(self):
        sub = self._sub
        try:
            while not self._halt.is_set():
                got = sub.recv(0.1)
                if got is None:
                    continue
                topic, m = got
                now = time.monotonic()
                with self._lock:
                    self._last_msg = now
                    if topic == "pose":
                        self.poses += 1
                        self._pose = m
                        self._flags_seen[m["flags"]] = now
                    elif topic == "status":
                        self._status = m
                    elif topic == "meta":
                        self._links = {s: v["length_m"] for s, v in m["setup"]["links"].items()}
                    self.restarts = sub.restarts
        finally:
            sub.close()

    def stop(self):
        self._halt.set()

    def snapshot(self) -> dict:
        """The page's state: ``connected``, ``endpoint``, ``pose`` (the newest: seq, t,
        elbow_deg, link vectors, positions (m), flags), ``recent_flags`` (bits seen lately),
        ``status`` (the daemon's newest), ``links`` (link lengths, m), ``restarts``."""
        now = time.monotonic()
        with self._lock:
            connected = self._last_msg is not None and now - self._last_msg < GONE_S
            recent = 0
            for value, seen in list(self._flags_seen.items()):
                if now - seen < FLAGS_WINDOW_S:
                    recent |= value
                else:
                    del self._flags_seen[value]
            pose = self._pose
            return {
                "connected": connected, "endpoint": self.endpoint,
                "silent_s": None if self._last_msg is None else now - self._last_msg,
                "pose": None if pose is None else {k: pose[k] for k in POSE_KEYS},
                "recent_flags": recent, "status": self._status, "links": self._links,
                "restarts": self.restarts, "poses": self.poses,
            }
