"""The paper's calibration procedures, as fits over whole windows of fused SI data.

Inputs are (n, 3) arrays in one sensor's frame (its low-range gyroscope's axes): gyro rad/s,
acc (specific force) m/s^2; ``rate_hz`` the sample rate. Results are in the same frames.

- :func:`fit_pivot`: the sensor's gyro gain and accelerometer gain and bias from motions about
  a fixed pivot (the shoulder with the elbow locked, the elbow with the upper arm still) and
  stills: ``f = dw/dt x r + w x (w x r) + g0 u`` with ``u`` (up, in the sensor frame)
  following from integrating the corrected gyro; the accelerometer onto the gyro's axes. Also
  |f| = g in every still, and the gravity direction carried by the gyro from each still to
  the next must be the one the next still shows (this pins the gyro's scale).
- :func:`fit_e12`: E12 over SO(3) (Kabsch), ``w1 = E12 w2``, with residual and excitation.
- :func:`fit_elbow_axis`: e2 as the principal axis of the forearm's rate relative to the upper
  arm, sign by the first movement (flexion), e1 = E12 e2.
- :func:`fit_link`: L = -g/|g| over the hanging still (17, 18).
- :func:`calibrate`: all of it from a dump's counts, windows found (:mod:`.windows`) or given;
  :func:`calibrate_si`: the same from samples already in SI, less the fits that need counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd import flags
from armcapd.errors import ArmcapError
from armcapd.fusion import Corrections, Fusion
from armcapd.units import DEG, G

from . import matching as _matching
from . import windows
from .rotation import integrate_frames
from .windows import moving_mean, runs

#: E12 is refused when the second-strongest rotation direction has less rms rate than this
#: (deg/s) or than this fraction of the strongest.
MIN_EXCITATION_DPS = 5.0
MIN_EXCITATION_RATIO = 0.1
#: samples slower than this (deg/s) are left out of the E12 and elbow-axis fits.
MIN_RATE_DPS = 5.0
#: left out at both ends of every still (s): the still test lags a motion's slow start and end.
STILL_EDGE_S = 0.25
#: a pivot fit whose gyro or accelerometer gain is off 1 by more than this (fraction, along any
#: direction) has not converged: real parts are a few percent off.
MAX_GAIN_ERROR = 0.1
#: samples this near (s) one where a part saturated or clipped are left out of the fits too.
UNTRUSTED_PAD_S = 0.1


class CalibrationError(ArmcapError):
    """A calibration window that cannot give its estimate (names the window and why)."""


# --- rotations ---------------------------------------------------------------------------

def angle_deg(a, b) -> float:
    """Angle between two vectors, deg."""
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_angle_deg(R) -> float:
    """Angle of a rotation matrix, deg."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _unit(v):
    return v / np.linalg.norm(v)


# --- sensor errors from motions about a fixed pivot ---------------------------------------

@dataclass
class PivotFit:
    """One sensor's corrections, ``w = gyro_gain @ (w_m - gyro_bias)`` and
    ``f = acc_gain @ (a_m - acc_bias)`` (SI), and the fit's figures."""

    gyro_gain: np.ndarray
    gyro_bias: np.ndarray
    acc_gain: np.ndarray
    acc_bias: np.ndarray
    quality: dict = field(default_factory=dict)


def _sym(p):
    return np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])


