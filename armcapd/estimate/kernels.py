"""The causal estimator kernel (numba): frame matrices, tare, stills, re-tares, position.

One pure function, :func:`integrate`, runs over a block of samples with the state in and out; the
pose of sample k uses samples up to k only and the output does not depend on how the stream is cut
into blocks. ``run`` and ``process`` call it the same way (through
:class:`armcapd.estimate.estimator.Estimator`).

Units SI: rad/s, m/s^2 (specific force, +g up at rest), m, s. Frames: a sensor's frame is its
low-range gyroscope's axes; ``E = [i j k]`` (columns: the sensor axes in the world) maps sensor
vectors into the world, ``w_world = E @ w_sensor``. World (the tare's): z up, x the horizontal
direction the hand moves when the elbow flexes from the tare pose, y = z x x; origin the upper-arm
sensor at the tare. Sensor 0 is the upper arm, 1 the forearm.

Orientation: per step, the body rates are interpolated by the quadratic through the last three
samples (the line through the last two right after a start), and the step's rotation vector is its
Magnus expansion to second order, ``theta = int w + 1/2 int alpha x w`` (alpha the running
integral of w), applied with the exact exponential map; the frames are re-orthonormalised
every ORTHO_EVERY samples (a product of rotations drifts by ~1e-16 per step in rounding). A gap
of k-1 missing samples (``dseq = k``) is one step of k sample periods on the same interpolation.

Position: the upper-arm sensor's specific force rotated into the world plus ``(0, 0, -g)``,
integrated twice by the trapezoid rule. The velocity is held at zero in a still once it has
lasted two windows, if the velocity is below V_ZUPT then, else once it has lasted ``n_min`` (a
pause of the arm while the body carries it looks still for a moment), and when such a still ends it restarts from the integral of the acceleration over
the window (the motion may have begun there, below the thresholds).

Stills: a sample is still when, over the trailing ``window`` samples, every bias-corrected rate of
both sensors is below the gyro threshold (before the tare, whose biases are not known yet: every
rate within the threshold of the trailing window's mean rate, so a steady rotation at the very
start would pass for a still), each sensor's mean specific force is within the
accelerometer threshold of g in magnitude and, once tared, the upper-arm sensor's acceleration in
the world (its specific force rotated by the previous sample's E1, minus g) changes by less than
the accelerometer threshold across the window (mean of the newer half minus mean of the older
half: a constant offset, gravity leaking through a tilt error, does not count). A still is taken to begin ``window - 1`` samples before it is
detected. The tare is the first still met while waiting for one (at the start, after
:func:`request <armcapd.estimate.estimator.Estimator.request_tare>`, after a reconnect); it averages
the rates (gyro bias) and specific forces (tilt) over the still's first ``n_tare`` samples, and the
rows up to its last sample are nan. A still that reaches ``n_min`` samples after motion re-tares
each sensor's tilt (heading kept) from its mean specific force over the still's last ``n_tare``
samples (the whole still when it is shorter than ``n_tare + window``), flag RETARE.

Flags (armcapd.flags), per row: both sensors' part bits ORed; INVALID where a high-range part
saturated or a value was not finite; GAP after missing samples; STILL; RETARE; NO_TARE before a
tare is under way, IN_TARE during it (both with nan values); HEADING_FALLBACK on every row of a
tare that used the paper's heading rule; RECONNECTED (set by the estimator) until the next tare.

Layouts: ``params`` (float64, :func:`make_params`) and ``state`` (float64, :func:`new_state`) are
indexed by the ``P_*`` and ``S_*`` offsets below; frame matrices are stored row-major.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd import flags as _flags
from armcapd.estimate import pose as _pose

G = 9.80665  # m/s^2, standard gravity

# --- params layout -------------------------------------------------------------------------
P_RATE = 0      # sample rate, Hz
P_E1 = 1        # elbow axis in sensor 1's frame (3), unit
P_E2 = 4        # elbow axis in sensor 2's frame (3), unit
P_L1 = 7        # upper-arm link direction (shoulder -> elbow) in sensor 1's frame (3), unit
P_L2 = 10       # forearm link direction (elbow -> wrist) in sensor 2's frame (3), unit
P_LEN1 = 13     # upper-arm link length l1, m
P_LEN2 = 14     # forearm link length l2, m
P_D1 = 15       # distance of the upper-arm sensor from the shoulder, m
P_GYRO = 16     # still threshold on |w|, rad/s
P_ACC = 17      # still threshold on ||mean f| - g|, m/s^2
P_NWIN = 18     # still window, samples
P_NMIN = 19     # a still this long (samples) after motion re-tares
P_NTARE = 20    # the tare averages this many samples
P_RETARE = 21   # 1: re-tare in stills after motion, 0: never
P_NZUPT = 22    # the velocity is held at zero once a still has lasted this many samples
P_SIZE = 23

# --- state layout --------------------------------------------------------------------------
S_E1 = 0        # E1, row-major (9)
S_E2 = 9        # E2, row-major (9)
S_W1 = 18       # raw rates of the previous sample, both sensors (6)
S_W2 = 24       # raw rates of the sample before that (6)
S_HP = 30       # length of the previous step, s
S_NHIST = 31    # previous samples available to the interpolation (0, 1, 2)
S_BIAS = 32     # gyro biases from the tare, both sensors (6), rad/s
S_POS = 38      # upper-arm sensor position (3), m
S_VEL = 41      # its velocity (3), m/s
S_ACC = 44      # its acceleration at the previous sample (3), m/s^2
S_TARE = 47     # 0: waiting for a still, 1: tare under way, 2: tared
S_TAREN = 48    # samples averaged so far in the tare
S_TSUM = 49     # tare sums: raw rates (6), specific forces (6)
S_CALM = 61     # consecutive samples whose rates are below the threshold
S_STILLN = 62   # samples in the current still, counted from its beginning (0: not still)
S_MOVED = 63    # 1: motion since the last tare or re-tare
S_SSUM = 64     # sums of the specific forces over the re-tare's part of the current still (6)
S_PERSIST = 70  # flags set on every row until the next tare (RECONNECTED, HEADING_FALLBACK)
S_PEND = 71     # sample periods of skipped (non-finite) samples not yet integrated
S_RI = 72       # next write index of the ring
S_RN = 73       # samples in the ring
S_NSAMP = 74    # samples seen
S_NSTILL = 75   # stills begun
S_NRETARE = 76  # re-tares applied
S_NTARES = 77   # tares done
S_SCOUNT = 78   # samples in those sums
S_RSUM = 79     # sums over the ring (RING_STRIDE)
S_HSUM = 94     # sum of the world accelerations (ring values 12..14) over its newest half (3)
S_ZUPT = 97     # 1: the velocity was held at zero at the previous sample
S_RING = 98     # ring of the last ``window`` samples, RING_STRIDE values each: raw rates (6),
                # specific forces (6), the upper-arm sensor's acceleration in the world (3; 0
                # before the tare)
RING_STRIDE = 15

TARE_NONE, TARE_RUNNING, TARE_DONE = 0, 1, 2
ORTHO_EVERY = 8  # samples between re-orthonormalisations of the frames
V_ZUPT = 0.1     # m/s: a still younger than n_min holds the velocity at zero only from below this
FALLBACK_SIN = math.sin(math.radians(10.0))  # elbow axis within 10 deg of vertical

# flag bits and pose columns as compile-time constants
NO_TARE = _flags.NO_TARE
IN_TARE = _flags.IN_TARE
STILL = _flags.STILL
RETARE = _flags.RETARE
GAP = _flags.GAP
HEADING_FALLBACK = _flags.HEADING_FALLBACK
INVALID = _flags.INVALID
RECONNECTED = _flags.RECONNECTED
SATURATION_INVALID = _flags.SATURATION_INVALID
WIDTH = _pose.WIDTH
C_T = _pose.T
C_ELBOW = _pose.ELBOW
C_FLAGS = _pose.FLAGS
C_UPPER = _pose.UPPER.start
C_FORE = _pose.FORE.start
C_SENSOR1 = _pose.SENSOR1.start
C_SHOULDER = _pose.SHOULDER.start
C_ELBOW_POS = _pose.ELBOW_POS.start
C_WRIST = _pose.WRIST.start
C_E1 = _pose.E1.start
C_E2 = _pose.E2.start


def make_params(rate, e1, e2, L1, L2, l1, l2, d1, gyro_dps, acc_g, window_s, min_s, tare_s,
                retare) -> np.ndarray:
    """The params array: rate Hz; e1, e2, L1, L2 unit vectors in their sensors' frames; l1, l2, d1
    m; still thresholds deg/s and g, durations s (rounded to samples; the tare and the re-tare
    still last at least the window); retare bool."""
    p = np.zeros(P_SIZE)
    p[P_RATE] = rate
    for off, v in ((P_E1, e1), (P_E2, e2), (P_L1, L1), (P_L2, L2)):
        v = np.asarray(v, dtype=float)
        p[off:off + 3] = v / np.linalg.norm(v)
    p[P_LEN1], p[P_LEN2], p[P_D1] = l1, l2, d1
    p[P_GYRO] = math.radians(gyro_dps)
    p[P_ACC] = acc_g * G
    nwin = max(1, round(window_s * rate))
    p[P_NWIN] = nwin
    p[P_NMIN] = max(nwin, round(min_s * rate))
    p[P_NTARE] = max(nwin, round(tare_s * rate))
    p[P_RETARE] = 1.0 if retare else 0.0
    p[P_NZUPT] = 2 * nwin
    return p


def new_state(params) -> np.ndarray:
    """A fresh state for ``params``: no tare, no history."""
    return np.zeros(S_RING + RING_STRIDE * int(params[P_NWIN]))


@njit(cache=True, nogil=True, inline='always')
def _rotvec(wa, wb, wc, h, ih, ihp, iden, quadratic):
    """Rotation vector (rad, body frame) of the step from t_b to t_c = t_b + h, from the rates
    wa at t_b - hp, wb at t_b and wc at t_c (rad/s): the second-order Magnus expansion of the
    quadratic through the three (``quadratic``) or of the line through the last two.
    ih = 1/h, ihp = 1/hp, iden = 1/(h + hp)."""
    a0, a1, a2 = wb[0], wb[1], wb[2]
    f0 = (wc[0] - a0) * ih
    f1 = (wc[1] - a1) * ih
    f2 = (wc[2] - a2) * ih
    if quadratic:
        c0 = (f0 - (a0 - wa[0]) * ihp) * iden
        c1 = (f1 - (a1 - wa[1]) * ihp) * iden
        c2 = (f2 - (a2 - wa[2]) * ihp) * iden
    else:
        c0 = c1 = c2 = 0.0
    b0, b1, b2 = f0 - c0 * h, f1 - c1 * h, f2 - c2 * h
    # w(tau) = a + b tau + c tau^2 on [0, h]
    h2 = h * h
    i1, i2, i3 = h, h2 * 0.5, h2 * h / 3.0
    k3, k4, k5 = h2 * h / 12.0, h2 * h2 / 12.0, h2 * h2 * h / 60.0
    r0 = a0 * i1 + b0 * i2 + c0 * i3
    r1 = a1 * i1 + b1 * i2 + c1 * i3
    r2 = a2 * i1 + b2 * i2 + c2 * i3
    # 1/2 int alpha x w = (a x b) h^3/12 + (a x c) h^4/12 + (b x c) h^5/60
    r0 += (a1 * b2 - a2 * b1) * k3 + (a1 * c2 - a2 * c1) * k4 + (b1 * c2 - b2 * c1) * k5
    r1 += (a2 * b0 - a0 * b2) * k3 + (a2 * c0 - a0 * c2) * k4 + (b2 * c0 - b0 * c2) * k5
    r2 += (a0 * b1 - a1 * b0) * k3 + (a0 * c1 - a1 * c0) * k4 + (b0 * c1 - b1 * c0) * k5
    return r0, r1, r2


@njit(cache=True, nogil=True, inline='always')
def _rotate_body(E, r0, r1, r2):
    """E <- E exp([r]x) (Rodrigues), E row-major (9), r the body-frame rotation vector, rad."""
    th2 = r0 * r0 + r1 * r1 + r2 * r2
    if th2 < 0.0625:  # |r| < 0.25 rad: the series, truncation below 1e-17
        s = 1.0 + th2 * (-1.0 / 6.0 + th2 * (1.0 / 120.0 + th2 * (-1.0 / 5040.0 + th2 * (
            1.0 / 362880.0 - th2 / 39916800.0))))
        c = 0.5 + th2 * (-1.0 / 24.0 + th2 * (1.0 / 720.0 + th2 * (-1.0 / 40320.0 + th2 * (
            1.0 / 3628800.0 - th2 / 479001600.0))))
    else:
        th = math.sqrt(th2)
        s = math.sin(th) / th
        c = (1.0 - math.cos(th)) / th2
    # R = I + s K + c K^2, K = [r]x
    R00 = 1.0 - c * (r1 * r1 + r2 * r2)
    R11 = 1.0 - c * (r0 * r0 + r2 * r2)
    R22 = 1.0 - c * (r0 * r0 + r1 * r1)
    R01 = c * r0 * r1 - s * r2
    R10 = c * r0 * r1 + s * r2
    R02 = c * r0 * r2 + s * r1
    R20 = c * r0 * r2 - s * r1
    R12 = c * r1 * r2 - s * r0
    R21 = c * r1 * r2 + s * r0
    for i in range(3):
        x, y, z = E[3 * i], E[3 * i + 1], E[3 * i + 2]
        E[3 * i] = x * R00 + y * R10 + z * R20
        E[3 * i + 1] = x * R01 + y * R11 + z * R21
        E[3 * i + 2] = x * R02 + y * R12 + z * R22


@njit(cache=True, nogil=True)
def _orthonormalize(E):
    """One symmetric step E <- E (3 I - E^T E) / 2 (E row-major, 9): removes the rounding drift
    of the products of rotations, keeping E closest to the rotation it drifted from."""
    m00 = E[0] * E[0] + E[3] * E[3] + E[6] * E[6]
    m11 = E[1] * E[1] + E[4] * E[4] + E[7] * E[7]
    m22 = E[2] * E[2] + E[5] * E[5] + E[8] * E[8]
    m01 = E[0] * E[1] + E[3] * E[4] + E[6] * E[7]
    m02 = E[0] * E[2] + E[3] * E[5] + E[6] * E[8]
    m12 = E[1] * E[2] + E[4] * E[5] + E[7] * E[8]
    n00, n11, n22 = 1.5 - 0.5 * m00, 1.5 - 0.5 * m11, 1.5 - 0.5 * m22
    n01, n02, n12 = -0.5 * m01, -0.5 * m02, -0.5 * m12
    for i in range(3):
        x, y, z = E[3 * i], E[3 * i + 1], E[3 * i + 2]
        E[3 * i] = x * n00 + y * n01 + z * n02
        E[3 * i + 1] = x * n01 + y * n11 + z * n12
        E[3 * i + 2] = x * n02 + y * n12 + z * n22


@njit(cache=True, nogil=True)
def _tare_frame(E, f, e, fallback):
    """E (row-major, 9) from the mean specific force f (sensor frame) and the elbow axis e
    (sensor frame, unit): rows x', y', z' = the world axes in sensor coordinates, z' = f/|f|;
    x' along z' x (horizontal part of e), or with ``fallback`` along the horizontal part of the
    sensor's i axis (its j axis if i is vertical)."""
    nf = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    z0, z1, z2 = f[0] / nf, f[1] / nf, f[2] / nf
    if fallback:
        if abs(z0) < 0.999:
            x0, x1, x2 = 1.0 - z0 * z0, -z0 * z1, -z0 * z2
        else:
            x0, x1, x2 = -z1 * z0, 1.0 - z1 * z1, -z1 * z2
    else:
        d = e[0] * z0 + e[1] * z1 + e[2] * z2
        u0, u1, u2 = e[0] - d * z0, e[1] - d * z1, e[2] - d * z2
        x0, x1, x2 = z1 * u2 - z2 * u1, z2 * u0 - z0 * u2, z0 * u1 - z1 * u0
    nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    E[0], E[1], E[2] = x0, x1, x2
    E[3], E[4], E[5] = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    E[6], E[7], E[8] = z0, z1, z2


