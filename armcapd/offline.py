"""Offline processing of a dump: the causal estimator, then positions with look-ahead.

Orientation (E1, E2, the link vectors, the elbow angle) is the live estimator's, sample by
sample, unchanged: the dump goes through the live path's step
(:meth:`armcapd.pipeline.Pipeline.estimate`, a block per run of consecutive samples, at the
dump's own t). Positions are recomputed from the same frame matrices and specific force,
knowing the whole trial (:func:`positions`):

1. the trial is cut at its stills' anchors (a still's re-tare, else its middle) into spans
   over which the frame matrices are continuous;
2. per span, a small model of the upper-arm sensor's errors (gyro gain and bias: a tilt that
   grows with the motion; accelerometer bias and gain; a tilt at the anchor) is fitted by
   least squares with a prior of the size calibration leaves, to what the trial shows of it:
   the world acceleration in the stills at both ends (zero in truth), the velocity at the
   motion's end (zero), and, given, the measured final displacement; it is taken out;
3. the velocity is zero in the stills and integrated over each motion from a margin into the
   still before to one into the still after; what is left at its end is removed as a constant
   acceleration; what is left of the final displacement is spread over the motions with a
   weight that is zero at their ends (the paper's correction).

World frame: the tare's (z up); m, m/s, m/s^2, s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd import dumps as _dump
from armcapd import flags, pose
from armcapd.drivers.base import Block
from armcapd.dumps.imu_csv import SiFusion
from armcapd.errors import ArmcapError
from armcapd.estimate.estimator import Estimator
from armcapd.estimate.windows import runs
from armcapd.fusion import Corrections, Fusion, Matching
from armcapd.pipeline import Pipeline
from armcapd.units import G


@dataclass
class Processed:
    """Pose rows (n, pose.WIDTH), one per sample of the range in order (nan before the tare),
    and a report."""

    rows: np.ndarray
    info: dict = field(default_factory=dict)


def _velocity(t, spans, acc):
    """Velocity (n, 3) integrated over each span ``(c, d, closed)`` from rest at c, of the
    acceleration acc (n, 3); a closed span ends at rest too: what is left there is removed as a
    constant acceleration. Returns v and the closed spans' drifts."""
    v = np.zeros((len(t), 3))
    drifts = []
    for c, d, closed in spans:
        seg = _trapezoid(acc[c:d + 1], np.diff(t[c:d + 1]))
        if closed:
            drift = seg[-1].copy()
            seg -= drift[None, :] * ((t[c:d + 1] - t[c]) / (t[d] - t[c]))[:, None]
            drifts.append(drift)
        v[c:d + 1] = seg
    return v, drifts


def _trapezoid(x, dt):
    """Running trapezoid integral of x (n, ...) over steps dt (n-1,), starting at 0."""
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * dt.reshape((-1,) + (1,) * (x.ndim - 1)), axis=0)
    return out


#: The error model's prior standard deviations (what calibration leaves, per sensor axis) and
#: the observations' noise; SI (rad/s, m/s^2, rad, m/s, m), gains as fractions. In the
#: report (``info["error_model"]``, per span) biases are deg/s and mg, tilts deg.
PRIOR = {"gyro_gain": 3e-3, "gyro_bias": np.radians(0.05), "acc_bias": 2e-3 * G,
         "acc_gain": 3e-3, "tilt": np.radians(0.5)}
NOISE = {"still_acc": 1e-3 * G, "velocity": 0.005, "position": 0.002}
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
#: the error model's parameters per span: (name, count)
PARAMS = (("gyro_gain", 6), ("gyro_bias", 3), ("acc_bias", 3), ("acc_gain", 9), ("tilt", 2))


