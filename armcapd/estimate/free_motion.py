"""The elbow (hinge) axis, the joint centre and what follows from them, from arbitrary motion.

Inputs: each sensor's gyro (n, 3) rad/s and specific force (n, 3) m/s^2 in its own frame, at any
rate ``rate_hz`` (biases removed as well as known). Outputs in the same frames.

1. Axis (Seel et al. 2012, the kinematic hinge constraint): for a hinge, each segment's rate
   off the axis is the same vector seen from either side, so ``|w1 x e1| = |w2 x e2|`` at every
   sample; e1, e2 minimise the squared differences (Gauss-Newton on the two unit spheres, a few
   starts). The fit's residual, as ``atan(rms residual / rms rate)`` (deg), decides whether the
   joint is a hinge at all; the axes' uncertainty (deg) is the Gauss-Newton covariance with the
   residual's own variance and its correlation time (neighbouring samples are not independent).
2. Joint centre (Seel 2012; Olsson et al. 2020): the specific force at the joint,
   ``g_i = f_i + [dw_i]x r_i + [w_i]x^2 r_i``, is one vector seen from both sensors, so
   ``|g1| = |g2|``; r1, r2 (sensor to joint, m) minimise the differences. A hinge leaves the shift
   along the axis free: the point nearest both sensors is taken.
3. Sign: both axes point the same way when the joint centre's force has the same component
   along them (``g1 . e1 = g2 . e2``, a rotation about the axis leaves it alone). With the signs
   known, the joint centre is fitted again with that equation beside the magnitudes' (a hinge
   keeps both; in slow motion the magnitude alone takes the accelerometers' gain and axis errors
   for lever arms: on 10 minutes of slow simulated motion the straight arm moved from 2.0 to
   0.5 deg off).
4. What follows: L1 (shoulder -> elbow) along the joint centre seen from sensor 1 off the axis,
   L2 (elbow -> wrist) away from it seen from sensor 2, both exact for sensors on their link's
   line (the paper's rig); E12 the rotation about the hinge that makes the arm straight (L1 onto
   L2). Not determined (None, written as null) when the joint centre is not. The axes' common
   sign: flexion positive, taken as the side of the straight arm the elbow spends its time on
   (a real elbow flexes, it barely hyperextends); without L1, L2 the sign is arbitrary.
   With them null ``process`` gives the elbow about the hinge, zero where the forearm's
   orientation relative to the upper arm is the smallest rotation taking e2 onto e1 (E12's when
   E12 is known), and no link directions or joint positions
   (:meth:`armcapd.estimate.calibration.Calibration.elbow_reference`).

From a dump (:func:`calibrate_counts`) the sensors' corrections come first: the matching, the
stills' gyro biases, and each sensor's accelerometer gain and bias and gyro gain from the motion
(:mod:`.sensor_gains`: the upper arm about the shoulder, then the forearm about the elbow whose
velocity a first hinge fit gives, :func:`elbow_velocity`); the hinge fit runs again on the
corrected samples. Samples in SI (:func:`calibrate_si`) have no parts to correct.

Refusals (:class:`FreeMotionError`): :class:`NotAHinge` with the residual figure that decided
it; :class:`TooLittleExcitation` naming the axes that did not turn (never worded as the first).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd.errors import ArmcapError
from armcapd.fusion import Corrections, Fusion
from armcapd.units import DEG

from . import matching as _matching
from . import sensor_gains, windows

#: samples turning slower than this (deg/s, either sensor) are left out of the fits.
MIN_RATE_DPS = 10.0
#: the hinge constraint's residual beyond this (deg, atan(rms residual / rms rate)): not a hinge.
MAX_HINGE_RESIDUAL_DEG = 7.0
#: each segment must turn about at least two directions, the second at least this (deg/s rms)
#: and this fraction of the first; the elbow must flex at least this much (deg/s rms).
MIN_EXCITATION_DPS = 10.0
MIN_EXCITATION_RATIO = 0.1
MIN_FLEXION_DPS = 10.0
#: the axes' uncertainty beyond this (deg): too little excitation.
MAX_AXIS_UNCERTAINTY_DEG = 2.0
#: the accelerometers' biases fitted with the joint centre: a prior (m/s^2 rms per axis; the
#: rig's low-range parts: 10-20 mg).
ACC_BIAS_PRIOR = 0.2
#: L1, L2 (and E12) are not determined when the joint centre's uncertainty, as an angle seen
#: from the nearer sensor off the axis, is beyond this (deg).
MAX_LINK_UNCERTAINTY_DEG = 5.0
#: each gyro axis' scale error relative to the others: a prior (fraction, rms) and the most
#: believed (beyond it the axes are fitted without scales).
SCALE_PRIOR = 0.02
MAX_SCALE_ERROR = 0.1
#: the fits use at most this rate (Hz): a 1 kHz session is decimated (the rates are smooth).
FIT_RATE_HZ = 100.0
#: the rates' derivative for the joint centre: central difference after a moving mean this
#: long (s); the specific forces get the same moving mean.
SMOOTH_S = 0.02
#: the joint centre's rates, their derivative and the specific forces: a moving mean this long
#: (s). The derivative's noise is in the regressors (errors in variables): at 0.02 s on the
#: simulated rig's gyros it tilts the levers by ~5 mm off the segments' plane, the straight arm
#: by ~1.8 deg; at 0.05 s by ~1-2 mm.
SMOOTH_CENTRE_S = 0.05


class FreeMotionError(ArmcapError):
    """The free motion cannot give a hinge calibration (the message says why)."""


class NotAHinge(FreeMotionError):
    """The joint does not move like a hinge (the message gives the deciding figure)."""


class TooLittleExcitation(FreeMotionError):
    """The motion did not turn the segments about enough axes (the message names them)."""


@dataclass
class HingeFit:
    """What the free motion determines: e1, e2 (unit, each sensor's frame, consistent signs),
    r1, r2 (m, sensor to joint centre; None if not determined), L1, L2, E12 (None if not
    determined), and the figures (``quality``, JSON-able)."""

    e1: np.ndarray
    e2: np.ndarray
    r1: np.ndarray | None
    r2: np.ndarray | None
    L1: np.ndarray | None
    L2: np.ndarray | None
    E12: np.ndarray | None
    quality: dict = field(default_factory=dict)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _tangent(j):
    """Two unit vectors (2, 3) orthogonal to the unit j and to each other."""
    a = np.array([1.0, 0, 0]) if abs(j[0]) < 0.9 else np.array([0, 1.0, 0])
    b1 = _unit(np.cross(j, a))
    return np.stack([b1, np.cross(j, b1)])


def _moving_mean(x, width):
    if width <= 1:
        return x
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    n = len(x)
    lo = np.clip(np.arange(n) - width // 2, 0, n)
    hi = np.clip(np.arange(n) + width - width // 2, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def _correlation_factor(r):
    """1 + 2 sum of the residual's autocorrelation up to its first non-positive lag: how many
    samples count as one independent one (the covariance is scaled by it)."""
    r = r - r.mean()
    v = r @ r
    if v <= 0:
        return 1.0
    s = 0.0
    for lag in range(1, min(len(r) // 4, 200)):
        rho = (r[:-lag] @ r[lag:]) / v
        if rho <= 0:
            break
        s += rho
    return 1.0 + 2.0 * s


# --- 1. the axis ------------------------------------------------------------------------------

def _hinge_residual(w1, w2, j1, j2):
    c1, c2 = np.cross(w1, j1), np.cross(w2, j2)
    n1, n2 = np.linalg.norm(c1, axis=1), np.linalg.norm(c2, axis=1)
    return n1 - n2, c1, c2, n1, n2


def _axes_jacobian(w1, w2, j1, j2):
    """Residual (n,) and its Jacobian (n, 4) in the tangent planes of j1, j2 (and the
    tangents), with d|w x j| / dj = ((w x j) x w) / |w x j|."""
    r, c1, c2, n1, n2 = _hinge_residual(w1, w2, j1, j2)
    B1, B2 = _tangent(j1), _tangent(j2)
    g1 = np.cross(c1, w1) / np.maximum(n1, 1e-9)[:, None]
    g2 = np.cross(c2, w2) / np.maximum(n2, 1e-9)[:, None]
    return r, np.column_stack([g1 @ B1.T, -(g2 @ B2.T)]), c1, c2, n1, n2, B1, B2


def _fit_axes(w1, w2, j1, j2, iters=30, scales=None):
    """Gauss-Newton from (j1, j2); with ``scales`` (the residual's rms, rad/s, of a fit without
    them) each gyro axis' scale too: the rates seen as ``(1 + a_i) w``, the common scale, which
    the constraint cannot see, held by sum(a) = 0, and a prior of SCALE_PRIOR on each a_i (all
    scales 0 is a trivial zero of the constraint, far from here). Returns j1, j2, a (6,),
    residual (n,), Jacobian (n, 4 or 10)."""
    a = np.zeros(6)
    done = False
    for it in range(iters + 1):
        v1, v2 = w1 * (1 + a[:3]), w2 * (1 + a[3:])
        r, J, c1, c2, n1, n2, _, _ = _axes_jacobian(v1, v2, j1, j2)
        if scales is not None:
            # d|c| / da_k = (c / |c|) . ((w_k x_k) x j)
            u1, u2 = c1 / np.maximum(n1, 1e-9)[:, None], c2 / np.maximum(n2, 1e-9)[:, None]
            Js = np.empty((len(r), 6))
            for k in range(3):
                ek = np.zeros(3)
                ek[k] = 1.0
                Js[:, k] = w1[:, k] * (u1 @ np.cross(ek, j1))
                Js[:, 3 + k] = -w2[:, k] * (u2 @ np.cross(ek, j2))
            J = np.column_stack([J, Js])
        if done or it == iters:
            break
        if scales:
            extra = np.zeros((7, 10))
            extra[0, 4:] = np.sqrt(len(r)) * scales
            extra[1:, 4:] = np.eye(6) * scales / SCALE_PRIOR
            step, *_ = np.linalg.lstsq(np.vstack([J, extra]),
                                       -np.concatenate([r, extra[:, 4:] @ a]), rcond=None)
            a = a + step[4:]
        else:
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        B1, B2 = _tangent(j1), _tangent(j2)
        j1 = _unit(j1 + step[:2] @ B1)
        j2 = _unit(j2 + step[2:4] @ B2)
        done = np.abs(step).max() < 1e-10
    return j1, j2, a, r, J


def _starts(w1, w2):
    """Starting axes: each sensor's principal rate directions paired, and a few fixed ones."""
    _, _, v1 = np.linalg.svd(w1, full_matrices=False)
    _, _, v2 = np.linalg.svd(w2, full_matrices=False)
    fixed = [_unit(np.array(v, float)) for v in ((1, 1, 1), (1, -1, 0.5), (-0.5, 1, -1))]
    cands = [(v1[i], v2[k]) for i in range(3) for k in range(3)]
    cands += [(a, b) for a in fixed for b in fixed]
    return cands


def fit_axis(w1, w2, scales=True):
    """e1, e2 (unit, signs not yet related), the residual figure and the uncertainties; with
    ``scales`` each gyro axis' scale error relative to the others is fitted alongside (a few
    percent on the rig's parts tilt the axis by up to ~1 deg).

    w1, w2 (n, 3) rad/s, samples already selected. Returns (e1, e2, quality dict)."""
    best = None
    for j1, j2 in _starts(w1, w2):
        e1, e2, _, r, _ = _fit_axes(w1, w2, j1, j2, iters=15)
        cost = r @ r
        if best is None or cost < best[0] - 1e-12:
            best = (cost, e1, e2)
    e1, e2, a, r, J = _fit_axes(w1, w2, best[1], best[2])
    if scales:
        s1, s2, sa, sr, sJ = _fit_axes(w1, w2, e1, e2, scales=np.sqrt(np.mean(r ** 2)))
        if np.abs(sa).max() <= MAX_SCALE_ERROR:
            e1, e2, a, r, J = s1, s2, sa, sr, sJ
        else:
            scales = False
    n = len(r)
    rms_rate = np.sqrt(np.mean(0.5 * (np.sum(w1 ** 2, 1) + np.sum(w2 ** 2, 1))))
    resid_deg = float(np.degrees(np.arctan2(np.sqrt(np.mean(r ** 2)), rms_rate)))
    sigma2 = (r @ r) / max(n - J.shape[1], 1) * _correlation_factor(r)
    JtJ = J.T @ J
    if scales:   # the gauge sum(a) = 0 and the prior
        g = np.zeros(10)
        g[4:] = 1.0
        JtJ = JtJ + n * np.outer(g, g) + np.diag(np.r_[np.zeros(4), np.full(6, 1 / SCALE_PRIOR ** 2)]) * sigma2 / _correlation_factor(r)
    try:
        cov = sigma2 * np.linalg.inv(JtJ)
        unc = [float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[s, s]).max(), 0.0))))
               for s in (slice(0, 2), slice(2, 4))]
    except np.linalg.LinAlgError:
        unc = [float("inf"), float("inf")]
    return e1, e2, {"hinge_residual_deg": resid_deg,
                    "hinge_residual_dps": float(np.degrees(np.sqrt(np.mean(r ** 2)))),
                    "axis_uncertainty_deg": unc, "samples": int(n),
                    "gyro_scale_errors": a.tolist() if scales else None}


