"""Accuracy against the synthetic rig's truth: simulate, calibrate, process, compare.

    .venv/bin/python scripts/bench_accuracy.py [--scenarios paper arbitrary fast rough pitch] [--seeds 0 1 2]
                                               [--no-reconstruct] [--attitude aided|strapdown]

Per scenario and seed it runs ``armcapd simulate`` and ``armcapd calibrate`` (windows found in
the data), then processes (:func:`armcapd.offline.process`, what ``armcapd process``
runs) each **trial** as the paper evaluates it and a lab would process it: one throw, from the
start of the still before it to the end of the still after it (``--start S --end E``, the spans
from the simulator's ``windows``), with and without ``--final-position`` (the truth's
displacement of the upper-arm sensor at the trial's end, turned into the estimator's world by
the fitted yaw). It also reports the whole **session** of throws (the still before the first to
the end of the final still) as one span. ``--no-reconstruct`` processes with ``[fusion]
reconstruct = false`` (clipped samples left as they are, INVALID), for the figures without the
reconstruction through a clip.

Figures per run: position RMS (upper-arm sensor, cm) with and without ``--final-position``, R per
axis (with it) and their minimum over the axes that move >= 10 cm, the rotation about vertical
that best aligns the estimate with the truth, RMS angle of the upper-arm and forearm vectors
after it, elbow RMS and R; per scenario and seed the calibration's axis errors (deg). Every
required limit is checked on every trial (a pitch's throw against SCENARIO_LIMITS: elbow 1 deg,
segments 1.5 deg, positions 3 / 10 cm, R 0.99; its calibration against the others' limits); the
worst case over all runs is printed last. ``--attitude`` picks ``[estimator] attitude``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ARMCAPD = [sys.executable, "-m", "armcapd"]

# the paper's figures (METHOD.md): Table 1 and 2 means; its calibration check with both sensors
# mounted 20 deg off (estimated e2, L1, L2 against the true ones, mount angles 23.1 and 23.0 deg)
PAPER = {"R_x": 0.98, "R_y": 0.97, "R_z": 0.99, "upper_rms_deg": 6.8, "fore_rms_deg": 6.24,
         "elbow_R": 1.00, "e2_err_deg": 6.4, "L1_err_deg": 3.0, "L2_err_deg": 4.1,
         "mount1_err_deg": 3.1, "mount2_err_deg": 3.0}
LIMITS = {  # name: (limit, "<=" | ">=" | "abs<=")
    "elbow_rms_deg": (0.5, "<="), "upper_rms_deg": (0.75, "<="), "fore_rms_deg": (0.75, "<="),
    "e1_err_deg": (0.5, "<="), "e2_err_deg": (0.5, "<="), "E12_err_deg": (0.5, "<="),
    "L1_err_deg": (2.0, "<="), "L2_err_deg": (2.0, "<="), "yaw_deg": (3.0, "abs<="),
    "pos_rms_cm_final": (1.5, "<="), "R_min_final": (0.995, ">="), "pos_rms_cm_free": (6.0, "<="),
}
#: issue 17's limits over a pitch's throw (its calibration is held to LIMITS like the others')
SCENARIO_LIMITS = {"pitch": {
    "elbow_rms_deg": (1.0, "<="), "upper_rms_deg": (1.5, "<="), "fore_rms_deg": (1.5, "<="),
    "pos_rms_cm_final": (3.0, "<="), "R_min_final": (0.99, ">="), "pos_rms_cm_free": (10.0, "<="),
}}
TRIAL_COLS = [  # (header, key, paper)
    ("RMS final (cm)", "pos_rms_cm_final", None), ("R min", "R_min_final", None),
    ("RMS free (cm)", "pos_rms_cm_free", None), ("R x", "R_x", PAPER["R_x"]),
    ("R y", "R_y", PAPER["R_y"]), ("R z", "R_z", PAPER["R_z"]), ("yaw (deg)", "yaw_deg", None),
    ("upper (deg)", "upper_rms_deg", PAPER["upper_rms_deg"]),
    ("fore (deg)", "fore_rms_deg", PAPER["fore_rms_deg"]), ("elbow (deg)", "elbow_rms_deg", None),
    ("elbow R", "elbow_R", PAPER["elbow_R"])]
CAL_COLS = [("e1", "e1_err_deg", None), ("e2", "e2_err_deg", PAPER["e2_err_deg"]),
            ("E12", "E12_err_deg", None), ("L1", "L1_err_deg", PAPER["L1_err_deg"]),
            ("L2", "L2_err_deg", PAPER["L2_err_deg"]),
            ("mount 1", "mount1_err_deg", PAPER["mount1_err_deg"]),
            ("mount 2", "mount2_err_deg", PAPER["mount2_err_deg"])]


def sh(*args):
    r = subprocess.run([*ARMCAPD, *map(str, args)], capture_output=True, text=True, cwd=ROOT)
    if r.returncode:
        raise SystemExit(f"{' '.join(map(str, args))} failed:\n{r.stdout}{r.stderr}")
    return r.stdout


def angle_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_fit(est, ref):
    """The rotation about z (deg) taking est directions (n, 3) best onto ref."""
    num = np.sum(est[:, 0] * ref[:, 1] - est[:, 1] * ref[:, 0])
    den = np.sum(est[:, 0] * ref[:, 0] + est[:, 1] * ref[:, 1])
    return float(np.degrees(np.arctan2(num, den)))


def pearson(x, y):
    x, y = x - x.mean(), y - y.mean()
    return float(np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y)))


def spans(info):
    """{name: (start, end)} s: each throw's trial (the still before it to the still after it)
    and the whole session of throws."""
    w = info["windows"]
    stills = w["stills"]
    out = {}
    for i, (a, b) in enumerate(w["throws"]):
        before = max(s for s, e in stills if e <= a + 1e-9)
        after = min(e for s, e in stills if s >= b - 1e-9)
        out[f"throw{i + 1}"] = (before, after)
    out["session"] = (out["throw1"][0], w["final_still"][1])
    return out


def compare(rows, truth):
    """The metrics of pose rows against the truth (upper-arm sensor displacement from the tare)."""
    from armcapd import pose

    t_truth = truth["t"]
    idx = np.clip(np.searchsorted(t_truth, rows[:, pose.T] - 1e-9), 0, len(t_truth) - 1)
    ok = np.isfinite(rows[:, pose.ELBOW])
    idx, r = idx[ok], rows[ok]
    i0 = idx[0]                       # the tare (process writes rows from the trial's start)
    up, fo = r[:, pose.UPPER], r[:, pose.FORE]
    yaw = yaw_fit(np.vstack([up, fo]), np.vstack([truth["upper"][idx], truth["fore"][idx]]))
    Rz = rot_z(yaw)
    out = {"yaw_deg": yaw,
           "upper_rms_deg": float(np.sqrt(np.mean(angle_deg(up @ Rz.T, truth["upper"][idx]) ** 2))),
           "fore_rms_deg": float(np.sqrt(np.mean(angle_deg(fo @ Rz.T, truth["fore"][idx]) ** 2)))}
    el = r[:, pose.ELBOW]
    out["elbow_rms_deg"] = float(np.sqrt(np.mean((el - truth["elbow_deg"][idx]) ** 2)))
    out["elbow_R"] = pearson(el, truth["elbow_deg"][idx])
    ref = truth["sensor1"][idx] - truth["sensor1"][i0]
    est = r[:, pose.SENSOR1] @ Rz.T
    out["pos_rms_cm"] = float(100 * np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
    for k, ax in enumerate("xyz"):
        out[f"R_{ax}"] = pearson(est[:, k], ref[:, k]) if np.ptp(ref[:, k]) > 1e-3 else float("nan")
        out[f"moves_{ax}"] = bool(np.ptp(ref[:, k]) >= 0.10)
    Rs = [out[f"R_{ax}"] for ax in "xyz" if out[f"moves_{ax}"]]
    out["R_min"] = min(Rs) if Rs else float("nan")
    # the measured final displacement, in the estimator's world (turned back by the yaw)
    out["final_displacement"] = (Rz.T @ (truth["sensor1"][idx[-1]] - truth["sensor1"][i0])).tolist()
    return out


def cal_errors(cal, truth_cal):
    E12 = np.array(cal["E12"])
    T = np.array(truth_cal["E12"])
    err = {"E12_err_deg": float(np.degrees(np.arccos(np.clip((np.trace(E12.T @ T) - 1) / 2, -1, 1))))}
    for k in ("e1", "e2", "L1", "L2"):
        err[f"{k}_err_deg"] = float(angle_deg(np.array(cal[k]), np.array(truth_cal[k])))
    est = cal["quality"]["mount_angle_deg"]
    true = truth_cal["mount_angle_deg"]
    err["mount1_err_deg"] = abs(est["upper_arm"] - true[0])
    err["mount2_err_deg"] = abs(est["forearm"] - true[1])
    return err


def run_one(scenario, seed, work, reconstruct=True, attitude=None):
    """(calibration errors, {span: metrics}) of one simulated session; ``reconstruct`` False:
    processed with ``[fusion] reconstruct = false``; ``attitude`` (aided | strapdown) overrides
    the config's ``[estimator] attitude``."""
    from armcapd import config as _config
    from armcapd import dumps as _dump
    from armcapd import offline
    from armcapd.estimate.calibration import Calibration

    d = Path(work) / f"{scenario}-{seed}"
    sh("simulate", d, "--scenario", scenario, "--seed", seed)
    info = json.loads((d / "truth.json").read_text())
    truth = dict(np.load(d / "truth.npz"))
    sh("calibrate", d / "dump.armcap", "-c", d / "config.toml", "-o", d / "cal.json")
    cal_raw = json.loads((d / "cal.json").read_text())
    cal = Calibration.load(d / "cal.json")
    cfg = _config.load(d / "config.toml")
    if attitude:
        cfg.raw["estimator"] = {**cfg.section("estimator"), "attitude": attitude}
    dump = _dump.read(d / "dump.armcap", config=cfg)
    if not reconstruct:
        cfg = _config.from_dict({**cfg.raw, "fusion": {**cfg.raw.get("fusion", {}),
                                                       "reconstruct": False}}, cfg.path)
    out = {}
    for name, (start, end) in spans(info).items():
        free = compare(offline.process(dump, cfg, cal, start, end).rows, truth)
        final = compare(offline.process(dump, cfg, cal, start, end,
                                        free["final_displacement"]).rows, truth)
        res = {k: final[k] for k in ("yaw_deg", "upper_rms_deg", "fore_rms_deg", "elbow_rms_deg",
                                     "elbow_R", "R_x", "R_y", "R_z", "moves_x", "moves_y",
                                     "moves_z")}
        res.update({"start_s": start, "end_s": end, "pos_rms_cm_final": final["pos_rms_cm"],
                    "R_min_final": final["R_min"], "pos_rms_cm_free": free["pos_rms_cm"]})
        out[name] = res
    return cal_errors(cal_raw, info["calibration"]), out


