"""Vicon's ASCII export (Nexus CSV): read its Trajectories section, streaming; write one.

The file is a run of sections, each: its name alone on a line (any case: ``Trajectories``,
``TRAJECTORIES``, ``Devices``, ``Model Outputs``, ...), the rate (``100`` or ``100,Hz``), the
names (``Subject:Marker``, each over its X, Y, Z columns), the column header, the units (Nexus
2.x: ``mm`` under each column; the older layout has none, and its values are mm), then one line per
frame, ended by a blank line, a line of commas, or the next section's name. Cells are separated
by commas, or by semicolons (exports under European locale settings; then a decimal comma is read
too). Nexus 2.x headers are
``Frame,Sub Frame,X,Y,Z,...``, the older layout's ``Field #,X,Y,Z,...``; an empty cell is a marker
not seen in that frame. The older layout also puts Plug-in Gait's model outputs (names ending in
Angle(s), Force(s), Moment(s), Power(s)) among the trajectories; they are left out.

Only the Trajectories section is kept in memory, as float arrays; other sections are read past
line by line.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from armcapd.errors import DataError

from .take import UNIT_M, Take, bare, rate_problem, span_problem, unique_names

FORMAT = "nexus-csv"
OUTPUT_NAME = re.compile(r"(Angles?|Forces?|Moments?|Powers?)$")
_FIRST_OF_NUMBER = set("0123456789+-.")


def _number(cell: str):
    try:
        return float(cell)
    except ValueError:
        return None


class _Lines:
    """The file's lines, numbered from 1, as lists of cells (decoded as UTF-8, else Windows-1252).

    The separator is the comma, or the semicolon (with a decimal comma allowed) when the first line
    holding either has more semicolons, as exports made under European locale settings are."""

    def __init__(self, f, path):
        self.f, self.path, self.no, self.latin, self.delimiter = f, path, 0, False, None

    def raw(self):
        """The next line as text (None at the end)."""
        b = self.f.readline()
        if not b:
            return None
        self.no += 1
        if self.no == 1 and b.startswith(b"\xef\xbb\xbf"):
            b = b[3:]
        try:
            return b.decode("utf-8").rstrip("\r\n")
        except UnicodeDecodeError:
            self.latin = True
            return b.decode("cp1252", errors="replace").rstrip("\r\n")

    def cells(self, text: str) -> list[str]:
        if "\0" in text:
            raise DataError(f"{self.path}: line {self.no}: a NUL byte (not a text CSV file?)")
        if self.delimiter is None and ("," in text or ";" in text):
            self.delimiter = ";" if text.count(";") > text.count(",") else ","
        try:
            return next(csv.reader([text], delimiter=self.delimiter or ","), [])
        except csv.Error as e:
            raise DataError(f"{self.path}: line {self.no}: not CSV ({e})") from None

    def number(self, cell: str) -> float:
        """A cell's value (ValueError if not a number)."""
        return float(cell.replace(",", ".") if self.delimiter == ";" else cell)

    def row(self):
        text = self.raw()
        return None if text is None else self.cells(text)


def _blank(row) -> bool:
    return not any(c.strip() for c in row)


def _title(row) -> str | None:
    """The section name a line could be: one text cell, the others empty."""
    if not row or not _blank(row[1:]):
        return None
    name = row[0].strip()
    return name if name and _number(name) is None else None