class _PivotProblem:
    """Residuals of the pivot model over decimated samples, of |f| = g in the stills, and of
    the gravity direction carried by the gyro from each still to the next (but over an
    ``untrusted`` sample, (n,) bool); parameters [gyro gain sym (6), acc gain (9), acc bias (3),
    then per segment lever r (3), up u0 (3)]."""

    def __init__(self, gyro, acc, rate_hz, bias, segments, stills, smooth_s, step, untrusted):
        self.dt = 1.0 / rate_hz
        # still to still: the rates in between (bias: the two stills' mean), both stills' mean f
        self.transits = []
        self.transits_left_out = 0
        for sa, sb in zip(stills[:-1], stills[1:]):
            a, b = (sa.start + sa.stop) // 2, (sb.start + sb.stop) // 2
            if untrusted[a:b + 1].any():        # the rotation over a clip is unknown
                self.transits_left_out += 1
                continue
            wb = 0.5 * (gyro[sa].mean(axis=0) + gyro[sb].mean(axis=0))
            wm = gyro[a:b + 1] - wb
            wgt = G * np.sqrt(min(sa.stop - sa.start, sb.stop - sb.start) / step)
            self.transits.append((wm, acc[sa].mean(axis=0), acc[sb].mean(axis=0), wgt))
        self.width = max(int(round(smooth_s * rate_hz)), 1)
        self.seg = []
        for sl in segments:
            wm = gyro[sl] - _segment_bias(gyro, sl, stills, bias)
            idx = np.arange(self.width, len(wm) - self.width, step)
            self.seg.append((wm, self._smooth(acc[sl])[idx], idx))
        self.stills = [(acc[sl].mean(axis=0), np.sqrt((sl.stop - sl.start) / step)) for sl in stills]
        self._cache = (None, None)

    def _smooth(self, x):
        """A triangular low-pass (two moving means), alike on model and measurement."""
        return moving_mean(moving_mean(x, self.width), self.width)

    def _rotations(self, Gc):
        """Each segment's attitudes (n, 3, 3) and each transit's whole rotation (3, 3)."""
        key = Gc.tobytes()
        if self._cache[0] != key:
            segs = [integrate_frames(np.eye(3), np.ascontiguousarray(wm @ Gc.T), self.dt)
                    for wm, _, _ in self.seg]
            trans = [integrate_frames(np.eye(3), np.ascontiguousarray(wm @ Gc.T), self.dt)[-1]
                     for wm, _, _, _ in self.transits]
            self._cache = (key, (segs, trans))
        return self._cache[1]

    def unpack(self, p):
        Gc = np.eye(3) + _sym(p[0:6])
        A = np.eye(3) + p[6:15].reshape(3, 3)
        b = p[15:18]
        return Gc, A, b

    def residual(self, p):
        Gc, A, b = self.unpack(p)
        Rs, Rt = self._rotations(Gc)
        out = []
        for j, ((wm, am, idx), R) in enumerate(zip(self.seg, Rs)):
            r = p[18 + 6 * j: 21 + 6 * j]
            u0 = _unit(p[21 + 6 * j: 24 + 6 * j])
            w = wm @ Gc.T
            al = np.gradient(w, self.dt, axis=0)
            model = (np.cross(al, r) + np.cross(w, np.cross(w, r))
                     + G * np.einsum("kji,j->ki", R, u0))
            # model and measurement smoothed alike: the rate's derivative is noisy
            out.append(((am - b) @ A.T - self._smooth(model)[idx]).ravel())
        for mean, wgt in self.stills:
            out.append([wgt * (np.linalg.norm(A @ (mean - b)) - G)])
        for (_, fa, fb, wgt), R in zip(self.transits, Rt):
            ua, ub = _unit(A @ (fa - b)), _unit(A @ (fb - b))
            out.append(wgt * (R.T @ ua - ub))
        return np.concatenate(out)

    def start(self):
        p = np.zeros(18 + 6 * len(self.seg))
        for j, (_, am, _) in enumerate(self.seg):
            p[21 + 6 * j: 24 + 6 * j] = _unit(am[0])
        return p


def _segment_bias(gyro, sl, stills, default):
    """The gyro bias (n, 3) over the segment ``sl``: the line in time between the means of the
    last still before it and the first still after it (the bias drifts), else ``default``."""
    before = [s for s in stills if s.stop <= sl.start]
    after = [s for s in stills if s.start >= sl.stop]
    if not before or not after:
        return default
    sa, sb = before[-1], after[0]
    ba, bb = gyro[sa].mean(axis=0), gyro[sb].mean(axis=0)
    ca, cb = 0.5 * (sa.start + sa.stop - 1), 0.5 * (sb.start + sb.stop - 1)
    tau = (np.arange(sl.start, sl.stop) - ca) / (cb - ca)
    return ba + tau[:, None] * (bb - ba)


