"""Optical motion capture takes: read a Vicon Nexus CSV export (or a C3D file), write one, synthesize one.

A take is a set of marker trajectories in the lab frame (z up), in metres, one row per frame at
``rate_hz``; occluded frames are ``nan``. Frame ``k`` of the take (counted from its first frame)
is at ``k / rate_hz`` after the take's start.

The Nexus CSV 'Trajectories' section: the section name, the rate, the ``Subject:Marker`` names
(each over its X, Y, Z columns), ``Frame,Sub Frame,X,Y,Z,...``, the units, then one line per frame
(empty cells: occluded), ended by a blank line or the end of the file.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armcapd.errors import ArmcapError, DataError

UNIT_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}

#: the marker names ``armcapd simulate`` writes and ``armcapd evaluate`` looks for by default.
DEFAULT_MARKERS = {"shoulder": "SHO", "elbow": "ELB", "wrist": "WRI", "sensor1": "S1"}


@dataclass
class Take:
    """Marker trajectories: ``markers[name]`` is (n, 3) m in the lab frame, nan where occluded."""

    path: str
    rate_hz: float
    markers: dict[str, np.ndarray]

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.markers.values()))) if self.markers else 0

    def marker(self, name: str) -> np.ndarray:
        """The trajectory of ``name``, given with or without its ``Subject:`` prefix."""
        if name in self.markers:
            return self.markers[name]
        hits = [k for k in self.markers if k.rsplit(":", 1)[-1] == name.rsplit(":", 1)[-1]]
        if len(hits) == 1:
            return self.markers[hits[0]]
        known = ", ".join(self.markers) or "none"
        if hits:
            raise DataError(f"{self.path}: marker {name!r} is ambiguous ({', '.join(hits)}): "
                            "give it with its Subject: prefix")
        raise DataError(f"{self.path}: no marker {name!r} (markers in the take: {known})")


def read(path) -> Take:
    """Read a take: ``.c3d`` through ezc3d, anything else as a Nexus CSV export."""
    path = Path(path)
    if path.suffix.lower() == ".c3d":
        return read_c3d(path)
    return read_csv(path)


def read_csv(path) -> Take:
    """Read the 'Trajectories' section of a Vicon Nexus CSV export."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            lines = list(csv.reader(f))
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise DataError(f"{path}: not a text CSV file ({e})") from None
    start = next((i for i, row in enumerate(lines) if row and row[0].strip() == "Trajectories"), None)
    if start is None:
        raise DataError(f"{path}: no 'Trajectories' section (not a Vicon Nexus CSV export?)")
    if len(lines) < start + 5:
        raise DataError(f"{path}: line {start + 1}: the 'Trajectories' section has fewer than five header lines")
    rate_row, name_row, axis_row, unit_row = lines[start + 1: start + 5]
    try:
        rate = float(rate_row[0])
    except (IndexError, ValueError):
        raise DataError(f"{path}: line {start + 2}: expected the frame rate (Hz), got {','.join(rate_row)!r}") from None
    if not rate > 0:
        raise DataError(f"{path}: line {start + 2}: the frame rate must be positive, got {rate}")
    if [c.strip() for c in axis_row[:2]] != ["Frame", "Sub Frame"]:
        raise DataError(f"{path}: line {start + 4}: expected 'Frame,Sub Frame,X,Y,Z,...', got {','.join(axis_row[:5])!r}")
    columns = {}
    for col, name in enumerate(name_row):
        name = name.strip()
        if not name or col < 2:
            continue
        axes = [c.strip().upper() for c in axis_row[col:col + 3]]
        if axes != ["X", "Y", "Z"]:
            raise DataError(f"{path}: line {start + 4}: marker {name!r} (column {col + 1}) is not over X, Y, Z columns")
        unit = unit_row[col].strip() if col < len(unit_row) else ""
        if unit not in UNIT_M:
            raise DataError(f"{path}: line {start + 5}: unknown unit {unit!r} of marker {name!r} "
                            f"(known: {', '.join(UNIT_M)})")
        columns[name] = (col, UNIT_M[unit])
    if not columns:
        raise DataError(f"{path}: line {start + 3}: no marker names")

    frames, rows = [], []
    for i in range(start + 5, len(lines)):
        row = lines[i]
        if not row or not any(c.strip() for c in row):
            break
        try:
            frames.append(int(row[0]))
        except ValueError:
            raise DataError(f"{path}: line {i + 1}: expected a frame number, got {row[0]!r}") from None
        rows.append((i, row))
    if not frames:
        raise DataError(f"{path}: line {start + 6}: the 'Trajectories' section has no frames")
    frames = np.array(frames)
    if np.any(np.diff(frames) <= 0):
        bad = int(np.argmax(np.diff(frames) <= 0)) + 1
        raise DataError(f"{path}: line {rows[bad][0] + 1}: frame {frames[bad]} does not follow frame {frames[bad - 1]}")
    index = frames - frames[0]
    markers = {name: np.full((index[-1] + 1, 3), np.nan) for name in columns}
    for k, (i, row) in zip(index, rows):
        for name, (col, scale) in columns.items():
            cells = row[col:col + 3]
            if len(cells) < 3 or not all(c.strip() for c in cells):
                continue   # occluded
            try:
                markers[name][k] = [float(c) * scale for c in cells]
            except ValueError:
                raise DataError(f"{path}: line {i + 1}: marker {name!r}: not a number in {','.join(cells)!r}") from None
    return Take(str(path), rate, markers)


