"""One evaluation: sync the take to the pose rows, resample it at them, align the frames, compute the metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import align, metrics, sync
from .posefile import Pose
from .resample import at_times
from .take import DEFAULT_MARKERS, Take

KEYS = ("shoulder", "elbow", "wrist", "sensor1")


@dataclass
class Evaluation:
    """Everything the report shows. ``t`` (n,) s: the pose rows; ``est``: the pose's ``upper``,
    ``fore`` (unit), ``sensor1``, ``shoulder``, ``elbow``, ``wrist`` (m) and ``elbow_deg``; ``ref``:
    the markers resampled at ``t`` in the world frame (nan: occluded or outside the take), with
    their ``upper``, ``fore`` and ``elbow_deg``; ``rows``: the rows with a pose."""

    t: np.ndarray
    est: dict
    ref: dict
    rows: np.ndarray
    sync: sync.Sync
    align: align.Alignment
    metrics: dict


def evaluate(pose: Pose, take: Take, markers=None, vicon_start_s=0.0, max_gap_s=0.05,
             search_s=1.0) -> Evaluation:
    """``markers``: key (shoulder, elbow, wrist, sensor1) -> marker name (default DEFAULT_MARKERS);
    the take's first frame is nominally at ``vicon_start_s`` on the pose rows' clock."""
    names = {**DEFAULT_MARKERS, **(markers or {})}
    lab_frames = {k: take.marker(names[k]) for k in KEYS}
    t = pose.t
    est = {k: np.where(pose.has_pose[:, None], v, np.nan) for k, v in pose.vec.items()}
    est["elbow_deg"] = np.where(pose.has_pose, pose.elbow_deg, np.nan)
    rows = pose.has_pose & np.isfinite(est["upper"]).all(axis=1) & np.isfinite(est["fore"]).all(axis=1)

    pose_sig = sync.motion_signals(metrics.unit(est["upper"]), metrics.unit(est["fore"]), t)
    take_sig = sync.marker_signals(lab_frames["shoulder"], lab_frames["elbow"], lab_frames["wrist"],
                                   take.rate_hz, max_gap_s)
    s = sync.find_offset(t, pose_sig, take_sig, take.rate_hz, vicon_start_s, search_s)

    tau = t - vicon_start_s - s.offset_s
    lab = {k: at_times(p, take.rate_hz, tau, max_gap_s) for k, p in lab_frames.items()}
    lab_up, lab_fore = metrics.segment_dirs(lab)
    a = align.fit([est["upper"], est["fore"]], [lab_up, lab_fore],
                  [est[k] for k in KEYS], [lab[k] for k in KEYS])
    ref = {k: a.to_world(p) for k, p in lab.items()}
    ref["upper"], ref["fore"] = metrics.segment_dirs(ref)
    ref["elbow_deg"] = metrics.angle_deg(ref["upper"], ref["fore"])

    m = metrics.compute(est["elbow_deg"], est, ref, rows)
    m.update(yaw_deg=a.yaw_deg, shift_m=[float(x) for x in a.shift_m], align_rms_m=a.rms_m,
             offset_s=s.offset_s, sync_r=s.r, vicon_start_s=float(vicon_start_s),
             vicon_rate_hz=take.rate_hz, pose_rate_hz=pose.rate_hz, max_gap_s=max_gap_s,
             upper_length_m=_median_length(lab_frames["shoulder"], lab_frames["elbow"]),
             fore_length_m=_median_length(lab_frames["elbow"], lab_frames["wrist"]),
             markers={k: names[k] for k in KEYS})
    return Evaluation(t, est, ref, rows, s, a, m)


def _median_length(a, b) -> float:
    d = np.linalg.norm(b - a, axis=1)
    return float(np.nanmedian(d)) if np.isfinite(d).any() else float("nan")