# --- 2. the joint centre ----------------------------------------------------------------------

def _gamma(w, dw):
    """Gamma (n, 3, 3) with Gamma r = dw x r + w x (w x r)."""
    n = len(w)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    D = np.zeros((n, 3, 3))
    D[:, 0, 1], D[:, 0, 2], D[:, 1, 2] = -dw[:, 2], dw[:, 1], -dw[:, 0]
    D[:, 1, 0], D[:, 2, 0], D[:, 2, 1] = dw[:, 2], -dw[:, 1], dw[:, 0]
    return D + K @ K


def _centre_gn(f1, f2, G1, G2, B1, B2, prior, axes=None, iters=20):
    """Gauss-Newton for r_i = B_i p_i (off the axes) and, with ``prior`` (residual per unit of
    bias; None: no biases), the accelerometer biases b_i, each held toward 0 by ``prior * b_i``
    rows; the residuals |g1| - |g2| and, with ``axes`` (e1, e2, signs consistent), also
    g1 . e1 - g2 . e2. Returns p (4 or 10), residual (n or 2n,), Jacobian (its rows, 4 or 10
    columns; without the prior rows)."""
    k = 4 if prior is None else 10
    p = np.zeros(k)
    done = False
    for it in range(iters + 1):
        b1, b2 = (p[4:7], p[7:10]) if k == 10 else (0.0, 0.0)
        g1 = f1 - b1 + np.einsum("nij,j->ni", G1, p[:2] @ B1)
        g2 = f2 - b2 + np.einsum("nij,j->ni", G2, p[2:4] @ B2)
        n1, n2 = np.linalg.norm(g1, axis=1), np.linalg.norm(g2, axis=1)
        res = n1 - n2
        u1, u2 = g1 / n1[:, None], g2 / n2[:, None]
        cols = [np.einsum("ni,nij->nj", u1, G1) @ B1.T, -(np.einsum("ni,nij->nj", u2, G2) @ B2.T)]
        if k == 10:
            cols += [-u1, u2]
        J = np.column_stack(cols)
        if axes is not None:   # the axial part: one number seen from both sides of a hinge
            e1, e2 = axes
            cols = [(e1 @ G1) @ B1.T, -((e2 @ G2) @ B2.T)]
            if k == 10:
                cols += [np.tile(-e1, (len(res), 1)), np.tile(e2, (len(res), 1))]
            res = np.concatenate([res, g1 @ e1 - g2 @ e2])
            J = np.vstack([J, np.column_stack(cols)])
        if done or it == iters:
            break
        if k == 10:
            P = np.zeros((6, 10))
            P[:, 4:] = prior * np.eye(6)
            step, *_ = np.linalg.lstsq(np.vstack([J, P]), -np.concatenate([res, P @ p]), rcond=None)
        else:
            step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        p = p + step
        done = np.abs(step).max() < 1e-8
    return p, res, J


