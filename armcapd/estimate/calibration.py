"""The calibration of a rig: CAL.json, a contract.

Keys: ``E12`` (3x3, nested lists row by row: maps sensor-2 vectors into sensor 1's frame at the
locked elbow angle, w1 = E12 w2), ``e1``, ``e2`` (the elbow axis, unit, each in its own sensor's
frame; a positive rotation about it flexes the elbow), ``L1``, ``L2`` (link directions shoulder to
elbow and elbow to wrist, unit, each in its own sensor's frame), ``quality`` (a figure for each
estimate), and optionally ``matching`` and ``corrections`` (tables for fusion: high-to-low part
matching; gyro biases, accelerometer bias and gain, gyro scale). Frames: each sensor's low-range
gyroscope's axes.

``E12``, and ``L1`` with ``L2``, may be null: what a free-motion calibration could not determine
(:mod:`armcapd.estimate.free_motion`); the keys are still required. What the estimator then
does: :class:`armcapd.estimate.estimator.Estimator` (and docs/method.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armcapd.errors import ArmcapError
from armcapd.fusion import QUANTITIES, SENSORS, Corrections, Matching

UNIT_TOL = 1e-3      # |v| of a unit vector within this of 1
ROTATION_TOL = 1e-3  # |E12^T E12 - I| and |det - 1| within this
GAIN_MIN_SV = 0.1    # a gain (SI to SI, near identity) with a singular value below this is refused


class CalFileError(ArmcapError):
    """A CAL.json that cannot be used; the message names the file and the key."""


@dataclass
class Calibration:
    """E12 (3, 3); e1, e2, L1, L2 (3,) unit vectors in their sensors' frames (E12, and L1 with
    L2, None where not determined); optional fusion tables ``matching`` and ``corrections``;
    ``quality``: figures of merit (JSON-able)."""

    E12: np.ndarray | None
    e1: np.ndarray
    e2: np.ndarray
    L1: np.ndarray | None
    L2: np.ndarray | None
    quality: dict = field(default_factory=dict)
    matching: dict | None = None
    corrections: dict | None = None

    def __post_init__(self):
        if (self.L1 is None) != (self.L2 is None):
            raise ValueError("L1 and L2 are both known or both None")
        if self.E12 is not None:
            self.E12 = np.asarray(self.E12, dtype=float).reshape(3, 3)
        for name in ("e1", "e2", "L1", "L2"):
            if getattr(self, name) is not None:
                setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(3))

    @property
    def links_known(self) -> bool:
        """L1, L2 determined (else the arm's link directions and joint positions are unknown)."""
        return self.L1 is not None

    def elbow_reference(self):
        """(a1, a2): unit vectors off the axis (a1 in sensor 1's frame, a2 in sensor 2's) that
        coincide when the elbow is at zero: L1 and L2 when they are known (the straight arm);
        else a2 the unit vector off e2 nearest the sensor's axis (x, or y when e2 is near x) and
        a1 = R a2, R the relative orientation at zero: E12 (the protocol's locked elbow) when it
        is known, else the smallest rotation taking e2 onto e1. The elbow angle is the signed
        angle from E1 a1 to E2 a2 about the axis (flexion positive)."""
        if self.links_known:
            return self.L1, self.L2
        e1, e2 = self.e1, self.e2
        a2 = np.array([1.0, 0, 0]) if abs(e2[0]) < 0.9 else np.array([0, 1.0, 0])
        a2 = a2 - (a2 @ e2) * e2
        a2 /= np.linalg.norm(a2)
        a1 = (self.E12 if self.E12 is not None else _smallest_rotation(e2, e1)) @ a2
        a1 = a1 - (a1 @ e1) * e1
        return a1 / np.linalg.norm(a1), a2

    def to_dict(self) -> dict:
        def v(x):
            return None if x is None else x.tolist()
        d = {"E12": v(self.E12), "e1": self.e1.tolist(), "e2": self.e2.tolist(),
             "L1": v(self.L1), "L2": v(self.L2), "quality": self.quality}
        if self.matching is not None:
            d["matching"] = self.matching
        if self.corrections is not None:
            d["corrections"] = self.corrections
        return d

    def save(self, path) -> None:
        """Write CAL.json (indented, keys in contract order)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")

    @classmethod
    def from_dict(cls, data, path="<calibration>") -> Calibration:
        """Validate a parsed CAL.json; raises CalFileError naming ``path`` and the key."""
        if not isinstance(data, dict):
            raise CalFileError(f"{path}: expected a JSON object at the top level")
        missing = [k for k in ("E12", "e1", "e2", "L1", "L2") if k not in data]
        if missing:
            raise CalFileError(f"{path}: missing key(s) {', '.join(missing)}")
        E12 = None if data["E12"] is None else _matrix(data["E12"], path)
        vecs = {k: _unit(data[k], path, k) for k in ("e1", "e2")}
        if (data["L1"] is None) != (data["L2"] is None):
            k = "L1" if data["L1"] is None else "L2"
            raise CalFileError(f"{path}: {k}: null while {'L2' if k == 'L1' else 'L1'} is "
                                   f"not (the links are both known or both null)")
        for k in ("L1", "L2"):
            vecs[k] = None if data[k] is None else _unit(data[k], path, k)
        tables = {}
        for k in ("quality", "matching", "corrections"):
            v = data.get(k, {} if k == "quality" else None)
            if v is not None and not isinstance(v, dict):
                raise CalFileError(f"{path}: {k}: expected an object, got {type(v).__name__}")
            tables[k] = v
        _check_gains(tables, path)
        return cls(E12=E12, **vecs, **tables)

    @classmethod
    def load(cls, path) -> Calibration:
        """Read and validate CAL.json."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as e:
            raise CalFileError(f"{path}: cannot read: {e.strerror}") from None
        except UnicodeDecodeError as e:
            raise CalFileError(f"{path}: not a CAL.json (not UTF-8 text at byte {e.start})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalFileError(f"{path}: not valid JSON: line {e.lineno}: {e.msg}") from None
        return cls.from_dict(data, path)


def _smallest_rotation(a, b):
    """The rotation (3, 3) of least angle taking the unit a onto the unit b."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-12:   # opposite: half a turn about any axis off a
        u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        return 2 * np.outer(u, u) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _numbers(value, path, key, n):
    if (not isinstance(value, list) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise CalFileError(f"{path}: {key}: expected {n} numbers, got {json.dumps(value)}")
    if not all(math.isfinite(v) for v in value):
        raise CalFileError(f"{path}: {key}: values must be finite, got {value}")
    return np.array(value, dtype=float)


def _unit(value, path, key):
    v = _numbers(value, path, key, 3)
    norm = float(np.linalg.norm(v))
    if abs(norm - 1.0) > UNIT_TOL:
        raise CalFileError(f"{path}: {key}: expected a unit vector, |{key}| = {norm:.6g}")
    return v / norm


def _matrix(value, path):
    if not isinstance(value, list) or len(value) != 3:
        raise CalFileError(f"{path}: E12: expected 3 rows of 3 numbers, got {json.dumps(value)}")
    M = np.array([_numbers(row, path, f"E12[{i}]", 3) for i, row in enumerate(value)])
    err = float(np.abs(M.T @ M - np.eye(3)).max())
    det = float(np.linalg.det(M))
    if err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise CalFileError(f"{path}: E12: not a rotation (max |E12^T E12 - I| = {err:.3g}, "
                               f"det = {det:.6g})")
    return M


def _check_gains(tables, path):
    """The fusion tables read as fusion will (finite numbers, shapes), each gain invertible."""
    for key, kind, gains in (("matching", Matching, lambda t: t.M),
                             ("corrections", Corrections, lambda t: t.gain)):
        if tables[key] is None:
            continue
        try:
            g = gains(kind.from_dict(tables[key], str(path)))
        except ArmcapError as e:
            raise CalFileError(str(e)) from None
        for si, s in enumerate(SENSORS):
            for ki, k in enumerate(QUANTITIES):
                sv = float(np.linalg.svd(g[si, ki], compute_uv=False).min())
                if sv < GAIN_MIN_SV:
                    name = "M" if key == "matching" else f"{k}_gain"
                    raise CalFileError(f"{path}: {key}.{s}: {name} is zero or singular "
                                           f"(smallest singular value {sv:.3g})")


def load(path) -> Calibration:
    """Read and validate CAL.json (``Calibration.load``)."""
    return Calibration.load(path)
