"""systemd's readiness and watchdog protocol (sd_notify) over ``$NOTIFY_SOCKET``.

A datagram of ``KEY=value`` lines to the socket systemd names (a path, or ``@name`` for the
abstract namespace); nothing happens when the daemon was not started by systemd.
``$WATCHDOG_USEC`` (for this process, ``$WATCHDOG_PID``) is the watchdog period, us.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("armcapd.sdnotify")


class Notifier:
    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.addr = "\0" + addr[1:] if addr.startswith("@") else addr
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) if addr else None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        mine = not pid or pid == str(os.getpid())
        #: the watchdog period, s (None: no watchdog)
        self.watchdog_s = int(usec) / 1e6 if usec and usec.isdigit() and mine else None

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, **fields):
        """Send ``KEY=value`` lines (``ready=1`` -> ``READY=1``); errors are logged, not raised."""
        if self.sock is None:
            return
        msg = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            self.sock.sendto(msg, self.addr)
        except OSError as e:
            log.warning("sd_notify to %s failed: %s", self.addr.replace("\0", "@"), e)

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None