def _levenberg_marquardt(fun, p, iters=40, tol=1e-10):
    """Minimise |fun(p)|^2 (numeric Jacobian); returns p and the final residual vector."""
    r = fun(p)
    cost = r @ r
    lam = 1e-3
    for _ in range(iters):
        J = np.empty((len(r), len(p)))
        for i in range(len(p)):
            h = 1e-6 * max(1.0, abs(p[i]))
            q = p.copy()
            q[i] += h
            J[:, i] = (fun(q) - r) / h
        JtJ, Jtr = J.T @ J, J.T @ r
        improved = False
        while lam < 1e8:
            step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -Jtr)
            rn = fun(p + step)
            cn = rn @ rn
            if cn < cost:
                done = cost - cn < tol * cost
                p, r, cost, lam, improved = p + step, rn, cn, max(lam / 10, 1e-9), True
                break
            lam *= 10
        if not improved or done:
            break
    return p, r


def _embed(p0, held, q):
    """p0 with its entries not ``held`` replaced by q."""
    p = p0.copy()
    p[~held] = q
    return p


def fit_pivot(gyro, acc, rate_hz, segments, stills, smooth_s=0.05, step=10,
              untrusted=None) -> PivotFit:
    """One sensor's gyro gain (symmetric: scale and cross-axis; its rotation is the frame's
    definition), accelerometer gain (3x3, onto the gyro's axes) and bias, gyro bias.

    gyro, acc (n, 3) fused SI in the sensor frame; ``segments``: slices over which the sensor
    turns about a fixed pivot (each with its own lever and starting tilt); ``stills``: slices
    where it is still (gyro bias, and |f| = g there); ``untrusted`` (n,) bool: samples where a
    part saturated or clipped (no still-to-still rotation is carried across one; the segments
    and stills are the caller's to keep clear of them).
    """
    if untrusted is None:
        untrusted = np.zeros(len(gyro), bool)
    bias = np.mean(np.concatenate([gyro[sl] for sl in stills]), axis=0)
    prob = _PivotProblem(gyro, acc, rate_hz, bias, segments, stills, smooth_s, step, untrusted)
    # Two stages: the gyro's nominal gain held while the levers, tilts and accelerometer settle,
    # then all free. Freed at once, the first steps (levers 0, tilt from one sample) can trade
    # the gyro's scale for lever and tilt and sink into a minimum with the scale near 0.
    p0 = prob.start()
    held = np.zeros(len(p0), bool)
    held[:6] = True
    p, _ = _levenberg_marquardt(lambda q: prob.residual(_embed(p0, held, q)), p0[~held])
    p, r = _levenberg_marquardt(prob.residual, _embed(p0, held, p))
    Gc, A, b = prob.unpack(p)
    nseg = sum(len(s[2]) for s in prob.seg) * 3
    q = {
        "residual_ms2": float(np.sqrt(np.mean(r[:nseg] ** 2))) if nseg else None,
        "still_g_error_ms2": [float(x / w) for x, (_, w) in zip(r[nseg:], prob.stills)],
        "still_to_still_tilt_deg": [
            float(np.degrees(np.linalg.norm(r[k:k + 3]) / w)) for k, (_, _, _, w) in
            zip(range(nseg + len(prob.stills), len(r), 3), prob.transits)],
        "levers_m": [p[18 + 6 * j: 21 + 6 * j].tolist() for j in range(len(segments))],
        "gyro_scale": np.linalg.eigvalsh(Gc).tolist(),
        "acc_axes_rotation_deg": rotation_angle_deg(_polar(A)),
        "segments": len(segments), "stills": len(stills),
        "still_to_still_left_out": prob.transits_left_out,
    }
    gains = np.concatenate([np.linalg.eigvalsh(Gc), np.linalg.svd(A, compute_uv=False)])
    q["converged"] = bool(np.all(np.abs(gains - 1.0) <= MAX_GAIN_ERROR))
    return PivotFit(Gc, bias, A, b, q)


def _polar(A):
    u, _, vt = np.linalg.svd(A)
    return u @ vt


# --- E12, the elbow axis, the links ------------------------------------------------------

