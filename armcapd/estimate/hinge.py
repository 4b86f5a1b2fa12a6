"""The elbow held by the hinge: a stage of the estimator's kernel after both sensors' orientation
step (:func:`hold`, called from :func:`armcapd.estimate.kernels.integrate`).

The forearm's orientation relative to the upper arm is, for a hinge, ``R12 = E12 Rot(e2, theta)``
(``R12 = E1^T E2`` maps sensor-2 vectors into sensor 1's frame, ``E12`` the relative orientation
at theta = 0). The stage keeps theta (rad, about the hinge, positive = a positive rotation of
the forearm about e2, flexion with the calibration's signs) and, each sample:

1. predicts it from the step's rotation vectors of both sensors, ``theta += r2 . e2 - r1 . e1
   - beta h`` (Seel et al. 2014: the gyros' part);
2. corrects it toward the angle the joint centre's specific force shows from both sides
   (``g_i = f_i + [dw_i]x r_i + [w_i]x^2 r_i`` at the previous sample, dw its central difference;
   the angle between their parts off the axis, Seel 2014, Laidig et al. 2022), with gain
   ``k_theta`` (1/s) times a weight: the smaller of the two off-axis parts over g (capped at 1:
   none when the hinge is vertical) times ``exp(-d^2 / 2 sigma^2)``, d (m/s^2) the disagreement
   of the two sides in off-axis magnitude and axial part (a bad joint-centre force is ignored);
   until the measurements weigh 1 / k_theta seconds, their running mean with theta's at the tare
   instead, that one weighing 1 / k_theta seconds times the tare's gravity off the axis (as
   above: a tare with the hinge horizontal sets theta as well as any measurement; with the
   hinge vertical it says nothing about it); once past that start the same weighted residual
   also moves ``beta`` (rad/s, the gyros' relative bias about the hinge that the estimator's
   biases miss) with gain ``k_beta`` (1/s^2), and step 1 uses the rates less it: a PI loop
   (Mahony et al. 2008), so a gyro bias walking in long motion without stills (0.01
   deg/s/sqrt(s) on the rig's parts) no longer leaves theta ``d / (k_theta wgt)`` off;
3. moves the forearm's frame toward the hinge, ``E2 <- E2 exp(min(1, k_rel h) log(E2^T E1 E12
   Rot(e2, theta)))`` (Weygers and Kok 2020: the relative orientation kept on the constraint),
   so the forearm follows the upper arm's heading wherever that drifts.

Nothing drifts about the hinge while the hinge is not vertical for longer than ~1/k_theta. The
elbow angle is ``theta - zero`` (deg) in [ELBOW_MIN_DEG, ELBOW_MIN_DEG + 360): a real elbow's
range (about -10..160 deg from the straight arm) never wraps. The stage starts again at every
tare (theta from the tared frames). Params and state are flat float64 blocks of the kernel's
(``HP_*``, ``HS_*`` offsets from the tables :data:`PARAMS`, :data:`STATE`); nothing is allocated
per sample.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd.units import G

from .layout import Layout
from .rotation import expmap, mul_right

#: params (float64): one row per block, (name, size, unit, meaning)
PARAMS = Layout("HP_", (
    ("ON", 1, "0/1", "1: the hold runs (0: the elbow from the link vectors, E2 untouched)"),
    ("E1", 3, "unit", "hinge axis in sensor 1's frame"),
    ("E2", 3, "unit", "hinge axis in sensor 2's frame"),
    ("X1", 3, "unit", "x1 = E12 x2: sensor 1's basis off the axis"),
    ("Y1", 3, "unit", "y1 = e1 x x1"),
    ("X2", 3, "unit", "x2: a unit vector orthogonal to e2"),
    ("Y2", 3, "unit", "y2 = e2 x x2"),
    ("R1", 3, "m", "sensor 1 -> joint centre, its frame (0: unknown, its own force)"),
    ("R2", 3, "m", "sensor 2 -> joint centre, its frame"),
    ("ZERO", 1, "rad", "theta at the elbow's zero (the elbow angle is theta - zero)"),
    ("KTH", 1, "1/s", "k_theta: theta toward the joint centre's angle"),
    ("KREL", 1, "1/s", "k_rel: the forearm's frame toward the hinge"),
    ("SIGMA", 1, "m/s^2", "the two sides' disagreement tolerated"),
    ("KB", 1, "1/s^2", "k_beta: the gyros' relative bias about the hinge toward the residual"),
))

#: state (float64)
STATE = Layout("HS_", (
    ("THETA", 1, "rad", "theta (unwrapped)"),
    ("INIT", 1, "s", "the weight of theta's information since the tare, up to 1 / k_theta"),
    ("N", 1, "count", "samples kept in the history (0, 1, 2)"),
    ("TARES", 1, "count", "the kernel's tare count theta was started at"),
    ("W1", 6, "rad/s", "bias-corrected rates of the previous sample, both sensors"),
    ("W2", 6, "rad/s", "... of the sample before that"),
    ("F1", 6, "m/s^2", "specific forces of the previous sample"),
    ("H", 1, "s", "the previous step's length"),
    ("WEIGHT", 1, "0..1", "the last correction's weight, for diagnostics"),
    ("WNOW", 6, "rad/s", "this sample's bias-corrected rates (the call's copy)"),
    ("FNOW", 6, "m/s^2", "this sample's specific forces"),
    ("M", 9, "1", "scratch (3x3, row-major)"),
    ("BETA", 1, "rad/s", "the gyros' bias left about the hinge (b2 . e2 - b1 . e1 not removed)"),
))
globals().update(PARAMS.constants())
globals().update(STATE.constants())
__doc__ += ("\nparams (offset, size, name, unit, meaning):\n\n" + PARAMS.table()
            + "\n\nstate:\n\n" + STATE.table() + "\n")

#: default gains: theta's time constant toward the joint-centre angle 2 s; the forearm's frame
#: toward the hinge 1 s; the two sides' disagreement tolerated ~1 m/s^2; the relative bias'
#: gain K_THETA^2 / 4: theta and beta critically damped at full weight (beta's time constant
#: 2 / (k_theta wgt): 4 s at full weight, ~10 s at the long session's mean weight 0.4).
K_THETA = 0.5
K_REL = 1.0
SIGMA = 1.0
K_BETA = K_THETA ** 2 / 4.0
#: the elbow angle's range starts here (deg)
ELBOW_MIN_DEG = -90.0


def make_params(e1, e2, E12, r1=None, r2=None, zero=0.0, k_theta=K_THETA, k_rel=K_REL,
                sigma=SIGMA, k_beta=K_BETA) -> np.ndarray:
    """The params array (hold on): e1, e2 unit (each sensor's frame), E12 (3, 3, w1 = E12 w2 at
    theta 0), r1, r2 m (None: 0, the sensors' own specific force), zero rad, gains 1/s (k_beta
    1/s^2; 0: no bias about the hinge), sigma m/s^2."""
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
    p[HP_ON] = 1.0
    p[HP_ZERO], p[HP_KTH], p[HP_KREL], p[HP_SIGMA] = zero, k_theta, k_rel, sigma
    p[HP_KB] = k_beta
    return p


def off_params() -> np.ndarray:
    """The params of no hold."""
    return np.zeros(HP_SIZE)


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


@njit(cache=True, nogil=True, _nrt=False)
def _wrap(a):
    """a (rad) into [-pi, pi)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True, nogil=True, _nrt=False)