def read(path) -> Take:
    """Read the Trajectories section of a Vicon ASCII export (see the module doc)."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    with f:
        lines = _Lines(f, path)
        sections, take, title = [], None, None
        while (text := lines.raw()) is not None:
            if text[:1] in _FIRST_OF_NUMBER:         # a frame of some section, or a rate line
                if title is not None:
                    row = lines.cells(text)
                    if _is_number(lines, row[0]):
                        sections.append(title)
                        if title.casefold() == "trajectories" and take is None:
                            take, ended = _trajectories(lines, path, row)
                            title = _title(ended) if ended else None
                            continue
                title = None
                continue
            title = _title(lines.cells(text))
    if take is None:
        held = f"it holds: {', '.join(sections)}" if sections else "no sections found: not a Vicon Nexus CSV export?"
        raise DataError(f"{path}: no Trajectories section ({held})")
    take.sections = sections
    if lines.latin:
        take.notes.append("not UTF-8: read as Windows-1252")
    return take


def _trajectories(lines: _Lines, path, rate_row):
    """Read the section from its rate line; returns (the take, the line that ended it or None)."""
    at = lines.no
    rate = lines.number(rate_row[0])
    if rate_problem(rate):
        raise DataError(f"{path}: line {at}: {rate_problem(rate)} ({rate_row[0].strip()!r})")
    name_row, axis_row = lines.row(), lines.row()
    if name_row is None or axis_row is None:
        raise DataError(f"{path}: line {at}: the Trajectories section ends inside its header")
    head = [c.strip().casefold() for c in axis_row[:2]]
    if head[:1] == ["field #"]:
        first = 1
    elif head == ["frame", "sub frame"]:
        first = 2
    else:
        raise DataError(f"{path}: line {at + 2}: expected 'Frame,Sub Frame,X,Y,Z,...' or 'Field #,X,Y,Z,...', "
                        f"got {','.join(axis_row[:5])!r}")
    columns, outputs = [], []
    old = first == 1
    for col in range(first, len(name_row)):
        name = name_row[col].strip()
        if not name:
            continue
        if [c.strip().upper() for c in axis_row[col:col + 3]] != ["X", "Y", "Z"]:
            raise DataError(f"{path}: line {at + 2}: marker {name!r} (column {col + 1}) is not over X, Y, Z columns")
        if old and OUTPUT_NAME.search(bare(name)):
            outputs.append(name)
        else:
            columns.append((name, col))
    if not columns:
        what = f" (only model outputs: {', '.join(outputs)})" if outputs else ""
        raise DataError(f"{path}: line {at + 1}: the Trajectories section names no markers{what}")
    notes = []
    if outputs:
        notes.append(f"left out {len(outputs)} model outputs stored as trajectories ({', '.join(outputs[:3])}, ...)")
    row = lines.row()
    if row is not None and row and not row[0].strip() and not _blank(row):
        scale = [_unit(path, lines.no, row, name, col) for name, col in columns]
        row = lines.row()
    else:
        scale = [UNIT_M["mm"]] * len(columns)
        notes.append("no units row: values taken as mm")
    frames, data, ended = _frames(lines, path, row, columns)
    if not frames:
        raise DataError(f"{path}: line {lines.no}: the Trajectories section has no frames")
    frames = np.asarray(frames)
    if span_problem(int(frames[0]), int(frames[-1]), len(frames)):
        raise DataError(f"{path}: line {lines.no}: "
                        f"{span_problem(int(frames[0]), int(frames[-1]), len(frames))}")
    n = frames[-1] - frames[0] + 1
    names = unique_names([name for name, _ in columns])
    markers = {}
    for j, (name, s) in enumerate(zip(names, scale)):
        p = np.full((n, 3), np.nan)
        p[frames - frames[0]] = data[:, 3 * j:3 * j + 3] * s
        p[np.isnan(p).any(axis=1)] = np.nan
        markers[name] = p
    take = Take(str(path), float(rate), markers, FORMAT, int(frames[0]),
                labels={k: name for k, (name, _) in zip(names, columns)}, outputs=outputs, notes=notes)
    return take, ended


def _is_number(lines: _Lines, cell: str) -> bool:
    try:
        lines.number(cell)
        return True
    except ValueError:
        return False


def _unit(path, line, row, name, col) -> float:
    unit = (row[col].strip() if col < len(row) else "") or "mm"
    if unit.lower() not in UNIT_M:
        raise DataError(f"{path}: line {line}: unknown unit {unit!r} of marker {name!r} (known: {', '.join(UNIT_M)})")
    return UNIT_M[unit.lower()]


def _frames(lines: _Lines, path, row, columns):
    """The frame lines from ``row`` on: (frame numbers, (frames, 3 markers) float array, the line
    that ended the section or None); ``columns``: (name, first column) per marker."""
    cols = [c for _, col in columns for c in (col, col + 1, col + 2)]
    frames, data, n = [], np.empty((1024, len(cols))), 0
    while row is not None and not _blank(row):
        try:
            frame = int(row[0])
        except ValueError:
            if _title(row):
                break
            raise DataError(f"{path}: line {lines.no}: expected a frame number, got {row[0]!r}") from None
        if frames and frame <= frames[-1]:
            raise DataError(f"{path}: line {lines.no}: frame {frame} does not follow frame {frames[-1]}")
        width = len(row)
        try:
            values = [lines.number(row[c]) if c < width and row[c].strip() else np.nan for c in cols]
        except ValueError:
            bad = next(k for k, c in enumerate(cols) if c < width and row[c].strip() and not _is_number(lines, row[c]))
            raise DataError(f"{path}: line {lines.no}: marker {columns[bad // 3][0]!r} (column {cols[bad] + 1}): "
                            f"not a number: {row[cols[bad]]!r}") from None
        if n == len(data):
            data = np.resize(data, (2 * n, len(cols)))
        data[n] = values
        n += 1
        frames.append(frame)
        row = lines.row()
    return frames, data[:n], row


def write(path, markers: dict[str, np.ndarray], rate_hz: float, subject="Arm", first_frame=1) -> None:
    """Write trajectories (name -> (n, 3) m, nan: not seen) as a Nexus 2.x Trajectories section, in mm."""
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
