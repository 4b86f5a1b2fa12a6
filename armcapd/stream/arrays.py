"""The stream's maps to and from numpy arrays: pose rows (the :mod:`armcapd.pose` layout), a
``motion`` map packed straight from its arrays, a block's fused samples as an ``imu`` map.

Kept apart from :mod:`armcapd.stream.messages` so that a client that reads maps only never
imports numpy.
"""

from __future__ import annotations

import numpy as np

from armcapd import pose

from .messages import MOTION_KEYS, MOTION_VECTORS, POSE_VECTORS, SCHEMA_VERSION, fixstr


def _float_array(x) -> bytes:
    """A msgpack array32 of float64 (0xcb, big-endian) built from x (n,) or, for x (n, 3), of
    fixarrays of 3: numpy only, no Python object per value (packed off the pose path, it must
    not hold the interpreter long)."""
    x = np.ascontiguousarray(x, dtype=">f8")
    n = x.shape[0]
    per = 1 if x.ndim == 1 else x.shape[1]
    cell = np.empty((n, per, 9), np.uint8)
    cell[:, :, 0] = 0xCB
    cell[:, :, 1:] = x.reshape(n, per, 1).view(np.uint8).reshape(n, per, 8)
    if x.ndim == 1:
        body = cell.reshape(n, 9)
    else:
        body = np.empty((n, 1 + 9 * per), np.uint8)
        body[:, 0] = 0x90 | per
        body[:, 1:] = cell.reshape(n, 9 * per)
    return b"\xdd" + n.to_bytes(4, "big") + body.tobytes()


def pack_motion(seq0: int, seq1: int, t, positions: dict) -> bytes:
    """The ``motion`` map's bytes: ``t`` (n,) s, ``positions`` {MOTION_VECTORS key: (n, 3) m},
    n = seq1 - seq0 + 1 (standard msgpack, what :func:`unpackb` reads)."""
    out = [bytes([0x80 | len(MOTION_KEYS)]), fixstr("v"), bytes([SCHEMA_VERSION])]
    for key, value in (("seq0", seq0), ("seq1", seq1)):
        out += [fixstr(key), b"\xcf", int(value).to_bytes(8, "big")]
    out += [fixstr("t"), _float_array(t)]
    for key in MOTION_VECTORS:
        out += [fixstr(key), _float_array(positions[key])]
    return b"".join(out)


def motion_rows(m: dict) -> np.ndarray:
    """A ``motion`` map as pose rows (n, pose.WIDTH): its t and positions, nan elsewhere (the
    flags too)."""
    rows = np.full((len(m["t"]), pose.WIDTH), np.nan)
    rows[:, pose.T] = m["t"]
    for key in MOTION_VECTORS:
        rows[:, POSE_VECTORS[key]] = m[key]
    return rows


def pose_row(m: dict) -> np.ndarray:
    """A pose map back into a float64 row of the pose.py layout (``pose.WIDTH``)."""
    row = np.empty(pose.WIDTH)
    row[pose.T] = m["t"]
    row[pose.ELBOW] = m["elbow_deg"]
    for key, sl in POSE_VECTORS.items():
        row[sl] = m[key]
    row[pose.FLAGS] = m["flags"]
    return row


def imu_map(seq0: int, t, t_mono_ns: int, acc: np.ndarray, gyro: np.ndarray, part_flags) -> dict:
    """A block's fused samples: ``acc`` (m/s^2, specific force) and ``gyro`` (rad/s) as
    [sample][sensor][axis] in each sensor's own frame, ``flags`` as [sample][sensor]."""
    return {"v": SCHEMA_VERSION, "seq": seq0, "n": len(acc), "t": t.tolist(), "t_mono_ns": t_mono_ns,
            "acc": acc.tolist(), "gyro": gyro.tolist(), "flags": np.asarray(part_flags).tolist()}
