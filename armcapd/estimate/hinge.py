"""The elbow held by the hinge: a per-sample stage after each sensor's orientation step.

The forearm's orientation relative to the upper arm is, for a hinge, ``R12 = E12 Rot(e2, theta)``
(``R12 = E1^T E2`` maps sensor-2 vectors into sensor 1's frame, ``E12`` the relative orientation
at theta = 0). The stage keeps theta (rad, about the hinge, positive = a positive rotation of
the forearm about e2, flexion with the calibration's signs) and, each sample:

1. predicts it from the step's rotation vectors of both sensors, ``theta += r2 . e2 - r1 . e1``
   (Seel et al. 2014: the gyros' part);
2. corrects it toward the angle the joint centre's specific force shows from both sides
   (``g_i = f_i + [dw_i]x r_i + [w_i]x^2 r_i`` at the previous sample, dw its central difference;
   the angle between their parts off the axis, Seel 2014, Laidig et al. 2022), with gain
   ``k_theta`` (1/s) times a weight: the smaller of the two off-axis parts over g (capped at 1:
   none when the hinge is vertical) times ``exp(-d^2 / 2 sigma^2)``, d (m/s^2) the disagreement
   of the two sides in off-axis magnitude and axial part (a bad joint-centre force is ignored);
   from the start, until the measurements weigh 1 / k_theta seconds, their running mean instead;
3. moves the forearm's frame toward the hinge, ``E2 <- E2 exp(min(1, k_rel h) log(E2^T E1 E12
   Rot(e2, theta)))`` (Weygers and Kok 2020: the relative orientation kept on the constraint),
   so the forearm follows the upper arm's heading wherever that drifts.

Nothing drifts about the hinge while the hinge is not vertical for longer than ~1/k_theta.
The stage is pure: :func:`hinge_step` works on the kernel's row-major frames and on its own
params / state arrays (``HP_*``, ``HS_*``); :func:`run_batch` is a test driver integrating both
sensors with the estimator's own step (:mod:`armcapd.estimate.kernels`) plus the stage.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd.units import G

from .kernels import _tare_frame
from .rotation import ORTHO_EVERY
from .rotation import orthonormalize_flat as _orthonormalize
from .rotation import rotate_flat as _rotate_body
from .rotation import rotvec as _rotvec

# --- params layout (float64) -------------------------------------------------------------------
HP_E1 = 0        # hinge axis in sensor 1's frame (3), unit
HP_E2 = 3        # ... in sensor 2's (3), unit
HP_X1 = 6        # x1 = E12 x2 (3): sensor 1's basis off the axis
HP_Y1 = 9        # y1 = e1 x x1 (3)
HP_X2 = 12       # x2 (3): a unit vector orthogonal to e2
HP_Y2 = 15       # y2 = e2 x x2 (3)
HP_R1 = 18       # sensor 1 -> joint centre, m (3), in its frame (0: unknown)
HP_R2 = 21       # sensor 2 -> joint centre, m (3)
HP_ZERO = 24     # theta at the straight arm, rad (the elbow angle is theta - zero)
HP_KTH = 25      # k_theta, 1/s
HP_KREL = 26     # k_rel, 1/s
HP_SIGMA = 27    # sigma, m/s^2
HP_SIZE = 28

# --- state layout (float64) --------------------------------------------------------------------
HS_THETA = 0     # theta, rad (unwrapped)
HS_INIT = 1      # the measurements' weight (times s) taken in so far, up to 1 / k_theta
HS_N = 2         # samples kept in the history (0, 1, 2)
HS_W1 = 3        # rates of the previous sample, both sensors (6), rad/s
HS_W2 = 9        # rates of the sample before that (6)
HS_F1 = 15       # specific forces of the previous sample (6), m/s^2
HS_DTH = 21      # the previous step's predicted increment of theta, rad
HS_H = 22        # the previous step's length, s
HS_WEIGHT = 23   # the last correction's weight (0..1), for diagnostics
HS_SIZE = 24

#: default gains: theta's time constant toward the joint-centre angle 2 s; the forearm's frame
#: toward the hinge 1 s; the two sides' disagreement tolerated ~1 m/s^2.
K_THETA = 0.5
K_REL = 1.0
SIGMA = 1.0


def make_params(e1, e2, E12, r1=None, r2=None, zero=0.0, k_theta=K_THETA, k_rel=K_REL,
                sigma=SIGMA) -> np.ndarray:
    """The params array: e1, e2 unit (each sensor's frame), E12 (3, 3, w1 = E12 w2 at theta 0),
    r1, r2 m (None: 0, the sensors' own specific force), zero rad, gains 1/s, sigma m/s^2."""
    e1 = np.asarray(e1, float) / np.linalg.norm(e1)
    e2 = np.asarray(e2, float) / np.linalg.norm(e2)
    E12 = np.asarray(E12, float)
    a = np.array([1.0, 0, 0]) if abs(e2[0]) < 0.9 else np.array([0, 1.0, 0])
    x2 = np.cross(e2, a)
    x2 /= np.linalg.norm(x2)
    y2 = np.cross(e2, x2)
    x1 = E12 @ x2
    x1 = x1 - (x1 @ e1) * e1   # E12 e2 = e1 up to the fit's rounding
    x1 /= np.linalg.norm(x1)
    y1 = np.cross(e1, x1)
    p = np.zeros(HP_SIZE)
    for off, v in ((HP_E1, e1), (HP_E2, e2), (HP_X1, x1), (HP_Y1, y1), (HP_X2, x2), (HP_Y2, y2),
                   (HP_R1, r1), (HP_R2, r2)):
        p[off:off + 3] = 0.0 if v is None else v
    p[HP_ZERO], p[HP_KTH], p[HP_KREL], p[HP_SIGMA] = zero, k_theta, k_rel, sigma
    return p


def straight_zero(e1, e2, E12, L1, L2) -> float:
    """theta (rad) at the straight arm (L2 turned onto L1 off the axis) for this E12."""
    p = make_params(e1, e2, E12)
    L1, L2 = np.asarray(L1, float), np.asarray(L2, float)
    a1 = math.atan2(L1 @ p[HP_Y1:HP_Y1 + 3], L1 @ p[HP_X1:HP_X1 + 3])
    a2 = math.atan2(L2 @ p[HP_Y2:HP_Y2 + 3], L2 @ p[HP_X2:HP_X2 + 3])
    return float(math.remainder(a1 - a2, 2 * math.pi))


def params_for(e1, e2, E12=None, L1=None, L2=None, r1=None, r2=None, **gains) -> np.ndarray:
    """The params for a calibration: with E12, L1, L2 the elbow is 0 at the straight arm; with
    E12 null, theta is about the smallest rotation taking e2 onto e1 and the elbow's zero is
    that; with L1 or L2 null the zero is E12's own angle (the protocol's locked elbow). r1, r2
    (m): the joint centre seen from each sensor; the rig's geometry gives ``r1 = (l1 - d1) L1``,
    ``r2 = -d2 L2`` (the sensors on their links' lines); None: the sensors' own forces."""
    if E12 is None:
        E12 = _smallest_rotation(np.asarray(e2, float), np.asarray(e1, float))
    zero = 0.0 if L1 is None or L2 is None else straight_zero(e1, e2, E12, L1, L2)
    return make_params(e1, e2, E12, r1, r2, zero, **gains)


def _smallest_rotation(a, b):
    """The rotation (3, 3) of least angle taking the unit a onto the unit b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -0.999999:
        u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        return 2 * np.outer(u, u) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def new_state() -> np.ndarray:
    return np.zeros(HS_SIZE)


@njit(cache=True, nogil=True, inline='always')
def _wrap(a):
    """a (rad) into [-pi, pi)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True, nogil=True, inline='always')
def _dot(a, i, b, j):
    return a[i] * b[j] + a[i + 1] * b[j + 1] + a[i + 2] * b[j + 2]


@njit(cache=True, nogil=True)
def _centre_force(w, dw, f, p, off, out):
    """out = f + dw x r + w x (w x r), r = p[off:off+3] (sensor frame)."""
    r0, r1, r2 = p[off], p[off + 1], p[off + 2]
    c0, c1, c2 = w[1] * r2 - w[2] * r1, w[2] * r0 - w[0] * r2, w[0] * r1 - w[1] * r0
    out[0] = f[0] + dw[1] * r2 - dw[2] * r1 + w[1] * c2 - w[2] * c1
    out[1] = f[1] + dw[2] * r0 - dw[0] * r2 + w[2] * c0 - w[0] * c2
    out[2] = f[2] + dw[0] * r1 - dw[1] * r0 + w[0] * c1 - w[1] * c0


@njit(cache=True, nogil=True)
def _measure(w, wp, wpp, f, h, p):
    """The hinge angle (rad) the joint centre's force shows at the sample of rates w, force f
    (both sensors, (6,)), dw from the neighbours wp (after) and wpp (before) over h s; and its
    weight (0..1)."""
    g1 = np.empty(3)
    g2 = np.empty(3)
    dw = np.empty(3)
    for j in range(3):
        dw[j] = (wp[j] - wpp[j]) / h
    _centre_force(w[0:3], dw, f[0:3], p, HP_R1, g1)
    for j in range(3):
        dw[j] = (wp[3 + j] - wpp[3 + j]) / h
    _centre_force(w[3:6], dw, f[3:6], p, HP_R2, g2)
    ax1, ax2 = _dot(g1, 0, p, HP_E1), _dot(g2, 0, p, HP_E2)
    u1, v1 = _dot(g1, 0, p, HP_X1), _dot(g1, 0, p, HP_Y1)
    u2, v2 = _dot(g2, 0, p, HP_X2), _dot(g2, 0, p, HP_Y2)
    n1, n2 = math.sqrt(u1 * u1 + v1 * v1), math.sqrt(u2 * u2 + v2 * v2)
    s = p[HP_SIGMA]
    d2 = (n1 - n2) ** 2 + (ax1 - ax2) ** 2
    wgt = min(1.0, min(n1, n2) / G) * math.exp(-0.5 * d2 / (s * s))
    return math.atan2(v1, u1) - math.atan2(v2, u2), wgt


@njit(cache=True, nogil=True)
def _target(E1, p, theta, T):
    """T (row-major 9) = E1 E12 Rot(e2, theta) = E1 [x1 y1 e1] Rz(theta) [x2 y2 e2]^T."""
    c, s = math.cos(theta), math.sin(theta)
    M = np.empty(9)
    for i in range(3):
        a = c * p[HP_X2 + i] - s * p[HP_Y2 + i]       # column i of Rz(theta) [x2 y2 e2]^T
        b = s * p[HP_X2 + i] + c * p[HP_Y2 + i]
        e = p[HP_E2 + i]
        for r in range(3):   # M[r, i] = x1[r] a + y1[r] b + e1[r] e
            M[3 * r + i] = p[HP_X1 + r] * a + p[HP_Y1 + r] * b + p[HP_E1 + r] * e
    for r in range(3):
        for i in range(3):
            T[3 * r + i] = E1[3 * r] * M[i] + E1[3 * r + 1] * M[3 + i] + E1[3 * r + 2] * M[6 + i]


@njit(cache=True, nogil=True)
def _log_rel(E2, T):
    """Rotation vector (body frame of E2, rad) of E2^T T."""
    Q = np.empty(9)
    for i in range(3):
        for j in range(3):
            Q[3 * i + j] = E2[i] * T[j] + E2[3 + i] * T[3 + j] + E2[6 + i] * T[6 + j]
    v0, v1, v2 = Q[7] - Q[5], Q[2] - Q[6], Q[3] - Q[1]
    sn = 0.5 * math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    cs = 0.5 * (Q[0] + Q[4] + Q[8] - 1.0)
    ang = math.atan2(sn, cs)
    if sn < 1e-12:
        return 0.5 * v0, 0.5 * v1, 0.5 * v2
    k = ang / (2.0 * sn)
    return k * v0, k * v1, k * v2


@njit(cache=True, nogil=True)
def _relative_theta(E1, E2, p):
    """theta of the current relative orientation (its part about the hinge), rad."""
    # R12 = E1^T E2; theta = angle of R12 x2 in (x1, y1)
    q = np.empty(3)
    x0, x1, x2 = p[HP_X2], p[HP_X2 + 1], p[HP_X2 + 2]
    # world vector E2 x2, then into sensor 1: E1^T (E2 x2)
    wv = np.empty(3)
    for r in range(3):
        wv[r] = E2[3 * r] * x0 + E2[3 * r + 1] * x1 + E2[3 * r + 2] * x2
    for i in range(3):
        q[i] = E1[i] * wv[0] + E1[3 + i] * wv[1] + E1[6 + i] * wv[2]
    return math.atan2(_dot(q, 0, p, HP_Y1), _dot(q, 0, p, HP_X1))


@njit(cache=True, nogil=True)
def hinge_step(E1, E2, r1, r2, w, f, h, p, s):
    """One sample of the hinge stage, in place on E2 (row-major 9, sensor 2 -> world) and the
    state s; returns the elbow angle, deg (theta - zero).

    E1, E2: both frames after this sample's orientation step; r1, r2 (3,): that step's body
    rotation vectors, rad; w (6,) rad/s and f (6,) m/s^2: this sample's rates and specific
    forces, both sensors (biases removed), sensor frames; h: the step's length, s; p: params
    (``make_params``); s: state (``new_state``)."""
    dth = _dot(r2, 0, p, HP_E2) - _dot(r1, 0, p, HP_E1)
    if s[HS_N] == 0.0:
        s[HS_THETA] = _relative_theta(E1, E2, p)
    else:
        s[HS_THETA] += dth
    if s[HS_N] >= 2.0:
        # the previous sample's angle from the joint centre (central difference of the rates)
        th_m, wgt = _measure(s[HS_W1:HS_W1 + 6], w, s[HS_W2:HS_W2 + 6], s[HS_F1:HS_F1 + 6],
                             h + s[HS_H], p)
        prev = s[HS_THETA] - dth
        err = _wrap(th_m - prev)
        s[HS_WEIGHT] = wgt
        # a fast start: the running mean of the measurements until they weigh 1 / k_theta
        # seconds, then the constant gain (one noisy sample never sets theta)
        full = 1.0 / max(p[HP_KTH], 1e-12)
        if p[HP_KTH] > 0.0 and s[HS_INIT] < full and wgt > 0.0:
            s[HS_INIT] = min(s[HS_INIT] + wgt * h, full)
            gain = wgt * h / s[HS_INIT]
        else:
            gain = p[HP_KTH] * h * wgt
        s[HS_THETA] += min(1.0, gain) * err
    # the forearm's frame toward the hinge
    T = np.empty(9)
    _target(E1, p, s[HS_THETA], T)
    a0, a1, a2 = _log_rel(E2, T)
    k = min(1.0, p[HP_KREL] * h)
    _rotate_body(E2, k * a0, k * a1, k * a2)
    for j in range(6):
        s[HS_W2 + j] = s[HS_W1 + j]
        s[HS_W1 + j] = w[j]
        s[HS_F1 + j] = f[j]
    s[HS_DTH] = dth
    s[HS_H] = h
    s[HS_N] = min(s[HS_N] + 1.0, 2.0)
    return math.degrees(s[HS_THETA] - p[HP_ZERO])


@njit(cache=True, nogil=True)
def run_batch(gyro, acc, rate, p, n_tare):
    """Test driver: both sensors' frames and the elbow angle over a whole recording.

    gyro, acc (n, 2, 3) rad/s and m/s^2, sensor frames, biases removed, uniform at ``rate`` Hz;
    the frames start from the mean specific force over the first ``n_tare`` samples (tilt; the
    heading of each the horizontal part of its x axis) and are integrated with the estimator's
    step; the hinge stage runs on every sample. Returns elbow (n,) deg, E1, E2 (n, 3, 3)."""
    n = gyro.shape[0]
    elbow = np.empty(n)
    F1 = np.empty((n, 3, 3))
    F2 = np.empty((n, 3, 3))
    E1 = np.empty(9)
    E2 = np.empty(9)
    fm = np.zeros(6)
    for k in range(min(n_tare, n)):
        for j in range(6):
            fm[j] += acc[k, j // 3, j % 3] / min(n_tare, n)
    e = np.zeros(3)
    _tare_frame(E1.reshape((3, 3)), fm[0:3], e, True)
    _tare_frame(E2.reshape((3, 3)), fm[3:6], e, True)
    s = np.zeros(HS_SIZE)
    h = 1.0 / rate
    ih = rate
    iden = 0.5 * rate
    wa = np.empty(3)
    wb = np.empty(3)
    wc = np.empty(3)
    w = np.empty(6)
    f = np.empty(6)
    r1 = np.zeros(3)
    r2 = np.zeros(3)
    for k in range(n):
        for j in range(6):
            w[j] = gyro[k, j // 3, j % 3]
            f[j] = acc[k, j // 3, j % 3]
        if k >= 1:
            for sn in range(2):
                for j in range(3):
                    wa[j] = gyro[k - 2, sn, j] if k >= 2 else 0.0
                    wb[j] = gyro[k - 1, sn, j]
                    wc[j] = gyro[k, sn, j]
                a0, a1, a2 = _rotvec(wa, wb, wc, h, ih, ih, iden, k >= 2)
                if sn == 0:
                    r1[0], r1[1], r1[2] = a0, a1, a2
                    _rotate_body(E1, a0, a1, a2)
                else:
                    r2[0], r2[1], r2[2] = a0, a1, a2
                    _rotate_body(E2, a0, a1, a2)
            if k % ORTHO_EVERY == 0:
                _orthonormalize(E1)
                _orthonormalize(E2)
        elbow[k] = hinge_step(E1, E2, r1, r2, w, f, h, p, s)
        for i in range(3):
            for j in range(3):
                F1[k, i, j] = E1[3 * i + j]
                F2[k, i, j] = E2[3 * i + j]
    return elbow, F1, F2
