"""One evaluation: sync the take to the pose rows, resample it at them, align the frames, compute the metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.errors import DataError

from . import align, metrics, sync
from .posefile import Pose
from .resample import at_times
from .take import DEFAULT_MARKERS, Take

KEYS = ("shoulder", "elbow", "wrist", "sensor1")
SEGMENT_WARN_DEG = 45.0   # a segment whose markers differ from its estimate by more (RMS) is warned of


@dataclass
class Evaluation:
    """Everything the report shows. ``t`` (n,) s: the pose rows; ``est``: the pose's ``upper``,
    ``fore`` (unit), ``sensor1``, ``shoulder``, ``elbow``, ``wrist`` (m) and ``elbow_deg``; ``ref``:
    the markers resampled at ``t`` in the world frame (nan: occluded or outside the take), with
    their ``upper``, ``fore`` and ``elbow_deg``; ``rows``: the rows with a pose; ``warnings``: what
    may make the figures wrong (a poor sync, segments far from their markers), for the user."""

    t: np.ndarray
    est: dict
    ref: dict
    rows: np.ndarray
    sync: sync.Sync
    align: align.Alignment
    metrics: dict
    warnings: list


def evaluate(pose: Pose, take: Take, markers=None, vicon_start_s=0.0, max_gap_s=0.05,
             search_s=1.0) -> Evaluation:
    """``markers``: key (shoulder, elbow, wrist, sensor1) -> marker name (default DEFAULT_MARKERS);
    the take's first frame is nominally at ``vicon_start_s`` on the pose rows' clock."""
    names = {**DEFAULT_MARKERS, **(markers or {})}
    names = {k: take.resolve(names[k]) for k in KEYS}
    lab_frames = {k: take.markers[names[k]] for k in KEYS}
    for k in KEYS:
        if not np.isfinite(lab_frames[k]).all(axis=1).any():
            raise DataError(f"{take.path}: marker {names[k]!r} ({k}) is never seen in the take's "
                            f"{take.n_frames} frames")
    window = sync.window_frames(take.rate_hz)
    if take.n_frames < window:
        raise DataError(f"{take.path}: the take has {take.n_frames} frames ({take.n_frames / take.rate_hz:.3f} s), "
                        f"fewer than the time sync's smoothing window ({window} frames at {take.rate_hz:g} Hz)")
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
    segment = _segment_check(m, names)
    m.update(yaw_deg=a.yaw_deg, shift_m=[float(x) for x in a.shift_m], align_rms_m=a.rms_m,
             offset_s=s.offset_s, sync_r=s.r, sync_warning=s.warning, segment_warning=segment,
             vicon_start_s=float(vicon_start_s),
             vicon_rate_hz=take.rate_hz, pose_rate_hz=pose.rate_hz, max_gap_s=max_gap_s,
             upper_length_m=_median_length(lab_frames["shoulder"], lab_frames["elbow"]),
             fore_length_m=_median_length(lab_frames["elbow"], lab_frames["wrist"]),
             markers={k: names[k] for k in KEYS})
    warnings = [w for w in (s.warning and f"{take.path}: {s.warning}", segment and f"{take.path}: {segment}") if w]
    return Evaluation(t, est, ref, rows, s, a, m, warnings)


def _segment_check(m: dict, names: dict) -> str | None:
    """A warning when a segment's markers point far from its estimate (markers swapped?), else None."""
    far = [f"the {seg} ({names[a]} -> {names[b]}) {m[key]:.0f} deg" for seg, key, a, b in
           (("upper arm", "upper_rms_deg", "shoulder", "elbow"), ("forearm", "fore_rms_deg", "elbow", "wrist"))
           if m[key] > SEGMENT_WARN_DEG]
    if not far:
        return None
    return (f"the markers' segments differ from the estimate by more than {SEGMENT_WARN_DEG:g} deg RMS: "
            f"{', '.join(far)}; markers mapped the wrong way round (--markers)?")


def _median_length(a, b) -> float:
    d = np.linalg.norm(b - a, axis=1)
    return float(np.nanmedian(d)) if np.isfinite(d).any() else float("nan")