def _centre_force(w, wp, wpp, f, o, ih2, p, off):
    """f + dw x r + w x (w x r) (sensor frame) for the sensor at o (0, 3) of the 6-vectors w,
    f; dw = (wp - wpp) ih2; r = p[off:off+3]."""
    r0, r1, r2 = p[off], p[off + 1], p[off + 2]
    w0, w1, w2 = w[o], w[o + 1], w[o + 2]
    d0, d1, d2 = ((wp[o] - wpp[o]) * ih2, (wp[o + 1] - wpp[o + 1]) * ih2,
                  (wp[o + 2] - wpp[o + 2]) * ih2)
    c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
    return (f[o] + d1 * r2 - d2 * r1 + w1 * c2 - w2 * c1,
            f[o + 1] + d2 * r0 - d0 * r2 + w2 * c0 - w0 * c2,
            f[o + 2] + d0 * r1 - d1 * r0 + w0 * c1 - w1 * c0)


@njit(cache=True, nogil=True)
def _measure(w, wp, wpp, f, h2, p):
    """The hinge angle (rad) the joint centre's force shows at the sample of rates w, force f
    (both sensors, (6,)), dw from the neighbours wp (after) and wpp (before) over h2 s; and its
    weight (0..1)."""
    ih2 = 1.0 / h2
    a0, a1, a2 = _centre_force(w, wp, wpp, f, 0, ih2, p, HP_R1)
    b0, b1, b2 = _centre_force(w, wp, wpp, f, 3, ih2, p, HP_R2)
    ax1 = a0 * p[HP_E1] + a1 * p[HP_E1 + 1] + a2 * p[HP_E1 + 2]
    ax2 = b0 * p[HP_E2] + b1 * p[HP_E2 + 1] + b2 * p[HP_E2 + 2]
    u1 = a0 * p[HP_X1] + a1 * p[HP_X1 + 1] + a2 * p[HP_X1 + 2]
    v1 = a0 * p[HP_Y1] + a1 * p[HP_Y1 + 1] + a2 * p[HP_Y1 + 2]
    u2 = b0 * p[HP_X2] + b1 * p[HP_X2 + 1] + b2 * p[HP_X2 + 2]
    v2 = b0 * p[HP_Y2] + b1 * p[HP_Y2 + 1] + b2 * p[HP_Y2 + 2]
    n1, n2 = math.sqrt(u1 * u1 + v1 * v1), math.sqrt(u2 * u2 + v2 * v2)
    s = p[HP_SIGMA]
    d2 = (n1 - n2) ** 2 + (ax1 - ax2) ** 2
    wgt = min(1.0, min(n1, n2) / G) * math.exp(-0.5 * d2 / (s * s))
    return math.atan2(v1, u1) - math.atan2(v2, u2), wgt


