"""The stream's message schema: topics, map keys, the schema version, packing and unpacking.

Every message has two frames, ``[topic, msgpack map]``; every map carries ``v`` (the schema
version). Topics: ``pose`` (one per sample), ``imu`` (one per driver block, while somebody
subscribes to it), ``status`` (once a second), ``meta`` (the last-value cache a new subscriber
gets at once), ``motion`` (once per motion, when the still after it is anchored).

The ``pose`` map (world frame of the tare: z up, x where the hand moves when the elbow flexes;
m, deg, s): ``seq``, ``t`` (s, the stream's clock), ``t_mono_ns`` (host CLOCK_MONOTONIC when the
sample's block arrived), ``elbow_deg``, ``upper``, ``fore`` (unit link vectors), ``sensor1``,
``shoulder``, ``elbow``, ``wrist`` (positions, m; 3 floats each), ``E1``, ``E2`` (sensor to world,
9 floats row-major), ``q1``, ``q2`` (each sensor's orientation, sensor to world, Hamilton
(w, x, y, z), unit; 4 floats) and ``flags`` (:mod:`armcapd.flags` bits). Undefined values are nan.
The live path packs pose maps a block at a time (:mod:`armcapd.stream.packing`), numpy arrays
go to and from maps in :mod:`armcapd.stream.arrays`; this module imports neither numba nor numpy,
so that a client starts quickly.

The ``motion`` map: one motion corrected with look-ahead to the still after it, as ``armcapd
process`` corrects it (:mod:`armcapd.estimate.motions`): ``seq0``, ``seq1`` (its first and last
sample, inclusive), ``t`` (the samples' times, s, as in ``pose``), ``sensor1``, ``shoulder``,
``elbow``, ``wrist`` (per sample ``[x, y, z]``, world frame, m; all numbers). Live poses whose
position such a message will still revise carry ``flags.PROVISIONAL``.
"""

from __future__ import annotations

import msgpack

from armcapd import flags, pose
from armcapd.pose import AXES, SENSORS

SCHEMA_VERSION = 1

POSE = b"pose"
IMU = b"imu"
STATUS = b"status"
META = b"meta"
MOTION = b"motion"
TOPICS = (POSE, IMU, STATUS, META, MOTION)
assert not any(a != b and b.startswith(a) for a in TOPICS for b in TOPICS), "a topic prefixes another"

#: pose-map key -> the pose row's column(s) (the armcapd.pose layout)
POSE_VECTORS = {
    "upper": pose.UPPER, "fore": pose.FORE, "sensor1": pose.SENSOR1, "shoulder": pose.SHOULDER,
    "elbow": pose.ELBOW_POS, "wrist": pose.WRIST, "E1": pose.E1, "E2": pose.E2, "q1": pose.Q1, "q2": pose.Q2,
}
POSE_KEYS = ("v", "seq", "t", "t_mono_ns", "elbow_deg", *POSE_VECTORS, "flags")

_packer = msgpack.Packer(use_bin_type=True)
packb = _packer.pack


def unpackb(data: bytes) -> dict:
    """A message body back into its map (raises ValueError on anything but a msgpack map)."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types on bad input
        raise ValueError(f"not a msgpack message: {e}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"expected a msgpack map, got {type(obj).__name__}")
    return obj


def fixstr(key: str) -> bytes:
    """A msgpack fixstr of ``key`` (under 32 bytes)."""
    b = key.encode()
    assert len(b) < 32
    return bytes([0xA0 | len(b)]) + b


MOTION_KEYS = ("v", "seq0", "seq1", "t", "sensor1", "shoulder", "elbow", "wrist")
MOTION_VECTORS = MOTION_KEYS[4:]


FRAME_CONVENTION = (
    "world: z up; x the horizontal direction the hand moves when the elbow flexes from the tare "
    "pose; y = z x x; origin the upper-arm sensor at the tare. E = [i j k]: columns are the sensor "
    "axes in the world (w_world = E @ w_sensor), sent row-major. Sensor 0 upper_arm, 1 forearm.")

_POS = [("sensor1", "upper_arm sensor"), ("shoulder", "shoulder"), ("elbow", "elbow"), ("wrist", "wrist")]


def pose_channels() -> list[dict]:
    """The pose channels in the XDF MoCap metadata vocabulary (label, marker, type, unit)."""
    ch = [{"label": "elbow_deg", "marker": "elbow", "type": "JointAngle", "unit": "degrees"}]
    for key, what in (("upper", "upper_arm"), ("fore", "forearm")):
        ch += [{"label": f"{key}_{a}", "marker": what, "type": f"Direction{a.upper()}",
                "unit": "normalized"} for a in AXES]
    for key, marker in _POS:
        ch += [{"label": f"{key}_{a}", "marker": marker, "type": f"Position{a.upper()}",
                "unit": "meters"} for a in AXES]
    for s, name in ((1, "upper_arm sensor"), (2, "forearm sensor")):
        ch += [{"label": f"E{s}_{r}{c}", "marker": name, "type": "OrientationMatrix",
                "unit": "normalized"} for r in range(3) for c in range(3)]
        ch += [{"label": f"q{s}_{c}", "marker": name, "type": f"Quat{c.upper()}",
                "unit": "normalized"} for c in "wxyz"]
    ch.append({"label": "flags", "marker": "", "type": "Flags", "unit": "bitmask"})
    return ch


def meta_map(config, calibration: dict, *, source_id: str, driver: str) -> dict:
    """The ``meta`` map: stream description (LSL/XDF style), channels, frames, config and
    calibration in force (``calibration`` as plain lists, with its ``source``)."""
    return {
        "v": SCHEMA_VERSION,
        "name": "armcapd", "type": "MoCap", "source_id": source_id,
        "nominal_srate": config.rate_hz, "channel_format": "float64",
        "topics": [t.decode() for t in TOPICS],
        "pose_keys": list(POSE_KEYS), "motion_keys": list(MOTION_KEYS),
        "channels": pose_channels(), "channel_count": len(pose_channels()),
        "csv_columns": list(pose.CSV_COLUMNS),
        "imu": {"sensors": list(SENSORS), "axes": list(AXES), "acc_unit": "m/s^2", "gyro_unit": "rad/s",
                "frame": "sensor (its low-range gyroscope's axes)"},
        "flags": {name: bit for bit, name in sorted(flags.NAMES.items())},
        "flag_notes": {"PROVISIONAL": "the position will still be revised: a later `motion` "
                                      "message carries this sample's corrected one"},
        "frame_convention": FRAME_CONVENTION,
        "setup": {"markers": [{"label": m} for _, m in _POS],
                  "links": {s: {"length_m": config.sensors[s].link_length_m,
                                "sensor_distance_m": config.sensors[s].sensor_distance_m}
                            for s in SENSORS}},
        "acquisition": {"driver": driver, "rate_hz": config.rate_hz},
        "config": config.raw,
        "calibration": calibration,
    }
