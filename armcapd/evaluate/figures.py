"""The evaluation's figures (PNG, matplotlib's Agg backend), after the paper's Figs. 9-12.

World frame (z up), metres and degrees; the estimate in solid lines, Vicon dashed.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import angle_deg  # noqa: E402
from .evaluation import Evaluation  # noqa: E402

EST, REF = "tab:blue", "tab:orange"
DPI = 110
FILES = {"trajectory": "trajectory_3d.png", "sensor": "sensor1_xyz.png", "angles": "angles.png"}


def write_all(ev: Evaluation, outdir) -> dict[str, str]:
    """Write every figure into ``outdir``; returns figure key -> file name."""
    outdir = Path(outdir)
    trajectory_3d(ev, outdir / FILES["trajectory"])
    sensor_xyz(ev, outdir / FILES["sensor"])
    angles(ev, outdir / FILES["angles"])
    return dict(FILES)


def _equal_3d(ax, pts):
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, 0.05)
        for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid):
            set_lim(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def trajectory_3d(ev: Evaluation, path) -> None:
    """Fig. 9: the elbow and wrist paths and a few arm postures; Fig. 10: the upper-arm sensor's path."""
    rows = ev.rows
    fig = plt.figure(figsize=(13, 6.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for side, ls, colours, grey, label in ((ev.est, "-", ("tab:blue", "tab:red"), "0.1", "3D sensors"),
                                           (ev.ref, "--", ("tab:cyan", "tab:orange"), "0.55", "Vicon")):
        for key, colour in zip(("elbow", "wrist"), colours):
            p = np.where(rows[:, None], side[key], np.nan)
            ax.plot(*p.T, color=colour, ls=ls, lw=1.0, label=f"{key}, {label}")
        for i in np.linspace(0, len(rows) - 1, 7).astype(int):
            if rows[i]:
                arm = np.stack([side["shoulder"][i], side["elbow"][i], side["wrist"][i]])
                ax.plot(*arm.T, color=grey, ls=ls, lw=2.0, marker="o", ms=3, alpha=0.8)
    _equal_3d(ax, np.concatenate([np.where(rows[:, None], s[k], np.nan) for s in (ev.est, ev.ref)
                                  for k in ("shoulder", "elbow", "wrist")]))
    ax.set_title("Elbow and wrist paths, arm at 7 instants (grey)", fontsize=11)
    ax.legend(loc="upper left", fontsize=8)
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    for side, colour, ls, label in ((ev.est, EST, "-", "3D sensor"), (ev.ref, REF, "--", "Vicon marker")):
        ax.plot(*np.where(rows[:, None], side["sensor1"], np.nan).T, color=colour, ls=ls, lw=1.2, label=label)
    _equal_3d(ax, np.concatenate([np.where(rows[:, None], s["sensor1"], np.nan) for s in (ev.est, ev.ref)]))
    ax.set_title("Upper-arm sensor path", fontsize=11)
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle("Trajectories in the world frame (solid: 3D sensors, dashed: Vicon)")
    fig.subplots_adjust(left=0.02, right=0.95, bottom=0.04, top=0.9, wspace=0.12)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def sensor_xyz(ev: Evaluation, path) -> None:
    """Fig. 11: the upper-arm sensor's x, y, z over time, with the correlation R of each."""
    t, rows = ev.t, ev.rows
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, "xyz")):
        ax.plot(t, np.where(rows, ev.est["sensor1"][:, i], np.nan), color=EST, lw=1.2, label="3D sensor")
        ax.plot(t, np.where(rows, ev.ref["sensor1"][:, i], np.nan), color=REF, lw=1.2, ls="--", label="Vicon")
        ax.set_ylabel(f"{name} (m)")
        ax.set_title(f"{name} coordinate   R = {ev.metrics['pos_r'][i]:.3f}", loc="left", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=9)
    axes[-1].set_xlabel("time on the dump's clock (s)")
    fig.suptitle(f"Upper-arm sensor position   RMS distance {ev.metrics['pos_rms_m'] * 1e3:.1f} mm")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def angles(ev: Evaluation, path) -> None:
    """Fig. 12: the angles between estimated and measured segments, and the elbow angle, with J and R."""
    t, rows, m = ev.t, ev.rows, ev.metrics
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for key, colour, label in (("upper", "tab:green", "upper arm"), ("fore", "tab:purple", "forearm")):
        d = np.where(rows, angle_deg(ev.est[key], ev.ref[key]), np.nan)
        top.plot(t, d, color=colour, lw=1.0, label=f"{label}   J = {m[f'{key}_rms_deg']:.2f} deg")
    top.set_ylabel("angle between vectors (deg)")
    top.set_title("Estimated vs measured segment directions", loc="left", fontsize=10)
    top.set_ylim(bottom=0)
    top.legend(loc="best", fontsize=9)
    top.grid(alpha=0.3)
    bottom.plot(t, np.where(rows, ev.est["elbow_deg"], np.nan), color=EST, lw=1.2, label="3D sensors")
    bottom.plot(t, np.where(rows, ev.ref["elbow_deg"], np.nan), color=REF, lw=1.2, ls="--", label="Vicon")
    bottom.set_ylabel("elbow angle (deg)")
    bottom.set_xlabel("time on the dump's clock (s)")
    bottom.set_title(f"Elbow angle   J = {m['elbow_rms_deg']:.2f} deg   R = {m['elbow_r']:.3f}",
                     loc="left", fontsize=10)
    bottom.legend(loc="best", fontsize=9)
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
