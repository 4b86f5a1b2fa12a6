"""The ``motion`` topic: each motion corrected off the publishing path, and the live position
carried on from the correction.

:class:`MotionWorker` is a per-block sink (on the loop thread it only copies the block's
few columns into a queue) and a worker thread that feeds them to
:class:`armcapd.estimate.motions.Motions`, the correction ``armcapd process`` makes. A closed
motion comes back packed; between blocks (:meth:`MotionWorker.poll`, on the loop thread) it is
published and the estimator's position is moved by what the correction changed at the motion's
end (:func:`armcapd.estimate.kernels.set_motion_end`): the live stream goes on from the
corrected end position and velocity, and its PROVISIONAL bit is cleared while the arm is still
in the still that anchored it. A new tare (or reconnect) starts the motions afresh; with
``[estimator] shoulder = "fixed"`` (nothing integrated) there are no motions.
"""

from __future__ import annotations

import logging
import queue
import threading

import numpy as np

from armcapd import flags, pose
from armcapd.estimate import kernels
from armcapd.estimate.motions import Motions
from armcapd.stream import arrays, messages

log = logging.getLogger("armcapd.daemon")

#: a motion longer than this (s) is not corrected (its rows are dropped; the live stream goes on)
MAX_MOTION_S = 120.0
_EXTRA = (pose.SENSOR1, pose.SHOULDER, pose.ELBOW_POS, pose.WRIST)
_STOP = object()


class MotionWorker:
    """``MotionWorker(pipeline, rate_hz)``: call it with every block (a sink), :meth:`poll`
    between blocks with the publisher, :meth:`close` at the end."""

    def __init__(self, pipeline, rate_hz: float):
        self.pipeline = pipeline
        self.max_rows = int(MAX_MOTION_S * rate_hz)
        self._in: queue.SimpleQueue = queue.SimpleQueue()
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._gen = 0                 # bumped at each new tare: older results are stale
        self._last_moving = -1        # seq of the last tared row not still
        self.published = 0
        self._thread = threading.Thread(target=self._work, name="armcapd-motions", daemon=True)
        self._thread.start()

    # -- the loop thread ------------------------------------------------------------------------
    def __call__(self, block, poses):
        est = self.pipeline.estimator
        if est.state is None or est.params[kernels.P_ARM] != 1.0:   # uncalibrated, or a fixed shoulder
            return
        rows = poses.rows
        fl = rows[:, pose.FLAGS].astype(np.int64)
        untared = np.flatnonzero(fl & (flags.NO_TARE | flags.IN_TARE))
        k = 0
        if len(untared):
            self._gen += 1
            self._in.put(self._gen)
            k = int(untared[-1]) + 1
            if k == len(rows):
                return
        moving = np.flatnonzero((fl[k:] & flags.STILL) == 0)
        if len(moving):
            self._last_moving = poses.seq0 + k + int(moving[-1])
        self._in.put((poses.seq0 + k, rows[k:].copy(), poses.acc[k:, 0].copy(),
                      poses.gyro[k:, 0].copy()))

    def poll(self, pub):
        """Publish the motions corrected meanwhile and carry the live position on from them."""
        while True:
            try:
                gen, body, seq1, delta, v_end = self._out.get_nowait()
            except queue.Empty:
                return
            pub.send(messages.MOTION, body)
            self.published += 1
            state = self.pipeline.estimator.state
            if gen != self._gen or state is None:
                continue
            settled = self._last_moving < seq1
            kernels.set_motion_end(state, state[kernels.S_POS:kernels.S_POS + 3] + delta,
                             v_end if settled else state[kernels.S_VEL:kernels.S_VEL + 3].copy(), settled)

    def rebase(self):
        """The live position was reset (``reset-position``): the motions start afresh, from
        the live position at their first still."""
        self._gen += 1
        self._in.put(-self._gen)

    def close(self, pub, timeout_s: float = 30.0):
        """Correct what is queued (up to ``timeout_s``), publish it, stop the worker."""
        self._in.put(_STOP)
        self._thread.join(timeout=timeout_s)
        self.poll(pub)

    # -- the worker thread ----------------------------------------------------------------------
    def _work(self):
        gen, tracker, offset = self._gen, Motions(), np.zeros(3)
        while True:
            item = self._in.get()
            if item is _STOP:
                return
            if isinstance(item, int):   # a new tare (from the origin), or a rebase (-gen)
                gen, tracker, offset = abs(item), Motions(), (np.zeros(3) if item > 0 else None)
                continue
            try:
                for mv in self._feed(tracker, *item):
                    if offset is None:   # rebased: from the live position at the first anchor
                        offset = mv.extra[0, 2:5] - mv.p[0]
                    mv.p = mv.p + offset
                    self._out.put((gen, *self._pack(mv)))
                if tracker.held > self.max_rows:
                    log.warning("a motion longer than %g s: not corrected", MAX_MOTION_S)
                    tracker, offset = Motions(), None
            except Exception:   # never the daemon's end: the live stream goes on uncorrected
                log.exception("motion correction failed; starting afresh")
                tracker, offset = Motions(), None

    @staticmethod
    def _feed(tracker, seq0, rows, f1, w1):
        fl = rows[:, pose.FLAGS].astype(np.int64)
        seq = seq0 + np.arange(len(rows), dtype=np.float64)
        extra = np.column_stack([seq, rows[:, pose.T]] + [rows[:, sl] for sl in _EXTRA])
        return tracker.feed(rows[:, pose.T], rows[:, pose.E1].reshape(-1, 3, 3), f1, w1,
                            (fl & flags.STILL) != 0, (fl & flags.RETARE) != 0, extra)

    @staticmethod
    def _pack(mv):
        """(body, the anchor's seq, the position change there (3,), the end velocity (3,))."""
        seq, t, live = mv.extra[:, 0], mv.extra[:, 1], mv.extra[:, 2:].reshape(-1, 4, 3)
        shift = mv.p - live[:, 0]
        pos = {key: live[1:, i] + shift[1:] for i, key in enumerate(messages.MOTION_VECTORS)}
        body = arrays.pack_motion(int(seq[1]), int(seq[-1]), t[1:], pos)
        return body, int(seq[-1]), shift[-1].copy(), mv.v[-1].copy()