@njit(cache=True, nogil=True)
def _horizontal_sin(f, e):
    """|horizontal part| of the unit axis e, vertical along f (both in the sensor frame)."""
    nf = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    d = (e[0] * f[0] + e[1] * f[1] + e[2] * f[2]) / nf
    return math.sqrt(max(0.0, 1.0 - d * d))


@njit(cache=True, nogil=True)
def _level(E, f):
    """Re-tare tilt, heading kept: E <- R E, R the smallest rotation taking E f / |E f| onto +z."""
    u0 = E[0] * f[0] + E[1] * f[1] + E[2] * f[2]
    u1 = E[3] * f[0] + E[4] * f[1] + E[5] * f[2]
    u2 = E[6] * f[0] + E[7] * f[1] + E[8] * f[2]
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / nu, u1 / nu, u2 / nu
    if u2 <= -0.999999:
        return
    # a = u x z, R = I + [a]x + [a]x^2 / (1 + u.z)
    a0, a1 = u1, -u0
    q = 1.0 / (1.0 + u2)
    R00, R01, R02 = 1.0 - q * a1 * a1, q * a0 * a1, a1
    R10, R11, R12 = q * a0 * a1, 1.0 - q * a0 * a0, -a0
    R20, R21, R22 = -a1, a0, 1.0 - q * (a0 * a0 + a1 * a1)
    for j in range(3):
        x, y, z = E[j], E[3 + j], E[6 + j]
        E[j] = R00 * x + R01 * y + R02 * z
        E[3 + j] = R10 * x + R11 * y + R12 * z
        E[6 + j] = R20 * x + R21 * y + R22 * z


