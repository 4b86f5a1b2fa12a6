"""The daemon's recording: the driver's raw blocks into a native dump, and the markers.

One recording at a time, started with ``run --record`` or ``record_start``, stopped by
``record_stop`` or at the end of the run. A marker is counted always, written when recording,
at the driver's seq of the last published sample.
"""

from __future__ import annotations

import logging

from armcapd.stream.control import ControlError

log = logging.getLogger("armcapd.daemon")


class Recording:
    """``factory(path) -> Recorder`` (:class:`armcapd.record.Recorder`) makes the recorder."""

    def __init__(self, factory):
        self.factory = factory
        self.recorder = None
        self.path: str | None = None
        self.markers = 0

    def start(self, path) -> str:
        if self.recorder is not None:
            raise ControlError(f"record_start: already recording to {self.path}")
        self.recorder = self.factory(path)
        self.path = str(path)
        log.info("recording to %s", path)
        return self.path

    def stop(self) -> str:
        if self.recorder is None:
            raise ControlError("record_stop: not recording")
        path, rec = self.path, self.recorder
        self.recorder = self.path = None
        rec.close()
        log.info("recording closed: %s", path)
        return path

    def marker(self, label: str, seq: int | None, driver_seq: int | None) -> bool:
        """A marker at published ``seq`` (None: before the first sample); whether it went into
        a recording (at ``driver_seq``)."""
        recorded = self.recorder is not None and seq is not None
        if recorded:
            self.recorder.marker(driver_seq, label)
        self.markers += 1
        log.info("marker %r at seq %s%s", label, seq, "" if recorded else " (not recording)")
        return recorded

    # -- the loop's calls --------------------------------------------------------------------
    def write(self, block, poses):
        """A per-block sink: the driver's ``block`` as it came (its own seq)."""
        if self.recorder is not None:
            self.recorder.write(block)

    def poll(self):
        """Between blocks: the recorder's timed flush and fsync."""
        if self.recorder is not None:
            self.recorder.poll()

    def close(self):
        if self.recorder is not None:
            self.stop()
