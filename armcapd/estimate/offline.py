"""Offline processing of a dump: the causal estimator, then positions with look-ahead.

Orientation (E1, E2, the link vectors, the elbow angle) is the live estimator's, sample by
sample, unchanged. Positions are recomputed from the same frame matrices and specific force,
knowing the whole trial:

1. per moving stretch between two stills, the world acceleration error is taken to grow from
   what remains at the still before (after its re-tare) to what the still after shows before
   its re-tare (tilt error accumulated over the motion, and accelerometer bias seen in the
   world), in proportion to the upper arm's accumulated rotation; it is removed;
2. the velocity left at the end of each stretch is removed as a constant acceleration over it
   (the velocity is zero in both stills);
3. given the measured final displacement of the upper-arm sensor (world frame, m), the
   difference is spread over the moving stretches with a weight that is zero at their ends,
   so velocities stay zero in the stills (the paper's correction to the final position).

World frame: the tare's (z up); m, m/s, m/s^2, s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd import flags as F
from armcapd.errors import ArmcapError
from armcapd.fusion import Corrections, Fusion, Matching
from armcapd.units import G

from . import pose as P
from .windows import runs


@dataclass
class Result:
    """Pose rows (n, pose.WIDTH) from the tare's first sample to the end, and a report."""

    rows: np.ndarray
    info: dict = field(default_factory=dict)


def _velocity(t, spans, err):
    """Velocity (n, 3) integrated over each span ``(c, d, closed)`` from rest at c, of the
    acceleration ``err(c, d)`` ((d - c + 1, 3)); a closed span ends at rest too: what is left
    there is removed as a constant acceleration. Returns v and the closed spans' drifts."""
    v = np.zeros((len(t), 3))
    drifts = []
    for c, d, closed in spans:
        seg = _trapezoid(err(c, d), np.diff(t[c:d + 1]))
        if closed:
            drift = seg[-1].copy()
            seg -= drift[None, :] * ((t[c:d + 1] - t[c]) / (t[d] - t[c]))[:, None]
            drifts.append(drift)
        v[c:d + 1] = seg
    return v, drifts


def _trapezoid(x, dt):
    """Running trapezoid integral of x (n, 3) over steps dt (n-1,), starting at 0."""
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * dt[:, None], axis=0)
    return out