@njit(cache=True, nogil=True)
def _off_axis_weight(f, p):
    """min(1, the smaller of the two specific forces' parts off the axis / g), f (6,) m/s^2."""
    u1 = f[0] * p[HP_X1] + f[1] * p[HP_X1 + 1] + f[2] * p[HP_X1 + 2]
    v1 = f[0] * p[HP_Y1] + f[1] * p[HP_Y1 + 1] + f[2] * p[HP_Y1 + 2]
    u2 = f[3] * p[HP_X2] + f[4] * p[HP_X2 + 1] + f[5] * p[HP_X2 + 2]
    v2 = f[3] * p[HP_Y2] + f[4] * p[HP_Y2 + 1] + f[5] * p[HP_Y2 + 2]
    return min(1.0, math.sqrt(min(u1 * u1 + v1 * v1, u2 * u2 + v2 * v2)) / G)


@njit(cache=True, nogil=True, _nrt=False)
def _b(p, c, s, m, j):
    """B[m, j], B = Rz(theta) [x2 y2 e2]^T (rows c x2 - s y2, s x2 + c y2, e2), c, s its
    cos, sin."""
    if m == 0:
        return c * p[HP_X2 + j] - s * p[HP_Y2 + j]
    if m == 1:
        return s * p[HP_X2 + j] + c * p[HP_Y2 + j]
    return p[HP_E2 + j]