def read_c3d(path) -> Take:
    """Read the point data of a C3D file (needs the optional ezc3d: ``pip install armcapd[c3d]``)."""
    path = Path(path)
    try:
        import ezc3d
    except ImportError:
        raise ArmcapError(f"{path}: reading C3D needs ezc3d, which is not installed "
                          "(pip install 'armcapd[c3d]')") from None
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises plain RuntimeError/ValueError on a bad file
        raise DataError(f"{path}: not a readable C3D file ({e})") from None
    point = c["parameters"]["POINT"]
    rate = float(point["RATE"]["value"][0])
    units = list(point.get("UNITS", {}).get("value", [])) or ["mm"]
    if units[0] not in UNIT_M:
        raise DataError(f"{path}: POINT:UNITS {units[0]!r} is not one of {', '.join(UNIT_M)}")
    xyz = np.array(c["data"]["points"][:3], dtype=float) * UNIT_M[units[0]]    # (3, markers, frames)
    residual = np.asarray(c["data"]["meta_points"]["residuals"][0], dtype=float)
    markers = {}
    for j, name in enumerate(point["LABELS"]["value"]):
        p = xyz[:, j, :].T.copy()
        p[np.isnan(p).any(axis=1) | (residual[j] < 0)] = np.nan
        markers[name.strip()] = p
    return Take(str(path), rate, markers)


def write_csv(path, markers: dict[str, np.ndarray], rate_hz: float, subject="Arm", first_frame=1) -> None:
    """Write trajectories (name -> (n, 3) m, nan: occluded) as a Nexus CSV 'Trajectories' section, in mm."""
    names = list(markers)
    n = len(markers[names[0]])
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["Trajectories"])
        w.writerow([f"{rate_hz:g}"])
        w.writerow(["", ""] + [c for name in names for c in (f"{subject}:{name}" if subject else name, "", "")])
        w.writerow(["Frame", "Sub Frame"] + ["X", "Y", "Z"] * len(names))
        w.writerow(["", ""] + ["mm"] * 3 * len(names))
        for k in range(n):
            row = [first_frame + k, 0]
            for name in names:
                p = markers[name][k]
                row += [""] * 3 if np.isnan(p).any() else [f"{v * 1e3:.3f}" for v in p]
            w.writerow(row)
        w.writerow([])


def rot_z(yaw_deg: float) -> np.ndarray:
    """The rotation about the vertical (z) by ``yaw_deg`` (counter-clockwise seen from above)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthesize(truth: dict, truth_rate_hz: float, *, rate_hz=120.0, seed=0, yaw_deg=30.0,
               shift_m=(1.2, -0.4, 1.0), offset_s=0.0237, noise_m=0.0005, occlusions=3,
               names=None) -> dict[str, np.ndarray]:
    """A Vicon take of the ground truth's markers, as a lab would record it.

    truth: ``shoulder``, ``elbow``, ``wrist``, ``sensor1`` (n, 3) m in armcapd's world frame,
    sampled at ``truth_rate_hz`` from t = 0. The lab frame is ``p_lab = Rz(yaw_deg) p + shift_m``;
    frame k is the truth at ``offset_s + k / rate_hz`` (held before 0), up to the truth's end;
    Gaussian noise of ``noise_m`` per coordinate; ``occlusions``: that many gaps of 20-400 ms on
    random markers, or a list of ``(marker, start_s, duration_s)`` (start in take time).
    Returns (marker name (``names``: key -> name, default DEFAULT_MARKERS) -> (frames, 3) m,
    a JSON-able dict of the take's truth: these parameters and the occlusions made).
    """
    names = names or DEFAULT_MARKERS
    rng = np.random.default_rng(seed)
    n_truth = len(truth["shoulder"])
    t_truth = np.arange(n_truth) / truth_rate_hz
    t = offset_s + np.arange(int(np.floor((t_truth[-1] - offset_s) * rate_hz)) + 1) / rate_hz
    R = rot_z(yaw_deg)
    out = {}
    for key, name in names.items():
        p = np.stack([np.interp(t, t_truth, truth[key][:, i]) for i in range(3)], axis=1)
        out[name] = p @ R.T + np.asarray(shift_m) + rng.normal(0.0, noise_m, p.shape)
    if isinstance(occlusions, int):
        gaps = [(rng.choice(list(out)), rng.uniform(0.1, 0.9) * t[-1], rng.uniform(0.02, 0.4))
                for _ in range(occlusions)]
    else:
        gaps = occlusions
    for name, start, duration in gaps:
        k0 = int(round(start * rate_hz))
        out[name][k0:k0 + max(1, int(round(duration * rate_hz)))] = np.nan
    info = {"rate_hz": float(rate_hz), "yaw_deg": float(yaw_deg), "shift_m": [float(v) for v in shift_m],
            "offset_s": float(offset_s), "noise_m": float(noise_m), "markers": dict(names),
            "occlusions": [[str(n), float(a), float(d)] for n, a, d in gaps],
            "frames": "p_lab = Rz(yaw_deg) p_world + shift_m; frame k at offset_s + k / rate_hz on "
                      "the dump's clock; occlusions: marker, start (s, take time), duration (s)"}
    return out, info


def write_simulated(session, outdir, args=None) -> dict:
    """``armcapd simulate``'s extra output: ``vicon.csv``, a take of the session's truth from a lab
    frame (see :func:`synthesize`, defaults), and ``vicon.json``, that take's truth."""
    seed = session.info["seed"]
    markers, info = synthesize(session.truth, session.rate_hz, seed=seed)
    paths = {"vicon": Path(outdir) / "vicon.csv", "vicon_truth": Path(outdir) / "vicon.json"}
    write_csv(paths["vicon"], markers, info["rate_hz"])
    paths["vicon_truth"].write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")
    return paths
