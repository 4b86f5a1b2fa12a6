"""The estimator: the one causal path from fused samples to poses, live (``run``) and offline
(``process``) alike.

Holds the kernel's params and state (:mod:`armcapd.estimate.kernels`) and feeds it blocks; the
result does not depend on how the stream is cut into blocks. Inputs SI in each sensor's frame
(sensor 0 upper arm): gyro rad/s, acc (specific force) m/s^2; output rows per
:mod:`armcapd.pose` in the world frame of the tare.
"""

from __future__ import annotations

import logging

import numpy as np

from armcapd import flags
from armcapd.errors import ArmcapError
from armcapd.pose import FLAGS, T, WIDTH

from . import hinge
from . import kernels
from .calibration import Calibration

log = logging.getLogger("armcapd.estimate")

class EstimatorInputError(ArmcapError):
    """Arrays handed to :meth:`Estimator.update` that do not fit together."""


class Estimator:
    """``Estimator(config, calibration)``: config an :class:`armcapd.config.Config` (rate, link
    geometry, ``[still]``, ``[estimator] attitude``), calibration a :class:`Calibration`, or None: uncalibrated, every
    pose nan and flagged NO_TARE until :meth:`load_calibration`; with ``orientation_only``
    (and no calibration) only each sensor's orientation is estimated, from the tare on, the
    world's x axis the sensor's own x axis made horizontal at the tare (the arm's columns
    nan). A calibration with L1, L2 null (free motion, joint centre not determined):
    elbow_deg from :meth:`Calibration.elbow_reference`, the link and joint columns nan.
    ``[estimator] hinge = "hold"``: the forearm's orientation held on the hinge
    (:mod:`armcapd.estimate.hinge`), elbow_deg the angle about it."""

    def __init__(self, config, calibration: Calibration | None, orientation_only: bool = False):
        if orientation_only and calibration is not None:
            raise ValueError("orientation_only is the mode without a calibration")
        self.config = config
        self._cal = calibration
        self.params = self.state = None
        if calibration is not None or orientation_only:
            self.params = self._params(calibration)
            self.state = kernels.new_state(self.params)

    def _params(self, cal: Calibration | None) -> np.ndarray:
        c = self.config
        st = c.section("still")
        still = (st["gyro_dps"], st["acc_g"], st["window_s"], st["min_s"], st["tare_s"],
                 st["retare"])
        attitude = c.section("estimator")["attitude"]
        if cal is None:
            return kernels.orientation_params(c.rate_hz, *still, attitude=attitude)
        up, fore = c.sensors["upper_arm"], c.sensors["forearm"]
        lengths = (up.link_length_m, fore.link_length_m, up.sensor_distance_m)
        if not cal.links_known:   # the elbow about its reference; links and joints nan
            lengths = (np.nan,) * 3
        hinge = self._hinge(cal) if c.section("estimator")["hinge"] == "hold" else None
        return kernels.make_params(c.rate_hz, cal.e1, cal.e2, *cal.elbow_reference(), *lengths, *still,
                             attitude=attitude, fixed_shoulder=self.fixed_shoulder, hinge=hinge)

    def _hinge(self, cal: Calibration) -> np.ndarray:
        """The hinge hold's params: the joint centre seen from each sensor (m) from the
        calibration's fit (``quality.joint_centre``, free motion) when it has one, else from the
        rig's geometry with the links known (``r1 = (l1 - d1) L1``, ``r2 = -d2 L2``: the sensors
        on their links' lines); without either, None: no hold (the gyros' angle about the
        calibrated axis alone drifts with the axis' error times the segments' common rotation:
        1.2 deg RMS on the arbitrary scenario against 0.27 with each sensor on its own)."""
        jc = cal.quality.get("joint_centre") if isinstance(cal.quality, dict) else None
        r1 = r2 = None
        if isinstance(jc, dict) and jc.get("determined") and "r1_m" in jc and "r2_m" in jc:
            r1, r2 = np.asarray(jc["r1_m"], float), np.asarray(jc["r2_m"], float)
        elif cal.links_known:
            up, fore = self.config.sensors["upper_arm"], self.config.sensors["forearm"]
            r1 = (up.link_length_m - up.sensor_distance_m) * cal.L1
            r2 = -fore.sensor_distance_m * cal.L2
        if r1 is None:
            return None
        return hinge.params_for(cal.e1, cal.e2, cal.E12, cal.L1, cal.L2, r1, r2)

    @property
    def fixed_shoulder(self) -> bool:
        """``[estimator] shoulder = "fixed"``: the shoulder at the world origin, positions from
        the orientations and the link geometry (nothing integrated, nothing to correct)."""
        return self.config.section("estimator")["shoulder"] == "fixed"

    @property
    def calibration(self) -> Calibration:
        return self._cal

    def update(self, t, dseq, gyro, acc, part_flags) -> np.ndarray:
        """Poses of one block: t (n,) s, dseq (n,) samples since the previous one (>= 1), gyro
        (n, 2, 3) rad/s, acc (n, 2, 3) m/s^2, part_flags (n, 2) armcapd.flags bits ->
        (n, pose.WIDTH) float64 rows."""
        t = np.ascontiguousarray(t, dtype=np.float64)
        n = t.shape[0] if t.ndim == 1 else -1
        dseq = np.ascontiguousarray(dseq, dtype=np.int64)
        gyro = np.ascontiguousarray(gyro, dtype=np.float64)
        acc = np.ascontiguousarray(acc, dtype=np.float64)
        part_flags = np.ascontiguousarray(part_flags, dtype=np.uint16)
        for name, a, shape in (("t", t, (n,)), ("dseq", dseq, (n,)), ("gyro", gyro, (n, 2, 3)),
                               ("acc", acc, (n, 2, 3)), ("part_flags", part_flags, (n, 2))):
            if n < 0 or a.shape != shape:
                raise EstimatorInputError(f"estimator: {name} has shape {a.shape}, expected "
                                          f"{shape if n >= 0 else '(n,)'}")
        if n and dseq.min() < 1:
            raise EstimatorInputError(f"estimator: dseq must be >= 1, got {int(dseq.min())}")
        tares = self.tares
        out = self.update_into(t, dseq, gyro, acc, part_flags, np.empty((n, WIDTH)))
        if self.tares != tares:
            self.log_tare()
        return out

    def update_into(self, t, dseq, gyro, acc, part_flags, out) -> np.ndarray:
        """:meth:`update` into ``out`` (n, pose.WIDTH) float64, for arrays already of the right
        dtypes, shapes and C order and dseq >= 1, unchecked, and without logging a tare (the
        pipeline's checked step, which logs it)."""
        if self.state is None:
            out[:] = _uncalibrated(t, dseq, part_flags)
            return out
        kernels.integrate(t, dseq, gyro, acc, part_flags, self.params, self.state, out)
        return out

    @property
    def tares(self) -> int:
        """Tares completed so far (0 uncalibrated); a caller that runs ``kernels.integrate`` on
        :attr:`params` and :attr:`state` itself calls :meth:`log_tare` when this rose."""
        return 0 if self.state is None else kernels.tares(self.state)

    def log_tare(self):
        """Log the tare just completed (and the heading rule it used)."""
        if self.summary()["heading_fallback"]:
            log.warning("tare: the elbow axis is within 10 deg of vertical; heading from the "
                        "sensors' i axes (the paper's rule)")
        else:
            log.info("tare done")

    def request_tare(self):
        """Start a new tare at the next still (the pose is nan until it is done)."""
        if self.state is not None:
            kernels.request_tare(self.state)

    def reset_position(self):
        """Make the upper-arm sensor's current position the origin, velocity zero."""
        if self.state is not None:
            kernels.reset_position(self.state)

    def load_calibration(self, cal: Calibration):
        """Use ``cal`` from now on; its elbow axis defines the heading, so a new tare follows."""
        self._cal = cal
        self.params = self._params(cal)
        self.state = kernels.load_calibration(self.state, self.params)

    def notify_reconnect(self):
        """The device was reopened: drop the history and the tare (RECONNECTED until re-tared)."""
        if self.state is not None:
            kernels.reconnect(self.state)

    def summary(self) -> dict:
        """JSON-able: tare state ("none" | "in_tare" | "tared"), samples, stills, retares,
        heading_fallback, calibrated."""
        if self.state is None:
            return {"tare": "none", "tares": 0, "samples": 0, "stills": 0, "retares": 0,
                    "heading_fallback": False, "calibrated": False}
        return {"calibrated": self._cal is not None, **kernels.summary(self.state)}


def _uncalibrated(t, dseq, part_flags) -> np.ndarray:
    """Rows of an estimator without a calibration: nan, ``t``, and the flags NO_TARE, the
    parts' bits of both sensors, INVALID on a saturated high-range part, GAP after a gap."""
    out = np.full((len(t), WIDTH), np.nan)
    out[:, T] = t
    fl = (part_flags[:, 0] | part_flags[:, 1]).astype(np.int64) | flags.NO_TARE
    fl[(fl & flags.SATURATION_INVALID) != 0] |= flags.INVALID
    fl[dseq > 1] |= flags.GAP
    out[:, FLAGS] = fl
    return out
