"""The free-motion hinge calibration and the hinge-held elbow angle on real two-IMU recordings.

Every CSV in ../shared/data/hinge/ (50 Hz, two IMUs across a joint, optical orientation of both,
IMU frame -> lab) through the commands a lab runs, with an ``[input] format = "imu-csv"`` config
mapping its columns (:func:`imu_csv_config`): ``armcapd calibrate FILE -c CFG --free-motion -o
CAL.json`` over the whole trial (gyro biases from its stills, no optics), then ``armcapd process
FILE -c CFG --calibration CAL.json -o POSE.csv`` (the estimator with its default ``[estimator]
hinge = "hold"``); the elbow angle is POSE.csv's ``elbow_deg``. The optics are used only to
score:

- axis: the principal axis of the rotation vectors of R12(0)^T R12(t), R12 = R1^T R2 (in IMU
  2's frame; in IMU 1's, R12(0) times it); error = angle to e1 / e2 up to sign;
- angle: the optical angle about that axis, atan2(sin, cos) of R12(0)^T R12(t); error =
  the estimate minus it (the sign matched to the axes'), wrapped, one constant (circular mean)
  removed, RMS over the trial. The optics glitch now and then (a marker set jumps ~30-180 deg
  for 1-3 samples while both gyros say otherwise): a reference sample next to a step whose
  optical rate disagrees with the gyros' relative rate by more than ``GLITCH_DPS`` is left out
  (counted in ``ref out``; ``all``: the RMS with them);
- rows: % of POSE.csv's rows from the tare on (its first row with a number) with a finite
  angle; POSE.csv has one row per input sample (checked);
- ``long xK``: the trial played forward, backward (time reversed: gyro negated, specific force
  as is: still a possible motion, continuous at the joins), forward, ... K times (a session K
  minutes long), with each gyro's bias (CAL.json's, taken out before the copies are made)
  drifting linearly by ``DRIFT_DPS`` per axis over it, written as a CSV and processed with the
  same CAL.json; the RMS over the first and the last minute.

The 2-DOF file must be refused as not a hinge; the line prints the refusal.

Simulated (``--sim``, the rig at 1 kHz, synthesized in memory): the free-motion axes on the
``paper``, ``arbitrary``, ``fast`` and ``rough`` scenarios against the truth (up to one common
sign; required within 1 deg); and on ``long`` (10 min of continuous arbitrary motion) the elbow
angle of the estimator (:class:`armcapd.estimate.estimator.Estimator`, what ``process`` runs,
over the fused session from its start) against the truth, RMS over the first and the last
minute of the continuous motion, no offset removed, with the free-motion and with the
protocol's calibration (each with its own fusion tables; the protocol's from the session's
protocol part, before the continuous motion; the free motion's from the whole session), beside
the same with ``[estimator] hinge = "off"``, and the free-motion axes and E12 with the
protocol's fusion tables (``fm+pr tables``: the free motion's own sensor gains against the
protocol's). The free motion's gains (accelerometer axes onto the gyro's, gyro gain) are
printed against the simulated parts' truth, or "not fitted" where the motion did not determine
them. Required: last <= 1.5x first and both <= 1 deg with the hold on.

Run: ``.venv/bin/python scripts/bench_hinge.py [--data DIR] [--long K] [--sim] [--seed N]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_real_data import load, quat_to_matrix  # noqa: E402

from armcapd import config  # noqa: E402
from armcapd.dumps import imu_csv  # noqa: E402
from armcapd.estimate import free_motion as fm  # noqa: E402
from armcapd.estimate.calibration import Calibration  # noqa: E402
from armcapd.pose import ELBOW  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "hinge"
SKIPPED = 77   # the exit status of a benchmark whose data are absent (`make bench` goes on)
GLITCH_DPS = 100.0
DRIFT_DPS = 0.3


def imu_csv_config(path, rate_hz=50.0):
    """Write the imu-csv config (TOML) of the hinge recordings' columns to ``path``: IMU 1 the
    upper arm, IMU 2 the forearm, SI units, time column ``t`` (the geometry a placeholder)."""
    def sensor(i):
        return {"acc": [f"acc{i}_{a}" for a in "xyz"], "gyro": [f"gyr{i}_{a}" for a in "xyz"],
                "acc_unit": "m/s^2", "gyro_unit": "rad/s"}
    raw = {"input": {"format": "imu-csv", "rate_hz": rate_hz, "time": "t",
                     "upper_arm": sensor(1), "forearm": sensor(2)},
           "sensors": {k: {"link_length_m": 0.3, "sensor_distance_m": 0.15} for k in config.SENSORS}}
    Path(path).write_text(config.dumps(raw))
    return path


def columns(tr):
    """gyro, acc (n, 2, 3) SI and the optical R12 (n, 3, 3)."""
    gyro = np.stack([tr.stack(f"gyr{i}_x", f"gyr{i}_y", f"gyr{i}_z") for i in (1, 2)], 1)
    acc = np.stack([tr.stack(f"acc{i}_x", f"acc{i}_y", f"acc{i}_z") for i in (1, 2)], 1)
    R1 = quat_to_matrix(tr.stack("q1_w", "q1_x", "q1_y", "q1_z"))
    R2 = quat_to_matrix(tr.stack("q2_w", "q2_x", "q2_y", "q2_z"))
    return gyro, acc, np.einsum("nji,njk->nik", R1, R2)


def optical_axis(R12):
    """j1, j2 (unit, IMU frames) and the optical angle (n,) rad about j2, from R12 (n, 3, 3)."""
    M = np.einsum("ji,njk->nik", R12[0], R12)
    v = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], 1) / 2
    c = (np.trace(M, axis1=1, axis2=2) - 1) / 2
    ang = np.arctan2(np.linalg.norm(v, axis=1), c)
    rv = v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None] * ang[:, None]
    ok = np.isfinite(rv).all(1)
    j2 = np.linalg.svd(rv[ok], full_matrices=False)[2][0]
    return R12[0] @ j2, j2, np.arctan2(v @ j2, c)


def glitches(theta_ref, gyro, e1, e2, rate):
    """Reference samples next to a step whose optical rate disagrees with the gyros' (n,) bool."""
    d_ref = np.degrees(np.angle(np.exp(1j * np.diff(theta_ref)))) * rate
    rel = np.degrees(gyro[:, 1] @ e2 - gyro[:, 0] @ e1)
    bad = np.abs(d_ref - 0.5 * (rel[1:] + rel[:-1])) > GLITCH_DPS
    out = np.zeros(len(theta_ref), bool)
    out[:-1] |= bad
    out[1:] |= bad
    return out | ~np.isfinite(theta_ref)