@njit(cache=True, nogil=True)
def _ring_resum(state, nwin, ri):
    """Recompute the ring's sums exactly (no rounding drift); ri the next write index."""
    for j in range(RING_STRIDE):
        s = 0.0
        for i in range(nwin):
            s += state[S_RING + RING_STRIDE * i + j]
        state[S_RSUM + j] = s
    for j in range(3):
        s = 0.0
        for i in range(1, nwin // 2 + 1):
            s += state[S_RING + RING_STRIDE * ((ri - i) % nwin) + 12 + j]
        state[S_HSUM + j] = s


@njit(cache=True, nogil=True, inline='always')
def _tare_quiet(state, nwin, gthr2, athr):
    """True while the tare's still stays quiet: each sensor's rates and specific force over the
    trailing window within the still thresholds of their means since the tare began (a pause
    of the rotation while the arm still accelerates, or a rotation still slowing, is no tare)."""
    irn = 1.0 / nwin
    itn = 1.0 / state[S_TAREN]
    for s in range(2):
        qg = 0.0
        qa = 0.0
        for j in range(3):
            o = 3 * s + j
            v = state[S_RSUM + o] * irn - state[S_TSUM + o] * itn
            qg += v * v
            v = state[S_RSUM + 6 + o] * irn - state[S_TSUM + 6 + o] * itn
            qa += v * v
        if qg >= gthr2 or qa >= athr * athr:
            return False
    return True


@njit(cache=True, nogil=True)
def integrate(t, dseq, gyro, acc, part_flags, params, state, out):
    """Run the estimator over one block, in place on ``state``, writing ``out``.

    t (n,) s; dseq (n,) int64 samples since the previous one (1; k after k-1 missing); gyro (n, 2, 3)
    rad/s and acc (n, 2, 3) m/s^2 in each sensor's frame; part_flags (n, 2) uint16 (armcapd.flags);
    params, state as documented above; out (n, pose.WIDTH) float64 pose rows (nan before the tare).
    A sample with a non-finite value is skipped like a missing one (INVALID; its period joins the
    next step) and restarts the still detection.
    """
    n = t.shape[0]
    rate = params[P_RATE]
    gthr2 = params[P_GYRO] * params[P_GYRO]
    athr = params[P_ACC]
    nwin = int(params[P_NWIN])
    half = nwin // 2
    nmin = params[P_NMIN]
    nzupt = params[P_NZUPT]
    ntare = params[P_NTARE]
    retare_on = params[P_RETARE] != 0.0
    l1, l2, d1 = params[P_LEN1], params[P_LEN2], params[P_D1]
    e1 = params[P_E1:P_E1 + 3]
    e2 = params[P_E2:P_E2 + 3]
    L1 = params[P_L1:P_L1 + 3]
    L2 = params[P_L2:P_L2 + 3]
    E1 = state[S_E1:S_E1 + 9]
    E2 = state[S_E2:S_E2 + 9]
    wa = np.empty(3)
    wb = np.empty(3)
    wc = np.empty(3)
    was_zupt = False
    zupt = False
    fm = np.empty(3)
    for k in range(n):
        fl = np.int64(part_flags[k, 0]) | np.int64(part_flags[k, 1])
        if fl & SATURATION_INVALID:
            fl |= INVALID
        ds = dseq[k]
        if ds > 1:
            fl |= GAP
        state[S_NSAMP] += 1.0
        finite = True
        for s in range(2):
            for j in range(3):
                if not (math.isfinite(gyro[k, s, j]) and math.isfinite(acc[k, s, j])):
                    finite = False
        tare = int(state[S_TARE])
        still = False
        tared_now = False
        h = (ds + state[S_PEND]) / rate
        if not finite:
            fl |= INVALID
            state[S_PEND] += ds
            state[S_CALM] = 0.0
            state[S_RN] = 0.0
            state[S_RI] = 0.0
            for o in range(RING_STRIDE):
                state[S_RSUM + o] = 0.0
            for o in range(3):
                state[S_HSUM + o] = 0.0
            state[S_STILLN] = 0.0
            state[S_ZUPT] = 0.0
            state[S_MOVED] = 1.0
            if tare == TARE_RUNNING:
                tare = TARE_NONE
        else:
            state[S_PEND] = 0.0
            # ring of the last nwin samples and its sums
            ri = int(state[S_RI])
            base = S_RING + RING_STRIDE * ri
            full = state[S_RN] >= nwin
            if full:
                for o in range(RING_STRIDE):
                    state[S_RSUM + o] -= state[base + o]
            for s in range(2):
                for j in range(3):
                    o = 3 * s + j
                    state[base + o] = gyro[k, s, j]
                    state[base + 6 + o] = acc[k, s, j]
            for j in range(3):
                state[base + 12 + j] = 0.0
                if tare == TARE_DONE:
                    state[base + 12 + j] = (E1[3 * j] * acc[k, 0, 0] + E1[3 * j + 1] * acc[k, 0, 1]
                                            + E1[3 * j + 2] * acc[k, 0, 2])
            state[base + 14] -= G if tare == TARE_DONE else 0.0
            for o in range(RING_STRIDE):
                state[S_RSUM + o] += state[base + o]
            if half >= 1:
                drop = S_RING + RING_STRIDE * ((ri - half) % nwin) + 12
                for j in range(3):
                    state[S_HSUM + j] += state[base + 12 + j]
                    if state[S_RN] >= half:
                        state[S_HSUM + j] -= state[drop + j]
            ri += 1
            if ri == nwin:
                ri = 0
            state[S_RI] = ri
            if not full:
                state[S_RN] += 1.0
            if ri == 0 and state[S_RN] >= nwin:
                _ring_resum(state, nwin, ri)
            # still test: rates against the tare's biases, before it against the window's mean
            calm = True
            irn = 1.0 / state[S_RN]
            for s in range(2):
                q = 0.0
                for j in range(3):
                    if tare == TARE_DONE:
                        v = gyro[k, s, j] - state[S_BIAS + 3 * s + j]
                    else:
                        v = gyro[k, s, j] - state[S_RSUM + 3 * s + j] * irn
                    q += v * v
                if q >= gthr2:
                    calm = False
            state[S_CALM] = state[S_CALM] + 1.0 if calm else 0.0
            if state[S_CALM] >= nwin and state[S_RN] >= nwin:
                still = True
                for s in range(2):
                    q = 0.0
                    for j in range(3):
                        v = state[S_RSUM + 6 + 3 * s + j] / nwin
                        q += v * v
                    if abs(math.sqrt(q) - G) >= athr:
                        still = False
                if tare == TARE_DONE and half >= 1:
                    q = 0.0
                    for j in range(3):
                        hs = state[S_HSUM + j]
                        v = hs / half - (state[S_RSUM + 12 + j] - hs) / (nwin - half)
                        q += v * v
                    if q >= athr * athr:
                        still = False
            # orientation
            if tare == TARE_DONE and state[S_NHIST] >= 1:
                quadratic = state[S_NHIST] >= 2
                ih = 1.0 / h
                ihp = 1.0 / state[S_HP] if quadratic else 0.0
                iden = 1.0 / (h + state[S_HP]) if quadratic else 0.0
                for s in range(2):
                    for j in range(3):
                        bj = state[S_BIAS + 3 * s + j]
                        wa[j] = state[S_W2 + 3 * s + j] - bj
                        wb[j] = state[S_W1 + 3 * s + j] - bj
                        wc[j] = gyro[k, s, j] - bj
                    r0, r1, r2 = _rotvec(wa, wb, wc, h, ih, ihp, iden, quadratic)
                    _rotate_body(E1 if s == 0 else E2, r0, r1, r2)
                if int(state[S_NSAMP]) % ORTHO_EVERY == 0:
                    _orthonormalize(E1)
                    _orthonormalize(E2)
            for o in range(6):
                state[S_W2 + o] = state[S_W1 + o]
                state[S_W1 + o] = gyro[k, o // 3, o % 3]
            state[S_HP] = h
            if state[S_NHIST] < 2:
                state[S_NHIST] += 1.0
            # the current still
            was_zupt = state[S_ZUPT] != 0.0
            if still:
                if state[S_STILLN] == 0.0:
                    state[S_STILLN] = nwin
                    state[S_NSTILL] += 1.0
                    state[S_SCOUNT] = nwin
                    for o in range(6):
                        state[S_SSUM + o] = state[S_RSUM + 6 + o]
                else:
                    state[S_STILLN] += 1.0
                    if state[S_STILLN] == nmin - ntare + 1:  # the re-tare's part begins
                        state[S_SCOUNT] = 0.0
                        for o in range(6):
                            state[S_SSUM + o] = 0.0
                    state[S_SCOUNT] += 1.0
                    for o in range(6):
                        state[S_SSUM + o] += acc[k, o // 3, o % 3]
            else:
                state[S_STILLN] = 0.0
                state[S_MOVED] = 1.0
            sn = state[S_STILLN]
            if sn >= nzupt and not was_zupt and sn < nmin:
                q = 0.0
                for j in range(3):
                    q += state[S_VEL + j] * state[S_VEL + j]
                zupt = q < V_ZUPT * V_ZUPT
            else:
                zupt = sn >= nzupt
            state[S_ZUPT] = 1.0 if zupt else 0.0
            # tare
            if tare == TARE_NONE and still:
                tare = TARE_RUNNING
                state[S_TAREN] = nwin
                for o in range(12):
                    state[S_TSUM + o] = state[S_RSUM + o]
            elif tare == TARE_RUNNING:
                if still and _tare_quiet(state, nwin, gthr2, athr):
                    state[S_TAREN] += 1.0
                    for o in range(6):
                        state[S_TSUM + o] += gyro[k, o // 3, o % 3]
                        state[S_TSUM + 6 + o] += acc[k, o // 3, o % 3]
                else:
                    tare = TARE_NONE
            if tare == TARE_RUNNING and state[S_TAREN] >= ntare:
                nt = state[S_TAREN]
                for o in range(6):
                    state[S_BIAS + o] = state[S_TSUM + o] / nt
                f1 = np.empty(3)
                f2 = np.empty(3)
                for j in range(3):
                    f1[j] = state[S_TSUM + 6 + j] / nt
                    f2[j] = state[S_TSUM + 9 + j] / nt
                fallback = _horizontal_sin(f1, e1) < FALLBACK_SIN or _horizontal_sin(f2, e2) < FALLBACK_SIN
                _tare_frame(E1, f1, e1, fallback)
                _tare_frame(E2, f2, e2, fallback)
                state[S_PERSIST] = HEADING_FALLBACK if fallback else 0.0
                tare = TARE_DONE
                tared_now = True
                state[S_NTARES] += 1.0
                state[S_MOVED] = 0.0
        state[S_TARE] = tare
        persist = int(state[S_PERSIST])
        fl |= persist
        if still:
            fl |= STILL
        if tare == TARE_NONE:
            fl |= NO_TARE
        elif tare == TARE_RUNNING:
            fl |= IN_TARE
        row = out[k]
        row[C_T] = t[k]
        if tare != TARE_DONE:
            for c in range(WIDTH):
                row[c] = np.nan
            row[C_T] = t[k]
            row[C_FLAGS] = fl
            continue
        # re-tare and position
        if finite:
            if still and retare_on and state[S_MOVED] != 0.0 and state[S_STILLN] >= nmin:
                sn = state[S_SCOUNT]
                for j in range(3):
                    fm[j] = state[S_SSUM + j] / sn
                _level(E1, fm)
                for j in range(3):
                    fm[j] = state[S_SSUM + 3 + j] / sn
                _level(E2, fm)
                state[S_MOVED] = 0.0
                state[S_NRETARE] += 1.0
                fl |= RETARE
            fx, fy, fz = acc[k, 0, 0], acc[k, 0, 1], acc[k, 0, 2]
            ax = E1[0] * fx + E1[1] * fy + E1[2] * fz
            ay = E1[3] * fx + E1[4] * fy + E1[5] * fz
            az = E1[6] * fx + E1[7] * fy + E1[8] * fz - G
            if tared_now:
                for j in range(3):
                    state[S_POS + j] = 0.0
                    state[S_VEL + j] = 0.0
            else:
                hh = 0.5 * h
                fm[0], fm[1], fm[2] = ax, ay, az
                if was_zupt and not zupt:
                    # leaving a still: the motion may have begun within the window
                    rb = S_RING + RING_STRIDE * ((int(state[S_RI]) + nwin - 1) % nwin) + 12
                    for j in range(3):
                        state[S_VEL + j] = h * (state[S_RSUM + 12 + j] - state[rb + j])
                for j in range(3):
                    v0 = state[S_VEL + j]
                    v1 = 0.0 if zupt else v0 + hh * (state[S_ACC + j] + fm[j])
                    state[S_POS + j] += hh * (v0 + v1)
                    state[S_VEL + j] = v1
            state[S_ACC] = ax
            state[S_ACC + 1] = ay
            state[S_ACC + 2] = az
        _write_pose(row, E1, E2, L1, L2, e1, state[S_POS:S_POS + 3], l1, l2, d1)
        row[C_FLAGS] = fl
    return out


@njit(cache=True, nogil=True, inline='always')
def _write_pose(row, E1, E2, L1, L2, e1, p, l1, l2, d1):
    """Vectors, positions, elbow angle and frame matrices of one pose row."""
    u0 = E1[0] * L1[0] + E1[1] * L1[1] + E1[2] * L1[2]
    u1 = E1[3] * L1[0] + E1[4] * L1[1] + E1[5] * L1[2]
    u2 = E1[6] * L1[0] + E1[7] * L1[1] + E1[8] * L1[2]
    f0 = E2[0] * L2[0] + E2[1] * L2[1] + E2[2] * L2[2]
    f1 = E2[3] * L2[0] + E2[4] * L2[1] + E2[5] * L2[2]
    f2 = E2[6] * L2[0] + E2[7] * L2[1] + E2[8] * L2[2]
    x0 = E1[0] * e1[0] + E1[1] * e1[1] + E1[2] * e1[2]
    x1 = E1[3] * e1[0] + E1[4] * e1[1] + E1[5] * e1[2]
    x2 = E1[6] * e1[0] + E1[7] * e1[1] + E1[8] * e1[2]
    c0, c1, c2 = u1 * f2 - u2 * f1, u2 * f0 - u0 * f2, u0 * f1 - u1 * f0
    ang = math.degrees(math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), u0 * f0 + u1 * f1 + u2 * f2))
    row[C_ELBOW] = ang if c0 * x0 + c1 * x1 + c2 * x2 >= 0.0 else -ang
    row[C_UPPER], row[C_UPPER + 1], row[C_UPPER + 2] = u0, u1, u2
    row[C_FORE], row[C_FORE + 1], row[C_FORE + 2] = f0, f1, f2
    for j in range(3):
        uj = row[C_UPPER + j]
        row[C_SENSOR1 + j] = p[j]
        sh = p[j] - d1 * uj
        row[C_SHOULDER + j] = sh
        row[C_ELBOW_POS + j] = sh + l1 * uj
        row[C_WRIST + j] = sh + l1 * uj + l2 * row[C_FORE + j]
    for c in range(9):
        row[C_E1 + c] = E1[c]
        row[C_E2 + c] = E2[c]


def warm():
    """Compile (or load from the on-disk cache) and run the kernel once on a tiny input."""
    params = make_params(1000.0, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6, 0.3,
                         6.0, 0.05, 0.002, 0.003, 0.003, True)
    n = 8
    acc = np.zeros((n, 2, 3))
    acc[:, :, 2] = G
    state = new_state(params)
    integrate(np.arange(n) / 1000.0, np.ones(n, np.int64), np.zeros((n, 2, 3)), acc,
              np.zeros((n, 2), np.uint16), params, state, np.empty((n, WIDTH)))


@njit(cache=True, nogil=True)
def integrate_frames(E0, gyro, dt):
    """One sensor's frame matrices E[k] (n, 3, 3) from E0 (3, 3) at sample 0 and the rates gyro
    (n, 3) rad/s in its frame (bias already removed), samples dt s apart: the estimator's own
    step (the second-order Magnus expansion of the quadratic through the last three rates, the
    line through the first two; the exact exponential map; re-orthonormalised every ORTHO_EVERY
    samples). ``w_world = E[k] @ w_sensor``."""
    n = gyro.shape[0]
    out = np.empty((n, 3, 3))
    E = np.empty(9)
    for i in range(3):
        for j in range(3):
            E[3 * i + j] = E0[i, j]
    wa = np.empty(3)
    wb = np.empty(3)
    wc = np.empty(3)
    ih = 1.0 / dt
    iden = 1.0 / (2.0 * dt)
    for k in range(n):
        if k >= 1:
            for j in range(3):
                wa[j] = gyro[k - 2, j] if k >= 2 else 0.0
                wb[j] = gyro[k - 1, j]
                wc[j] = gyro[k, j]
            r0, r1, r2 = _rotvec(wa, wb, wc, dt, ih, ih, iden, k >= 2)
            _rotate_body(E, r0, r1, r2)
            if k % ORTHO_EVERY == 0:
                _orthonormalize(E)
        for i in range(3):
            for j in range(3):
                out[k, i, j] = E[3 * i + j]
    return out
