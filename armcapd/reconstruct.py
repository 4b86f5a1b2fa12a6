"""Through a clip: the fused rate (and specific force) of an axis while its high-range part is
beyond its range, reconstructed from the rate's smoothness across the clip, causally.

A stage between fusion and the estimator (:meth:`armcapd.fusion.Fusion.step`, and the live
kernel), streaming sample by sample with its own state, so that any cut of a recording into
blocks gives the same output. Each of the 12 streams (sensor s, kind acc/gyro, axis j of the
fused value in the sensor's frame; m/s^2 or rad/s) is clipped on a sample where its part's
``*_HIGH_SAT`` bit is set and ``|value| >= level`` (``CLIP_LEVEL`` of ``fusion.saturation *
range_high``: the axes that drove the bit, matching and gain errors allowed for).

Per clip of a stream (the method and its reasons: docs/method.md, "Through a clip"):

1. entry: a quadratic fitted to the last ``PRE`` samples before it gives the value, slope and
   curvature at the last good sample; while the clip lasts each clipped sample is that quadratic
   extrapolated, never below the measured magnitude (the truth is beyond it): what the pose sees
   at once;
2. exit: once ``POST`` good samples have followed, a quadratic fitted to them gives the same at
   the first of them; a quintic Hermite joining both ends (values, slopes, curvatures) is the
   reconstruction of every clipped sample (again never below the measured magnitude);
3. catch-up: what the reconstruction integrates to beyond what was output during the clip is
   added to the sample that completed the exit (rad/s or m/s^2 times samples, over one sample),
   so that the integrated rotation and velocity after the clip are the reconstruction's.

Flags: on every reconstructed sample and on the catch-up sample the sensor's
:data:`~armcapd.flags.RECONSTRUCTED` bit is set and its kind's ``*_HIGH_SAT`` bit cleared (the
pose is not INVALID there). A clip longer than ``max_gap`` samples, or one without ``PRE_MIN``
good samples before it, is not reconstructed: its samples keep their measured values and
``*_HIGH_SAT`` (INVALID in the pose), from the sample where that became known on. Time is counted
in samples (a gap in the sequence is not seen here).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import flags as F

PRE = 20          # good samples fitted before a clip
PRE_MIN = 3       # at least this many, else the clip is not reconstructed
POST = 12          # good samples fitted after a clip (the catch-up's delay)
MAX_GAP = 256     # the longest clip the state can hold, samples
CLIP_LEVEL = 0.9  # a stream is clipped at |value| >= this * saturation * range_high

HIGH_BITS = (F.ACC_HIGH_SAT, F.GYRO_HIGH_SAT)
RECONSTRUCTED = F.RECONSTRUCTED

# rpar: per stream (s, k) the clip level; then max_gap (samples)
R_LEVEL = 0                      # (2, 2) -> 4 values
R_MAX_GAP = 4
N_RPAR = 5

# per-part state, rstate[s, k, :] (a part: sensor s, kind k, its three fused axes)
T_MODE = 0            # 0 normal, 1 in a clip (or its exit), 2 given up (until good again)
T_HN = 1              # good samples in the history (<= PRE)
T_HPOS = 2            # next slot of the history ring
T_GAP = 3             # samples since the clip's entry (clipped and good ones)
T_POST = 4            # good samples in a row since the last clipped one
T_V0, T_S0, T_C0 = 5, 8, 11   # the entry's quadratics (3 axes each, at the last good sample)
T_HIST = 14                                 # PRE x 3 values
T_POSTV = T_HIST + 3 * PRE                  # POST x 3 values
N_GAP = MAX_GAP + POST                      # a clip and its exit
T_OUT = T_POSTV + 3 * POST                  # N_GAP x 3: what was output in the clip
T_MEAS = T_OUT + 3 * N_GAP                  # N_GAP x 3: what was measured
T_MASK = T_MEAS + 3 * N_GAP                 # N_GAP: the clipped axes (bit j)
N_STATE = T_MASK + N_GAP
LAMBDA = 1e-4     # weight of the clipped axes' own smooth interpolation against the others'


def new_state() -> np.ndarray:
    """A fresh state (no history, no clip): (2 sensors, 2 kinds, N_STATE) float64."""
    return np.zeros((2, 2, N_STATE))


def make_params(levels, max_gap: int) -> np.ndarray:
    """rpar from levels (2 sensors, 2 kinds acc/gyro; SI, m/s^2 or rad/s) and max_gap
    (samples, at most MAX_GAP; 0 turns the reconstruction off)."""
    if not 0 <= max_gap <= MAX_GAP:
        raise ValueError(f"max_gap must be within 0..{MAX_GAP} samples, got {max_gap}")
    p = np.zeros(N_RPAR)
    p[R_LEVEL:R_LEVEL + 4] = np.asarray(levels, dtype=np.float64).ravel()
    p[R_MAX_GAP] = max_gap
    return p


@njit(cache=True, nogil=True)
def quad_end(x, n):
    """Least-squares quadratic through x[0..n-1] at tau = 0..n-1: (value, slope, curvature) at
    tau = 0 (slope per sample, curvature per sample^2); n >= 3."""
    s = np.zeros(5)
    b = np.zeros(3)
    for i in range(n):
        tau = float(i)
        p = 1.0
        for m in range(5):
            s[m] += p
            p *= tau
        b[0] += x[i]
        b[1] += x[i] * tau
        b[2] += x[i] * tau * tau
    # the normal equations' Hankel matrix [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]], by Cramer's rule
    a, bb, c, d, e = s[0], s[1], s[2], s[3], s[4]
    det = a * (c * e - d * d) - bb * (bb * e - d * c) + c * (bb * d - c * c)
    c0 = (b[0] * (c * e - d * d) - bb * (b[1] * e - d * b[2]) + c * (b[1] * d - c * b[2])) / det
    c1 = (a * (b[1] * e - d * b[2]) - b[0] * (bb * e - d * c) + c * (bb * b[2] - b[1] * c)) / det
    c2 = (a * (c * b[2] - b[1] * d) - bb * (bb * b[2] - b[1] * c) + b[0] * (bb * d - c * c)) / det
    return c0, c1, 2.0 * c2


@njit(cache=True, nogil=True)
def hermite5(v0, s0, c0, v1, s1, c1, H, tau):
    """The quintic on [0, H] with value, slope and curvature v0, s0, c0 at 0 and v1, s1, c1
    at H, at tau."""
    u = tau / H
    u2 = u * u
    u3 = u2 * u
    u4 = u3 * u
    u5 = u4 * u
    h0 = 1.0 - 10.0 * u3 + 15.0 * u4 - 6.0 * u5
    h1 = u - 6.0 * u3 + 8.0 * u4 - 3.0 * u5
    h2 = 0.5 * (u2 - 3.0 * u3 + 3.0 * u4 - u5)
    h3 = 0.5 * (u3 - 2.0 * u4 + u5)
    h4 = -4.0 * u3 + 7.0 * u4 - 3.0 * u5
    h5 = 10.0 * u3 - 15.0 * u4 + 6.0 * u5
    return (v0 * h0 + H * s0 * h1 + H * H * c0 * h2 + H * H * c1 * h3 + H * s1 * h4 + v1 * h5)


@njit(cache=True, nogil=True)
def _push(st, v):
    pos = int(st[T_HPOS])
    for j in range(3):
        st[T_HIST + 3 * pos + j] = v[j]
    st[T_HPOS] = (pos + 1) % PRE
    if st[T_HN] < PRE:
        st[T_HN] += 1.0


@njit(cache=True, nogil=True)
def _off(f, v):
    """v (3,) less its component along the unit f."""
    d = f[0] * v[0] + f[1] * v[1] + f[2] * v[2]
    return v - f * d


@njit(cache=True, nogil=True)
def _exit(st, g, buf):
    """The reconstruction of the clip's samples 0 .. g - POST (in st's records), once its POST
    good samples are in: returns each axis's catch-up (value x samples)."""
    v0, s0, c0 = st[T_V0:T_V0 + 3], st[T_S0:T_S0 + 3], st[T_C0:T_C0 + 3]
    v1, s1, c1 = np.empty(3), np.empty(3), np.empty(3)
    for j in range(3):
        for i in range(POST):
            buf[i] = st[T_POSTV + 3 * i + j]
        v1[j], s1[j], c1[j] = quad_end(buf, POST)
    H = g + 2.0 - POST                               # the first post sample's tau
    # the fast event's direction: what rises into the clip and falls out of it (else the
    # ends' mean direction)
    f = s0 - s1
    nf = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if nf * H < 1e-3 * np.sqrt(v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2]):
        f = v0 + v1
        nf = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if nf > 0.0:
        f /= nf
    # the ends projected off f: the slow part, interpolated on its own
    p0, ps0, pc0 = _off(f, v0), _off(f, s0), _off(f, c0)
    p1, ps1, pc1 = _off(f, v1), _off(f, s1), _off(f, c1)
    catch = np.zeros(3)
    h = np.empty(3)
    pp = np.empty(3)
    for m in range(g + 1 - POST):
        mask = int(st[T_MASK + m])
        if mask == 0:
            continue
        tau = m + 1.0
        num = 0.0
        den = 0.0
        for j in range(3):
            pp[j] = hermite5(p0[j], ps0[j], pc0[j], p1[j], ps1[j], pc1[j], H, tau)
            meas = st[T_MEAS + 3 * m + j]
            if mask & (1 << j):
                h[j] = hermite5(v0[j], s0[j], c0[j], v1[j], s1[j], c1[j], H, tau)
                num += LAMBDA * f[j] * (h[j] - pp[j])
                den += LAMBDA * f[j] * f[j]
            else:
                num += f[j] * (meas - pp[j])
                den += f[j] * f[j]
        alpha = num / den if den > 0.0 else 0.0
        for j in range(3):
            if mask & (1 << j):
                meas = st[T_MEAS + 3 * m + j]
                r = alpha * f[j] + pp[j] if den > 0.0 else h[j]
                sign = 1.0 if meas >= 0.0 else -1.0
                r = sign * max(sign * r, sign * meas)    # the truth is beyond the reading
                catch[j] += r - st[T_OUT + 3 * m + j]
    return catch


