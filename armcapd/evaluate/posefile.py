"""Read POSE.csv (the contract ``armcapd process`` writes): a header of column names, then one row per sample.

Columns read: :data:`armcapd.pose.ARM_COLUMNS` (the orientations and more may follow, and ``#`` lines are comments):
``t`` s on the dump's clock, unit vectors ``upper`` (shoulder -> elbow) and ``fore`` (elbow -> wrist)
and positions in m in the world frame (z up), ``nan`` where undefined, ``flags`` a bit mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armcapd import flags
from armcapd.errors import DataError
from armcapd.pose import ARM_COLUMNS

NO_POSE = flags.NO_TARE | flags.IN_TARE | flags.INVALID
VECTORS = ("upper", "fore", "sensor1", "shoulder", "elbow", "wrist")


@dataclass
class Pose:
    """The pose rows: ``t`` (n,) s, ``elbow_deg`` (n,), each of VECTORS (n, 3), ``flags`` (n,) int;
    ``has_pose`` (n,) bool: the flags allow a pose (nan values are still possible)."""

    path: str
    t: np.ndarray
    elbow_deg: np.ndarray
    vec: dict[str, np.ndarray]
    flags: np.ndarray

    @property
    def has_pose(self) -> np.ndarray:
        return (self.flags & NO_POSE) == 0

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.t)))


def read(path) -> Pose:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    lines = text.splitlines()
    head = next((i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")), None)
    if head is None:
        raise DataError(f"{path}: empty (expected a header line of column names)")
    names = [c.strip() for c in lines[head].split(",")]
    missing = [c for c in ARM_COLUMNS if c not in names]
    if missing:
        raise DataError(f"{path}: line {head + 1}: missing column(s) {', '.join(missing)}")
    col = {c: names.index(c) for c in ARM_COLUMNS}
    rows = []
    for i in range(head + 1, len(lines)):
        line = lines[i]
        if not line.strip() or line.startswith("#"):
            continue
        cells = line.split(",")
        if len(cells) != len(names):
            raise DataError(f"{path}: line {i + 1}: {len(cells)} cells, the header has {len(names)}")
        try:
            rows.append([float(cells[col[c]]) for c in ARM_COLUMNS])
        except ValueError:
            raise DataError(f"{path}: line {i + 1}: a cell is not a number") from None
    if len(rows) < 2:
        raise DataError(f"{path}: fewer than two pose rows")
    a = np.array(rows)
    j = {c: k for k, c in enumerate(ARM_COLUMNS)}
    t = a[:, j["t"]]
    if not np.all(np.diff(t) > 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 1
        raise DataError(f"{path}: data row {bad + 1}: t = {t[bad]} does not increase")
    vec = {v: a[:, j[f"{v}_x"]:j[f"{v}_x"] + 3] for v in VECTORS}
    return Pose(str(path), t, a[:, j["elbow_deg"]], vec, a[:, j["flags"]].astype(np.int64))

