"""Resample a marker trajectory (frames at a fixed rate, nan where occluded) at arbitrary times.

Gaps up to ``max_gap_s`` (the time between the valid frames either side) are bridged by a straight
line; longer gaps stay nan. Between valid frames the trajectory is a cubic Hermite (Catmull-Rom)
curve: tangents by central differences, one-sided at the ends of a valid run.
"""

from __future__ import annotations

import numpy as np


def fill_short_gaps(p: np.ndarray, rate_hz: float, max_gap_s: float) -> np.ndarray:
    """A copy of ``p`` (n, d) with the nan runs no longer than ``max_gap_s`` filled linearly."""
    p = np.array(p, dtype=float)
    ok = ~np.isnan(p).any(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return p
    span = np.diff(idx)
    for a, b in zip(idx[:-1][span > 1], idx[1:][span > 1]):
        if (b - a) / rate_hz <= max_gap_s + 1e-9:
            w = (np.arange(a + 1, b) - a)[:, None] / (b - a)
            p[a + 1:b] = p[a] * (1 - w) + p[b] * w
    return p


def at_times(p: np.ndarray, rate_hz: float, t: np.ndarray, max_gap_s=0.05) -> np.ndarray:
    """``p`` (n, d): frame k at time k / rate_hz; returns (len(t), d), nan outside the take or in long gaps."""
    q = fill_short_gaps(p, rate_hz, max_gap_s)
    n = len(q)
    ok = ~np.isnan(q).any(axis=1)
    u = np.asarray(t, dtype=float) * rate_hz
    k = np.floor(u).astype(np.int64)
    s = (u - k)[:, None]
    out = np.full((len(u), q.shape[1]), np.nan)
    inside = (k >= 0) & (k < n)
    k_in = np.clip(k, 0, n - 1)
    exact = inside & (s[:, 0] == 0) & ok[k_in]                # on a frame (the last one included)
    out[exact] = q[k_in[exact]]
    use = inside & (k < n - 1)
    use &= ok[k_in] & ok[np.clip(k + 1, 0, n - 1)] & ~exact
    k, s = k[use], s[use]
    p0, p1 = q[k], q[k + 1]
    km, kp = np.clip(k - 1, 0, n - 1), np.clip(k + 2, 0, n - 1)
    prev_ok = (k >= 1) & ok[km]
    next_ok = (k + 2 < n) & ok[kp]
    m0 = np.where(prev_ok[:, None], (p1 - q[km]) / 2, p1 - p0)
    m1 = np.where(next_ok[:, None], (q[kp] - p0) / 2, p1 - p0)
    s2, s3 = s * s, s * s * s
    out[use] = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0
                + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1)
    return out
