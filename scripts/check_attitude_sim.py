"""The attitude stages against the simulated rig's truth: aided beside strapdown, and no tilt
correction in a pitching-speed throw.

    .venv/bin/python scripts/check_attitude_sim.py [--scenarios paper arbitrary fast rough] [--seeds 0]

Per scenario and seed: :func:`armcapd.sim.synthesize` written out and ``armcapd calibrate`` run
on it (as scripts/bench_accuracy.py does), the counts fused with the calibration's matching and
corrections tables (what ``process`` uses), each sensor's orientation by
:func:`armcapd.estimate.attitude.orientations` (tare: the first 0.5 s, hanging still) aided and
strapdown, against the truth's E: the total-error RMS (deg) after one constant heading offset
over the whole session and over the throws, the worst error in a throw, the inclination-error
RMS; per throw, the tilt correction applied inside it (sum of the angles, deg) and on the
samples the fast-motion gate holds; and the error gained over each throw (end minus start),
aided and strapdown. The sensors' frames are their own (no segment calibration needed).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from armcapd.estimate import attitude
from armcapd.estimate.calibration import Calibration
from armcapd.fusion import Corrections, Fusion, Matching
from armcapd.sim import synthesize, write_session

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_real_data import quat_to_matrix, rot_angle, rz  # noqa: E402


def heading_fit(E, R):
    """The constant rotation about world z best taking the estimates E (n, 3, 3) onto R."""
    A_ = np.einsum("kij,klj->il", R, E)
    return rz(np.arctan2(A_[1, 0] - A_[0, 1], A_[0, 0] + A_[1, 1]))


def errors_deg(E, R, H):
    """Per-sample total error (deg) of E against R after the heading H, and inclination error."""
    tot = np.degrees(rot_angle(np.einsum("ji,kjl->kil", H, R) @ np.transpose(E, (0, 2, 1))))
    inc = np.degrees(np.arccos(np.clip(np.sum(E[:, 2, :] * R[:, 2, :], axis=1), -1, 1)))
    return tot, inc


def session(scenario, seed):
    """(session, gyro (n, 2, 3) rad/s, acc (n, 2, 3) m/s^2): the synthetic counts fused with
    the tables of ``armcapd calibrate`` run on the written session."""
    s = synthesize(scenario, seed)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        write_session(s, d)
        r = subprocess.run([sys.executable, "-m", "armcapd", "calibrate", str(d / "dump.armcap"),
                            "-c", str(d / "config.toml"), "-o", str(d / "cal.json")],
                           capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"armcapd calibrate failed:\n{r.stdout}{r.stderr}")
        cal = Calibration.load(d / "cal.json")
    fusion = Fusion(s.config, Matching.from_dict(cal.matching) if cal.matching else None,
                    Corrections.from_dict(cal.corrections) if cal.corrections else None)
    fu = fusion.convert(s.counts)
    return s, fu.gyro, fu.acc


def check(scenario, seed, params=None):
    """{sensor: {method: figures}} and the per-throw rows, see the module's doc."""
    s, gyro, acc = session(scenario, seed)
    throws = [(a, b) for k, a, b in s.info["phases"] if k == "throw"]
    in_throw = np.zeros(len(s.t), bool)
    for a, b in throws:
        in_throw |= (s.t >= a) & (s.t < b)
    out, rows = {}, []
    for i, name in enumerate(("upper_arm", "forearm")):
        R = s.truth["E1" if i == 0 else "E2"]
        out[name] = {}
        for method, p in (("aided", params if params is not None else attitude.make_params()),
                          ("strapdown", attitude.make_params(aided=False))):
            q, tr = attitude.orientations(s.rate_hz, gyro[:, i], acc[:, i], p, trace=True)
            E = quat_to_matrix(q)
            H = heading_fit(E, R)
            tot, inc = errors_deg(E, R, H)
            out[name][method] = {
                "rms": float(np.sqrt(np.mean(tot ** 2))),
                "rms_throws": float(np.sqrt(np.mean(tot[in_throw] ** 2))),
                "max_throws": float(tot[in_throw].max()),
                "inc_rms": float(np.sqrt(np.mean(inc ** 2))),
            }
            for j, (a, b) in enumerate(throws):
                m = (s.t >= a) & (s.t < b)
                k0, k1 = np.flatnonzero(m)[[0, -1]]
                rows.append({"sensor": name, "method": method, "throw": j,
                             "corr_deg": float(np.degrees(tr["correction"][m].sum())),
                             "corr_held_deg": float(np.degrees(tr["correction"][m & tr["held"]].sum())),
                             "held_s": float(tr["held"][m].sum() / s.rate_hz),
                             "gain_deg": float(tot[k1] - tot[k0])})
    return out, rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["paper", "arbitrary", "fast", "rough"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    args = ap.parse_args(argv)
    print("orientation error vs the simulator's truth (deg), one constant heading offset removed")
    print(f"  {'scenario':9s} {'seed':>4s} {'sensor':9s} {'method':9s} {'rms':>6s} "
          f"{'throws':>6s} {'max thr':>7s} {'inc':>6s}")
    per_throw = []
    for sc in args.scenarios:
        for seed in args.seeds:
            out, rows = check(sc, seed)
            per_throw += [dict(r, scenario=sc, seed=seed) for r in rows]
            for sensor, d in out.items():
                for method, f in d.items():
                    print(f"  {sc:9s} {seed:4d} {sensor:9s} {method:9s} {f['rms']:6.2f} "
                          f"{f['rms_throws']:6.2f} {f['max_throws']:7.2f} {f['inc_rms']:6.2f}")
    print("\nper throw (aided): the tilt correction applied inside it (deg, summed), of it on "
          "held samples (must be 0), seconds held; error gained over the throw, aided / strapdown")
    strap = {(r["scenario"], r["seed"], r["sensor"], r["throw"]): r for r in per_throw
             if r["method"] == "strapdown"}
    for r in per_throw:
        if r["method"] != "aided":
            continue
        g = strap[(r["scenario"], r["seed"], r["sensor"], r["throw"])]["gain_deg"]
        print(f"  {r['scenario']:9s} {r['seed']:4d} {r['sensor']:9s} throw {r['throw']}: "
              f"corr {r['corr_deg']:7.4f}, held {r['corr_held_deg']:.4f} over {r['held_s']:.2f} s; "
              f"gained {r['gain_deg']:+.3f} / {g:+.3f}")


if __name__ == "__main__":
    main()
