"""Accuracy against the synthetic rig's truth: simulate, calibrate, process, compare.

    .venv/bin/python scripts/bench_accuracy.py [--scenarios paper arbitrary fast rough] [--seeds 0]

Per scenario and seed it runs ``armcapd simulate``, ``armcapd calibrate`` (windows found in the
data) and ``armcapd process`` over the throw trial (from the still before the first throw to the
end of the final still), with and without ``--final-position`` (the truth's displacement), and
prints the paper's figures beside ours: position R per axis and RMS (upper-arm sensor), RMS angle
of the upper-arm and forearm vectors after one rotation about vertical (itself reported), elbow
RMS and R, and the calibration's axis errors (deg). Each required limit is checked and marked.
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
LIMITS = {  # name: (limit, "<=" or ">=")
    "elbow_rms_deg": (0.5, "<="), "upper_rms_deg": (0.75, "<="), "fore_rms_deg": (0.75, "<="),
    "e1_err_deg": (0.5, "<="), "e2_err_deg": (0.5, "<="), "E12_err_deg": (0.5, "<="),
    "L1_err_deg": (2.0, "<="), "L2_err_deg": (2.0, "<="), "yaw_deg": (3.0, "abs<="),
    "pos_rms_cm_final": (1.5, "<="), "R_min_final": (0.995, ">="), "pos_rms_cm_free": (6.0, "<="),
}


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


def read_pose(path):
    with open(path) as f:
        cols = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return {c: data[:, i] for i, c in enumerate(cols)}


def vec(p, name):
    return np.column_stack([p[f"{name}_x"], p[f"{name}_y"], p[f"{name}_z"]])


def pearson(x, y):
    x, y = x - x.mean(), y - y.mean()
    return float(np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y)))


def trial(info):
    """(start, end) s of the throw trial: the still before the first throw to the final still's end."""
    w = info["windows"]
    throw0 = min(a for a, _ in w["throws"])
    before = [a for a, b in w["stills"] if b <= throw0 + 1e-9]
    return (max(before) if before else throw0 - 1.0), w["final_still"][1]