def angle_errors(elbow_deg, theta_ref, valid):
    """Estimate minus reference (deg), wrapped, one constant removed (circular mean over valid)."""
    d = np.radians(elbow_deg) - theta_ref
    off = np.angle(np.nanmean(np.exp(1j * d[valid])))
    return np.degrees(np.angle(np.exp(1j * (d - off))))


def axis_err(e, j):
    return float(np.degrees(np.arccos(min(1.0, abs(float(e @ j))))))


def palindrome(x, k, negate=False):
    """x forward, backward, forward, ... k times (the backward copies negated with ``negate``)."""
    parts = [x if i % 2 == 0 else (-x[::-1] if negate else x[::-1]) for i in range(k)]
    return np.concatenate(parts)


def sh(*args):
    """``armcapd ARGS``: (exit status, stderr)."""
    r = subprocess.run([sys.executable, "-m", "armcapd", *map(str, args)], capture_output=True,
                       text=True)
    return r.returncode, r.stderr


def write_csv(path, t, gyro, acc):
    """A hinge-data CSV (the columns :func:`imu_csv_config` maps) of t (n,) s, gyro, acc
    (n, 2, 3) SI."""
    cols = [t] + [x[:, i, j] for i in (0, 1) for x in (acc, gyro) for j in range(3)]
    names = ["t"] + [f"{k}{i}_{a}" for i in (1, 2) for k in ("acc", "gyr") for a in "xyz"]
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(names), comments="",
               fmt="%.9g")