def fit_centre(f1, f2, G1, G2, e1, e2, axial=False):
    """r1, r2 (m) with g1 = f1 - b1 + G1 r1 and g2 = f2 - b2 + G2 r2 the same vector seen from
    both sides: |g1| = |g2| and, with ``axial`` (e1, e2 of consistent signs), g1 . e1 = g2 . e2
    (least squares; r only off the axes: a hinge leaves the shift along them free, the point
    nearest both sensors is taken), b_i the accelerometers' biases (m/s^2, held toward 0 by a
    prior of ACC_BIAS_PRIOR: in slow motion a bias of 0.1 m/s^2 weighs as much as the
    centripetal term of a lever's few cm); the uncertainty (m) of r off the axes.

    The axial equation matters in slow motion: there gravity dominates g, and the magnitude
    alone is as sensitive to the accelerometers' gain and axis errors (1-2 %, ~1 deg) as to
    the levers, while the axial part adds what the magnitude does not see of them."""
    B1, B2 = _tangent(e1), _tangent(e2)
    axes = (e1, e2) if axial else None
    _, res0, _ = _centre_gn(f1, f2, G1, G2, B1, B2, None, axes)
    prior = np.sqrt(np.mean(res0 ** 2)) / ACC_BIAS_PRIOR
    p, res, J = _centre_gn(f1, f2, G1, G2, B1, B2, prior, axes)
    r1, r2 = p[:2] @ B1, p[2:4] @ B2
    g1 = f1 - p[4:7] + np.einsum("nij,j->ni", G1, r1)
    g2 = f2 - p[7:10] + np.einsum("nij,j->ni", G2, r2)
    sigma2 = (res @ res) / max(len(res) - 10, 1) * _correlation_factor(res)
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J + (prior ** 2 / _correlation_factor(res)) *
                                     np.diag(np.r_[np.zeros(4), np.ones(6)]))
        unc = float(np.sqrt(max(np.linalg.eigvalsh(cov[:4, :4]).max(), 0.0)))
    except np.linalg.LinAlgError:
        unc = float("inf")
    return r1, r2, g1, g2, {"residual_ms2": float(np.sqrt(np.mean(res ** 2))), "uncertainty_m": unc,
                            "acc_bias_ms2": [p[4:7].tolist(), p[7:10].tolist()]}