def positions(t, E1, f1, w1, still, retare, final_displacement=None, min_still_s=0.5,
              edge_s=0.25):
    """Look-ahead positions (n, 3) of the upper-arm sensor, and a report.

    t (n,) s; E1 (n, 3, 3) sensor-to-world frame matrices (nan where undefined); f1 (n, 3)
    specific force, w1 (n, 3) rate (rad/s), both in sensor 1's frame; still, retare (n,) bool
    (the estimator's STILL and RETARE flags); stills shorter than ``min_still_s`` (a pause
    mid-motion) count as motion; the acceleration error a still shows is taken ``edge_s`` away
    from its ends. The first still is the tare's; rows where E1 is nan get nan.
    ``final_displacement`` (3,) m: the sensor's measured displacement at the end.
    """
    n = len(t)
    ok = np.all(np.isfinite(E1.reshape(n, 9)), axis=1)
    acc = np.einsum("kij,kj->ki", E1, f1) - np.array([0.0, 0.0, G])
    acc[~ok] = 0.0
    still = still & ok
    st = [(a, b) for a, b in runs(still) if t[b - 1] - t[a] >= min_still_s]
    rot = np.linalg.norm(w1, axis=1)
    dt = np.diff(t)
    info = {"stretches": []}
    # each still's anchor: where its re-tare turns E1 (else its middle); between two anchors the
    # frame matrices are continuous and the velocity is zero at both
    anchor = []
    for a, b in st:
        k = np.flatnonzero(retare[a:b])
        anchor.append(a + int(k[0]) if len(k) else (a + b) // 2)
    # what a still shows of the acceleration error is taken away from its ends (the still
    # test lags the motion's first and last, slowest, part)
    m = int(np.searchsorted(t, t[0] + edge_s))
    weights = np.zeros(n)
    spans = []                 # (c, d, closed): anchor to anchor, or the last anchor to the end
    corr = {}                  # per span: the acceleration error modelled over it
    for i, (a, b) in enumerate(st):
        c = anchor[i]
        last = i + 1 == len(st)
        d = n - 1 if last else anchor[i + 1]
        if d <= c:
            continue
        e0 = acc[c:max(b - m, c + 1)].mean(axis=0)      # after this still's re-tare
        if last:
            corr[c] = np.broadcast_to(e0, (d + 1 - c, 3))
        else:
            a2 = st[i + 1][0]
            e1 = acc[min(a2 + m, d - 1):d].mean(axis=0)  # the next still, before its re-tare
            s = np.cumsum(rot[c:d + 1])
            s = (s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, d + 1 - c))[:, None]
            # the tilt error the next still shows, grown with the rotation, acts on gravity
            # and on the motion's own acceleration alike; what is left of the error there
            # (vertical: scale, bias) grows the same way
            tilt = np.array([-(e1 - e0)[1], (e1 - e0)[0], 0.0]) / G
            rest = e1 - e0 - np.cross(tilt, [0.0, 0.0, G])
            corr[c] = np.cross(s * tilt, acc[c:d + 1] + [0.0, 0.0, G]) + e0 + rest * s
            m0, m1 = b, a2                                # the motion between the stills
            tau = (t[m0:m1] - t[m0 - 1]) / (t[m1] - t[m0 - 1])
            weights[m0:m1] = np.sin(np.pi * tau) ** 2 * (t[m1] - t[m0 - 1])
            info["stretches"].append({
                "start_s": float(t[m0]), "stop_s": float(t[m1]),
                "tilt_error_deg": float(np.degrees(np.hypot(e1[0], e1[1]) / G)),
                "acc_error_end_ms2": e1.tolist()})
        spans.append((c, d, not last))
    v, drifts = _velocity(t, spans, lambda c, d: acc[c:d + 1] - corr[c])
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


def process(dump, config, cal, start=None, end=None, final_position=None) -> Result:
    """Run the estimator over ``dump`` (armcapd.dump.Dump) from ``start`` to ``end`` (s, on
    the dump's clock) with the calibration ``cal``, and return the rows from the tare's first
    sample on, positions recomputed with look-ahead (see the module's doc)."""
    from .estimator import Estimator

    fusion = Fusion(config, Matching.from_dict(cal.matching) if cal.matching else None,
                    Corrections.from_dict(cal.corrections) if cal.corrections else None)
    t = np.asarray(dump.t, dtype=np.float64)
    i0, i1 = _range(t, start, end)
    fu = fusion.convert(dump.counts[i0:i1])
    seq = np.asarray(dump.seq[i0:i1], dtype=np.int64)
    dseq = np.concatenate([[1], np.diff(seq)]).astype(np.int64)
    est = Estimator(config, cal)
    rows = est.update(t[i0:i1], dseq, fu.gyro, fu.acc, fu.flags)
    fl = rows[:, P.FLAGS].astype(np.int64)
    tared = np.flatnonzero(fl & F.IN_TARE)
    if len(tared) == 0:
        raise ArmcapError(f"no still for the tare from {t[i0]:g} s on: the arm never rests "
                          f"for {config.section('still')['tare_s']:g} s")
    # the still (and so the tare) began a still window before it was detected
    nwin = max(int(round(config.section("still")["window_s"] * config.rate_hz)), 1)
    k0 = max(int(tared[0]) - (nwin - 1), 0)
    rows, fl = rows[k0:], fl[k0:]
    E1 = rows[:, P.E1].reshape(-1, 3, 3)
    p, info = positions(rows[:, P.T], E1, fu.acc[k0:, 0], fu.gyro[k0:, 0],
                        (fl & F.STILL) != 0, (fl & F.RETARE) != 0, final_position)
    shift = p - rows[:, P.SENSOR1]
    for sl in (P.SENSOR1, P.SHOULDER, P.ELBOW_POS, P.WRIST):
        rows[:, sl] += shift
    info.update({"tare_start_s": float(rows[0, P.T]), "rows": int(len(rows))})
    return Result(rows, info)