def _basis(t, E1, f1, w1, fw, spans):
    """The world acceleration error (K, n, 3) per unit of each parameter of the upper-arm
    sensor's error model, and the parameters' prior standard deviations (K,).

    Per span (each its own: biases drift, and a span the model does not explain must not
    distort the others), ``PARAMS`` in order: gyro gain (symmetric, 6) and bias (3), whose
    tilt error ``dtheta`` grows from the span's anchor as the integral of E1 times the rate
    error and acts as ``dtheta x f_world``; accelerometer bias (3) and gain (3x3), acting as
    ``E1 (b + A f)``; a tilt at the anchor (about x and y)."""
    n = len(t)
    dt = np.diff(t)
    out, sigma = [], []
    for c, d, _ in spans:
        sl = slice(c, d + 1)
        E, f, w, fs = E1[sl], f1[sl], w1[sl], fw[sl]
        rates = []                               # body-frame rate error per parameter
        for i, j in _SYM:
            r = np.zeros_like(w)
            r[:, i] += w[:, j]
            if i != j:
                r[:, j] += w[:, i]
            rates.append(r)
        rates += [np.broadcast_to(np.eye(3)[j], w.shape) for j in range(3)]
        terms = [np.cross(_trapezoid(np.einsum("kij,kj->ki", E, r), dt[c:d]), fs) for r in rates]
        terms += [E[:, :, j] for j in range(3)]
        terms += [E[:, :, i] * f[:, j:j + 1] for i in range(3) for j in range(3)]
        terms += [np.cross(np.eye(3)[ax], fs) for ax in range(2)]
        for term in terms:
            full = np.zeros((n, 3))
            full[sl] = term
            out.append(full)
        sigma += [PRIOR[k] for k, m in PARAMS for _ in range(m)]
    return np.stack(out), np.array(sigma)


def _fit_errors(B, sigma, obs):
    """The error parameters' posterior mean (K,) given linear observations ``obs``: a list of
    (H (m, K), y (m,), noise sd): a ridge (Gaussian prior) least squares."""
    H = np.vstack([h / s for h, _, s in obs] + [np.diag(1.0 / sigma)])
    y = np.concatenate([yy / s for _, yy, s in obs] + [np.zeros(len(sigma))])
    return np.linalg.lstsq(H, y, rcond=None)[0]


