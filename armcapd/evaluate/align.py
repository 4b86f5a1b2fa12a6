"""Frame alignment: the lab frame is the estimator's world turned about the vertical and shifted.

``p_lab = Rz(yaw) p_world + shift``. Both frames have z up (the estimate's vertical is measured,
its heading a convention), so one rotation about z and a translation are fitted: the yaw from the
segment directions (they do not drift as positions do), the shift from the positions given that yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.errors import DataError



def rot_z(yaw_deg: float) -> np.ndarray:
    """The rotation about the vertical (z) by ``yaw_deg`` (counter-clockwise seen from above)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Alignment:
    """yaw_deg: the lab frame's heading from the world's (deg); shift_m (3,) m; rms_m: the RMS
    distance of the fitted positions to the markers (m; nan, and shift_m zero, when the estimate
    has no positions)."""

    yaw_deg: float
    shift_m: np.ndarray
    rms_m: float

    def to_world(self, p_lab: np.ndarray) -> np.ndarray:
        """Lab coordinates (..., 3) m -> the estimator's world frame."""
        return (np.asarray(p_lab) - self.shift_m) @ rot_z(self.yaw_deg)

    def to_lab(self, p_world: np.ndarray) -> np.ndarray:
        return np.asarray(p_world) @ rot_z(self.yaw_deg).T + self.shift_m


def _pairs(world, lab):
    w = np.concatenate([np.asarray(a).reshape(-1, 3) for a in world])
    q = np.concatenate([np.asarray(b).reshape(-1, 3) for b in lab])
    ok = np.isfinite(w).all(axis=1) & np.isfinite(q).all(axis=1)
    return w[ok], q[ok]


def fit(dirs_world, dirs_lab, pts_world, pts_lab) -> Alignment:
    """Fit from lists of matching (n, 3) arrays: directions (unit vectors) and positions (m);
    rows with a nan on either side are left out."""
    e, v = _pairs(dirs_world, dirs_lab)
    if len(e) < 3:
        raise DataError("frame alignment: fewer than 3 segment directions seen by both sides")
    cross = np.sum(e[:, 0] * v[:, 1] - e[:, 1] * v[:, 0])
    dot = np.sum(e[:, 0] * v[:, 0] + e[:, 1] * v[:, 1])
    if np.hypot(cross, dot) < 1e-6 * len(e):
        raise DataError("frame alignment: the segments stay vertical, their heading cannot be matched")
    yaw = float(np.degrees(np.arctan2(cross, dot)))
    p, q = _pairs(pts_world, pts_lab)
    if len(p) < 1:   # no estimated positions: directions only, the shift unknown
        return Alignment(yaw, np.zeros(3), float("nan"))
    turned = p @ rot_z(yaw).T
    shift = np.mean(q - turned, axis=0)
    rms = float(np.sqrt(np.mean(np.sum((turned + shift - q) ** 2, axis=1))))
    return Alignment(yaw, shift, rms)
