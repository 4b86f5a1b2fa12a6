"""The protocol's windows in a dump, and the rest levels its still test needs.

Works on fused SI data, (n, 2, 3) arrays in each sensor's frame (sensor 0 = upper arm):
gyro in rad/s, acc (specific force) in m/s^2. Windows are half-open sample ranges
``[start, stop)``; times in seconds from the first sample.

The protocol: the arm hanging still; the elbow locked and the arm turned about the shoulder;
the elbow flexed and extended with the upper arm still; throws; stills between them. Each
moving stretch between two stills is classified by what the two gyroscopes saw:

- ``elbow_flexion``: the upper arm (nearly) still, the forearm turning about one axis;
- ``locked_elbow``: both sensors turning at the same rate (|w1| = |w2| when E12 is fixed)
  for several seconds (the part of the stretch where they do);
- ``throw``: anything else.

The ``static_hanging`` still is the first still (the protocol starts hanging).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.still import centred
from armcapd.units import G

KINDS = ("static_hanging", "locked_elbow", "elbow_flexion", "throw", "still")
LOCK_DPS = 10.0    # |w1| and |w2| within this (deg/s): the elbow is locked
MOVING_DPS = 20.0  # a locked-elbow rotation turns the arm faster than this, rms (deg/s)
LOCK_TRIM_S = 0.5  # left out at both ends of a locked-elbow run, s


@dataclass(frozen=True)
class Window:
    """A stretch of samples ``[start, stop)`` of one kind (see ``KINDS``)."""

    kind: str
    start: int
    stop: int

    def seconds(self, rate_hz: float) -> tuple[float, float]:
        return self.start / rate_hz, self.stop / rate_hz

    def slice(self) -> slice:
        return slice(self.start, self.stop)

    def __len__(self):
        return self.stop - self.start


def moving_mean(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving mean along axis 0 (edges use the samples available)."""
    width = max(int(width), 1)
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x], axis=0), axis=0)
    n = len(x)
    lo = np.clip(np.arange(n) - width // 2, 0, n)
    hi = np.clip(np.arange(n) + (width - width // 2), 0, n)
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def still_mask(gyro, acc, rate_hz, gyro_dps=6.0, acc_g=0.05, window_s=0.1, gyro_bias=None,
               g_ref=G):
    """True where both sensors are still by :func:`armcapd.still.centred` over ``window_s``
    (gyro (n, 2, 3) rad/s, acc m/s^2; thresholds deg/s and g; ``gyro_bias`` (2, 3) and
    ``g_ref`` (scalar or (2,)) what a still sensor reads)."""
    nwin = max(int(round(window_s * rate_hz)), 1)
    return centred(gyro, acc, nwin, np.radians(gyro_dps), acc_g * G, gyro_bias, g_ref).all(axis=1)


def rest_levels(gyro, acc, rate_hz, window_s=0.1):
    """What the sensors read at rest, before any calibration: the gyro bias (2, 3) rad/s and
    |f| (2,) m/s^2, as medians over the samples whose signals barely vary (each gyro axis'
    and |f|'s moving standard deviation within twice its 10th percentile)."""
    w = max(int(round(window_s * rate_hz)), 2)

    def mstd(x):
        return np.sqrt(np.maximum(moving_mean(x * x, w) - moving_mean(x, w) ** 2, 0.0))

    an = np.linalg.norm(acc, axis=2)
    sg = mstd(gyro).max(axis=2)             # (n, 2)
    sa = mstd(an)
    calm = np.all(sg <= 2 * np.percentile(sg, 10, axis=0), axis=1) & np.all(
        sa <= 2 * np.percentile(sa, 10, axis=0), axis=1)
    if calm.sum() < w:
        return np.zeros((2, 3)), np.full(2, G)
    return np.median(gyro[calm], axis=0), np.median(an[calm], axis=0)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The ``[start, stop)`` runs of True in a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def stills(mask, rate_hz, min_s=1.0) -> list[tuple[int, int]]:
    """Still runs at least ``min_s`` long."""
    return [(a, b) for a, b in runs(mask) if (b - a) >= min_s * rate_hz]


def _together(gyro, rate_hz, bad=None):
    """The longest run ``(a, b)`` (indices into ``gyro`` (n, 2, 3) rad/s, biases removed) over
    which both sensors turn at the same rate (their |w| within ``LOCK_DPS`` of each other,
    smoothed over 0.2 s; ``bad`` (n,) samples, untrusted, do not break a run), and the upper
    arm's smoothed |w| (n,)."""
    w = max(int(0.2 * rate_hz), 1)
    n1 = moving_mean(np.linalg.norm(gyro[:, 0], axis=1), w)
    n2 = moving_mean(np.linalg.norm(gyro[:, 1], axis=1), w)
    same = np.abs(n1 - n2) < np.radians(LOCK_DPS)
    if bad is not None:
        same |= bad
    best = max(runs(same), key=lambda r: r[1] - r[0], default=None)
    return best, n1


def locked_part(gyro, rate_hz, window, min_s=2.0):
    """A given locked-elbow ``window`` (start, stop) cut to its longest run where both sensors
    turn at the same rate (gyro (n, 2, 3) rad/s, biases removed; see :func:`_together`): the
    elbow moving into or out of its locked angle at the ends is left out. Unchanged when that
    run is shorter than ``min_s`` (the fit then reports the mismatch in its residual)."""
    a, b = window
    best, _ = _together(gyro[a:b], rate_hz)
    if best is None or best[1] - best[0] < min_s * rate_hz:
        return window
    return a + best[0], a + best[1]


def _locked_run(gyro, rate_hz, min_s, bad):
    """The longest run ``(a, b)`` (indices into ``gyro``) over which both sensors turn at the
    same rate (:func:`_together`) and the arm turns, less ``LOCK_TRIM_S`` at both ends; None
    if shorter than ``min_s``."""
    best, n1 = _together(gyro, rate_hz, bad)
    if best is None or best[1] - best[0] < min_s * rate_hz:
        return None
    turning = n1[best[0]:best[1]][~bad[best[0]:best[1]]]
    if not len(turning) or np.sqrt(np.mean(turning ** 2)) < np.radians(MOVING_DPS):
        return None
    trim = int(LOCK_TRIM_S * rate_hz)    # the elbow may still be settling at the ends
    return best[0] + trim, best[1] - trim


def classify(gyro, rate_hz, lock_min_s=4.0, untrusted=None) -> list[tuple[str, int, int]]:
    """The kind of one moving stretch, from its gyro data (n, 2, 3) rad/s, biases removed:
    ``[(kind, a, b)]`` with indices into the stretch. A locked-elbow rotation is the stretch's
    longest run with both sensors at the same rate, at least ``lock_min_s`` long (the elbow
    may move into and out of its locked angle around it). ``untrusted`` (n,) bool: samples
    where a part saturated or clipped, left out of every figure (all of them: a throw)."""
    bad = np.zeros(len(gyro), bool) if untrusted is None else np.asarray(untrusted, bool)
    good = gyro[~bad]
    if not len(good):
        return [("throw", 0, len(gyro))]
    n1 = np.linalg.norm(good[:, 0], axis=1)
    n2 = np.linalg.norm(good[:, 1], axis=1)
    r1, r2 = np.sqrt(np.mean(n1 ** 2)), np.sqrt(np.mean(n2 ** 2))
    if r2 > 0 and r1 < 0.15 * r2:
        s = np.linalg.svd(good[:, 1], compute_uv=False)
        if s[1] < 0.2 * s[0]:
            return [("elbow_flexion", 0, len(gyro))]
    lock = _locked_run(gyro, rate_hz, lock_min_s, bad)
    if lock is not None:
        return [("locked_elbow", *lock)]
    return [("throw", 0, len(gyro))]


def find(gyro, acc, rate_hz, gyro_dps=6.0, acc_g=0.05, window_s=0.1, min_s=1.0,
         min_motion_s=0.3, untrusted=None) -> list[Window]:
    """Every still and every moving stretch between stills, classified, in time order; the
    first still is the hanging one (the protocol starts with it).

    The sensors' rest levels (:func:`rest_levels`) are taken out first, so the thresholds
    apply to uncalibrated data. A moving stretch shorter than ``min_motion_s`` is left out (a twitch, not a motion).
    ``untrusted`` (n,) bool: samples where a part saturated or clipped, never still and left
    out of the classification.
    """
    bias, g_ref = rest_levels(gyro, acc, rate_hz, window_s)
    mask = still_mask(gyro, acc, rate_hz, gyro_dps, acc_g, window_s, bias, g_ref)
    bad = np.zeros(len(gyro), bool) if untrusted is None else np.asarray(untrusted, bool)
    st = stills(mask & ~bad, rate_hz, min_s)
    if not st:
        return []
    out: list[Window] = []
    for i, (a, b) in enumerate(st):
        out.append(Window("static_hanging" if i == 0 else "still", a, b))
        if i + 1 < len(st) and st[i + 1][0] - b >= min_motion_s * rate_hz:
            stop = st[i + 1][0]
            out.extend(Window(k, b + c, b + d) for k, c, d in
                       classify(gyro[b:stop] - bias, rate_hz, untrusted=bad[b:stop]))
    return out


def still_part(window, still_runs, min_len):
    """``window`` (start, stop) cut to the still run (start, stop) it overlaps most, when that
    overlap is at least ``min_len`` samples; else ``window`` unchanged."""
    a, b = window
    best = max(((min(b, d) - max(a, c), (max(a, c), min(b, d))) for c, d in still_runs),
               default=(0, window))
    return best[1] if best[0] >= min_len else (a, b)


def first(windows: list[Window], kind: str) -> Window | None:
    return next((w for w in windows if w.kind == kind), None)
