"""What the serial and USB drivers share: a byte link carrying wire-protocol frames.

A subclass opens and reads its link (``_connect``, ``_disconnect``, ``_read``); this class turns
the bytes into :class:`Block` s, extends the 32-bit wire sequence counter to an unbounded one,
and survives the link going away: the state becomes 'disconnected', the link is reopened with
exponential backoff, and a successful reopen calls :meth:`Driver.mark_reconnected` (the tare is
then invalid). No exception escapes :meth:`recv` once the driver is open.
"""

from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np

from armcapd import wire
from armcapd.drivers.base import Block, Driver, DriverError, DriverState, now_ns
from armcapd.drivers.options import Option

log = logging.getLogger("armcapd.drivers")

#: frames are extended this way: forward steps up to half the wire counter's range are gaps;
#: anything else is a counter reset and is re-anchored on the host clock.
_HALF = wire.SEQ_MODULUS // 2


class LinkLost(Exception):
    """The link went away (unplugged, hung up); ``_read`` raises it, the driver reconnects."""


class FramedDriver(Driver):
    """Base of drivers whose device speaks docs/wire-protocol.md over a byte link.

    Its options, which a subclass adds to its own ``OPTIONS``: ``backoff_s`` (first reconnect
    delay, s), ``backoff_max_s`` (the delay doubles up to this, s).
    """

    OPTIONS = {
        "backoff_s": Option(float, 0.05, "s", "first delay before reopening a lost link", above=0),
        "backoff_max_s": Option(float, 2.0, "s", "the reopen delay doubles up to this", above=0),
    }

    def __init__(self, config, **options):
        super().__init__(config, **options)
        self.deframer = wire.Deframer(self.n_channels)
        self._queue: deque = deque()        # (seq, t_mono_ns, counts) of frames not yet returned
        self._last_wire_end: int | None = None
        self._last_seq_end: int | None = None
        self._last_t_ns = 0
        self._relinked = False               # the link was reopened since the last frame
        self._connected = False
        self._retry_at = 0.0
        self._backoff = self.options["backoff_s"]

    # -- what a link implements -----------------------------------------------------------
    def _connect(self):
        """Open the link; raise DriverError (or OSError) when the device is not there."""
        raise NotImplementedError

    def _disconnect(self):
        """Release the link; must not raise."""
        raise NotImplementedError

    def _read(self, timeout: float) -> bytes:
        """Bytes that arrived within ``timeout`` s (possibly none); raise LinkLost when gone."""
        raise NotImplementedError

    # -- lifecycle --------------------------------------------------------------------------
    def _open(self):
        self._connect()
        self._connected = True

    def _close(self):
        if self._connected:
            self._disconnect()
        self._connected = False

    # -- data -------------------------------------------------------------------------------
    def _recv_internal(self, timeout):
        deadline = None if timeout is None else time.monotonic() + timeout
        first = True                        # even recv(0) reads what is already there
        while True:
            if self._queue:
                return self._take_block()
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if left == 0.0 and not first:
                return None
            first = False
            if not self._connected:
                self._try_reconnect(left)
                continue
            try:
                data = self._read(0.05 if left is None else min(left, 0.05))
            except LinkLost as e:
                self._lose_link(e)
                continue
            if data:
                self._ingest(data, now_ns())

    def _ingest(self, data: bytes, t_ns: int):
        frames = self.deframer.feed(data)
        for f in frames:
            seq = self._extend(f.seq, t_ns, len(f.counts))
            self._queue.append((seq, t_ns, f.counts))
        d = self.deframer
        self.stats.checksum_errors = d.checksum_errors
        self.stats.extra.update(malformed=d.malformed, overlong=d.overlong,
                                garbage_bytes=d.garbage_bytes, bytes=d.bytes)

    def _extend(self, wire_seq: int, t_ns: int, n: int) -> int:
        """The unbounded sequence number of a frame whose wire counter reads ``wire_seq``."""
        if self._last_seq_end is None:
            seq = wire_seq
        else:
            step = (wire_seq - self._last_wire_end) % wire.SEQ_MODULUS
            elapsed = (t_ns - self._last_t_ns) * 1e-9 * self.rate_hz
            if self._relinked:
                # first frame after a reconnect: trust the device's counter if it agrees with
                # the host's clock (the device kept sampling), else re-anchor on the clock.
                plausible = abs(step - elapsed) <= self.rate_hz + 0.1 * elapsed
            else:
                plausible = step < _HALF
            if plausible:
                seq = self._last_seq_end + step
            else:
                seq = self._last_seq_end + max(0, round(elapsed) - n)
                self.stats.extra["seq_resets"] = self.stats.extra.get("seq_resets", 0) + 1
                log.warning("%s: sequence counter jumped to %d: re-anchored on the host clock",
                            self.name, wire_seq)
        self._last_wire_end = (wire_seq + n) % wire.SEQ_MODULUS
        self._relinked = False
        self._last_seq_end = seq + n
        self._last_t_ns = t_ns
        return seq

    def _take_block(self) -> Block:
        """The longest run of consecutive frames that arrived together."""
        seq0, t_ns, counts = self._queue.popleft()
        parts = [counts]
        end = seq0 + len(counts)
        while self._queue and self._queue[0][0] == end and self._queue[0][1] == t_ns:
            _, _, c = self._queue.popleft()
            parts.append(c)
            end += len(c)
        return Block(seq0, t_ns, parts[0] if len(parts) == 1 else np.concatenate(parts))

    # -- faults -----------------------------------------------------------------------------
    def _lose_link(self, why):
        log.warning("%s: link lost (%s); reconnecting", self.name, why)
        self._disconnect()
        self._connected = False
        self.stats.state = DriverState.DISCONNECTED
        self.stats.extra["last_error"] = str(why)
        self.deframer.resync()
        self._relinked = True
        self._backoff = self.options["backoff_s"]
        self._retry_at = time.monotonic() + self._backoff

    def _try_reconnect(self, left: float | None):
        wait = self._retry_at - time.monotonic()
        if wait > 0:
            time.sleep(wait if left is None else max(0.0, min(wait, left)))
            if time.monotonic() < self._retry_at:
                return
        try:
            self._connect()
        except (DriverError, OSError, ValueError) as e:
            self._backoff = min(2 * self._backoff, self.options["backoff_max_s"])
            self._retry_at = time.monotonic() + self._backoff
            self.stats.extra["last_error"] = str(e)
            return
        self._connected = True
        self.mark_reconnected()
        log.warning("%s: reconnected (reconnect %d): a re-tare is required",
                    self.name, self.stats.reconnects)
