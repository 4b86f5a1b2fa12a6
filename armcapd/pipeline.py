"""One block's way from raw counts to poses: fusion, the estimator, pose packing.

:meth:`Pipeline.step` takes a driver :class:`~armcapd.drivers.base.Block` (its seq the
published one, its time from the block's own clock or times) and returns its :class:`Poses`.
Two implementations of the same step live here and nowhere else: the compiled one
(:func:`armcapd.live_kernel.live_block`: one call for the whole block, where the estimator is
calibrated and the counts are the fusion's dtype, C-contiguous, with every channel) and the
checked one (fusion with its checks on the counts, the estimator also uncalibrated, the
packing: one call each). They give the same poses, byte for byte; ``armcapd process`` runs the
checked one over a dump (:meth:`Pipeline.estimate`, no packing), so live poses are the offline
ones. A tare completed in a step is logged here, once.
"""

from __future__ import annotations

import numpy as np

from armcapd import pose
from armcapd.live_kernel import SATURATED, live_block
from armcapd.stream import packing

#: live_block's clock argument when the block brings its samples' times
GIVEN_TIMES = (0.0, 0, 1.0, 0.0)


class Poses:
    """One block's results, each of n rows: ``t`` (s), ``dseq`` (samples since the previous
    one), fused ``acc`` (m/s^2) and ``gyro`` (rad/s) per sensor and axis in each sensor's frame,
    ``part_flags``, pose ``rows`` (:mod:`armcapd.pose`) and, packed, ``bodies`` (the
    pose messages, memoryviews); ``seq0`` (published), ``t_mono_ns`` (the block's arrival),
    ``saturated`` (samples with a part saturated), ``flags`` (the last pose's).

    The live path's arrays for one block length are allocated once and reused: a step's
    Poses is valid until the next step of the same length (sinks copy what they keep).
    """

    def __init__(self, n: int, packed: bool = True):
        self.t = np.empty(n)
        self.dseq = np.ones(n, np.int64)
        self.acc = np.empty((n, 2, 3))
        self.gyro = np.empty((n, 2, 3))
        self.part_flags = np.empty((n, 2), np.uint16)
        self.rows = np.empty((n, pose.WIDTH))
        self.packed = packing.PoseBuffer(n) if packed else None
        self.bodies = self.packed.bodies if packed else []
        #: live_block's work tuple
        self.arrays = (self.t, self.dseq, self.acc, self.gyro, self.part_flags, self.rows,
                       self.packed.buf if packed else None)
        self.seq0 = self.t_mono_ns = self.saturated = self.flags = 0

    def __len__(self):
        return len(self.t)


class Pipeline:
    """``Pipeline(fusion, estimator)``: an :class:`armcapd.fusion.Fusion` and an
    :class:`armcapd.estimate.estimator.Estimator` of the same config."""

    def __init__(self, fusion, estimator):
        self.fusion = fusion
        self.estimator = estimator
        self.last_seq: int | None = None   # the last sample stepped
        self._poses: dict[int, Poses] = {}   # by block length

    # -- what the daemon's control changes ----------------------------------------------------
    def load_calibration(self, cal, fusion):
        """Use ``cal`` (a Calibration) and its ``fusion`` from the next block on (a new tare)."""
        self.fusion = fusion
        self.estimator.load_calibration(cal)

    def notify_reconnect(self):
        """The device was reopened: the estimator drops its history and the tare."""
        self.estimator.notify_reconnect()

    # -- the step ------------------------------------------------------------------------------
    def step(self, block) -> Poses:
        """Fuse, estimate and pack one block (samples seq0 .. seq0 + n - 1, after
        ``last_seq``); returns its Poses (see there for how long it is valid)."""
        n = len(block)
        p = self._poses.get(n)
        if p is None:
            p = self._poses[n] = Poses(n)
        dseq0 = self._dseq0(block)
        est, fusion, counts = self.estimator, self.fusion, block.counts
        tares = est.tares
        if est.state is not None and counts.dtype == fusion.count_dtype \
                and counts.flags.c_contiguous and counts.shape[1] >= fusion.n_channels:
            if block.t is None:   # the types fixed (a config's rate may be an int): one compile
                c = block.clock
                clock = (c.t0, c.seq_origin, c.rate_hz, 1.0)
            else:
                clock = GIVEN_TIMES
                p.t[:] = block.t
            p.saturated, p.flags = live_block(counts, fusion.kernel_args, clock, block.seq0, dseq0,
                                              block.t_mono_ns, est.params, est.state, p.arrays,
                                              packing.POSE_PACKER)
        else:   # uncalibrated, or counts to check (a clear error on bad ones) and convert
            self._checked(block, dseq0, p)
            p.packed.fill(block.seq0, p.t, block.t_mono_ns, p.rows)
        p.seq0, p.t_mono_ns = block.seq0, block.t_mono_ns
        self._stepped(block, tares)
        return p

    def estimate(self, block) -> Poses:
        """:meth:`step` without the packing, into arrays of its own (``bodies`` empty): the
        offline path."""
        p = Poses(len(block), packed=False)
        dseq0 = self._dseq0(block)
        tares = self.estimator.tares
        self._checked(block, dseq0, p)
        p.seq0, p.t_mono_ns = block.seq0, block.t_mono_ns
        self._stepped(block, tares)
        return p

    def _dseq0(self, block) -> int:
        return 1 if self.last_seq is None else block.seq0 - self.last_seq

    def _checked(self, block, dseq0, p):
        """The step one call each: fusion with its checks, the estimator (also uncalibrated)."""
        f = self.fusion.step(block.counts)
        p.acc[:], p.gyro[:], p.part_flags[:] = f.acc, f.gyro, f.flags
        p.t[:] = block.times()
        p.dseq[0] = dseq0
        self.estimator.update_into(p.t, p.dseq, p.gyro, p.acc, p.part_flags, p.rows)
        p.saturated = int(np.count_nonzero((p.part_flags & SATURATED).any(axis=1)))
        p.flags = int(p.rows[-1, pose.FLAGS])

    def _stepped(self, block, tares):
        self.last_seq = block.seq0 + len(block) - 1
        if self.estimator.tares != tares:
            self.estimator.log_tare()
