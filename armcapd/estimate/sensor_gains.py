"""Each sensor's accelerometer gain and bias and gyro gain from arbitrary motion: gravity carried
by the gyro.

Inputs per sensor: fused gyro (n, 3) rad/s (biases removed as well as known) and specific force
(n, 3) m/s^2, in the sensor's frame (its low-range gyroscope's axes); outputs the corrections
:class:`armcapd.fusion.Corrections` applies: ``f = acc_gain @ (f_m - acc_bias)``,
``w = gyro_gain @ w_m`` (the gain symmetric: its rotation is the frame's definition).

The model (no stills needed): over a time span the world-frame specific force integrates to
the velocity change plus gravity's, ``sum_t R(t) f(t) dt = dv + g tau u``, R the attitude from
the corrected gyro relative to the span's window start, u the window's up. The session is cut
into windows of ``WINDOW_S`` (each with its own up u and gyro bias change: the bias drifts),
each into spans of about ``SPAN_S`` whose bounds sit where the segments turn slowest. dv is the
velocity change of the point the segment turns about (the shoulder; the elbow, whose velocity
the caller gives when known) plus the sensor's own about it, ``R [w]x rho`` with the lever rho
fitted alongside; what is left is the span's residual, weighted by the pivot's speed bound
(``speed`` plus ``SPEED_FLOOR``) and Huber-weighted against spans where the pivot moved much.
An accelerometer turned or scaled against its gyro shows as gravity turning otherwise than the
gyro says (first order once the sensor turns within a window); ``|u| = 1`` pins the scale.
Gauss-Newton, the gyro re-integrated each iteration.

Priors of real parts' magnitudes hold what the motion leaves free. When the accelerometer's
rotation onto the gyro's axes has a standard error beyond ``MAX_ROTATION_SE`` (too little
rotation, or too few windows) the accelerometer is not fitted (identity, bias zero), and when the
gyro gain's entries are known to worse than ``MAX_GYRO_GAIN_SE`` neither is it; the quality
says why.
"""

from __future__ import annotations

import numpy as np

from armcapd.units import DEG, G

from .rotation import integrate_frames

#: window length (s): one up vector and one gyro bias change per window.
WINDOW_S = 10.0
#: span length (s), nominal; each bound moved to the slowest sample within a quarter span.
SPAN_S = 2.0
#: the elbow's speed, where its velocity is not known, is taken as at most this lever (m) times
#: the upper arm's rate; every pivot's speed bound has SPEED_FLOOR (m/s) added: the weight of a
#: span's dv is 1 / (SPEED_FLOOR + the bounds at its ends).
ARM_M = 0.35
SPEED_FLOOR = 0.05
#: at least this many windows; the accelerometer's rotation onto the gyro's axes with a standard
#: error beyond MAX_ROTATION_SE (rad, about any axis): not fitted.
MIN_WINDOWS = 3
MAX_ROTATION_SE = 2e-3
#: the gyro gain is fitted (else identity) when each entry's standard error is within this.
MAX_GYRO_GAIN_SE = 2e-3
#: priors (rms), what real parts show: gain entries off identity (a few %, ~1 deg of axes),
#: accelerometer bias (m/s^2, ~30 mg), the windows' gyro bias change (rad/s). They hold what
#: the motion does not determine (an arm turned within a limited range sees gravity along few
#: directions, so the scale and bias along them trade off) near the nominal part.
PRIOR_GAIN = 0.03
PRIOR_ACC_BIAS = 0.3
PRIOR_BIAS_CHANGE = 0.3 * DEG
PRIOR_LEVER = 1.0
ITERATIONS = 12
#: spans whose dv is beyond this many times the median span's weigh as that (Huber).
HUBER = 2.5
#: the sums run over block means at about this rate (Hz), after the gyro's integration at the
#: full rate.
FIT_RATE_HZ = 100.0

_SYM = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]


def _skew(v):
    """[v]x (m, 3, 3) of v (m, 3)."""
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def _sym(p):
    S = np.eye(3)
    for k, (i, j) in enumerate(_SYM):
        S[i, j] += p[k]
        if i != j:
            S[j, i] += p[k]
    return S


