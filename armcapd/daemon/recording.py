"""The daemon's recording: the driver's raw blocks into a native dump, and the markers.

One recording at a time, started with ``run --record`` or ``record_start``, stopped by
``record_stop`` or at the end of the run. A marker is counted always, written when recording,
at the driver's seq of the last published sample. A recording that cannot be written (a full
disk, a file size limit, a removed folder) is closed with what it has (it reads to its last
complete block), its reason kept in :attr:`Recording.error` for ``status`` and logged; the
stream goes on.
"""

from __future__ import annotations

import logging

from armcapd.errors import ArmcapError
from armcapd.stream.control import ControlError, short

log = logging.getLogger("armcapd.daemon")


class Recording:
    """``factory(path) -> Recorder`` (:class:`armcapd.record.Recorder`) makes the recorder."""

    def __init__(self, factory):
        self.factory = factory
        self.recorder = None
        self.path: str | None = None
        self.markers = 0
        #: why the last recording ended early (None: it did not)
        self.error: str | None = None

    def start(self, path) -> str:
        if self.recorder is not None:
            raise ControlError(f"already recording to {self.path}")
        self.recorder = self.factory(path)
        self.path = str(path)
        self.error = None
        log.info("recording to %s", short(path))
        return self.path

    def stop(self) -> str:
        if self.recorder is None:
            raise ControlError("not recording")
        path, rec = self.path, self.recorder
        self.recorder = self.path = None
        rec.close()
        log.info("recording closed: %s", short(path))
        return path

    def marker(self, label: str, seq: int | None, driver_seq: int | None) -> bool:
        """A marker at published ``seq`` (None: before the first sample); whether it went into
        a recording (at ``driver_seq``)."""
        recorded = self.recorder is not None and seq is not None
        if recorded:
            try:
                self.recorder.marker(driver_seq, label)
            except (OSError, ArmcapError) as e:
                self._failed(e)
                recorded = False
        self.markers += 1
        log.info("marker %r at seq %s%s", short(label), seq, "" if recorded else " (not recording)")
        return recorded

    # -- the loop's calls --------------------------------------------------------------------
    def write(self, block, poses):
        """A per-block sink: the driver's ``block`` as it came (its own seq)."""
        if self.recorder is not None:
            try:
                self.recorder.write(block)
            except (OSError, ArmcapError) as e:
                self._failed(e)

    def poll(self):
        """Between blocks: the recorder's timed flush and fsync."""
        if self.recorder is not None:
            try:
                self.recorder.poll()
            except (OSError, ArmcapError) as e:
                self._failed(e)

    def _failed(self, e: Exception):
        """Writing failed: close the recording with what reached the file, keep the reason."""
        path, rec = self.path, self.recorder
        self.recorder = self.path = None
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        self.error = f"{path}: {reason}"
        try:
            rec.close()
        except (OSError, ArmcapError):
            pass   # the same failure again, flushing what is left: what reached the file stays
        log.error("recording stopped: %s (streaming goes on)", short(self.error))

    def close(self):
        if self.recorder is not None:
            self.stop()