@njit(cache=True, nogil=True, _nrt=False)
def _q(M, p, c, s, i, j):
    """Q[i, j] = (A B)[i, j], A in M (row-major)."""
    q = 0.0
    for m in range(3):
        q += M[3 * i + m] * _b(p, c, s, m, j)
    return q


@njit(cache=True, nogil=True)
def _pull(E1, E2, p, theta, k, M):
    """E2 <- E2 exp(k log(E2^T T)), T = E1 E12 Rot(e2, theta) = E1 [x1 y1 e1] Rz(theta)
    [x2 y2 e2]^T (E1, E2 row-major 9, sensor -> world; k 0..1; M 9 floats of scratch)."""
    # Q = E2^T T = A B, A = E2^T E1 [x1 y1 e1] (into M), B = Rz(theta) [x2 y2 e2]^T
    for i in range(3):
        for m in range(3):
            off = HP_X1 if m == 0 else (HP_Y1 if m == 1 else HP_E1)
            a = 0.0
            for r in range(3):
                a += E2[3 * r + i] * (E1[3 * r] * p[off] + E1[3 * r + 1] * p[off + 1]
                                      + E1[3 * r + 2] * p[off + 2])
            M[3 * i + m] = a
    c, s = math.cos(theta), math.sin(theta)
    # v = (Q21 - Q12, Q02 - Q20, Q10 - Q01), tr = Q00 + Q11 + Q22 (the same sums in the same
    # order: 0 - a + b is b - a exactly)
    v0 = v1 = v2 = tr = 0.0
    for i in range(3):
        for j in range(3):
            q = _q(M, p, c, s, i, j)
            if i == j:
                tr += q
            elif (i, j) == (2, 1):
                v0 += q
            elif (i, j) == (1, 2):
                v0 -= q
            elif (i, j) == (0, 2):
                v1 += q
            elif (i, j) == (2, 0):
                v1 -= q
            elif (i, j) == (1, 0):
                v2 += q
            else:
                v2 -= q
    cs = 0.5 * (tr - 1.0)
    sn = 0.5 * math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    g = 0.5 * k if sn < 1e-12 else k * math.atan2(sn, cs) / (2.0 * sn)
    R = M.reshape((3, 3))
    expmap(g * v0, g * v1, g * v2, R)
    mul_right(E2.reshape((3, 3)), R)


@njit(cache=True, nogil=True)
def _relative_theta(E1, E2, p):
    """theta of the current relative orientation (its part about the hinge), rad: the angle of
    R12 x2 = E1^T E2 x2 in (x1, y1)."""
    w0 = E2[0] * p[HP_X2] + E2[1] * p[HP_X2 + 1] + E2[2] * p[HP_X2 + 2]
    w1 = E2[3] * p[HP_X2] + E2[4] * p[HP_X2 + 1] + E2[5] * p[HP_X2 + 2]
    w2 = E2[6] * p[HP_X2] + E2[7] * p[HP_X2 + 1] + E2[8] * p[HP_X2 + 2]
    u = v = 0.0
    for i in range(3):
        qi = E1[i] * w0 + E1[3 + i] * w1 + E1[6 + i] * w2
        u += qi * p[HP_X1 + i]
        v += qi * p[HP_Y1 + i]
    return math.atan2(v, u)


