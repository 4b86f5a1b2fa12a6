"""Through a clip: a part's fused value (rate, specific force) while one of its high-range axes
is beyond its range, reconstructed causally from what is still known.

A stage between fusion and the estimator (:meth:`armcapd.fusion.Fusion.step`, and the live
kernel), streaming sample by sample with its own state, so that any cut of a recording into
blocks gives the same output. A part (sensor s, kind acc/gyro; m/s^2 or rad/s, the fused
value in the sensor's frame) is clipped on a sample where fusion set its ``*_HIGH_SAT`` bit;
its clipped high-range axes are those fusion found saturated (``fusion.saturation * range`` or
an ADC rail). A clipped raw axis j is wrong by an unknown amount delta_j along a known
direction of the fused value, ``d_j = G @ M[:, j]`` (the matching onto the low part and the
corrections: the raw axis leaks into every fused one).

Per clip of a part (the method and its reasons: docs/method.md, "Through a clip"):

1. while the clip lasts, the part's samples are output as measured (held at the rails), with
   RECONSTRUCTED set: the pose lags by what the rails cut off;
2. exit: once ``POST`` good samples have followed, quadratics fitted to the ``PRE`` good
   samples before the clip and to those after give each fused axis's value, slope and
   curvature at both ends. The fast event's direction f is what rose into the clip and fell
   out of it (the slopes' difference); the value less its part along f is slow but, for a
   gyroscope, turns with the spin in the sensor's frame: it is interpolated across the clip by
   quintic Hermites (values, slopes, curvatures at both ends) in the frame the spin does not
   turn (the spin's angle from the reconstructed rate, ``SPIN_PASSES`` times in turn).
   Per clipped sample, the measured value plus sum_j delta_j d_j must equal alpha f plus that
   slow part: three equations for alpha and the delta_j (delta_j never on the rails' wrong
   side), a weak prior tying alpha to the Hermite of the whole value where they are not
   separable;
3. catch-up: what the reconstruction adds over the clip (delta_j d_j per sample) is added to the
   sample that completed the exit (value x samples over one sample), each sample's share turned
   back by the body's rotation from it to that sample (a gyroscope's reconstructed rates), so
   that the integrated rotation and velocity after the clip are the reconstruction's.

Flags: on every clipped sample of a reconstructed clip and on its catch-up sample the sensor's
:data:`~armcapd.flags.RECONSTRUCTED` bit is set and its kind's ``*_HIGH_SAT`` bit cleared (the
pose is not INVALID there). A clip longer than ``max_gap`` samples, or one without ``PRE_MIN``
good samples before it, is not reconstructed: its samples keep ``*_HIGH_SAT`` (INVALID in the
pose) from the sample where that became known on. Time is counted in samples (a gap in the
sequence is not seen here).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import flags
from .fusion_kernels import CH_HI, OF_HI, RNG_HI, SC_HI

PRE = 20          # good samples fitted before a clip
PRE_MIN = 3       # at least this many, else the clip is not reconstructed
POST = 12         # good samples fitted after a clip (the catch-up's delay)
MAX_GAP = 256     # the longest clip the state can hold, samples
LAMBDA = 1e-4     # weight of the prior alpha ~ the Hermite of the whole value, against the data
SPIN_PASSES = 3   # the spin's angle and the rate it turns, solved in turn this many times

HIGH_BITS = (flags.ACC_HIGH_SAT, flags.GYRO_HIGH_SAT)
RECONSTRUCTED = flags.RECONSTRUCTED

# rpar: per part (s, k) the directions d_j (3 x 3, column j = d_j), then max_gap (samples)
R_DIR = 0                        # (2, 2, 3, 3) -> 36 values
R_MAX_GAP = 36
R_DT = 37                        # the sample period, s
N_RPAR = 38

# per-part state, rstate[s, k, :]
T_MODE = 0            # 0 normal, 1 in a clip (or its exit), 2 given up (until good again)
T_HN = 1              # good samples in the history (<= PRE)
T_HPOS = 2            # next slot of the history ring
T_GAP = 3             # samples since the clip's entry (clipped and good ones)
T_POST = 4            # good samples in a row since the last clipped one
T_V0, T_S0, T_C0 = 5, 8, 11   # the entry's quadratics (3 axes each, at the last good sample)
T_HIST = 14                                 # PRE x 3 values
T_POSTV = T_HIST + 3 * PRE                  # POST x 3 values
N_GAP = MAX_GAP + POST                      # a clip and its exit
T_MEAS = T_POSTV + 3 * POST                 # N_GAP x 3: what was measured (and output)
T_MASK = T_MEAS + 3 * N_GAP                 # N_GAP: bit j raw axis j clipped, bit 3 + j negative
N_STATE = T_MASK + N_GAP


def new_state() -> np.ndarray:
    """A fresh state (no history, no clip): (2 sensors, 2 kinds, N_STATE) float64."""
    return np.zeros((2, 2, N_STATE))


def make_params(directions, max_gap: int, rate_hz: float) -> np.ndarray:
    """rpar from directions (2 sensors, 2 kinds acc/gyro, 3, 3: column j the fused value's change
    per unit of raw high-range axis j, i.e. corrections gain @ matching M) and max_gap (samples,
    at most MAX_GAP; 0 turns the reconstruction off) and the sampling rate (Hz)."""
    if not 0 <= max_gap <= MAX_GAP:
        raise ValueError(f"max_gap must be within 0..{MAX_GAP} samples, got {max_gap}")
    p = np.zeros(N_RPAR)
    p[R_DIR:R_DIR + 36] = np.asarray(directions, dtype=np.float64).ravel()
    p[R_MAX_GAP] = max_gap
    p[R_DT] = 1.0 / rate_hz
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
def _solve(A, b, n):
    """Solve A[:n, :n] x = b[:n] by Gaussian elimination with partial pivoting (in place);
    returns False where singular."""
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if abs(A[p, c]) < 1e-300:
            return False
        if p != c:
            for k in range(n):
                A[c, k], A[p, k] = A[p, k], A[c, k]
            b[c], b[p] = b[p], b[c]
        for r in range(c + 1, n):
            m = A[r, c] / A[c, c]
            for k in range(c, n):
                A[r, k] -= m * A[c, k]
            b[r] -= m * b[c]
    for c in range(n - 1, -1, -1):
        x = b[c]
        for k in range(c + 1, n):
            x -= A[c, k] * b[k]
        b[c] = x / A[c, c]
    return True


@njit(cache=True, nogil=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True, nogil=True)
def _turn(f, v, th):
    """v (3,) turned by th (rad) about the unit f."""
    c, s = np.cos(th), np.sin(th)
    return v * c + _cross(f, v) * s + f * ((f[0] * v[0] + f[1] * v[1] + f[2] * v[2]) * (1.0 - c))


@njit(cache=True, nogil=True)
def _expm(v):
    """The rotation matrix of the rotation vector v (3,) (rad)."""
    th = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / (th * th)) * _mat(K, K)


@njit(cache=True, nogil=True)
def _mat(A, B):
    """A @ B for 3x3 arrays."""
    C = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True, nogil=True)
def _unspun(f, p, ps, pc, w, dw, th):
    """The slow part's value, slope and curvature (per sample) in the frame not spun by the fast
    rotation: p, ps, pc those in the sensor's frame, w, dw the spin per sample and its change
    per sample (rad), th the spin so far (rad)."""
    fp = _cross(f, p)
    q = _turn(f, p, th)
    qs = _turn(f, ps + w * fp, th)
    qc = _turn(f, pc + 2.0 * w * _cross(f, ps) + dw * fp + w * w * _cross(f, fp), th)
    return q, qs, qc


@njit(cache=True, nogil=True)
def _sample(mask, meas, pp, ah, f, dirs, A, b, col, which):
    """Solve one clipped sample: meas (3,) + sum_j delta_j d_j = alpha f + pp, the prior
    alpha ~ ah; returns n (the unknowns, 0 if singular), the solution in b (alpha, delta...),
    the raw axes in which."""
    n = 1
    for j in range(3):
        col[0, j] = -f[j]
    for a in range(3):
        if mask & (1 << a):
            for j in range(3):
                col[n, j] = dirs[j, a]
            which[n - 1] = a
            n += 1
    for u in range(n):                               # normal equations, the prior on alpha
        for w in range(n):
            A[u, w] = col[u, 0] * col[w, 0] + col[u, 1] * col[w, 1] + col[u, 2] * col[w, 2]
        b[u] = (col[u, 0] * (pp[0] - meas[0]) + col[u, 1] * (pp[1] - meas[1])
                + col[u, 2] * (pp[2] - meas[2]))
    A[0, 0] += LAMBDA
    b[0] += LAMBDA * ah
    return n if _solve(A, b, n) else 0


@njit(cache=True, nogil=True)
def _exit(st, g, dirs, spin_dt, buf):
    """The reconstruction of the clip's samples 0 .. g - POST (in st's records), once its POST
    good samples are in: returns the catch-up (3,), value x samples. ``spin_dt``: the sample
    period (s) for a gyroscope (the slow part spins with the fast rotation), 0 otherwise."""
    v0, s0, c0 = st[T_V0:T_V0 + 3], st[T_S0:T_S0 + 3], st[T_C0:T_C0 + 3]
    v1, s1, c1 = np.empty(3), np.empty(3), np.empty(3)
    for j in range(3):
        for i in range(POST):
            buf[i] = st[T_POSTV + 3 * i + j]
        v1[j], s1[j], c1[j] = quad_end(buf, POST)
    H = g + 2.0 - POST                               # the first post sample's tau
    ng = g + 1 - POST                                # the clip's samples (tau = 1 .. H - 1)
    # the fast event's direction: what rises into the clip and falls out of it (else the
    # ends' mean direction)
    f = s0 - s1
    nf = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if nf * H < 1e-3 * np.sqrt(v0[0] * v0[0] + v0[1] * v0[1] + v0[2] * v0[2]):
        f = v0 + v1
        nf = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    if nf > 0.0:
        f /= nf
    p0, ps0, pc0 = _off(f, v0), _off(f, s0), _off(f, c0)   # the slow part at both ends
    p1, ps1, pc1 = _off(f, v1), _off(f, s1), _off(f, c1)
    fv0, fs0 = f[0] * v0[0] + f[1] * v0[1] + f[2] * v0[2], f[0] * s0[0] + f[1] * s0[1] + f[2] * s0[2]
    fv1, fs1 = f[0] * v1[0] + f[1] * v1[1] + f[2] * v1[2], f[0] * s1[0] + f[1] * s1[1] + f[2] * s1[2]
    A = np.empty((4, 4))
    b = np.empty(4)
    col = np.empty((4, 3))
    which = np.empty(3, np.int64)
    alpha = np.empty(ng + 2)                         # the fast rate at tau = 0 .. H
    phi = np.zeros(ng + 2)                           # the spin at tau (rad)
    delta = np.zeros((ng, 3))
    alpha[0], alpha[ng + 1] = fv0, fv1
    for m in range(ng):
        alpha[m + 1] = (f[0] * st[T_MEAS + 3 * m] + f[1] * st[T_MEAS + 3 * m + 1]
                        + f[2] * st[T_MEAS + 3 * m + 2])
    passes = SPIN_PASSES if spin_dt > 0.0 else 1
    for it in range(passes):
        if spin_dt > 0.0:
            for m in range(1, ng + 2):
                phi[m] = phi[m - 1] + 0.5 * (alpha[m - 1] + alpha[m]) * spin_dt
        q0, qs0, qc0 = _unspun(f, p0, ps0, pc0, fv0 * spin_dt, fs0 * spin_dt, 0.0)
        q1, qs1, qc1 = _unspun(f, p1, ps1, pc1, fv1 * spin_dt, fs1 * spin_dt, phi[ng + 1])
        for m in range(ng):
            mask = int(st[T_MASK + m])
            if mask & 7 == 0:
                continue
            tau = m + 1.0
            q = np.empty(3)
            for j in range(3):
                q[j] = hermite5(q0[j], qs0[j], qc0[j], q1[j], qs1[j], qc1[j], H, tau)
            pp = _turn(f, q, -phi[m + 1])
            ah = 0.0                                 # alpha from the whole value's Hermite
            for j in range(3):
                ah += f[j] * hermite5(v0[j], s0[j], c0[j], v1[j], s1[j], c1[j], H, tau)
            n = _sample(mask, st[T_MEAS + 3 * m:T_MEAS + 3 * m + 3], pp, ah, f, dirs, A, b,
                        col, which)
            if n == 0:
                continue
            for j in range(3):
                delta[m, j] = 0.0
            for u in range(1, n):
                a = which[u - 1]
                sign = -1.0 if mask & (8 << a) else 1.0
                delta[m, a] = sign * max(sign * b[u], 0.0)   # the truth is beyond the rail
            r = 0.0
            for j in range(3):
                x = st[T_MEAS + 3 * m + j]
                for a in range(3):
                    x += delta[m, a] * dirs[j, a]
                r += f[j] * x
            alpha[m + 1] = r
    # each sample's missing rate carried to the catch-up's sample c, turned back by the body's
    # rotation between them (rotations about different axes do not commute): Q_m, the product
    # of the rates' steps m + 1 .. c, built backwards (for a gyroscope; else not turned)
    catch = np.zeros(3)
    miss = np.empty(3)
    Q = np.eye(3)
    w = np.empty(3)
    for m in range(g, -1, -1):
        if m < ng:
            for j in range(3):
                miss[j] = (delta[m, 0] * dirs[j, 0] + delta[m, 1] * dirs[j, 1]
                           + delta[m, 2] * dirs[j, 2])
            for j in range(3):                       # += Q^T miss
                catch[j] += Q[0, j] * miss[0] + Q[1, j] * miss[1] + Q[2, j] * miss[2]
        if spin_dt > 0.0:
            for j in range(3):
                w[j] = st[T_MEAS + 3 * m + j] * spin_dt
                if m < ng:
                    w[j] += miss[j] * spin_dt
            Q = _mat(_expm(w), Q)
    return catch


@njit(cache=True, nogil=True)
def _part(st, v, mask, dirs, max_gap, spin_dt, buf):
    """One sample of one part, v (3,) in place, mask its clipped raw axes (bit j, bit 3 + j
    where negative): returns 0 untouched, 1 reconstructed (or carrying the catch-up), 2 not
    reconstructable."""
    clipped = mask & 7
    mode = st[T_MODE]
    if mode == 2.0:                                   # given up: wait for good samples
        if clipped:
            return 2
        st[T_MODE] = 0.0
        st[T_HN] = 0.0
        mode = 0.0
    if mode == 0.0:
        if not clipped:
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
    if clipped and g >= max_gap:                     # too long: not reconstructed
        st[T_MODE] = 2.0
        return 2
    if not clipped and g >= max_gap + POST - 1:
        st[T_MODE] = 0.0
        st[T_HN] = 0.0
        _push(st, v)
        return 0
    for j in range(3):
        st[T_MEAS + 3 * g + j] = v[j]
    st[T_MASK + g] = mask
    st[T_GAP] = g + 1.0
    if clipped:
        st[T_POST] = 0.0
        return 1
    npost = int(st[T_POST])
    for j in range(3):
        st[T_POSTV + 3 * npost + j] = v[j]
    st[T_POST] = npost + 1.0
    if npost + 1 < POST:
        return 0
    catch = _exit(st, g, dirs, spin_dt, buf)                  # the exit: reconstruction, catch-up
    for j in range(3):
        v[j] += catch[j]
    st[T_MODE] = 0.0
    st[T_HN] = 0.0
    st[T_HPOS] = 0.0
    for i in range(POST):
        _push(st, st[T_POSTV + 3 * i:T_POSTV + 3 * i + 3])
    return 1


@njit(cache=True, nogil=True)
def reconstruct(counts, ints, par, sat_frac, cmax, acc, gyro, flags, rpar, rstate):
    """Reconstruct the clipped samples of one block in place.

    counts (n, ch) the block's ADC counts and ints, par, sat_frac, cmax fusion's (see
    :mod:`armcapd.fusion_kernels`: which high-range axes clipped); acc (n, 2, 3) m/s^2 and gyro
    (n, 2, 3) rad/s fused, each sensor's frame; flags (n, 2) uint16 part bits; rpar from
    :func:`make_params`, rstate from :func:`new_state` (carried from block to block).
    """
    n = acc.shape[0]
    max_gap = int(rpar[R_MAX_GAP])
    dt = rpar[R_DT]
    buf = np.empty(max(PRE, POST))
    dirs = rpar[R_DIR:R_DIR + 36].reshape((2, 2, 3, 3))
    for i in range(n):
        for s in range(2):
            fl = np.int64(flags[i, s])
            for k in range(2):
                x = acc if k == 0 else gyro
                hb = np.int64(HIGH_BITS[k])
                mask = 0
                if fl & hb:
                    lim = sat_frac * par[s, k, RNG_HI]
                    for j in range(3):
                        c = counts[i, ints[s, k, CH_HI + j]]
                        h = c * par[s, k, SC_HI + j] + par[s, k, OF_HI + j]
                        if c == 0 or c == cmax or abs(h) >= lim:
                            mask |= 1 << j
                            if h < 0.0:
                                mask |= 8 << j
                how = _part(rstate[s, k], x[i, s], mask, dirs[s, k], max_gap, dt if k else 0.0, buf)
                if how == 1:
                    fl |= RECONSTRUCTED
                    if mask:
                        fl &= ~hb
            flags[i, s] = np.uint16(fl)