def fit_e12(w1, w2, what="locked-elbow window"):
    """E12 (w1 = E12 w2) over SO(3) from rates (n, 3) rad/s of both sensors turning together.

    Returns E12 and its quality: residual (rms |w1 - E12 w2|, deg/s), excitation (rms rate
    along the three principal directions, deg/s). Raises CalibrationError when the motion
    excites fewer than two axes.
    """
    fast = np.linalg.norm(w2, axis=1) > MIN_RATE_DPS * DEG
    w1, w2 = w1[fast], w2[fast]
    if len(w2) < 10:
        raise CalibrationError(f"{what}: the arm hardly turns (fewer than 10 samples above "
                               f"{MIN_RATE_DPS:g} deg/s): rotate the arm about the shoulder")
    exc = np.linalg.svd(w2, compute_uv=False) / np.sqrt(len(w2)) / DEG
    if exc[1] < MIN_EXCITATION_DPS or exc[1] < MIN_EXCITATION_RATIO * exc[0]:
        raise CalibrationError(
            f"{what}: the rotation excites fewer than two axes (rms rate along its principal "
            f"directions {exc[0]:.1f}, {exc[1]:.1f}, {exc[2]:.1f} deg/s; the second must be at "
            f"least {MIN_EXCITATION_DPS:g} deg/s and {MIN_EXCITATION_RATIO:.0%} of the first), "
            f"so E12 is undetermined: turn the arm about the shoulder in two directions")
    u, _, vt = np.linalg.svd(w1.T @ w2)
    E12 = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    res = np.sqrt(np.mean(np.sum((w1 - w2 @ E12.T) ** 2, axis=1))) / DEG
    return E12, {"residual_dps": float(res), "excitation_dps": exc.tolist(), "samples": int(len(w2))}


def fit_elbow_axis(w1, w2, E12, rate_hz, what="elbow-flexion window"):
    """e1, e2 (unit, in each sensor's frame) from rates (n, 3) rad/s over a flexion.

    The principal axis of the forearm's rate relative to the upper arm (in sensor 2's frame),
    signed so that the first movement (flexion) is a positive rotation about it.
    Quality: axis spread (deg, atan of the second over the first singular value), excursion
    (deg, the range of the flexion angle), samples.
    """
    rel = w2 - w1 @ E12          # E12^T w1, row-wise
    fast = np.linalg.norm(rel, axis=1) > MIN_RATE_DPS * DEG
    if fast.sum() < 10:
        raise CalibrationError(f"{what}: the elbow hardly moves (fewer than 10 samples above "
                               f"{MIN_RATE_DPS:g} deg/s): flex and extend the elbow")
    _, s, vt = np.linalg.svd(rel[fast], full_matrices=False)
    e2 = vt[0]
    theta = np.cumsum(rel @ e2) / rate_hz
    big = np.abs(theta) > 0.5 * np.abs(theta).max()
    if theta[np.argmax(big)] < 0:
        e2, theta = -e2, -theta
    e1 = E12 @ e2
    q = {"spread_deg": float(np.degrees(np.arctan2(s[1], s[0]))),
         "excursion_deg": float(np.degrees(theta.max() - theta.min())),
         "samples": int(fast.sum())}
    return e1, e2, q


def fit_link(acc, gyro):
    """L = -mean(f)/|mean(f)| over the hanging still (acc, gyro (n, 3) SI, corrected).

    Quality: stillness (rms |w| deg/s, rms deviation of f from its mean, m/s^2), |g| seen (m/s^2).
    """
    m = acc.mean(axis=0)
    q = {"stillness_dps": float(np.sqrt(np.mean(np.sum(gyro ** 2, axis=1))) / DEG),
         "acc_rms_ms2": float(np.sqrt(np.mean(np.sum((acc - m) ** 2, axis=1)))),
         "g_ms2": float(np.linalg.norm(m)), "samples": int(len(acc))}
    return -_unit(m), q


def mount_angle_deg(L, e) -> float:
    """The angle (deg) of the rotation from the sensor's axes to the link frame
    [L, e_perp, L x e_perp] (e's sign taken to make it the smaller): 0 for a sensor whose
    x axis lies along the link and y along the elbow axis; 20 on the paper's rig."""
    ep = _unit(e - np.dot(e, L) * L)
    return min(rotation_angle_deg(np.column_stack([L, s * ep, np.cross(L, s * ep)])) for s in (1, -1))