def limits(label) -> dict:
    """The limits of a row (``pitch/0/throw 1``, ``worst pitch``, ``pitch/0``): its scenario's."""
    scenario = label.removeprefix("worst ").split("/")[0]
    return {**LIMITS, **SCENARIO_LIMITS.get(scenario, {})}


def check(name, value, label=""):
    lim_of = limits(label)
    if name not in lim_of or not np.isfinite(value):
        return ""
    lim, op = lim_of[name]
    ok = abs(value) <= lim if op == "abs<=" else (value <= lim if op == "<=" else value >= lim)
    return "" if ok else " FAIL"


def fmt(v):
    return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"


def worst(name, values):
    """The worst of values for a figure: the one farthest on the wrong side of its limit."""
    values = [v for v in values if np.isfinite(v)]
    if (name in LIMITS and LIMITS[name][1] == ">=") or name.startswith("R_") or name == "elbow_R":
        return min(values)
    return max(values, key=abs)


def table(title, cols, rows):
    """Print a markdown table: rows [(label, {key: value})], with the paper's row first."""
    print(f"\n{title}\n")
    print("| run | " + " | ".join(h for h, _, _ in cols) + " |")
    print("| --- |" + " --- |" * len(cols))
    print("| paper | " + " | ".join("" if p is None else f"{p}" for _, _, p in cols) + " |")
    fails = 0
    for label, vals in rows:
        cells = []
        for _, k, _ in cols:
            mark = check(k, vals[k], label if cols is TRIAL_COLS else "")
            fails += bool(mark)
            cells.append(fmt(vals[k]) + mark)
        print(f"| {label} | " + " | ".join(cells) + " |")
    return fails


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["paper", "arbitrary", "fast", "rough", "pitch"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--json", help="write the figures to this file too")
    ap.add_argument("--no-reconstruct", action="store_true",
                    help="process with [fusion] reconstruct = false (clipped samples INVALID)")
    ap.add_argument("--attitude", choices=("aided", "strapdown"),
                    help="the estimator's attitude (default: the config's)")
    args = ap.parse_args(argv)
    cals, trials = {}, {}
    with tempfile.TemporaryDirectory() as work:
        for sc in args.scenarios:
            for seed in args.seeds:
                cals[f"{sc}/{seed}"], per = run_one(sc, seed, work, not args.no_reconstruct,
                                                    args.attitude)
                for name, res in per.items():
                    trials[f"{sc}/{seed}/{name}"] = res
    keys = [k for k in trials if not k.endswith("/session")]
    worst_row = {k: worst(k, [trials[r][k] for r in keys]) for _, k, _ in TRIAL_COLS}
    per_scenario = [(f"worst {sc}", {k: worst(k, [trials[r][k] for r in keys
                                                  if r.startswith(sc + "/")])
                                     for _, k, _ in TRIAL_COLS}) for sc in args.scenarios]
    fails = table("Per trial (one throw, the still before it to the still after it); "
                  "limits checked", TRIAL_COLS, [(k, trials[k]) for k in keys])
    table("Worst case over the trials, per scenario and overall", TRIAL_COLS,
          per_scenario + [("worst of all", worst_row)])
    table("Whole session of throws as one span (for information; limits marked)", TRIAL_COLS,
          [(k, v) for k, v in trials.items() if k.endswith("/session")])
    fails += table("Calibration axis errors (deg)", CAL_COLS, list(cals.items()))
    print(f"\n{fails} limit(s) missed over the trials and calibrations" if fails
          else "\nevery limit met on every trial and calibration")
    if args.json:
        Path(args.json).write_text(json.dumps({"calibration": cals, "trials": trials}, indent=2))
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
