"""The evaluation's outputs: ``metrics.json`` (a contract), the figures and a one-page Markdown report.

metrics.json holds at least ``elbow_rms_deg``, ``elbow_r``, ``upper_rms_deg``, ``fore_rms_deg``,
``pos_r`` ([x, y, z]), ``pos_rms_m``, ``yaw_deg``, ``offset_s`` (deg, m, s; ``null`` where undefined),
``sync_r`` (the time sync's correlation) and ``sync_warning`` (why the sync may be wrong, or ``null``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from . import figures
from .evaluation import Evaluation

CONTRACT = ("elbow_rms_deg", "elbow_r", "upper_rms_deg", "fore_rms_deg", "pos_r", "pos_rms_m",
            "yaw_deg", "offset_s", "sync_r", "sync_warning")

#: the paper's Table 1 (position R of the upper-arm sensor, x, y, z) and Table 2 (forearm and
#: upper-arm RMS angle error, deg; elbow angle R), three trials and the mean, as printed.
PAPER_TABLE1 = {"1": (0.99, 0.98, 1.00), "2": (0.99, 0.96, 1.00), "3": (0.97, 0.99, 0.98),
                "Ave.": (0.98, 0.97, 0.99)}
PAPER_TABLE2 = {"1": (6.49, 8.21, 1.00), "2": (6.65, 4.8, 1.00), "3": (5.58, 7.39, 1.00),
                "Ave.": (6.24, 6.8, 1.00)}


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def write_metrics(metrics: dict, path) -> None:
    Path(path).write_text(json.dumps(_clean(metrics), indent=2) + "\n", encoding="utf-8")


def _f(v, digits=2):
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _trial(k):
    return "paper, mean" if k == "Ave." else f"paper, trial {k}"


def tables(m: dict, label="this take") -> str:
    """Markdown: Tables 1 and 2 with this take's row beside the paper's trials, then the rest."""
    out = ["**Table 1: position R of the upper-arm sensor against its marker**", "",
           "| | x | y | z |", "| --- | --- | --- | --- |"]
    for k, vals in PAPER_TABLE1.items():
        out.append(f"| {_trial(k)} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    out.append(f"| **{label}** | " + " | ".join(f"**{_f(r)}**" for r in m["pos_r"]) + " |")
    out += ["", "**Table 2: RMS angle between estimated and measured segments (deg), elbow angle R**", "",
            "| | forearm | upper arm | elbow angle R |", "| --- | --- | --- | --- |"]
    for k, (fore, upper, r) in PAPER_TABLE2.items():
        out.append(f"| {_trial(k)} | {fore:.2f} | {upper:.2f} | {r:.2f} |")
    out.append(f"| **{label}** | **{_f(m['fore_rms_deg'])}** | **{_f(m['upper_rms_deg'])}** | "
               f"**{_f(m['elbow_r'], 3)}** |")
    out += ["", "**More of this take**", "", "| quantity | value |", "| --- | --- |",
            f"| elbow angle RMS difference J | {_f(m['elbow_rms_deg'])} deg |",
            f"| upper arm: inclination / heading part | {_f(m['upper_incl_rms_deg'])} / "
            f"{_f(m['upper_head_rms_deg'])} deg |",
            f"| forearm: inclination / heading part | {_f(m['fore_incl_rms_deg'])} / "
            f"{_f(m['fore_head_rms_deg'])} deg |",
            f"| sensor position RMS distance | {_f(m['pos_rms_m'] * 1e3, 1)} mm |",
            f"| time offset of the take (sync r {_f(m['sync_r'], 3)}) | {m['offset_s'] * 1e3:.2f} ms "
            f"after --vicon-start {m['vicon_start_s']:g} s |",
            f"| lab frame: yaw, shift | {m['yaw_deg']:.2f} deg, "
            f"({', '.join(f'{v:.3f}' for v in m['shift_m'])}) m |",
            f"| pose rows with a pose / with Vicon (position, forearm) | {m['n_pose_rows']} / "
            f"{m['n_pos']}, {m['n_fore']} |",
            f"| marker segment lengths (upper, fore) | {_f(m['upper_length_m'], 3)}, "
            f"{_f(m['fore_length_m'], 3)} m |"]
    return "\n".join(out) + "\n"


def write(ev: Evaluation, outdir, pose_path="", vicon_path="") -> dict[str, Path]:
    """Write metrics.json, the figures and report.md into ``outdir``; returns name -> path."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    write_metrics(ev.metrics, outdir / "metrics.json")
    pngs = figures.write_all(ev, outdir)
    page = [f"# armcapd evaluate: {Path(pose_path).name} against {Path(vicon_path).name}", "",
            "Estimate (3D sensors) against optical motion capture, in the estimator's world frame "
            "(z up) after the fitted lab-frame yaw and shift; over the pose rows that have Vicon data "
            f"(occlusions longer than {ev.metrics['max_gap_s'] * 1e3:g} ms left out). "
            "The paper's figures are from METHOD.md (Tables 1 and 2).", "",
            *(f"**Warning: {w}**\n" for w in ev.warnings),
            tables(ev.metrics),
            "## Figures", "",
            f"![Arm and sensor trajectories (Figs. 9, 10)]({pngs['trajectory']})", "",
            f"![Sensor x, y, z over time with R (Fig. 11)]({pngs['sensor']})", "",
            f"![Segment angle differences and elbow angle with J and R (Fig. 12)]({pngs['angles']})", ""]
    (outdir / "report.md").write_text("\n".join(page), encoding="utf-8")
    return {"metrics": outdir / "metrics.json", "report": outdir / "report.md",
            **{k: outdir / v for k, v in pngs.items()}}