# --- the whole fit ----------------------------------------------------------------------------

def _excitation(w):
    """rms rate (deg/s) along the principal directions (3,) and the directions (3, 3)."""
    _, s, vt = np.linalg.svd(w, full_matrices=False)
    return s / np.sqrt(len(w)) / DEG, vt


def _check_excitation(w1, w2):
    """Raise TooLittleExcitation naming each segment's missing directions (sensor frames)."""
    missing = []
    figures = {}
    for name, w in (("upper arm", w1), ("forearm", w2)):
        exc, vt = _excitation(w)
        figures[name] = exc.tolist()
        if exc[1] < MIN_EXCITATION_DPS or exc[1] < MIN_EXCITATION_RATIO * exc[0]:
            about = ", ".join("(" + ", ".join(f"{c:+.2f}" for c in vt[i]) + ")" for i in (1, 2))
            missing.append(f"the {name} turned about one direction only ({exc[0]:.0f} deg/s rms "
                           f"about ({', '.join(f'{c:+.2f}' for c in vt[0])}), {exc[1]:.1f} and "
                           f"{exc[2]:.1f} deg/s about {about} in its sensor's frame)")
    if missing:
        raise TooLittleExcitation(
            f"too little excitation for the elbow axis: {'; '.join(missing)}; each segment must "
            f"turn about at least two directions (the second >= {MIN_EXCITATION_DPS:g} deg/s rms "
            f"and >= {MIN_EXCITATION_RATIO:.0%} of the first)")
    return figures