@njit(cache=True, nogil=True)
def hinge_step(E1, E2, r1, r2, w, f, h, p, s, tares):
    """One sample of the hinge stage, in place on E2 (row-major 9, sensor 2 -> world) and the
    state s; starts again (theta from E1, E2) when ``tares`` (the kernel's tare count) is not
    the one it started at.

    E1, E2: both frames after this sample's orientation step; r1, r2 (3,): that step's body
    rotation vectors, rad (0: no step); w (6,) rad/s and f (6,) m/s^2: this sample's rates and
    specific forces, both sensors (biases removed), sensor frames; h: the step's length, s; p:
    params (``make_params``); s: state (``STATE``)."""
    full = 1.0 / max(p[HP_KTH], 1e-12)
    if s[HS_TARES] != tares:   # the tare's theta weighs as much as its gravity shows of it
        s[HS_TARES] = tares
        s[HS_N] = 0.0
        s[HS_INIT] = full * _off_axis_weight(f, p)
        s[HS_BETA] = 0.0
    # the step's turn about the hinge, rad (r2 . e2 - r1 . e1; written out: a helper called with
    # these literal offsets would be compiled once per offset)
    dth = (r2[0] * p[HP_E2] + r2[1] * p[HP_E2 + 1] + r2[2] * p[HP_E2 + 2]
           - (r1[0] * p[HP_E1] + r1[1] * p[HP_E1 + 1] + r1[2] * p[HP_E1 + 2]) - s[HS_BETA] * h)
    if s[HS_N] == 0.0:
        s[HS_THETA] = _relative_theta(E1, E2, p)
    else:
        s[HS_THETA] += dth
    if s[HS_N] >= 2.0:
        # the previous sample's angle from the joint centre (central difference of the rates)
        th_m, wgt = _measure(s[HS_W1:HS_W1 + 6], w, s[HS_W2:HS_W2 + 6], s[HS_F1:HS_F1 + 6],
                             h + s[HS_H], p)
        err = _wrap(th_m - (s[HS_THETA] - dth))
        s[HS_WEIGHT] = wgt
        # a fast start: the running mean of the measurements until they weigh 1 / k_theta
        # seconds, then the constant gain (one noisy sample never sets theta)
        if p[HP_KTH] > 0.0 and s[HS_INIT] < full and wgt > 0.0:
            s[HS_INIT] = min(s[HS_INIT] + wgt * h, full)
            gain = wgt * h / s[HS_INIT]
        else:
            gain = p[HP_KTH] * h * wgt
            s[HS_BETA] -= p[HP_KB] * h * wgt * err   # the integral part, once theta has settled
        s[HS_THETA] += min(1.0, gain) * err
    _pull(E1, E2, p, s[HS_THETA], min(1.0, p[HP_KREL] * h), s[HS_M:HS_M + 9])
    for j in range(6):
        s[HS_W2 + j] = s[HS_W1 + j]
        s[HS_W1 + j] = w[j]
        s[HS_F1 + j] = f[j]
    s[HS_H] = h
    s[HS_N] = min(s[HS_N] + 1.0, 2.0)


@njit(cache=True, nogil=True, inline='always')
def hold(E1, E2, rv, gyro, acc, bias, h, p, s, tares):
    """The kernel's call: :func:`hinge_step` on this sample, a no-op with the hold off. rv (6,)
    both sensors' rotation vectors of this sample's orientation step (rad; consumed: zeroed
    here); gyro, acc (2, 3): this sample's raw rates rad/s and specific forces m/s^2; bias
    (6,): the gyro biases, rad/s."""
    if p[HP_ON] == 0.0:
        return
    for j in range(6):
        s[HS_WNOW + j] = gyro[j // 3, j % 3] - bias[j]
        s[HS_FNOW + j] = acc[j // 3, j % 3]
    hinge_step(E1, E2, rv[0:3], rv[3:6], s[HS_WNOW:HS_WNOW + 6], s[HS_FNOW:HS_FNOW + 6], h, p,
               s, tares)
    for j in range(6):
        rv[j] = 0.0


@njit(cache=True, nogil=True, inline='always')
def elbow_deg(p, s):
    """The held elbow angle, deg: theta - zero in [ELBOW_MIN_DEG, ELBOW_MIN_DEG + 360)."""
    a = math.degrees(s[HS_THETA] - p[HP_ZERO]) - ELBOW_MIN_DEG
    return a - 360.0 * math.floor(a / 360.0) + ELBOW_MIN_DEG
