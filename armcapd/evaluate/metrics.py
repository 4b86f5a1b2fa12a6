"""The paper's metrics (METHOD.md, 3.2): estimate against markers, both in the world frame.

All over the pose rows that have both a pose and the markers needed (occlusions left out):
position R per axis and RMS distance of the upper-arm sensor; RMS angle between estimated and
measured upper-arm and forearm directions, each split into inclination (the difference of the
polar angles from +z) and heading (the rest: inclination^2 + heading^2 = angle^2); the elbow
angle's RMS difference (the paper's J) and R. Degrees, metres.
"""

from __future__ import annotations

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    """Vectors (..., 3) scaled to unit length."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson's r of two series (nan when empty or constant)."""
    if len(x) < 2:
        return float("nan")
    x, y = x - x.mean(), y - y.mean()
    den = np.sqrt(np.sum(x * x) * np.sum(y * y))
    return float(np.sum(x * y) / den) if den > 0 else float("nan")


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between direction vectors (n, 3), deg (of the upper arm and forearm: the elbow
    angle, 0 with the arm straight)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))


def split_deg(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inclination, heading) parts of the angle between unit vectors ``est`` and ``ref`` (n, 3), deg.

    Inclination: the difference of the polar angles from +z (never more than the angle); heading:
    the rest, ``sqrt(angle^2 - inclination^2)``, signed as the azimuth difference (+: est turned
    counter-clockwise seen from above)."""
    incl = np.degrees(np.arccos(np.clip(est[:, 2], -1, 1)) - np.arccos(np.clip(ref[:, 2], -1, 1)))
    total = angle_deg(est, ref)
    daz = np.arctan2(est[:, 1], est[:, 0]) - np.arctan2(ref[:, 1], ref[:, 0])
    sign = np.where(np.sin(daz) < 0, -1.0, 1.0)
    return incl, sign * np.sqrt(np.maximum(total ** 2 - incl ** 2, 0.0))


def segment_dirs(m: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Upper-arm (shoulder -> elbow) and forearm (elbow -> wrist) unit vectors of marker positions."""
    return unit(m["elbow"] - m["shoulder"]), unit(m["wrist"] - m["elbow"])


def compute(pose_elbow_deg: np.ndarray, est: dict[str, np.ndarray], ref: dict[str, np.ndarray],
            rows: np.ndarray) -> dict:
    """``est``: ``upper``, ``fore`` (unit), ``sensor1`` (m) per pose row; ``ref``: the markers
    ``shoulder``, ``elbow``, ``wrist``, ``sensor1`` at the same rows, world frame, nan where
    occluded; ``rows``: the rows with a pose. Returns the metrics dict (see the module doc)."""
    def ok(*arrays):
        return rows & np.all([np.isfinite(x).reshape(len(x), -1).all(axis=1) for x in arrays], axis=0)

    out: dict = {"n_pose_rows": int(rows.sum())}
    s = ok(est["sensor1"], ref["sensor1"])
    d = est["sensor1"][s] - ref["sensor1"][s]
    out["n_pos"] = int(s.sum())
    out["pos_r"] = [pearson(est["sensor1"][s, i], ref["sensor1"][s, i]) for i in range(3)]
    out["pos_rms_m"] = rms(np.linalg.norm(d, axis=1))
    out["pos_rms_axis_m"] = [rms(d[:, i]) for i in range(3)]
    up_ref, fore_ref = segment_dirs(ref)
    for name, e, r in (("upper", est["upper"], up_ref), ("fore", est["fore"], fore_ref)):
        k = ok(e, r)
        ev, rv = unit(e[k]), r[k]
        incl, head = split_deg(ev, rv)
        out[f"n_{name}"] = int(k.sum())
        out[f"{name}_rms_deg"] = rms(angle_deg(ev, rv))
        out[f"{name}_incl_rms_deg"] = rms(incl)
        out[f"{name}_head_rms_deg"] = rms(head)
    k = ok(pose_elbow_deg, up_ref, fore_ref)
    ref_elbow = angle_deg(up_ref[k], fore_ref[k])
    out["n_elbow"] = int(k.sum())
    out["elbow_rms_deg"] = rms(pose_elbow_deg[k] - ref_elbow)
    out["elbow_r"] = pearson(pose_elbow_deg[k], ref_elbow)
    return out