# --- the whole calibration from a dump ----------------------------------------------------

WINDOW_KINDS = ("static_hanging", "locked_elbow", "elbow_flexion")


@dataclass
class Result:
    """What :func:`calibrate` found: the estimates (sensor frames), the fusion's matching and
    corrections, the quality figures, and the windows used (kind -> (start, stop) samples)."""

    E12: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    matching: object
    corrections: object
    quality: dict
    windows: dict
    found: list


def untrusted(part_flags, rate_hz, pad_s=UNTRUSTED_PAD_S) -> np.ndarray:
    """(n,) bool: the samples no fit may learn from, where a part of either sensor saturated or
    clipped (fused flags (n, 2), :data:`armcapd.flags.SATURATION_INVALID`), and ``pad_s`` either
    side of them (the fits' smoothing and derivatives reach that far)."""
    bad = np.any(np.asarray(part_flags) & flags.SATURATION_INVALID, axis=1)
    pad = int(round(pad_s * rate_hz))
    if not bad.any() or pad <= 0:
        return bad
    c = np.concatenate([[0], np.cumsum(bad)])
    k = np.arange(len(bad))
    return c[np.minimum(k + pad + 1, len(bad))] - c[np.maximum(k - pad, 0)] > 0


def _clean(window, bad):
    """``window`` (start, stop) cut to its longest run free of ``bad`` samples, and how many of
    its samples that leaves out."""
    a, b = window
    if not bad[a:b].any():
        return window, 0
    best = max(runs(~bad[a:b]), key=lambda r: r[1] - r[0], default=(0, 0))
    return (a + best[0], a + best[1]), (b - a) - (best[1] - best[0])


def calibrate(config, counts, given=None, t0=0.0) -> Result:
    """Calibrate from a dump's counts (n, ch). ``given``: kind -> (start, stop) samples for any
    of ``WINDOW_KINDS``; the others are found in the data (:func:`windows.find`). A given
    hanging window is cut to the still it overlaps (:func:`windows.still_part`), a given
    locked-elbow window to where both sensors turn together (:func:`windows.locked_part`).
    ``t0`` (s): the time of sample 0, for the messages and the report.

    No fit learns from a sample where a part saturated or clipped (:func:`untrusted`): the
    matching leaves them out, the windows are cut to their longest run without one, stills
    holding one are dropped and no still-to-still rotation is carried across one;
    ``quality["left_out"]`` counts what was left out."""
    rate = config.rate_hz
    fu0 = Fusion(config).convert(counts)
    bad = untrusted(fu0.flags, rate)
    use, found, still_runs, mask = _windows(config, fu0.gyro, fu0.acc, given, t0, bad)
    kept = [r for r in still_runs if not bad[r[0]:r[1]].any()]
    left_out = {"saturated_samples": int(np.any(fu0.flags & flags.SATURATION_INVALID, axis=1).sum()),
                "untrusted_samples": int(bad.sum()), "stills": len(still_runs) - len(kept)}
    if len(kept) < len(still_runs):
        still_runs = kept
        mask[:] = False
        for a, b in kept:
            mask[a:b] = True
    matching = _matching.fit(config, counts, still_mask=mask, exclude=bad)
    left_out["matching"] = {s: {k: q["left_out"] for k, q in qs.items()}
                            for s, qs in matching.quality.items()}
    fu1 = Fusion(config, matching).convert(counts)
    _settle(use, given, fu1.gyro - fu1.gyro[mask].mean(axis=0), still_runs, rate)
    lock, ok = slice(*use["locked_elbow"]), ~bad
    left_out["windows"] = {k: int(bad[slice(*use[k])].sum()) for k in WINDOW_KINDS}
    # the pivot integrates the rates through its segments: each its longest run without a clip
    seg = {k: _clean(use[k], bad) for k in ("locked_elbow", "elbow_flexion")}
    left_out["pivot_segments"] = {k: n for k, (_, n) in seg.items()}
    segs = {k: slice(*w) for k, (w, _) in seg.items()}
    stills = [slice(a, b) for a, b in still_runs]
    # a locked-elbow motion that cannot give E12 is refused before anything is fitted to it
    fit_e12(fu1.gyro[lock, 0][ok[lock]], fu1.gyro[lock, 1][ok[lock]],
            _what("locked-elbow", use, rate, t0))
    # each sensor's gains and biases: both turn about the shoulder in the locked-elbow motion,
    # the forearm about the elbow in the flexion
    gain, bias, qs = np.tile(np.eye(3), (2, 2, 1, 1)), np.zeros((2, 2, 3)), {}
    left_out["still_to_still"] = {}
    for s, over in ((0, [segs["locked_elbow"]]), (1, [segs["locked_elbow"], segs["elbow_flexion"]])):
        pf = fit_pivot(fu1.gyro[:, s], fu1.acc[:, s], rate, over, stills, untrusted=bad)
        name = ("upper_arm", "forearm")[s]
        left_out["still_to_still"][name] = pf.quality["still_to_still_left_out"]
        if not pf.quality["converged"]:
            names = ("locked-elbow",) if s == 0 else ("locked-elbow", "elbow-flexion")
            raise CalibrationError(
                f"{('upper arm', 'forearm')[s]}: the fit of its gyro and accelerometer gains over "
                f"the {' and '.join(_what(k, use, rate, t0) for k in names)} did not converge "
                f"(gyro scale {', '.join(f'{x:.3f}' for x in pf.quality['gyro_scale'])}, more "
                f"than {MAX_GAIN_ERROR:.0%} off 1): check that the elbow was locked, and the "
                f"upper arm still, over those windows")
        gain[s, 0], bias[s, 0], gain[s, 1], bias[s, 1] = pf.acc_gain, pf.acc_bias, pf.gyro_gain, pf.gyro_bias
        qs[name] = pf.quality
    corrections = Corrections(gain, bias)
    fu = Fusion(config, matching, corrections).convert(counts)
    est, quality = _geometry(fu.gyro, fu.acc, use, rate, t0,
                             {"sensor_errors": qs, "left_out": left_out}, ok)
    return Result(*est, matching, corrections, quality, use, found)


