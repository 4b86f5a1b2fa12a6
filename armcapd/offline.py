"""Offline processing of a dump: the causal estimator, then positions with look-ahead.

Orientation (E1, E2, the link vectors, the elbow angle) is the live estimator's, sample by
sample, unchanged: the dump goes through the live path's step
(:meth:`armcapd.pipeline.Pipeline.estimate`, a block per run of consecutive samples, at the
dump's own t). Positions are recomputed from the same frame matrices and specific force,
knowing the whole trial (:func:`positions`):

1. the trial is cut at its stills' anchors (a still's re-tare, else its middle) into spans
   over which the frame matrices are continuous;
2. per span (a motion: from one still's anchor to the next's), a small model of the upper-arm sensor's errors (gyro gain and bias: a tilt that
   grows with the motion; accelerometer bias and gain; a tilt at the anchor) is fitted by
   least squares with a prior of the size calibration leaves, to what the trial shows of it:
   the world acceleration in the stills at both ends (zero in truth), the velocity at the
   motion's end (zero), and, given, the measured final displacement; it is taken out.
   Without a final displacement each span is corrected on its own, from the position the
   previous one ended at, as soon as its end still is anchored: the daemon's ``motion`` topic
   (:mod:`armcapd.estimate.motions`) is this same correction, live;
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
from armcapd.estimate import motions
from armcapd.estimate.estimator import Estimator
from armcapd.estimate.motions import EDGE_S, MIN_STILL_S, Motions, inputs_ok
from armcapd.fusion import Corrections, Fusion, Matching
from armcapd.pipeline import Pipeline


@dataclass
class Processed:
    """Pose rows (n, pose.WIDTH), one per sample of the range in order (nan before the tare),
    and a report."""

    rows: np.ndarray
    info: dict = field(default_factory=dict)


def positions(t, E1, f1, w1, still, retare, final_displacement=None, min_still_s=MIN_STILL_S,
              edge_s=EDGE_S, arm=None):
    """Look-ahead positions (n, 3) of the upper-arm sensor, and a report.

    t (n,) s; E1 (n, 3, 3) sensor-to-world frame matrices (nan where undefined); f1 (n, 3)
    specific force, w1 (n, 3) rate (rad/s), both in sensor 1's frame; still, retare (n,) bool
    (the estimator's STILL and RETARE flags); stills shorter than ``min_still_s`` (a pause
    mid-motion) count as motion; the acceleration error a still shows is taken ``edge_s`` away
    from its ends. The first still is the tare's; rows where E1 is nan, or f1 or w1 (a missing
    value: an imu-csv file's empty cell), get nan.
    ``final_displacement`` (3,) m: the sensor's measured displacement at the end. ``arm`` (n, 3)
    m: the shoulder to the sensor in the world (the pose rows' sensor1 - shoulder): without a
    final displacement, a motion through which the shoulder stays put is the arm turning about
    it (:mod:`armcapd.estimate.motions`).

    Without it, motion by motion (:class:`armcapd.estimate.motions.Motions`, the daemon's
    ``motion`` topic). With it, the error models of all motions are fitted together with the
    final displacement as one more observation, and what is left of it is spread over the
    motions (step 3). ``info`` reports each motion ("stretches": its span and the velocity
    drift left after the model) and the fitted model per span ("error_model"), and the
    final-position correction left for step 3.
    """
    n = len(t)
    tracker = Motions(min_still_s, edge_s)
    moves = tracker.feed(t, E1, f1, w1, still, retare, arm=arm) + tracker.finish()
    if tracker.bias is None:
        raise ArmcapError("no still in the trial to anchor the positions on")
    ok = inputs_ok(E1, f1, w1)
    if final_displacement is not None:
        moves = _with_final(t, E1, f1, w1 - tracker.bias, ok, moves, tracker, final_displacement)
    p = np.zeros((n, 3))
    for mv in moves:
        p[mv.i0:mv.i1 + 1] = mv.p
    tail, c = tracker.tail()
    if tail is not None:
        p[c:] = tail
    info = {"stretches": [{k: mv.info[k] for k in ("start_s", "stop_s", "velocity_drift_ms",
                                                    "shoulder_held")}
                          for mv in moves],
            "error_model": [mv.info["error_model"] for mv in moves]}
    if not moves:
        del info["error_model"]
    if final_displacement is not None:
        if not moves:
            raise ArmcapError("--final-position: the trial has no motion between two stills to "
                              "spread the correction over")
        weights = np.zeros(n)
        for mv in moves:
            m0, m1 = mv.geometry["stretch"]
            tau = (t[m0:m1] - t[m0 - 1]) / (t[m1] - t[m0 - 1])
            weights[m0:m1] = np.sin(np.pi * tau) ** 2 * (t[m1] - t[m0 - 1])
        delta = np.asarray(final_displacement, dtype=np.float64) - p[-1]
        h = np.cumsum(weights) / weights.sum()
        p = p + h[:, None] * delta[None, :]
        info["final_position_correction_m"] = delta.tolist()
    p[~ok] = np.nan
    return p, info


def _with_final(t, E1, f1, w, ok, moves, tracker, final_displacement):
    """The motions again, their error models fitted together with the measured final
    displacement (m) as one more observation (the whole trial's end position)."""
    K = sum(k for _, k in motions.PARAMS)
    acc = motions.world_acc(E1, f1, ok)
    Es, fs = np.where(ok[:, None, None], E1, 0.0), np.where(ok[:, None], f1, 0.0)
    blocks, obs, end_H = [], [], []
    for i, mv in enumerate(moves):
        sl = slice(mv.i0, mv.i1 + 1)
        tl, El, fl = t[sl], Es[sl], fs[sl]
        B, sigma = motions.basis(tl, El, fl, w[sl] * ok[sl, None], np.einsum("kij,kj->ki", El, fl))
        blocks.append((B, sigma, sl))
        g = mv.geometry
        for H, y, s in motions.still_obs(B, acc[sl], g["views"], g["motion"], tl):
            full = np.zeros((len(y), K * len(moves)))
            full[:, K * i:K * (i + 1)] = H
            obs.append((full, y, s))
        dtl = np.diff(tl)
        end_H.append(np.stack([motions.trapezoid(motions.closed_velocity(tl, B[k], *g["motion"])[0], dtl)[-1]
                               for k in range(K)], axis=1))
    end = lambda mv, a: motions.trapezoid(motions.closed_velocity(t[mv.i0:mv.i1 + 1], a[mv.i0:mv.i1 + 1],
                                                      *mv.geometry["motion"])[0],
                                    np.diff(t[mv.i0:mv.i1 + 1]))[-1]
    tail, c = tracker.tail()
    p_end = sum(end(mv, acc) for mv in moves) + (tail[-1] - tail[0] if tail is not None else 0.0)
    obs.append((np.hstack(end_H), p_end - np.asarray(final_displacement, float),
                motions.NOISE["position"]))
    sigma = np.concatenate([s for _, s, _ in blocks])
    x = motions.fit_errors(None, sigma, obs)
    out, p0 = [], np.zeros(3)
    for i, (mv, (B, _, sl)) in enumerate(zip(moves, blocks)):
        xi = x[K * i:K * (i + 1)]
        a = acc[sl] - np.einsum("k,kij->ij", xi, B)
        v, drift = motions.closed_velocity(t[sl], a, *mv.geometry["motion"])
        p = p0[None, :] + motions.trapezoid(v, np.diff(t[sl]))
        p0 = p[-1].copy()
        out.append(motions.Motion(mv.i0, mv.i1, p, v, {**mv.info, "velocity_drift_ms": drift.tolist(),
                                                  "error_model": motions.report(xi),
                                                  "shoulder_held": False}, mv.geometry))
    if tail is not None:   # the tail goes on from the new end
        tracker.p_end = p0
    return out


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
    positions recomputed with look-ahead from the tare on (see the module's doc; with
    ``[estimator] shoulder = "fixed"`` the estimator's own, from the orientations). ``cal``
    None: the orientations only (the estimator's orientation-only mode), no positions."""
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
    if final_position is not None and pipeline.estimator.fixed_shoulder:
        raise ArmcapError(f"--final-position: {config.path}: estimator.shoulder is \"fixed\" "
                          f"(positions from the orientations: nothing integrated to correct)")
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
    if cal is not None and not pipeline.estimator.fixed_shoulder:
        tr, fl = rows[k0:], fl[k0:]
        E1 = tr[:, pose.E1].reshape(-1, 3, 3)
        p, info = positions(tr[:, pose.T], E1, acc1[k0:], gyro1[k0:],
                            (fl & flags.STILL) != 0, (fl & flags.RETARE) != 0, final_position,
                            arm=tr[:, pose.SENSOR1] - tr[:, pose.SHOULDER])
        shift = p - tr[:, pose.SENSOR1]
        for sl in (pose.SENSOR1, pose.SHOULDER, pose.ELBOW_POS, pose.WRIST):
            tr[:, sl] += shift
        # corrected: nothing is provisional up to the last still (a trial that ends moving
        # keeps the bit on its uncorrected end)
        last = np.flatnonzero(fl & flags.STILL)
        if len(last):
            tr[:last[-1] + 1, pose.FLAGS] = fl[:last[-1] + 1] & ~flags.PROVISIONAL
    info.update({"tare_start_s": float(rows[k0, pose.T]), "tare_row": int(k0), "rows": int(len(rows))})
    return Processed(rows, info)