def calibrate(gyro1, acc1, gyro2, acc2, rate_hz, what="the free motion") -> HingeFit:
    """The hinge calibration from free motion of both segments (see the module docstring).

    gyro_i (n, 3) rad/s, acc_i (n, 3) m/s^2 (specific force), sensor frames, biases removed;
    rows with a non-finite value are left out. Raises NotAHinge / TooLittleExcitation."""
    gyro1, acc1, gyro2, acc2 = (np.asarray(x, dtype=np.float64) for x in (gyro1, acc1, gyro2, acc2))
    width = max(int(round(SMOOTH_S * rate_hz)), 1)
    ok = np.all(np.isfinite(np.concatenate([gyro1, acc1, gyro2, acc2], axis=1)), axis=1)
    w1s, w2s = _moving_mean(np.where(ok[:, None], gyro1, 0), width), _moving_mean(np.where(ok[:, None], gyro2, 0), width)
    okw = ok.copy()
    okw[1:] &= ok[:-1]
    okw[:-1] &= ok[1:]
    step = max(int(rate_hz // FIT_RATE_HZ), 1)
    idx = np.arange(width, len(ok) - width, step)
    idx = idx[okw[idx]]
    fast = np.maximum(np.linalg.norm(w1s[idx], axis=1), np.linalg.norm(w2s[idx], axis=1)) > MIN_RATE_DPS * DEG
    idx = idx[fast]
    if len(idx) < 50:
        raise TooLittleExcitation(f"too little excitation in {what}: fewer than 50 samples "
                                  f"(at {min(FIT_RATE_HZ, rate_hz):g} Hz) turn faster than "
                                  f"{MIN_RATE_DPS:g} deg/s: move both segments")
    w1, w2 = w1s[idx], w2s[idx]
    exc = _check_excitation(w1, w2)
    e1, e2, q = fit_axis(w1, w2)
    if q["hinge_residual_deg"] > MAX_HINGE_RESIDUAL_DEG:
        raise NotAHinge(
            f"{what}: not a hinge: the hinge constraint |w1 x e1| = |w2 x e2| leaves "
            f"{q['hinge_residual_deg']:.1f} deg (atan of rms residual {q['hinge_residual_dps']:.1f} "
            f"deg/s over the rms rate; a hinge stays below {MAX_HINGE_RESIDUAL_DEG:g} deg)")
    flex = np.sqrt(np.mean((w2 @ e2 - w1 @ e1) ** 2)) / DEG
    flex = min(flex, np.sqrt(np.mean((w2 @ e2 + w1 @ e1) ** 2)) / DEG)
    if flex < MIN_FLEXION_DPS:
        raise TooLittleExcitation(
            f"too little excitation for the elbow axis in {what}: the elbow hardly flexed "
            f"({flex:.1f} deg/s rms about the hinge, at least {MIN_FLEXION_DPS:g}): with the "
            f"elbow locked any axis fits; flex and extend it while moving")
    if max(q["axis_uncertainty_deg"]) > MAX_AXIS_UNCERTAINTY_DEG:
        raise TooLittleExcitation(
            f"too little excitation for the elbow axis in {what}: its uncertainty is "
            f"{q['axis_uncertainty_deg'][0]:.1f} deg (upper arm), {q['axis_uncertainty_deg'][1]:.1f} "
            f"deg (forearm), above {MAX_AXIS_UNCERTAINTY_DEG:g}: turn both segments about more "
            f"directions (rms rates {', '.join(f'{x:.0f}' for x in exc['upper arm'])} deg/s "
            f"(upper arm), {', '.join(f'{x:.0f}' for x in exc['forearm'])} deg/s (forearm) along "
            f"their principal directions)")

    # joint centre, then the sign of e2 from the centre's force along the axis
    wc = max(int(round(SMOOTH_CENTRE_S * rate_hz)), 1)
    w1c, w2c = (_moving_mean(np.where(ok[:, None], x, 0), wc) for x in (gyro1, gyro2))
    f1s, f2s = (_moving_mean(np.where(ok[:, None], x, 0), wc) for x in (acc1, acc2))
    G1 = _gamma(w1c[idx], np.gradient(w1c, 1.0 / rate_hz, axis=0)[idx])
    G2 = _gamma(w2c[idx], np.gradient(w2c, 1.0 / rate_hz, axis=0)[idx])
    f1, f2 = f1s[idx], f2s[idx]
    r1, r2, g1, g2, qc = fit_centre(f1, f2, G1, G2, e1, e2)
    corr = float(np.sum((g1 @ e1) * (g2 @ e2)))
    if corr < 0:
        e2 = -e2
    r1, r2, g1, g2, qc = fit_centre(f1, f2, G1, G2, e1, e2, axial=True)
    axial = np.abs(g1 @ e1) + np.abs(g2 @ e2)
    qc["axial_agreement_ms2"] = float(np.sqrt(np.mean((g1 @ e1 - g2 @ e2) ** 2)))
    qc["axial_rms_ms2"] = float(np.sqrt(np.mean(axial ** 2)) / 2)
    lever = min(np.linalg.norm(r1 - (r1 @ e1) * e1), np.linalg.norm(r2 - (r2 @ e2) * e2))
    qc["link_uncertainty_deg"] = float(np.degrees(np.arctan2(qc["uncertainty_m"], lever)))
    determined = qc["link_uncertainty_deg"] <= MAX_LINK_UNCERTAINTY_DEG
    L1 = L2 = E12 = None
    sign_by = "arbitrary"
    if determined:
        L1, L2 = _unit(r1 - (r1 @ e1) * e1), -_unit(r2 - (r2 @ e2) * e2)
        # flexion positive: the elbow spends its time on the positive side of the straight arm
        theta = hinge_angles(w1s, w2s, e1, e2, rate_hz)
        E12 = straight_rotation(e1, e2, L1, L2)
        a0 = _acc_angles(f1s[idx], f2s[idx], G1, G2, r1, r2, e1, e2, E12)
        off = np.angle(np.sum(np.exp(1j * (a0 - theta[idx]))))
        rel = np.angle(np.exp(1j * (theta[idx] + off)))
        if np.median(rel) < 0:
            e1, e2 = -e1, -e2
            E12 = straight_rotation(e1, e2, L1, L2)
        sign_by = "flexion positive (the side of the straight arm the elbow spent its time on)"
    quality = {
        "method": "free_motion",
        **q,
        "excitation_dps": exc,
        "flexion_dps": float(flex),
        "joint_centre": {**qc, "r1_m": r1.tolist(), "r2_m": r2.tolist(), "determined": bool(determined)},
        "sign": sign_by,
        "window_samples": int(len(ok)),
    }
    return HingeFit(e1, e2, r1 if determined else None, r2 if determined else None, L1, L2, E12, quality)


def straight_rotation(e1, e2, L1, L2):
    """E12 (w1 = E12 w2) at the straight arm: the rotation taking e2 onto e1 and the part of L2
    off the axis onto that of L1."""
    a2 = _unit(L2 - (L2 @ e2) * e2)
    a1 = _unit(L1 - (L1 @ e1) * e1)
    F1 = np.column_stack([a1, np.cross(e1, a1), e1])
    F2 = np.column_stack([a2, np.cross(e2, a2), e2])
    return F1 @ F2.T


def hinge_angles(w1, w2, e1, e2, rate_hz):
    """The angle about the hinge (rad, (n,)) integrated from the rates, 0 at sample 0."""
    d = w2 @ e2 - w1 @ e1
    return np.concatenate([[0.0], np.cumsum(0.5 * (d[1:] + d[:-1]))]) / rate_hz


def _acc_angles(f1, f2, G1, G2, r1, r2, e1, e2, E12):
    """The hinge angle (rad) relative to E12 each sample would show from the joint centre's
    specific force seen from both sides (no weighting)."""
    g1 = f1 + np.einsum("nij,j->ni", G1, r1)
    g2 = f2 + np.einsum("nij,j->ni", G2, r2)
    x2 = _tangent(e2)[0]
    y2 = np.cross(e2, x2)
    x1, y1 = E12 @ x2, E12 @ y2
    return np.arctan2(g1 @ y1, g1 @ x1) - np.arctan2(g2 @ y2, g2 @ x2)


def elbow_velocity(w1, w2, f1, f2, rate_hz, fit, lever1):
    """The elbow's velocity (n, 3) m/s in sensor 2's frame, ``R21 (w1 x (lever1 + r1))``: the
    upper arm turning about the shoulder (lever1: shoulder -> sensor 1, r1 sensor 1 -> joint
    centre, sensor 1's frame), R21 = (E12 Rot(e2, theta))^T with theta the hinge angle from the
    rates (w_i (n, 3) rad/s), its offset every ``WINDOW_S`` from the joint centre's specific
    force (f_i (n, 3) m/s^2; weighted by its part off the axis). None without a joint centre."""
    if fit.E12 is None:
        return None
    e1, e2, E12 = fit.e1, fit.e2, fit.E12
    theta = hinge_angles(w1, w2, e1, e2, rate_hz)
    step = max(int(rate_hz // FIT_RATE_HZ), 1)
    width = max(int(round(SMOOTH_S * rate_hz)), 1)
    idx = np.arange(width, len(w1) - width, step)
    ws = [_moving_mean(w, width) for w in (w1, w2)]
    fs = [_moving_mean(f, width) for f in (f1, f2)]
    Gs = [_gamma(w[idx], np.gradient(w, 1.0 / rate_hz, axis=0)[idx]) for w in ws]
    g1 = fs[0][idx] + np.einsum("nij,j->ni", Gs[0], fit.r1)
    g2 = fs[1][idx] + np.einsum("nij,j->ni", Gs[1], fit.r2)
    a0 = _acc_angles(fs[0][idx], fs[1][idx], *Gs, fit.r1, fit.r2, e1, e2, E12)
    wgt = np.minimum(np.linalg.norm(np.cross(g1, e1), axis=1), np.linalg.norm(np.cross(g2, e2), axis=1))
    z = wgt * np.exp(1j * (a0 - theta[idx]))
    block = (idx / rate_hz // sensor_gains.WINDOW_S).astype(np.int64)
    nb = int(block.max()) + 1
    off = np.angle(np.bincount(block, z.real, nb) + 1j * np.bincount(block, z.imag, nb))
    centres = (np.arange(nb) + 0.5) * sensor_gains.WINDOW_S
    t = np.arange(len(w1)) / rate_hz
    off = np.unwrap(off)
    th = theta + np.interp(t, centres, off)
    # R21 v = Rot(e2, -theta) E12^T v
    v1 = np.cross(w1, lever1 + fit.r1) @ E12             # E12^T (w1 x l), rows
    c, s_ = np.cos(th)[:, None], np.sin(th)[:, None]
    along = (v1 @ e2)[:, None] * e2
    return v1 * c - np.cross(e2, v1) * s_ + along * (1 - c)


# --- from a dump of the rig -------------------------------------------------------------------

def _stills(config, gyro, acc):
    """The still runs (:func:`armcapd.estimate.windows.stills`, thresholds of ``[still]``) of
    fused samples gyro, acc (n, 2, 3) rad/s, m/s^2 (finite), and their mask (n,)."""
    rate = config.rate_hz
    st = config.section("still")
    bias0, g_ref = windows.rest_levels(gyro, acc, rate, st["window_s"])
    mask = windows.still_mask(gyro, acc, rate, st["gyro_dps"], st["acc_g"], st["window_s"], bias0, g_ref)
    runs = windows.stills(mask, rate, st["min_s"])
    still = np.zeros(len(gyro), bool)
    for a, b in runs:
        still[a:b] = True
    return runs, still


def _gyro_bias(config, gyro, acc, runs, still):
    """The gyro biases (2, 3) rad/s: the mean over the stills, else the rest levels."""
    if runs:
        return gyro[still].mean(axis=0)
    return windows.rest_levels(gyro, acc, config.rate_hz, config.section("still")["window_s"])[0]


def calibrate_counts(config, counts, start=None, stop=None, what="the dump"):
    """The free-motion calibration from a dump's counts (n, ch) over samples [start, stop):
    fused as the protocol's calibration fuses them (high-to-low matching fitted with the
    stills, :class:`armcapd.fusion.Matching`), gyro biases the mean over the stills (else the
    sensors' rest levels), each sensor's accelerometer gain and bias and gyro gain from the
    motion (:mod:`.sensor_gains`; identity where the motion does not determine them), then the
    hinge fit on the corrected samples. No fit learns from a sample where a part saturated or
    clipped. Returns (HingeFit, Matching, Corrections)."""
    from .fit import untrusted

    rate = config.rate_hz
    fu0 = Fusion(config).convert(counts)
    runs, still = _stills(config, fu0.gyro, fu0.acc)
    bad = untrusted(fu0.flags, rate)
    matching = _matching.fit(config, counts, still_mask=still if runs else None, exclude=bad)
    fu = Fusion(config, matching).convert(counts)
    bias = _gyro_bias(config, fu.gyro, fu.acc, runs, still)
    sl = slice(start, stop)
    g = fu.gyro[sl] - bias
    speed = sensor_gains.speed_bound(windows.moving_mean(g, max(int(0.1 * rate), 1)))
    spans = sensor_gains.spans(np.linalg.norm(g, axis=2).sum(axis=1), ~bad[sl], rate)
    fa = fu.acc[sl]
    gn = np.where(bad[sl][:, None, None], np.nan, g)
    first = calibrate(gn[:, 0], fa[:, 0], gn[:, 1], fa[:, 1], rate, what)
    A1, b1, S1, q1 = sensor_gains.fit_sensor(g[:, 0], fa[:, 0], rate, spans, speed[:, 0])
    pivot_v = None
    if q1["gain_fitted"]:
        pivot_v = elbow_velocity(g[:, 0] @ S1.T, g[:, 1], fa[:, 0] @ A1.T - A1 @ b1, fa[:, 1], rate,
                                 first, np.asarray(q1["lever_m"]))
    A2, b2, S2, q2 = sensor_gains.fit_sensor(g[:, 1], fa[:, 1], rate, spans,
                                             speed[:, 0 if pivot_v is not None else 1], pivot_v)
    q2["elbow_velocity"] = "from the upper arm and the hinge" if pivot_v is not None else "unknown"
    for A, q, f in ((A1, q1, fa[:, 0]), (A2, q2, fa[:, 1])):
        k = None if q["gain_fitted"] else sensor_gains.still_scale(f, still[sl] & ~bad[sl])
        if k is not None:
            A *= k
            q["acc_scale_from_stills"] = k
    gain = np.array([[A1, S1], [A2, S2]])
    cbias = np.array([[b1, np.zeros(3)], [b2, np.zeros(3)]])
    qs = {"upper_arm": q1, "forearm": q2}
    cbias[:, 1] = bias
    corrections = Corrections(gain, cbias)
    fc = Fusion(config, matching, corrections).convert(counts)
    gc, ac = np.where(bad[:, None, None], np.nan, fc.gyro)[sl], fc.acc[sl]
    fit = calibrate(gc[:, 0], ac[:, 0], gc[:, 1], ac[:, 1], rate, what)
    fit.quality["gyro_bias_rad_s"] = np.asarray(bias).tolist()
    fit.quality["stills"] = len(runs)
    fit.quality["sensor_errors"] = qs
    fit.quality["untrusted_samples"] = int(bad[sl].sum())
    return fit, matching, corrections


def calibrate_si(config, gyro, acc, seq, start=None, stop=None, what="the file"):
    """The free-motion calibration from samples in SI (an imu-csv file: gyro, acc (n, 2, 3)
    rad/s, m/s^2, each sensor's frame; seq (n,) sample numbers, a gap where they jump) over
    rows [start, stop). Missing values and gaps are left out of the fits (with the samples
    next to them); gyro biases the mean over the stills, else the rest levels (both found on
    the samples with every value, the missing ones interpolated). Returns a HingeFit."""
    gyro, acc = np.asarray(gyro, np.float64), np.asarray(acc, np.float64)
    seq = np.asarray(seq, np.int64)
    ok = np.isfinite(gyro).all(axis=(1, 2)) & np.isfinite(acc).all(axis=(1, 2))
    if not ok.any():
        raise FreeMotionError(f"{what}: every sample has a missing value")
    filled = []
    for x in (gyro, acc):   # for the stills and the biases only
        flat = x.reshape(len(x), -1).copy()
        k = np.arange(len(x))
        for c in range(flat.shape[1]):
            flat[~ok, c] = np.interp(k[~ok], k[ok], flat[ok, c])
        filled.append(flat.reshape(x.shape))
    runs, still = _stills(config, *filled)
    bias = _gyro_bias(config, *filled, runs, still)
    sl = slice(start, stop)
    s = seq[sl] - seq[sl][0]
    grid = np.full((int(s[-1]) + 1, 2, 2, 3), np.nan)   # the rows on their sample grid
    grid[s, 0] = gyro[sl] - bias
    grid[s, 1] = acc[sl]
    g, a = grid[:, 0], grid[:, 1]
    fit = calibrate(g[:, 0], a[:, 0], g[:, 1], a[:, 1], config.rate_hz, what)
    fit.quality["gyro_bias_rad_s"] = np.asarray(bias).tolist()
    fit.quality["stills"] = len(runs)
    fit.quality["missing_samples"] = int((~ok[sl]).sum() + len(grid) - len(s))
    return fit


def cal_dict(fit: HingeFit, matching=None, corrections=None) -> dict:
    """CAL.json's content for a free-motion fit (E12, L1, L2 null where not determined; the
    fusion tables of a dump's fit, none for samples in SI)."""
    def v(x):
        return None if x is None else np.asarray(x).tolist()
    d = {"E12": v(fit.E12), "e1": v(fit.e1), "e2": v(fit.e2), "L1": v(fit.L1), "L2": v(fit.L2),
         "quality": fit.quality}
    if matching is not None:
        d["matching"] = matching.to_dict()
    if corrections is not None:
        d["corrections"] = corrections.to_dict()
    return d