def calibrate_si(config, gyro, acc, given=None, t0=0.0) -> Result:
    """Calibrate from samples already in SI (gyro (n, 2, 3) rad/s, acc (n, 2, 3) m/s^2, each
    sensor's frame; an imu-csv file), as :func:`calibrate` does from counts, less what needs
    counts and parts: no matching of the parts and no fit of the sensors' gains and biases
    (``matching`` and ``corrections`` None). The gyro biases, the stills' mean rates, are taken
    out for the E12 and elbow-axis fits. Missing values (nan) are filled in by linear
    interpolation for the fits (``quality["missing_filled"]``: how many samples)."""
    rate = config.rate_hz
    gyro, acc = np.array(gyro, dtype=np.float64), np.array(acc, dtype=np.float64)
    bad = ~(np.isfinite(gyro).all(axis=(1, 2)) & np.isfinite(acc).all(axis=(1, 2)))
    if bad.all():
        raise CalibrationError("every sample has a missing value")
    if bad.any():
        k = np.arange(len(bad))
        for x in (gyro, acc):
            flat = x.reshape(len(x), -1)
            for c in range(flat.shape[1]):
                flat[bad, c] = np.interp(k[bad], k[~bad], flat[~bad, c])
    use, found, still_runs, mask = _windows(config, gyro, acc, given, t0)
    gyro = gyro - gyro[mask].mean(axis=0)
    _settle(use, given, gyro, still_runs, rate)
    est, quality = _geometry(gyro, acc, use, rate, t0, {"missing_filled": int(bad.sum())})
    return Result(*est, None, None, quality, use, found)


