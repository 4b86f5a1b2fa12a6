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


def _trapezoid(x, dt):
    """Running trapezoid integral of x (n, 3) over steps dt (n-1,), starting at 0."""
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * dt[:, None], axis=0)
    return out


def positions(t, E1, f1, w1, still, retare, final_displacement=None):
    """Look-ahead positions (n, 3) of the upper-arm sensor, and a report.

    t (n,) s; E1 (n, 3, 3) sensor-to-world frame matrices (nan where undefined); f1 (n, 3)
    specific force, w1 (n, 3) rate (rad/s), both in sensor 1's frame; still, retare (n,) bool
    (the estimator's STILL and RETARE flags). The first still is the tare's; rows where E1 is nan
    get nan. ``final_displacement`` (3,) m: the sensor's measured displacement at the end.
    """
    n = len(t)
    ok = np.all(np.isfinite(E1.reshape(n, 9)), axis=1)
    acc = np.einsum("kij,kj->ki", E1, f1) - np.array([0.0, 0.0, G])
    acc[~ok] = 0.0
    still = still & ok
    st = runs(still)
    rot = np.linalg.norm(w1, axis=1)
    dt = np.diff(t)
    corr = np.zeros((n, 3))
    info = {"stretches": []}

    def before_retare(a, b):
        k = np.flatnonzero(retare[a:b])
        stop = a + k[0] if len(k) else b
        return acc[a:max(stop, a + 1)].mean(axis=0)

    def after_retare(a, b):
        k = np.flatnonzero(retare[a:b])
        begin = a + k[-1] if len(k) else a
        return acc[begin:b].mean(axis=0)

    weights = np.zeros(n)
    for i, (a, b) in enumerate(st):
        if i + 1 == len(st):
            if b < n:   # moving to the end: only the error already known can be removed
                corr[b:] = after_retare(a, b)
            break
        c, d = b, st[i + 1][0]                 # the moving stretch [c, d)
        e0, e1 = after_retare(a, b), before_retare(*st[i + 1])
        s = np.cumsum(rot[c:d])
        s = s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, d - c)
        corr[c:d] = e0 + (e1 - e0) * s[:, None]
        tau = (t[c:d] - t[c - 1]) / (t[d] - t[c - 1])
        weights[c:d] = np.sin(np.pi * tau) ** 2 * (t[d] - t[c - 1])
        info["stretches"].append({"start_s": float(t[c]), "stop_s": float(t[d]),
                                  "tilt_error_deg": float(np.degrees(np.hypot(*e1[:2]) / G)),
                                  "acc_error_end_ms2": e1.tolist()})
    a_c = acc - corr
    a_c[still] = 0.0
    v = _trapezoid(a_c, dt)
    # velocity zero in every still: remove each stretch's end velocity as a constant acceleration
    for i, (a, b) in enumerate(st):
        v[a:b] = 0.0
        if i + 1 < len(st):
            c, d = b, st[i + 1][0]
            v[c:d] -= v[c - 1]
            end = v[d - 1] + 0.5 * a_c[d - 1] * (t[d] - t[d - 1])
            v[c:d] -= end[None, :] * ((t[c:d] - t[c - 1]) / (t[d] - t[c - 1]))[:, None]
            info["stretches"][i]["velocity_drift_ms"] = end.tolist()
    if st and st[0][0] > 0:
        v[:st[0][0]] = 0.0
    p = _trapezoid(v, dt)
    if final_displacement is not None:
        if weights.sum() == 0:
            raise ArmcapError("--final-position: the trial has no motion between two stills to "
                              "spread the correction over")
        h = np.cumsum(weights) / weights.sum()
        delta = np.asarray(final_displacement, dtype=np.float64) - p[-1]
        p = p + h[:, None] * delta[None, :]
        info["final_position_correction_m"] = delta.tolist()
    p[~ok] = np.nan
    return p, info


def _index(t, s, what):
    if s is None:
        return None
    if not (t[0] <= s <= t[-1]):
        raise ArmcapError(f"{what} {s:g} s is outside the dump ({t[0]:g} .. {t[-1]:g} s)")
    return int(np.searchsorted(t, s))


def process(dump, config, cal, start=None, end=None, final_position=None) -> Result:
    """Run the estimator over ``dump`` (armcapd.dump.Dump) from ``start`` to ``end`` (s, on
    the dump's clock) with the calibration ``cal``, and return the rows from the tare's first
    sample on, positions recomputed with look-ahead (see the module's doc)."""
    from .estimator import Estimator

    fusion = Fusion(config, Matching.from_dict(cal.matching) if cal.matching else None,
                    Corrections.from_dict(cal.corrections) if cal.corrections else None)
    t = np.asarray(dump.t, dtype=np.float64)
    i0 = _index(t, start, "--start") or 0
    i1 = _index(t, end, "--end")
    i1 = len(t) if i1 is None else i1 + 1
    if i1 - i0 < 2:
        raise ArmcapError(f"--start .. --end holds {i1 - i0} samples")
    fu = fusion.convert(dump.counts[i0:i1])
    seq = np.asarray(dump.seq[i0:i1], dtype=np.int64)
    dseq = np.concatenate([[1], np.diff(seq)]).astype(np.int64)
    est = Estimator(config, cal)
    rows = est.update(t[i0:i1], dseq, fu.gyro, fu.acc, fu.flags)
    fl = rows[:, P.FLAGS].astype(np.int64)
    tared = np.flatnonzero(fl & F.IN_TARE)
    if len(tared) == 0:
        tared = np.flatnonzero(~fl & F.NO_TARE)
    if len(tared) == 0:
        raise ArmcapError(f"no still for the tare from {t[i0]:g} s on: the arm never rests "
                          f"for {config.section('still')['tare_s']:g} s")
    k0 = int(tared[0])
    rows, fl = rows[k0:], fl[k0:]
    E1 = rows[:, P.E1].reshape(-1, 3, 3)
    p, info = positions(rows[:, P.T], E1, fu.acc[k0:, 0], fu.gyro[k0:, 0],
                        (fl & F.STILL) != 0, (fl & F.RETARE) != 0, final_position)
    shift = p - rows[:, P.SENSOR1]
    for sl in (P.SENSOR1, P.SHOULDER, P.ELBOW_POS, P.WRIST):
        rows[:, sl] += shift
    info.update({"tare_start_s": float(rows[0, P.T]), "rows": int(len(rows))})
    return Result(rows, info)
