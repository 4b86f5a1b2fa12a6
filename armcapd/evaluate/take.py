"""A motion-capture take as the readers hand it over: marker trajectories, what the file holds, names.

A take is a set of marker trajectories in the lab frame (z up), in metres, one row per frame at
``rate_hz``; frames where a marker is not seen are ``nan``. Frame ``k`` of the take (counted from
its first frame, numbered ``first_frame`` by the capture software) is at ``k / rate_hz`` after the
take's start.

Names: each marker is under a name unique within the take: its label, or ``LABEL#2``, ``LABEL#3``
... for the second and later of a label the file repeats (the first keeps ``LABEL#1``), and
``uname*N`` (the N-th point, from 1) for a point without a label. :meth:`Take.marker` finds a
marker by that name, by its label, or by its label without the ``Subject:`` prefix, and refuses a
name more than one marker answers to, listing them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from armcapd.errors import DataError

#: the marker names ``armcapd simulate`` writes and ``armcapd evaluate`` looks for by default.
DEFAULT_MARKERS = {"shoulder": "SHO", "elbow": "ELB", "wrist": "WRI", "sensor1": "S1"}

UNIT_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}

#: the frame rates a reader takes (Hz): optical capture runs at tens to a few thousand Hz
RATE_MAX_HZ = 1e5
#: the most frames a take may span beyond those it holds (gaps), times the frames it holds
SPAN_MAX_RATIO = 100


def rate_problem(rate) -> str | None:
    """What is wrong with a take's frame rate (Hz), or None."""
    if not 0 < rate <= RATE_MAX_HZ:   # false for nan too
        return f"the frame rate must be positive and at most {RATE_MAX_HZ:g} Hz, got {rate:g}"
    return None


def span_problem(first: int, last: int, held: int) -> str | None:
    """What is wrong with frame numbers from ``first`` to ``last`` for ``held`` frames, or None."""
    span = last - first + 1
    if span > SPAN_MAX_RATIO * held + 10_000:
        return (f"the frame numbers span {first} to {last} ({span} frames) for {held} frames "
                f"held: a frame number jumps")
    return None


def bare(label: str) -> str:
    """The label without its ``Subject:`` prefix."""
    return label.rsplit(":", 1)[-1]


def unique_names(labels: list[str]) -> list[str]:
    """One name per label, unique: repeated labels get ``#1``, ``#2`` ..., empty ones ``uname*N``."""
    labels = [lab if lab else f"uname*{j + 1}" for j, lab in enumerate(labels)]
    count, seen, taken = Counter(labels), Counter(), set(labels)
    out = []
    for lab in labels:
        if count[lab] == 1:
            out.append(lab)
            continue
        seen[lab] += 1
        name, k = f"{lab}#{seen[lab]}", seen[lab]
        while name in taken:                   # a file that also holds a label like 'RKNE#2'
            k += 1
            name = f"{lab}#{k}"
        taken.add(name)
        out.append(name)
    return out


@dataclass
class Take:
    """Marker trajectories and what the file holds.

    ``markers[name]``: (n, 3) m in the lab frame, nan where not seen; ``labels[name]`` the label as
    the file gives it, ``descriptions[name]`` its description ('' when none); ``format``:
    ``nexus-csv`` or ``c3d``; ``first_frame``: the first frame's number as the capture software
    numbers frames; ``sections``: what the file holds, in file order; ``outputs``: the model
    outputs stored as points, left out of ``markers``; ``notes``: what the reader assumed or left
    out (for a warning)."""

    path: str
    rate_hz: float
    markers: dict[str, np.ndarray]
    format: str = "nexus-csv"
    first_frame: int = 1
    sections: list[str] = field(default_factory=list)
    labels: dict[str, str] = field(default_factory=dict)
    descriptions: dict[str, str] = field(default_factory=dict)
    outputs: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.markers.values()))) if self.markers else 0

    def visible(self, name: str) -> float:
        """The fraction of frames in which marker ``name`` (its unique name) has a position."""
        p = self.markers[name]
        return float(np.isfinite(p).all(axis=1).mean()) if len(p) else 0.0

    def resolve(self, name: str) -> str:
        """The unique name of the marker ``name`` means (see the module doc), or a DataError."""
        if name in self.markers and self.labels.get(name, name) == name:
            return name
        hits = [k for k in self.markers if self.labels.get(k, k) == name]
        if not hits and ":" not in name:
            hits = [k for k in self.markers if bare(self.labels.get(k, k)) == name]
        if not hits and name in self.markers:   # a unique name such as 'RKNE#2'
            return name
        if len(hits) == 1:
            return hits[0]
        if hits:
            listed = ", ".join(f"{k} ({self.descriptions[k]})" if self.descriptions.get(k) else k for k in hits)
            raise DataError(f"{self.path}: marker {name!r} is ambiguous, {len(hits)} markers answer to it: "
                            f"{listed}; give one of these names")
        if name in self.outputs or any(bare(o) == name for o in self.outputs):
            raise DataError(f"{self.path}: {name!r} is a model output, not a marker")
        known = ", ".join(self.markers) or "none"
        raise DataError(f"{self.path}: no marker {name!r} (markers in the take: {known})")

    def marker(self, name: str) -> np.ndarray:
        """The trajectory (n, 3) m of the marker ``name`` means (see :meth:`resolve`)."""
        return self.markers[self.resolve(name)]