def _windows(config, gyro, acc, given, t0, untrusted=None):
    """The protocol's windows to use (kind -> (start, stop)), every window found, the still
    runs less their edges, and their mask (n,), from fused SI samples (n, 2, 3) (``untrusted``
    (n,) bool: samples where a part saturated or clipped, see :func:`windows.find`)."""
    rate = config.rate_hz
    st = config.section("still")
    found = windows.find(gyro, acc, rate, st["gyro_dps"], st["acc_g"], st["window_s"], st["min_s"],
                   untrusted=untrusted)
    use = {}
    for kind in WINDOW_KINDS:
        if given and given.get(kind) is not None:
            use[kind] = tuple(given[kind])
        else:
            w = windows.first(found, kind)
            if w is None:
                raise CalibrationError(f"no {kind.replace('_', '-')} window given and none found in "
                                       f"the data (found: {describe(found, rate, t0) or 'nothing'}); "
                                       f"give it as --{kind.replace('_', '-')} A:B")
            use[kind] = (w.start, w.stop)
    # the still test lags a motion's slow start and end: the stills' edges are left out
    edge = int(STILL_EDGE_S * rate)
    still_runs = [(w.start + edge, w.stop - edge) for w in found
                  if w.kind in ("still", "static_hanging") and len(w) > 4 * edge]
    if not still_runs:
        raise CalibrationError("no still of at least "
                               f"{st['min_s']:g} s in the data: the gyro biases need one")
    mask = np.zeros(len(gyro), bool)
    for a, b in still_runs:
        mask[a:b] = True
    return use, found, still_runs, mask


def _settle(use, given, gyro, still_runs, rate):
    """Cut the windows in ``use`` (in place) to their usable part: a given locked-elbow window
    to where both sensors turn together (gyro (n, 2, 3) rad/s, biases removed); the hanging
    window to its still part (a found one less the still test's edges)."""
    edge = int(STILL_EDGE_S * rate)
    if given and given.get("locked_elbow") is not None:
        use["locked_elbow"] = windows.locked_part(gyro, rate, use["locked_elbow"])
    if not (given and given.get("static_hanging") is not None):
        a, b = use["static_hanging"]
        use["static_hanging"] = (a + edge, b - edge) if b - a > 4 * edge else (a, b)
    else:   # a given window that runs into the motion next to it: its still part only
        use["static_hanging"] = windows.still_part(use["static_hanging"], still_runs, int(0.5 * rate))


def _geometry(gyro, acc, use, rate, t0, more, ok=None):
    """(E12, e1, e2, L1, L2) from (corrected) SI samples (n, 2, 3) over the windows ``use``
    (their samples where ``ok`` (n,) bool, default all), and the quality figures (with
    ``more`` before the windows)."""
    def part(x, kind):
        sl = slice(*use[kind])
        return x[sl] if ok is None else x[sl][ok[sl]]

    g_lock, g_flex = part(gyro, "locked_elbow"), part(gyro, "elbow_flexion")
    g_hang, a_hang = part(gyro, "static_hanging"), part(acc, "static_hanging")
    E12, q12 = fit_e12(g_lock[:, 0], g_lock[:, 1], _what("locked-elbow", use, rate, t0))
    e1, e2, qe = fit_elbow_axis(g_flex[:, 0], g_flex[:, 1], E12, rate,
                                _what("elbow-flexion", use, rate, t0))
    L1, q1 = fit_link(a_hang[:, 0], g_hang[:, 0])
    L2, q2 = fit_link(a_hang[:, 1], g_hang[:, 1])
    return (E12, e1, e2, L1, L2), {
        "E12": {**q12, "angle_deg": rotation_angle_deg(E12)},
        "elbow_axis": qe,
        "L1": q1, "L2": q2,
        "mount_angle_deg": {"upper_arm": mount_angle_deg(L1, e1), "forearm": mount_angle_deg(L2, e2)},
        "link_vs_axis_deg": {"upper_arm": angle_deg(L1, e1), "forearm": angle_deg(L2, e2)},
        **more,
        "windows_s": {k: [t0 + a / rate, t0 + b / rate] for k, (a, b) in use.items()},
    }


def _what(name, use, rate, t0):
    a, b = use[name.replace("-", "_")]
    return f"{name} window {t0 + a / rate:.2f}:{t0 + b / rate:.2f} s"


def describe(found, rate, t0=0.0) -> str:
    """The windows as ``kind A:B s, ...``."""
    return ", ".join(f"{w.kind} {t0 + w.start / rate:.2f}:{t0 + w.stop / rate:.2f} s" for w in found)