def compare(pose, truth, t_truth, start):
    """The metrics of one POSE.csv against the truth (upper-arm sensor displacement from the tare)."""
    idx = np.clip(np.searchsorted(t_truth, pose["t"] - 1e-9), 0, len(t_truth) - 1)
    ok = np.isfinite(pose["elbow_deg"])
    idx = idx[ok]
    up, fo = vec(pose, "upper")[ok], vec(pose, "fore")[ok]
    yaw = yaw_fit(np.vstack([up, fo]), np.vstack([truth["upper"][idx], truth["fore"][idx]]))
    Rz = rot_z(yaw)
    out = {"yaw_deg": yaw,
           "upper_rms_deg": float(np.sqrt(np.mean(angle_deg(up @ Rz.T, truth["upper"][idx]) ** 2))),
           "fore_rms_deg": float(np.sqrt(np.mean(angle_deg(fo @ Rz.T, truth["fore"][idx]) ** 2)))}
    el = pose["elbow_deg"][ok]
    out["elbow_rms_deg"] = float(np.sqrt(np.mean((el - truth["elbow_deg"][idx]) ** 2)))
    out["elbow_R"] = pearson(el, truth["elbow_deg"][idx])
    i0 = int(np.searchsorted(t_truth, pose["t"][0] - 1e-9))
    ref = truth["sensor1"][idx] - truth["sensor1"][i0]
    est = vec(pose, "sensor1")[ok] @ Rz.T
    out["pos_rms_cm"] = float(100 * np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
    for k, ax in enumerate("xyz"):
        moves = np.ptp(ref[:, k]) >= 0.10
        out[f"R_{ax}"] = pearson(est[:, k], ref[:, k]) if np.ptp(ref[:, k]) > 1e-3 else float("nan")
        out[f"moves_{ax}"] = bool(moves)
    Rs = [out[f"R_{ax}"] for ax in "xyz" if out[f"moves_{ax}"]]
    out["R_min"] = min(Rs) if Rs else float("nan")
    out["final_displacement"] = (truth["sensor1"][idx[-1]] - truth["sensor1"][i0]).tolist()
    return out


def cal_errors(cal, truth_cal):
    E12 = np.array(cal["E12"])
    T = np.array(truth_cal["E12"])
    err = {"E12_err_deg": float(np.degrees(np.arccos(np.clip((np.trace(E12.T @ T) - 1) / 2, -1, 1))))}
    for k in ("e1", "e2", "L1", "L2"):
        err[f"{k}_err_deg"] = float(angle_deg(np.array(cal[k]), np.array(truth_cal[k])))
    return err


def run_one(scenario, seed, work):
    d = Path(work) / f"{scenario}-{seed}"
    sh("simulate", d, "--scenario", scenario, "--seed", seed)
    info = json.loads((d / "truth.json").read_text())
    truth = dict(np.load(d / "truth.npz"))
    t_truth = truth["t"]
    sh("calibrate", d / "dump.armcap", "-c", d / "config.toml", "-o", d / "cal.json")
    cal = json.loads((d / "cal.json").read_text())
    res = cal_errors(cal, info["calibration"])
    start, end = trial(info)
    base = ["process", d / "dump.armcap", "-c", d / "config.toml", "--calibration", d / "cal.json",
            "--start", start, "--end", end]
    sh(*base, "-o", d / "free.csv")
    free = compare(read_pose(d / "free.csv"), truth, t_truth, start)
    # the final displacement in the estimator's world: the truth's, turned back by the yaw
    disp = rot_z(free["yaw_deg"]).T @ np.array(free["final_displacement"])
    sh(*base, "--final-position", *disp, "-o", d / "final.csv")
    final = compare(read_pose(d / "final.csv"), truth, t_truth, start)
    res.update({k: final[k] for k in ("yaw_deg", "upper_rms_deg", "fore_rms_deg", "elbow_rms_deg",
                                      "elbow_R", "R_x", "R_y", "R_z", "moves_x", "moves_y", "moves_z")})
    res["pos_rms_cm_final"] = final["pos_rms_cm"]
    res["R_min_final"] = final["R_min"]
    res["pos_rms_cm_free"] = free["pos_rms_cm"]
    res["R_free"] = [free["R_x"], free["R_y"], free["R_z"]]
    est = cal["quality"]["mount_angle_deg"]
    true = info["calibration"]["mount_angle_deg"]
    res["mount1_err_deg"] = abs(est["upper_arm"] - true[0])
    res["mount2_err_deg"] = abs(est["forearm"] - true[1])
    return res


def check(name, value):
    lim, op = LIMITS[name]
    if not np.isfinite(value):
        return "n/a"
    ok = abs(value) <= lim if op == "abs<=" else (value <= lim if op == "<=" else value >= lim)
    return "ok" if ok else "FAIL"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["paper", "arbitrary", "fast", "rough"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--json", help="write the figures to this file too")
    args = ap.parse_args(argv)
    results = {}
    with tempfile.TemporaryDirectory() as work:
        for sc in args.scenarios:
            for seed in args.seeds:
                results[f"{sc}/{seed}"] = run_one(sc, seed, work)
    rows = [("position R x", "R_x", PAPER["R_x"], None),
            ("position R y", "R_y", PAPER["R_y"], None),
            ("position R z", "R_z", PAPER["R_z"], None),
            ("position R min over axes moving >= 10 cm", "R_min_final", None, "R_min_final"),
            ("position RMS, --final-position (cm)", "pos_rms_cm_final", None, "pos_rms_cm_final"),
            ("position RMS, without (cm)", "pos_rms_cm_free", None, "pos_rms_cm_free"),
            ("rotation about vertical (deg)", "yaw_deg", None, "yaw_deg"),
            ("upper-arm RMS angle (deg)", "upper_rms_deg", PAPER["upper_rms_deg"], "upper_rms_deg"),
            ("forearm RMS angle (deg)", "fore_rms_deg", PAPER["fore_rms_deg"], "fore_rms_deg"),
            ("elbow RMS (deg)", "elbow_rms_deg", None, "elbow_rms_deg"),
            ("elbow R", "elbow_R", PAPER["elbow_R"], None),
            ("e1 error (deg)", "e1_err_deg", None, "e1_err_deg"),
            ("e2 error (deg)", "e2_err_deg", PAPER["e2_err_deg"], "e2_err_deg"),
            ("E12 error (deg)", "E12_err_deg", None, "E12_err_deg"),
            ("L1 error (deg)", "L1_err_deg", PAPER["L1_err_deg"], "L1_err_deg"),
            ("L2 error (deg)", "L2_err_deg", PAPER["L2_err_deg"], "L2_err_deg"),
            ("upper-arm mount angle error (deg)", "mount1_err_deg", PAPER["mount1_err_deg"], None),
            ("forearm mount angle error (deg)", "mount2_err_deg", PAPER["mount2_err_deg"], None)]
    keys = list(results)
    print("| figure | paper | " + " | ".join(keys) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in keys) + " |")
    failures = 0
    for label, key, paper, lim in rows:
        cells = []
        for k in keys:
            v = results[k][key]
            mark = ""
            if lim:
                mark = check(lim, v)
                failures += mark == "FAIL"
                mark = f" {mark}"
            cells.append(f"{v:.4f}{mark}" if abs(v) < 10 else f"{v:.2f}{mark}")
        print(f"| {label} | {'' if paper is None else paper} | " + " | ".join(cells) + " |")
    print(f"\n{failures} limit(s) missed" if failures else "\nevery limit met")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