def elbow_of(data, cfg, cal, pose):
    """``armcapd process`` of ``data``: POSE.csv's elbow_deg (n,) and t (n,)."""
    rc, err = sh("process", data, "-c", cfg, "--calibration", cal, "-o", pose)
    if rc:
        raise SystemExit(f"process {data}: {err.strip()}")
    rows = np.genfromtxt(pose, delimiter=",", names=True, comments="#")
    return rows["elbow_deg"], rows["t"]


def after_tare(elbow):
    """% of the rows from the first with a number on that have one."""
    ok = np.isfinite(elbow)
    return 100.0 * float(ok[np.argmax(ok):].mean()) if ok.any() else 0.0


def trial(path, long_k):
    tr = load(path)
    _, _, R12 = columns(tr)
    rate = tr.rate
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = imu_csv_config(tmp / "hinge.toml", rate)
        cal_path = tmp / "CAL.json"
        rc, err = sh("calibrate", path, "-c", cfg, "--free-motion", "-o", cal_path)
        if rc:
            return {"name": tr.name, "refused": err.strip(), "status": rc}
        cal = Calibration.load(cal_path)
        d = imu_csv.read(path, config.load(cfg))
        elbow, t = elbow_of(path, cfg, cal_path, tmp / "POSE.csv")
        if len(elbow) != len(d.gyro):
            raise SystemExit(f"{path.name}: POSE.csv has {len(elbow)} rows for {len(d.gyro)} samples")
        bias = np.asarray(cal.quality["gyro_bias_rad_s"])
        g = d.gyro - bias
        j1, j2, th_ref = optical_axis(R12)
        sign = 1.0 if cal.e2 @ j2 >= 0 else -1.0
        ref = sign * th_ref
        glitch = glitches(ref, g, cal.e1, cal.e2, rate)
        valid = ~glitch & np.isfinite(elbow)
        err = angle_errors(elbow, ref, valid)
        row = {"name": tr.name, "e1": axis_err(cal.e1, j1), "e2": axis_err(cal.e2, j2),
               "resid": cal.quality["hinge_residual_deg"],
               "unc": max(cal.quality["axis_uncertainty_deg"]),
               "rms": float(np.sqrt(np.mean(err[valid] ** 2))),
               "rms_all": float(np.sqrt(np.nanmean(err ** 2))), "rows": after_tare(elbow),
               "ref_out": int(glitch.sum()), "n": len(elbow), "cal": cal}
        if long_k > 1:
            gl = palindrome(g, long_k, negate=True)
            n = len(gl)
            drift = (np.radians(DRIFT_DPS) * (np.arange(n) / n)[:, None, None]
                     * np.array([1.0, -1.0, 1.0]) * np.array([1.0, -1.0])[:, None])
            write_csv(tmp / "long.csv", np.arange(n) / rate, gl + bias + drift,
                      palindrome(d.acc, long_k))
            el, _ = elbow_of(tmp / "long.csv", cfg, cal_path, tmp / "POSE_long.csv")
            rl, vl = palindrome(ref, long_k), palindrome(valid, long_k) & np.isfinite(el)
            e = angle_errors(el, rl, vl)
            m = int(60 * rate)
            row["long_first"] = float(np.sqrt(np.mean(e[:m][vl[:m]] ** 2)))
            row["long_last"] = float(np.sqrt(np.mean(e[-m:][vl[-m:]] ** 2)))
            row["long_s"] = n / rate
    return row


# --- the simulated rig ---------------------------------------------------------------------------

def axis_vs_truth(e1, e2, truth):
    """Axis errors (deg) against the truth, up to one common sign."""
    t1, t2 = np.asarray(truth["e1"]), np.asarray(truth["e2"])
    s = 1.0 if e1 @ t1 + e2 @ t2 >= 0 else -1.0
    return tuple(float(np.degrees(np.arccos(np.clip(s * e @ t, -1, 1)))) for e, t in ((e1, t1), (e2, t2)))


