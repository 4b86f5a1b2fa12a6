"""C3D files (c3d.org): the 3D points that are markers, read through the optional ezc3d.

What is read: POINT:USED points, labelled by POINT:LABELS, then LABELS2, LABELS3, ... (255 a
parameter; entries past USED are spare and ignored, missing ones give ``uname*N``), described by
DESCRIPTIONS, DESCRIPTIONS2, ...; the scale (POINT:SCALE, applied by ezc3d) and POINT:UNITS (mm
when absent); the rate POINT:RATE (the header's when absent); the header's first frame (1-based).
A point is not seen in a frame where its residual is negative or it sits at exactly (0, 0, 0), as
capture software writes gaps. Points whose labels POINT:ANGLES, FORCES, MOMENTS, POWERS, SCALARS or
REACTIONS (and their LABELS2-style continuations) list are model outputs and left out. A file
holding fewer frames than its header gives is refused (ezc3d would cut it short silently).
"""

from __future__ import annotations

import contextlib
import os
import struct
import sys
from pathlib import Path

import numpy as np

from armcapd.errors import ArmcapError, DataError

from .take import UNIT_M, Take, bare, rate_problem, unique_names

FORMAT = "c3d"
OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")


def _strings(group: dict, name: str) -> list[str]:
    """A string parameter and its continuations (NAME, NAME2, NAME3, ...), stripped."""
    out, k = [], 1
    while (p := group.get(name if k == 1 else f"{name}{k}")) is not None:
        out += [str(s).replace("\0", "").strip() for s in np.atleast_1d(p["value"])]
        k += 1
    return out


def _first(group: dict, name: str):
    p = group.get(name)
    v = np.atleast_1d(p["value"]) if p is not None else []
    return v[0] if len(v) else None


def _sections(c) -> list[str]:
    fp = _first(c["parameters"].get("FORCE_PLATFORM", {}), "USED")
    held = [("POINT", c["data"]["points"].shape[1]), ("ANALOG", c["data"]["analogs"].shape[1]),
            ("FORCE_PLATFORM", int(fp or 0))]
    return [name for name, n in held if n > 0]


@contextlib.contextmanager
def _stdout_to_stderr():
    """While ezc3d reads: anything its C++ side prints goes to stderr, never into our stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _header_frames(path: Path) -> int | None:
    """The frame count the header gives (words 4 and 5; byte order from the parameter section's
    processor type, 86 = big-endian); None when unreadable or at the 16-bit limit."""
    with open(path, "rb") as f:
        head = f.read(512)
        if len(head) < 12 or not head[0]:
            return None
        f.seek((head[0] - 1) * 512 + 3)
        proc = f.read(1)
    first, last = struct.unpack_from(">HH" if proc == b"\x56" else "<HH", head, 6)
    return None if last >= 0xFFFF or last < first else last - first + 1


def read(path) -> Take:
    """Read the markers of a C3D file (needs the optional ezc3d: ``pip install 'armcapd[c3d]'``)."""
    path = Path(path)
    try:
        import ezc3d
    except ImportError:
        raise ArmcapError(f"{path}: reading C3D needs ezc3d, which is not installed "
                          "(pip install 'armcapd[c3d]')") from None
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        with _stdout_to_stderr():
            c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises plain RuntimeError/ValueError/IndexError on a bad file
        raise DataError(f"{path}: not a readable C3D file ({e})") from None
    point = c["parameters"].get("POINT", {})
    points = np.asarray(c["data"]["points"], dtype=float)            # (4, points, frames)
    expected = _header_frames(path)
    if expected is not None and points.shape[2] < expected:
        raise DataError(f"{path}: truncated: {points.shape[2]} of the {expected} frames its header gives")
    sections = _sections(c)
    n = points.shape[1]
    if n == 0:
        held = f"it holds {', '.join(sections)}" if sections else "it holds no data"
        raise DataError(f"{path}: no 3D points (POINT:USED is 0; {held})")
    if points.shape[2] == 0:
        raise DataError(f"{path}: no frames")
    rate = _first(point, "RATE")
    rate = float(c["header"]["points"]["frame_rate"] if rate is None else rate)
    if rate_problem(rate):
        raise DataError(f"{path}: POINT:RATE: {rate_problem(rate)}")
    notes = []
    unit = _first(point, "UNITS")
    if unit is None or not str(unit).strip():
        notes.append("no POINT:UNITS: values taken as mm")
        unit = "mm"
    unit = str(unit).strip()
    if unit.lower() not in UNIT_M:
        raise DataError(f"{path}: POINT:UNITS {unit!r} is not one of {', '.join(UNIT_M)}")

    labels = (_strings(point, "LABELS") + [""] * n)[:n]
    descriptions = (_strings(point, "DESCRIPTIONS") + [""] * n)[:n]
    listed = {s for g in OUTPUT_GROUPS for s in _strings(point, g) if s}
    is_output = [bool(lab) and (lab in listed or bare(lab) in listed) for lab in labels]
    names = unique_names(labels)
    xyz = points[:3] * UNIT_M[unit.lower()]
    residual = np.asarray(c["data"]["meta_points"]["residuals"], dtype=float)[0]   # (points, frames)
    markers, kept_labels, kept_desc, outputs = {}, {}, {}, []
    for j, name in enumerate(names):
        if is_output[j]:
            outputs.append(name)
            continue
        p = xyz[:, j, :].T.copy()
        p[np.isnan(p).any(axis=1) | (residual[j] < 0) | (p == 0).all(axis=1)] = np.nan
        markers[name], kept_labels[name], kept_desc[name] = p, labels[j], descriptions[j]
    if not markers:
        raise DataError(f"{path}: no markers: its {n} points are all model outputs ({', '.join(outputs[:3])}, ...)")
    first = int(c["header"]["points"]["first_frame"]) + 1        # ezc3d counts from 0, the header from 1
    return Take(str(path), rate, markers, FORMAT, first, sections, kept_labels, kept_desc, outputs, notes)