def _tangent(u):
    a = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    b1 = np.cross(u, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(u, b1)])


def spans(speed, usable, rate_hz):
    """Windows: a list of span bounds (k+1 sample indices each, multiples of the fits' decimation
    :func:`step`) where every sample is ``usable`` (n,) bool; bounds at the slowest ``speed``
    (n,) m/s within a quarter span."""
    n, st = len(speed), step(rate_hz)
    span, q = int(round(SPAN_S * rate_hz / st)), int(round(SPAN_S * rate_hz / st / 4))
    per = max(int(round(WINDOW_S / SPAN_S)), 2)
    sp = speed[:n - n % st].reshape(-1, st).max(axis=1)
    bounds = [0]
    while bounds[-1] + span + q < len(sp):
        c = bounds[-1] + span
        bounds.append(c - q + int(np.argmin(sp[c - q:c + q + 1])))
    bad = np.concatenate([[0], np.cumsum(~usable)])
    out = []
    for k in range(0, len(bounds) - per, per):
        b = np.asarray(bounds[k:k + per + 1]) * st
        if bad[b[-1]] == bad[b[0]]:
            out.append(b)
    return out


def step(rate_hz):
    """The fits' decimation: block means of this many samples (about FIT_RATE_HZ)."""
    return max(int(rate_hz // FIT_RATE_HZ), 1)


def _window_rows(w_m, f_m, b, A, c, S, rho, db, u, dt, weights, pivot_v):
    """One window's residuals (3 per span) and Jacobian blocks: global (3k, 21: A row-major, c,
    S sym, the lever rho) and own (3k, 5: bias change, u's tangent)."""
    a0, a1 = b[0], b[-1]
    st = step(1.0 / dt)
    wm, fm = w_m[a0:a1], f_m[a0:a1]
    R = integrate_frames(np.eye(3), np.ascontiguousarray(wm @ S.T - db), dt)

    def blocks(x):
        return x.reshape((-1, st) + x.shape[1:]).mean(axis=1)

    R, wm, fm, h = blocks(R), blocks(wm), blocks(fm), dt * st
    Rf = np.einsum("mij,mj->mi", R, fm @ A.T - c)
    Phi = np.cumsum(R, axis=0) * h                                  # int R ds
    Ew = np.zeros((len(wm), 6, 3))
    for k, (i, j) in enumerate(_SYM):
        Ew[:, k, i] += wm[:, j]
        if i != j:
            Ew[:, k, j] += wm[:, i]
    PsiS = np.cumsum(np.einsum("mij,mkj->mik", R, Ew), axis=0) * h   # (m, 3, 6)
    K = _skew(Rf)
    cols_A = np.einsum("mij,mk->mijk", R, fm).reshape(len(R), 3, 9)
    V = np.einsum("mij,mjk->mik", R, _skew(wm @ S.T - db))       # the lever's velocity R [w]x
    P = np.zeros((len(R), 3)) if pivot_v is None else np.einsum("mij,mj->mi", R, blocks(pivot_v[a0:a1]))
    cols = np.concatenate([cols_A, -R, -np.einsum("mij,mjk->mik", K, PsiS)], axis=2)
    cols_b = np.einsum("mij,mjk->mik", K, Phi)
    B = _tangent(u)
    edges = (b - a0) // st
    res, Jg, Jw = [], [], []
    for s in range(len(edges) - 1):
        sl = slice(edges[s], edges[s + 1])
        tau = (edges[s + 1] - edges[s]) * h
        wgt = weights[s]
        dV = V[min(edges[s + 1], len(V) - 1)] - V[edges[s]]
        dP = P[min(edges[s + 1], len(P) - 1)] - P[edges[s]]
        res.append(wgt * (Rf[sl].sum(axis=0) * h - G * tau * u - dV @ rho - dP))
        Jg.append(wgt * np.concatenate([cols[sl].sum(axis=0) * h, -dV], axis=1))
        Jw.append(wgt * np.concatenate([cols_b[sl].sum(axis=0) * h, -G * tau * B.T], axis=1))
    return np.concatenate(res), np.vstack(Jg), np.vstack(Jw)


def fit_sensor(w_m, f_m, rate_hz, windows, speed, pivot_v=None):
    """One sensor's acc gain A (3, 3), acc bias (3,) m/s^2 (f = A (f_m - bias)), gyro gain S
    (3, 3) symmetric (w = S w_m), and the quality. w_m, f_m (n, 3) SI; ``windows`` from
    :func:`spans`; ``speed`` (n,) m/s, the bound on the speed of the point the segment turns
    about (its velocity change is the residual; the sensor's own about that point is modelled,
    ``R [w]x rho`` with the lever rho (m, sensor frame) fitted alongside); ``pivot_v`` (n, 3)
    m/s: that point's velocity where it is known (in the sensor's frame)."""
    dt = 1.0 / rate_hz
    nw = len(windows)
    q = {"windows": nw, "window_s": WINDOW_S, "span_s": SPAN_S}
    if nw < MIN_WINDOWS:
        return _unfitted(q, f"{nw} windows of {WINDOW_S:g} s without a clip, {MIN_WINDOWS} needed")
    weights = [1.0 / (SPEED_FLOOR + speed[b[:-1]] + speed[b[1:]]) for b in windows]
    A, c, S, rho = np.eye(3), np.zeros(3), np.eye(3), np.zeros(3)
    db = np.zeros((nw, 3))
    us = []
    for b in windows:
        R = integrate_frames(np.eye(3), np.ascontiguousarray(w_m[b[0]:b[-1]]), dt)
        m = np.einsum("mij,mj->i", R, f_m[b[0]:b[-1]])
        us.append(m / np.linalg.norm(m))
    us = np.array(us)
    ng = 21
    prior = np.r_[np.full(9, 1 / PRIOR_GAIN), np.full(3, 1 / PRIOR_ACC_BIAS), np.full(6, 1 / PRIOR_GAIN),
                  np.full(3, 1 / PRIOR_LEVER)]
    for it in range(ITERATIONS + 1):
        rows = [_window_rows(w_m, f_m, b, A, c, S, rho, db[k], us[k], dt, weights[k], pivot_v)
                for k, b in enumerate(windows)]
        nr = sum(len(r[0]) for r in rows)
        J = np.zeros((nr, ng + 5 * nw))
        r = np.empty(nr)
        o = 0
        for k, (rk, Jg, Jw) in enumerate(rows):
            J[o:o + len(rk), :ng], J[o:o + len(rk), ng + 5 * k: ng + 5 * k + 5] = Jg, Jw
            r[o:o + len(rk)] = rk
            o += len(rk)
        # Huber: a span whose dv is far beyond the others' (the pivot moved) weighs less
        norm = np.linalg.norm(r.reshape(-1, 3), axis=1)
        h = np.repeat(np.sqrt(np.minimum(1.0, HUBER * np.median(norm) / np.maximum(norm, 1e-12))), 3)
        r, J = r * h, J * h[:, None]
        cur = np.r_[(A - np.eye(3)).ravel(), c, [S[i, j] - (i == j) for i, j in _SYM], rho]
        P = np.zeros((ng + 3 * nw, ng + 5 * nw))
        P[:ng, :ng] = np.diag(prior)
        for k in range(nw):
            P[ng + 3 * k: ng + 3 * k + 3, ng + 5 * k: ng + 5 * k + 3] = np.eye(3) / PRIOR_BIAS_CHANGE
        pr = np.r_[prior * cur, (db / PRIOR_BIAS_CHANGE).ravel()]
        # the residual's scale: the priors weigh against the data's own noise
        sigma = np.sqrt(max(r @ r / max(nr - ng - 5 * nw, 1), 1e-12))
        if it == ITERATIONS:
            break
        step, *_ = np.linalg.lstsq(np.vstack([J, sigma * P]), -np.concatenate([r, sigma * pr]),
                                   rcond=None)
        A = A + step[:9].reshape(3, 3)
        c = c + step[9:12]
        S = S + _sym(step[12:18]) - np.eye(3)
        rho = rho + step[18:21]
        for k in range(nw):
            db[k] += step[ng + 5 * k: ng + 5 * k + 3]
            u = us[k] + step[ng + 5 * k + 3: ng + 5 * k + 5] @ _tangent(us[k])
            us[k] = u / np.linalg.norm(u)
        if np.abs(step).max() < 1e-9:
            break
    N = J.T @ J + sigma ** 2 * P.T @ P
    # the rotation of A (its antisymmetric part) and the rest, each entry's standard error
    T = np.zeros((3, ng))
    for k, (i, j) in enumerate(((2, 1), (0, 2), (1, 0))):
        T[k, 3 * i + j], T[k, 3 * j + i] = 0.5, -0.5
    try:
        cov = sigma ** 2 * np.linalg.inv(N)[:ng, :ng]
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
        se_rot = float(np.sqrt(np.clip(np.diag(T @ cov @ T.T), 0, None)).max())
    except np.linalg.LinAlgError:
        se, se_rot = np.full(ng, np.inf), float("inf")
    q.update({"acc_rotation_se_deg": float(np.degrees(se_rot)),
              "acc_gain_se": float(se[:9].max()), "acc_bias_se_ms2": float(se[9:12].max()),
              "gyro_gain_se": float(se[12:18].max()),
              "dv_rms_ms": float(np.sqrt(np.mean((r / h / np.concatenate(
                  [np.repeat(w, 3) for w in weights])) ** 2))),
              "spans_down_weighted": int((h[::3] < 1).sum()),
              "gyro_bias_change_dps": float(np.abs(db).max() / DEG), "lever_m": rho.tolist()})
    q["gyro_gain_fitted"] = bool(q["gyro_gain_se"] <= MAX_GYRO_GAIN_SE)
    if not q["gyro_gain_fitted"]:
        q["gyro_reason"] = (f"gyro gain known to {q['gyro_gain_se']:.2g}, {MAX_GYRO_GAIN_SE:g} "
                            f"needed: too little rotation")
        S = np.eye(3)
    else:
        q["gyro_scale"] = np.linalg.eigvalsh(S).tolist()
    q["gain_fitted"] = bool(se_rot <= MAX_ROTATION_SE)
    if not q["gain_fitted"]:
        q["reason"] = (f"the accelerometer's axes known to {np.degrees(se_rot):.2g} deg, "
                       f"{np.degrees(MAX_ROTATION_SE):.2g} needed: too little rotation")
        return np.eye(3), np.zeros(3), S, q
    q["acc_axes_rotation_deg"] = _rotation_deg(A)
    return A, np.linalg.solve(A, c), S, q


def _rotation_deg(A):
    u, _, vt = np.linalg.svd(A)
    Q = u @ vt
    return float(np.degrees(np.arccos(np.clip((np.trace(Q) - 1) / 2, -1, 1))))


def _unfitted(q, reason):
    q.update({"gain_fitted": False, "reason": reason, "gyro_gain_fitted": False, "gyro_reason": reason})
    return np.eye(3), np.zeros(3), np.eye(3), q


def still_scale(f_m, still):
    """The accelerometer's common scale (a number) that makes ``|f| = g`` over the still samples
    (``still`` (n,) bool, f_m (n, 3) m/s^2), for one whose gain the motion did not determine:
    without it the still test (``|f|`` within ``[still] acc_g`` of g) can miss every still, and
    the estimator never tares. None without a still sample."""
    if not still.any():
        return None
    return float(G / np.mean(np.linalg.norm(f_m[still], axis=1)))


def speed_bound(gyro):
    """(n, 2) m/s: the bound on the speed of the point each segment turns about, beyond
    SPEED_FLOOR (the weights add it): the shoulder 0, the elbow (where its velocity is not known)
    ARM_M times the upper arm's rate; gyro (n, 2, 3) rad/s, smoothed."""
    w1 = np.linalg.norm(gyro[:, 0], axis=1)
    return np.stack([np.zeros_like(w1), ARM_M * w1], axis=1)