def positions(t, E1, f1, w1, still, retare, final_displacement=None, min_still_s=0.5,
              edge_s=0.25):
    """Look-ahead positions (n, 3) of the upper-arm sensor, and a report.

    t (n,) s; E1 (n, 3, 3) sensor-to-world frame matrices (nan where undefined); f1 (n, 3)
    specific force, w1 (n, 3) rate (rad/s), both in sensor 1's frame; still, retare (n,) bool
    (the estimator's STILL and RETARE flags); stills shorter than ``min_still_s`` (a pause
    mid-motion) count as motion; the acceleration error a still shows is taken ``edge_s`` away
    from its ends. The first still is the tare's; rows where E1 is nan, or f1 or w1 (a missing
    value: an imu-csv file's empty cell), get nan.
    ``final_displacement`` (3,) m: the sensor's measured displacement at the end.

    The method is the module's (steps 1-3); ``info`` reports each motion ("stretches": its
    span and the velocity drift left after the model) and the fitted model per span
    ("error_model"), and the final-position correction left for step 3.
    """
    n = len(t)
    ok = (np.all(np.isfinite(E1.reshape(n, 9)), axis=1) & np.all(np.isfinite(f1), axis=1)
          & np.all(np.isfinite(w1), axis=1))
    E1 = np.where(ok[:, None, None], E1, 0.0)
    f1 = np.where(ok[:, None], f1, 0.0)
    w1 = np.where(ok[:, None], w1, 0.0)
    fw = np.einsum("kij,kj->ki", E1, f1)
    acc = fw - np.array([0.0, 0.0, G])
    acc[~ok] = 0.0
    still = still & ok
    st = [(a, b) for a, b in runs(still) if t[b - 1] - t[a] >= min_still_s]
    if not st:
        raise ArmcapError("no still in the trial to anchor the positions on")
    a0, b0 = st[0]
    w = w1 - w1[a0:b0][ok[a0:b0]].mean(axis=0)
    w[~ok] = 0.0
    dt = np.diff(t)
    info = {"stretches": []}
    anchor = []
    for a, b in st:
        k = np.flatnonzero(retare[a:b])
        anchor.append(a + int(k[0]) if len(k) else (a + b) // 2)
    m = int(np.searchsorted(t, t[0] + edge_s))
    weights = np.zeros(n)
    spans, views, motions = [], [], []
    # spans (c, d, closed): anchor to anchor (the tilt model restarts at each); per closed span
    # the two stills' views of the acceleration error; motions (u, e, closed): where the
    # velocity is integrated, from a margin into the still before to one into the still after
    # (zero elsewhere: the arm is still there)
    for i, (a, b) in enumerate(st):
        c = anchor[i]
        last = i + 1 == len(st)
        d = n - 1 if last else anchor[i + 1]
        if d <= c:
            continue
        u = min(max(c, b - m), d)
        if last:
            if b < n:          # the trial ends moving
                motions.append((u, n - 1, False))
            continue
        a2 = st[i + 1][0]
        spans.append((c, d, True))
        views.append(((c, max(b - m, c + 1)), (min(a2 + m, d - 1), d)))
        motions.append((u, max(min(a2 + m, d), u + 1), True))
        m0, m1 = b, a2                                # the motion between the stills
        tau = (t[m0:m1] - t[m0 - 1]) / (t[m1] - t[m0 - 1])
        weights[m0:m1] = np.sin(np.pi * tau) ** 2 * (t[m1] - t[m0 - 1])
        info["stretches"].append({"start_s": float(t[m0]), "stop_s": float(t[m1])})
    if spans:
        B, sigma = _basis(t, E1, f1, w, fw, spans)
        K = len(sigma)
        obs = []
        for ((p0, q0), (p1, q1)), (u, e, _) in zip(views, motions):
            for p, q in ((p0, q0), (p1, q1)):
                obs.append((B[:, p:q].mean(axis=1).T, acc[p:q].mean(axis=0), NOISE["still_acc"]))
            vb = np.einsum("k,pkj->pj", np.r_[0.5 * dt[u:e], 0] + np.r_[0, 0.5 * dt[u:e]],
                           B[:, u:e + 1])
            obs.append((vb.T, np.trapezoid(acc[u:e + 1], t[u:e + 1], axis=0), NOISE["velocity"]))
        if final_displacement is not None:
            end = lambda a: _trapezoid(_velocity(t, motions, a)[0], dt)[-1]
            Hp = np.stack([end(B[k]) for k in range(K)], axis=1)
            obs.append((Hp, end(acc) - np.asarray(final_displacement, float), NOISE["position"]))
        x = _fit_errors(B, sigma, obs)
        acc = acc - np.einsum("k,kij->ij", x, B)
        per = x.reshape(len(spans), -1)
        scale = {"gyro_bias": np.degrees(1.0), "acc_bias": 1e3 / G, "tilt": np.degrees(1.0)}
        info["error_model"] = []
        for row in per:
            split = np.split(row, np.cumsum([m for _, m in PARAMS])[:-1])
            info["error_model"].append({k: (v * scale.get(k, 1.0)).tolist()
                                        for (k, _), v in zip(PARAMS, split)})
    v, drifts = _velocity(t, motions, acc)
    for st_info, drift in zip(info["stretches"], drifts):
        st_info["velocity_drift_ms"] = drift.tolist()
    p = _trapezoid(v, dt)
    if final_displacement is not None:
        if weights.sum() == 0:
            raise ArmcapError("--final-position: the trial has no motion between two stills to "
                              "spread the correction over")
        delta = np.asarray(final_displacement, dtype=np.float64) - p[-1]
        h = np.cumsum(weights) / weights.sum()
        p = p + h[:, None] * delta[None, :]
        info["final_position_correction_m"] = delta.tolist()
    p[~ok] = np.nan
    return p, info


def _range(t, start, end):
    """Sample indices [i0, i1) of start .. end (s; None: the dump's ends)."""
    if start is not None and start > t[-1]:
        raise ArmcapError(f"--start {start:g} s is after the dump's end ({t[-1]:g} s)")
    if end is not None and end < t[0]:
        raise ArmcapError(f"--end {end:g} s is before the dump's start ({t[0]:g} s)")
    i0 = 0 if start is None else int(np.searchsorted(t, start - 1e-9))
    i1 = len(t) if end is None else int(np.searchsorted(t, end + 1e-9))
    if i1 - i0 < 2:
        raise ArmcapError(f"--start .. --end holds {max(i1 - i0, 0)} samples")
    return i0, i1


def process(dump, config, cal, start=None, end=None, final_position=None) -> Processed:
    """Run the estimator over ``dump`` (an armcapd.dumps.Dump, or an imu-csv file's
    armcapd.dumps.imu_csv.ImuCsv for a physical config) from ``start`` to ``end`` (s, on the
    dump's clock) with the calibration ``cal``, and return one row per sample of that range,
    positions recomputed with look-ahead from the tare on (see the module's doc). ``cal`` None:
    the orientations only (the estimator's orientation-only mode), no positions."""
    if cal is None and final_position is not None:
        raise ArmcapError("--final-position needs --calibration (without one only the "
                          "orientations are estimated)")
    if config.physical:   # SI already: the calibration's matching and corrections are for counts
        fusion, payload = SiFusion(), dump.samples()
    else:
        fusion = Fusion(config, Matching.from_dict(cal.matching) if cal and cal.matching else None,
                        Corrections.from_dict(cal.corrections) if cal and cal.corrections else None)
        payload = dump.counts
    t = np.asarray(dump.t, dtype=np.float64)
    i0, i1 = _range(t, start, end)
    seq = np.asarray(dump.seq, dtype=np.int64)
    pipeline = Pipeline(fusion, Estimator(config, cal, orientation_only=cal is None))
    # the live path's step over each run of consecutive samples, at the dump's own t
    steps = [pipeline.estimate(Block(int(seq[i0 + a]), 0, payload[i0 + a:i0 + b],
                                     t=t[i0 + a:i0 + b]))
             for a, b in _dump.block_bounds(seq[i0:i1], i1 - i0)]
    rows = np.concatenate([p.rows for p in steps])
    acc1, gyro1 = (np.concatenate([getattr(p, k)[:, 0] for p in steps]) for k in ("acc", "gyro"))
    fl = rows[:, pose.FLAGS].astype(np.int64)
    done = np.flatnonzero((fl & (flags.NO_TARE | flags.IN_TARE)) == 0)
    if len(done) == 0:
        raise ArmcapError(f"no still for the tare from {t[i0]:g} s on: the arm never rests "
                          f"for {config.section('still')['tare_s']:g} s")
    # the tare: the run of IN_TARE rows that completed (earlier ones were broken off); its
    # still began a still window before it was detected
    waiting = np.flatnonzero((fl[:done[0]] & flags.IN_TARE) == 0)
    first = int(waiting[-1]) + 1 if len(waiting) else 0
    nwin = max(int(round(config.section("still")["window_s"] * config.rate_hz)), 1)
    k0 = max(first - (nwin - 1), 0)
    info = {}
    if cal is not None:
        tr, fl = rows[k0:], fl[k0:]
        E1 = tr[:, pose.E1].reshape(-1, 3, 3)
        p, info = positions(tr[:, pose.T], E1, acc1[k0:], gyro1[k0:],
                            (fl & flags.STILL) != 0, (fl & flags.RETARE) != 0, final_position)
        shift = p - tr[:, pose.SENSOR1]
        for sl in (pose.SENSOR1, pose.SHOULDER, pose.ELBOW_POS, pose.WRIST):
            tr[:, sl] += shift
    info.update({"tare_start_s": float(rows[k0, pose.T]), "tare_row": int(k0), "rows": int(len(rows))})
    return Processed(rows, info)