def sim_elbow(session, e1, e2, E12, L1, L2, matching=None, corrections=None, hold=True,
              quality=None):
    """The estimator's elbow (n,) deg on a synthetic session with this calibration (``quality``:
    its CAL.json quality, where a free-motion fit keeps the joint centre), ``[estimator]
    hinge`` "hold" or "off"."""
    from armcapd.estimate.calibration import Calibration as Cal
    from armcapd.estimate.estimator import Estimator
    from armcapd.fusion import Fusion

    cfg = session.config.with_section("estimator", {"hinge": "hold" if hold else "off"})
    fu = Fusion(cfg, matching, corrections).convert(session.counts)
    cal = Cal(E12, e1, e2, L1, L2, quality or {})   # the fusion tables are Fusion's
    n = len(fu.gyro)
    est = Estimator(cfg, cal)
    rows = est.update(np.arange(n) / cfg.rate_hz, np.ones(n, np.int64), fu.gyro, fu.acc,
                      fu.flags)
    return rows[:, ELBOW]


def gains_vs_truth(s, c, quality):
    """Per sensor: 'acc axes err / gyro gain err' against the simulated parts' truth (deg, max
    entry), or 'not fitted'."""
    from armcapd.fusion import Corrections
    from armcapd.sim.sensors import true_tables

    t = Corrections.from_dict(true_tables(s.parts)[1])
    out = []
    for si, name in enumerate(("upper_arm", "forearm")):
        q = quality["sensor_errors"][name]
        if not q["gain_fitted"]:
            out.append("not fitted")
            continue
        u, _, vt = np.linalg.svd(c.gain[si, 0] @ np.linalg.inv(t.gain[si, 0]))
        rot = np.degrees(np.arccos(np.clip((np.trace(u @ vt) - 1) / 2, -1, 1)))
        out.append(f"{rot:.2f} deg/{np.abs(c.gain[si, 1] - t.gain[si, 1]).max():.4f}")
    return " | ".join(out)


