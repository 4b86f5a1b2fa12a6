"""The daemon's figures, its ``status`` message and the systemd watchdog.

:class:`Monitor` counts per block (saturated samples, publish lag, the tare's transitions, which
it logs) and, once a period, turns the counters into rates; the ``status`` map is assembled by
the daemon from the rooms' figures. The watchdog is fed
only while samples flow.
"""

from __future__ import annotations

import logging
import time
from collections import deque

from armcapd import flags

log = logging.getLogger("armcapd.daemon")

STATUS_S = 1.0      # status period, s
LOG_S = 10.0        # a status log line this often, s
RATE_S = 10.0       # the sample rate is measured over about this long, s


class Monitor:
    """Figures of one run of ``driver`` (its ``stats``), reported through ``notifier``
    (:class:`armcapd.sdnotify.Notifier`)."""

    def __init__(self, driver, notifier):
        self.driver = driver
        self.notifier = notifier
        self.started = time.monotonic()
        self.last_flags = flags.NO_TARE
        self.saturations = 0
        self.rate = 0.0          # samples/s: see :meth:`period`
        self.cpu = 0.0           # % of one core over the last period
        self.lag_ms = {"mean": 0.0, "max": 0.0}   # block arrival -> its poses sent, last period
        self._lag_sum = self._lag_n = self._lag_max = 0   # ns
        self._cpu0 = time.process_time()
        self._status_at = self._log_at = self.started
        self._first = True
        self._arrived = None     # (time.monotonic_ns, driver samples) at the last block's poses
        self._marks = deque()    # such pairs, one a period, over the last RATE_S

    # -- per block ---------------------------------------------------------------------------
    def sent(self, t_mono_ns: int):
        """A block that arrived at ``t_mono_ns`` (host CLOCK_MONOTONIC, ns) has its poses out."""
        now = time.monotonic_ns()
        self._arrived = (now, self.driver.stats.samples)
        if not self._marks:
            self._marks.append(self._arrived)
        lag = now - t_mono_ns
        self._lag_sum += lag
        self._lag_n += 1
        if lag > self._lag_max:
            self._lag_max = lag

    def block(self, poses):
        """Count a stepped block (:class:`armcapd.pipeline.Poses`); log the tare's transitions."""
        self.saturations += poses.saturated
        fl = poses.flags
        if (fl ^ self.last_flags) & (flags.NO_TARE | flags.IN_TARE) or self._first:
            log.info("seq %d: %s", poses.seq0 + len(poses) - 1,
                     "no tare yet (waiting for a still)" if fl & flags.NO_TARE
                     else "tare under way" if fl & flags.IN_TARE else "tared")
        self.last_flags = fl
        self._first = False

    # -- per period --------------------------------------------------------------------------
    def due(self, now: float) -> bool:
        return now >= self._status_at + STATUS_S

    def period(self, now: float):
        """Close the period ending ``now`` (time.monotonic): rate, CPU, lag.

        The rate is samples over time between blocks' arrivals (the first block's at the
        earliest, so start-up and warm-up are not in it), over the last RATE_S: counting a
        period's samples against its wall time was off by the blocks straddling its ends
        (900 to 1100 Hz for a steady 1000). 0 when no block came in the period."""
        dt = now - self._status_at
        cpu = time.process_time()
        marks = self._marks
        if self._arrived is not None and self._arrived != marks[-1]:
            marks.append(self._arrived)
            while len(marks) > 2 and marks[-1][0] - marks[1][0] >= RATE_S * 1e9:
                marks.popleft()
            (t0, s0), (t1, s1) = marks[0], marks[-1]
            self.rate = (s1 - s0) / ((t1 - t0) / 1e9)
        else:
            self.rate = 0.0
        self.cpu = 100.0 * (cpu - self._cpu0) / dt
        self._status_at, self._cpu0 = now, cpu
        if self._lag_n:
            self.lag_ms = {"mean": self._lag_sum / self._lag_n / 1e6, "max": self._lag_max / 1e6}
        self._lag_sum = self._lag_n = self._lag_max = 0

    def report(self, now: float, st: dict):
        """After a status ``st`` went out: the watchdog, systemd's status line, and every
        ``LOG_S`` a log line."""
        if self.rate > 0:
            self.notifier.notify(watchdog=1, status=f"{self.rate:.0f} Hz, {st['subscribers']} "
                                 f"subscribers, tare {st['tare']}")
        else:
            self.notifier.notify(status=f"no samples from the {self.driver.name} driver")
        if now >= self._log_at + LOG_S:
            self._log_at = now
            log.info("%d samples, %.1f Hz, %d gaps (%d lost), %d checksum errors, %d saturated, "
                     "%d subscribers, CPU %.1f %%, tare %s%s", st["samples"], st["rate_hz"],
                     st["gaps"], st["lost"], st["checksum_errors"], st["saturations"],
                     st["subscribers"], st["cpu_percent"], st["tare"],
                     f", recording {st['recording']}" if st["recording"] else "")