@njit(cache=True, nogil=True)
def _part(st, v, mask, max_gap, buf):
    """One sample of one part, v (3,) in place, mask its clipped axes (bit j): returns 0
    untouched, 1 reconstructed (or carrying the catch-up), 2 not reconstructable."""
    mode = st[T_MODE]
    if mode == 2.0:                                   # given up: wait for good samples
        if mask:
            return 2
        st[T_MODE] = 0.0
        st[T_HN] = 0.0
        mode = 0.0
    if mode == 0.0:
        if not mask:
            _push(st, v)
            return 0
        hn = int(st[T_HN])
        if hn < PRE_MIN or max_gap < 1:
            st[T_HN] = 0.0
            st[T_MODE] = 2.0
            return 2
        pos = int(st[T_HPOS])
        for j in range(3):                           # newest first: tau = 0, 1, ... back
            for i in range(hn):
                buf[i] = st[T_HIST + 3 * ((pos - 1 - i) % PRE) + j]
            a, b, c = quad_end(buf, hn)
            st[T_V0 + j], st[T_S0 + j], st[T_C0 + j] = a, -b, c   # slope forward in time
        st[T_GAP] = 0.0
        st[T_POST] = 0.0
        st[T_MODE] = 1.0
    g = int(st[T_GAP])
    if mask and g >= max_gap:                        # too long: not reconstructed
        st[T_MODE] = 2.0
        return 2
    if not mask and g >= max_gap + POST - 1:
        st[T_MODE] = 0.0
        st[T_HN] = 0.0
        _push(st, v)
        return 0
    for j in range(3):
        st[T_OUT + 3 * g + j] = v[j]
        st[T_MEAS + 3 * g + j] = v[j]
    st[T_MASK + g] = mask
    st[T_GAP] = g + 1.0
    if mask:
        st[T_POST] = 0.0
        return 1
    npost = int(st[T_POST])
    for j in range(3):
        st[T_POSTV + 3 * npost + j] = v[j]
    st[T_POST] = npost + 1.0
    if npost + 1 < POST:
        return 0
    catch = _exit(st, g, buf)                        # the exit: reconstruction, catch-up
    for j in range(3):
        v[j] += catch[j]
    st[T_MODE] = 0.0
    st[T_HN] = 0.0
    st[T_HPOS] = 0.0
    for i in range(POST):
        _push(st, st[T_POSTV + 3 * i:T_POSTV + 3 * i + 3])
    return 1


@njit(cache=True, nogil=True)
def reconstruct(acc, gyro, flags, rpar, rstate):
    """Reconstruct clipped samples of one block in place: acc (n, 2, 3) m/s^2, gyro (n, 2, 3)
    rad/s (fused, each sensor's frame), flags (n, 2) uint16 part bits; rpar from
    :func:`make_params`, rstate from :func:`new_state` (carried from block to block)."""
    n = acc.shape[0]
    max_gap = int(rpar[R_MAX_GAP])
    buf = np.empty(PRE)
    high = (np.int64(HIGH_BITS[0]), np.int64(HIGH_BITS[1]))
    for i in range(n):
        for s in range(2):
            fl = np.int64(flags[i, s])
            for k in range(2):
                x = acc if k == 0 else gyro
                hb = high[k]
                level = rpar[R_LEVEL + 2 * s + k]
                mask = 0
                if fl & hb:
                    for j in range(3):
                        if abs(x[i, s, j]) >= level:
                            mask |= 1 << j
                how = _part(rstate[s, k], x[i, s], mask, max_gap, buf)
                if how == 1:
                    fl |= RECONSTRUCTED
                    if mask:
                        fl &= ~hb
            flags[i, s] = np.uint16(fl)