def sim_tables(seed):
    from armcapd.estimate import fit as protocol
    from armcapd.sim.session import synthesize

    ok = True
    print(f"\nsimulated rig (seed {seed}): free-motion axis over the whole session vs the truth "
          f"(one common sign)")
    print(f"{'scenario':10s} {'e1 deg':>7s} {'e2 deg':>7s} {'unc':>5s} {'L1 deg':>7s} {'elbow fm':>9s} "
          f"{'elbow pr':>9s}  gains (upper arm | forearm: acc axes vs truth / gyro gain max error)")
    for name in ("paper", "arbitrary", "fast", "rough"):
        s = synthesize(name, seed)
        tr = s.info["calibration"]
        f, m, c = fm.calibrate_counts(s.config, s.counts, what=name)
        a1, a2 = axis_vs_truth(f.e1, f.e2, tr)
        l1 = "   null" if f.L1 is None else f"{np.degrees(np.arccos(np.clip(f.L1 @ tr['L1'], -1, 1))):7.2f}"
        el_f = sim_elbow(s, f.e1, f.e2, f.E12, f.L1, f.L2, m, c, quality=f.quality)
        pr = protocol.calibrate(s.config, s.counts)
        el_p = sim_elbow(s, pr.e1, pr.e2, pr.E12, pr.L1, pr.L2, pr.matching, pr.corrections)
        rms = [float(np.sqrt(np.nanmean((e - s.truth["elbow_deg"]) ** 2)))   # from the tare on
               for e in (el_f, el_p)]
        print(f"{name:10s} {a1:7.2f} {a2:7.2f} {max(f.quality['axis_uncertainty_deg']):5.2f} {l1} "
              f"{rms[0]:9.2f} {rms[1]:9.2f}  {gains_vs_truth(s, c, f.quality)}")
        ok &= max(a1, a2) <= 1.0
    s = synthesize("long", seed)
    rate = s.config.rate_hz
    (fa, fb), = s.info["windows"]["free"]
    first = slice(int(fa * rate), int((fa + 60) * rate))
    last = slice(int((fb - 60) * rate), int(fb * rate))
    print(f"\nlong ({s.duration / 60:.1f} min, {fb - fa:.0f} s of continuous motion): elbow RMS "
          f"(deg, no offset removed) over the first and the last minute of it")
    print(f"{'calibration':12s} {'hold':>5s} {'first':>7s} {'last':>7s} {'ratio':>6s}")
    f, m, c = fm.calibrate_counts(s.config, s.counts, what="long")
    pr = protocol.calibrate(s.config, s.counts[:int(fa * rate)])   # the protocol part of it
    cals = {"free-motion": (f.e1, f.e2, f.E12, f.L1, f.L2, m, c, f.quality),
            "protocol": (pr.e1, pr.e2, pr.E12, pr.L1, pr.L2, pr.matching, pr.corrections, None),
            "fm+pr tables": (f.e1, f.e2, f.E12, f.L1, f.L2, pr.matching, pr.corrections,
                             f.quality)}
    for label, cal in cals.items():
        for hold in (True, False):
            err = sim_elbow(s, *cal[:7], hold=hold, quality=cal[7]) - s.truth["elbow_deg"]
            r1, r2 = (float(np.sqrt(np.mean(err[x] ** 2))) for x in (first, last))
            print(f"{label:12s} {'on' if hold else 'off':>5s} {r1:7.2f} {r2:7.2f} {r2 / r1:6.2f}")
            if hold and label != "fm+pr tables":
                ok &= r2 <= 1.5 * r1 and max(r1, r2) <= 1.0
    R = np.asarray(s.info["calibration"]["E12"]).T @ f.E12
    print(f"long's free-motion straight arm (E12): {np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))):.2f} "
          f"deg off the truth; fm+pr tables: the free-motion axes and E12 with the protocol's "
          f"fusion tables")
    a1, a2 = axis_vs_truth(f.e1, f.e2, s.info["calibration"])
    print(f"long's free-motion axis: {a1:.2f}, {a2:.2f} deg off the truth; its gains "
          f"(acc axes vs truth / gyro gain max error): {gains_vs_truth(s, c, f.quality)}")
    print(f"required (axes within 1 deg; long: last <= 1.5x first, both <= 1 deg): "
          f"{'met' if ok else 'NOT met'}")
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--long", type=int, default=5, metavar="K", help="palindromic copies (default 5)")
    ap.add_argument("--sim", action="store_true", help="also the simulated rig's tables")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not a.data.is_dir():   # a clone without ../shared: `make bench` goes on
        print(f"skipped: {a.data}: no such folder (the real recordings are not in the repo)",
              file=sys.stderr)
        return (0 if sim_tables(a.seed) else 1) if a.sim else SKIPPED
    files = sorted(a.data.glob("*.csv"))
    if not files:
        print(f"{a.data}: no CSV files", file=sys.stderr)
        return 2
    print(f"hinge data: {a.data} (free-motion calibration over each whole trial; angle RMS with "
          f"one constant offset removed; long: x{a.long} palindrome, bias drift {DRIFT_DPS} deg/s)")
    print(f"{'trial':12s} {'e1 deg':>7s} {'e2 deg':>7s} {'resid':>6s} {'unc':>5s} {'angle':>6s} "
          f"{'all':>6s} {'rows %':>7s} {'ref out':>7s} {'long 1st':>8s} {'long last':>9s}")
    ok = True
    for f in files:
        r = trial(f, a.long)
        one_dof = "_1D_" in f.name
        if "refused" in r:
            print(f"{r['name']:12s} refused: {r['refused']}")
            ok &= (not one_dof) and r["status"] == 2 and "not a hinge" in r["refused"]
            continue
        lf = f"{r.get('long_first', float('nan')):8.2f} {r.get('long_last', float('nan')):9.2f}"
        print(f"{r['name']:12s} {r['e1']:7.2f} {r['e2']:7.2f} {r['resid']:6.2f} {r['unc']:5.2f} "
              f"{r['rms']:6.2f} {r['rms_all']:6.2f} {r['rows']:7.1f} {r['ref_out']:7d} {lf}")
        ok &= one_dof and r["e1"] <= 2 and r["e2"] <= 2 and r["rms"] <= 3 and r["rows"] >= 95
    print("required (1-DOF: axis <= 2 deg both frames, angle RMS <= 3 deg, >= 95 % rows; 2-DOF "
          f"refused as not a hinge): {'met' if ok else 'NOT met'}")
    if a.sim:
        ok &= sim_tables(a.seed)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
