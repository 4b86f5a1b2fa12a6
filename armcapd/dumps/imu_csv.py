"""A CSV of IMU samples in physical units (``[input] format = "imu-csv"``) read into SI blocks.

The file: lines starting with ``#`` are comments (anywhere), blank lines are skipped; the first
other line is the header naming the columns; every later line is one sample, consecutive at
``input.rate_hz``. Only the columns the config maps (each sensor's ``acc`` and ``gyro``, the
``time`` column) are read and checked; the others, whatever their cells hold, are ignored.

Out comes what fusion makes of counts (:class:`ImuCsv`): acc (n, 2, 3) specific force, m/s^2,
and gyro (n, 2, 3), rad/s, each sensor's frame the axes of its columns (sensor 0 the upper arm);
part flags (n, 2) uint16 (:mod:`armcapd.flags`; none set: the file tells nothing of
saturation); t (n,) s; seq (n,) sample numbers from 0. An empty mapped cell is a missing value,
nan: the estimator flags the row INVALID and skips it like a missing sample.

Time: without a time column t = row / rate_hz and no sample is missing. With one, every cell is
a finite number, increasing; the column's own rate (:func:`column_rate`) must agree with
``rate_hz`` within :data:`RATE_TOLERANCE`; ``seq = round((t - t0) * column rate)``, so a step of
k periods is a gap of k - 1 samples (``dseq = k``), as from a driver, and a step under half a
period is an error. t is the column's own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armcapd.config import ACC_UNITS, AXES, GYRO_UNITS, SENSORS
from armcapd.errors import ArmcapError, DataError
from armcapd.fusion import Fused

#: the time column's rate may differ from ``input.rate_hz`` by this fraction at most
RATE_TOLERANCE = 0.01
#: one sample as a replay block carries it (:meth:`ImuCsv.samples`)
SAMPLE = np.dtype([("acc", np.float64, (2, 3)), ("gyro", np.float64, (2, 3)),
                   ("flags", np.uint16, (2,))])


@dataclass
class ImuCsv:
    """The samples of an imu-csv file (see the module's doc for units and frames)."""

    path: str
    t: np.ndarray       # (n,) s
    seq: np.ndarray     # (n,) int64, 0 at the first row
    acc: np.ndarray     # (n, 2, 3) m/s^2
    gyro: np.ndarray    # (n, 2, 3) rad/s
    flags: np.ndarray   # (n, 2) uint16
    rate_hz: float
    warnings: list = field(default_factory=list)

    def __len__(self):
        return len(self.t)

    @property
    def dseq(self) -> np.ndarray:
        """(n,) samples since the row before (1 at the first row; k after a gap of k - 1)."""
        return np.concatenate([[1], np.diff(self.seq)]).astype(np.int64)

    def samples(self) -> np.ndarray:
        """(n,) :data:`SAMPLE` records, the form a replay hands the daemon as a block."""
        out = np.empty(len(self), SAMPLE)
        out["acc"], out["gyro"], out["flags"] = self.acc, self.gyro, self.flags
        return out


class SiFusion:
    """The fusion stage for blocks of :data:`SAMPLE` records: they are SI already, so
    :meth:`convert` only unpacks them. ``count_dtype`` is None (no counts), so the daemon's
    fused counts kernel never applies to them."""

    count_dtype = None
    n_channels = 0

    def convert(self, samples) -> Fused:
        return Fused(np.ascontiguousarray(samples["acc"]), np.ascontiguousarray(samples["gyro"]),
                     np.ascontiguousarray(samples["flags"]))

    step = convert   # the pipeline's stage: nothing to reconstruct in SI samples


def column_rate(t) -> float:
    """A time column's rate (Hz): from its mean step when no step exceeds 1.5 times the median
    step (jittered stamps), else from the median step (a file with gaps)."""
    dt = np.diff(t)
    med = float(np.median(dt))
    if np.all(dt < 1.5 * med):
        return float((len(t) - 1) / (t[-1] - t[0]))
    return 1.0 / med


def _columns(config):
    """[(config key, column name, sensor, kind, axis)] of every mapped number column."""
    inp = config.section("input")
    return [(f"input.{s}.{kind} ({AXES[j]})", col, i, kind, j)
            for i, s in enumerate(SENSORS) for kind in ("acc", "gyro")
            for j, col in enumerate(inp[s][kind])]


def _lines(path):
    """The data lines as (physical line number, text), after the header; and the header's
    line number and cells. A last line cut short (no newline, fewer cells) is dropped."""
    try:
        text = Path(path).read_bytes().decode("utf-8-sig")
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not a text CSV (byte {e.start} is not UTF-8)") from None
    lines = text.split("\n")
    header = None
    rows = []
    for no, line in enumerate(lines, 1):
        line = line.rstrip("\r")
        if not line.strip() or line.startswith("#"):
            continue
        if header is None:
            header = (no, [c.strip().strip('"') for c in line.split(",")])
        else:
            rows.append((no, line))
    if header is None:
        raise DataError(f"{path}: no header line naming the columns")
    return header, rows, not text.endswith("\n")


def read(path, config) -> ImuCsv:
    """Read ``path`` as the imu-csv file of ``config`` (an :class:`armcapd.config.Config` with
    ``input.format = "imu-csv"``); raises DataError naming the line or the config key."""
    if not config.physical:
        raise ArmcapError(f"{config.path}: not an imu-csv config (input.format is "
                          f"{config.input_format!r})")
    inp = config.section("input")
    (hline, names), rows, unterminated = _lines(path)
    index = {}
    for k, name in enumerate(names):
        index.setdefault(name, []).append(k)
    mapped = _columns(config)
    wanted = [(key, col) for key, col, *_ in mapped]
    if inp["time"]:
        wanted.append(("input.time", inp["time"]))
    for key, col in wanted:
        if col not in index:
            raise DataError(f"{path}: line {hline}: {key}: column {col!r} is not in the header "
                            f"(columns: {', '.join(names)[:200]})")
        if len(index[col]) > 1:
            raise DataError(f"{path}: line {hline}: {key}: column {col!r} appears "
                            f"{len(index[col])} times in the header")
    warnings = []
    cols = sorted({index[col][0] for _, col in wanted})
    need = cols[-1] + 1
    cells = {k: [] for k in cols}
    line_no = []
    for r, (no, line) in enumerate(rows):
        parts = line.split(",")
        if len(parts) < need:
            if r == len(rows) - 1 and unterminated:
                warnings.append(f"{path}: line {no}: cut short (no newline at the end, "
                                f"{len(parts)} of {len(names)} cells): dropped")
                break
            raise DataError(f"{path}: line {no}: {len(parts)} cells, the header has {len(names)}")
        for k in cols:
            cells[k].append(parts[k].strip())
        line_no.append(no)
    if not line_no:
        raise DataError(f"{path}: no samples after the header (line {hline})")
    line_no = np.array(line_no)
    n = len(line_no)
    acc, gyro = np.empty((n, 2, 3)), np.empty((n, 2, 3))
    for key, col, s, kind, j in mapped:
        x = _numbers(path, cells[index[col][0]], line_no, key, col, empty_ok=True)
        unit = inp[SENSORS[s]][f"{kind}_unit"]
        (acc if kind == "acc" else gyro)[:, s, j] = x * (ACC_UNITS if kind == "acc" else GYRO_UNITS)[unit]
    rate = float(inp["rate_hz"])
    if inp["time"]:
        t = _numbers(path, cells[index[inp["time"]][0]], line_no, "input.time", inp["time"],
                     empty_ok=False)
        seq = _time_to_seq(path, t, line_no, rate, inp["time"])
    else:
        t = np.arange(n) / rate
        seq = np.arange(n, dtype=np.int64)
    return ImuCsv(str(path), t, seq, acc, gyro, np.zeros((n, 2), np.uint16), rate, warnings)


def _numbers(path, cells, line_no, key, col, empty_ok):
    """One column's cells as float64 (n,); an empty cell is nan when ``empty_ok``, else an
    error, as are text and (for the time) a value that is not finite, naming the line."""
    try:
        x = np.array([c or "nan" for c in cells] if empty_ok else cells, dtype=np.float64)
    except ValueError:   # the first bad cell, named (or a form only Python's float reads)
        x = np.array([_cell(path, c, line_no[r], key, col, empty_ok) for r, c in enumerate(cells)])
    if not empty_ok and not np.all(np.isfinite(x)):
        r = int(np.flatnonzero(~np.isfinite(x))[0])
        raise DataError(f"{path}: line {line_no[r]}: {key}: column {col!r} holds {cells[r]!r}, "
                        f"not a finite time")
    return x


def _cell(path, cell, no, key, col, empty_ok) -> float:
    if not cell:
        if empty_ok:
            return np.nan
        raise DataError(f"{path}: line {no}: {key}: the cell of column {col!r} is empty (the "
                        f"time of every sample is needed)")
    try:
        return float(cell)
    except ValueError:
        raise DataError(f"{path}: line {no}: {key}: column {col!r} holds {cell[:40]!r}, not a "
                        f"number") from None


def _time_to_seq(path, t, line_no, rate, col):
    """Sample numbers (n,) int64 of the time column t (s), checked (see the module's doc)."""
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        r = int(back[0]) + 1
        raise DataError(f"{path}: line {line_no[r]}: input.time: column {col!r} goes backwards, "
                        f"{t[r]!r} s after {t[r - 1]!r} s (line {line_no[r - 1]})")
    if len(t) < 2:
        return np.zeros(len(t), np.int64)
    if t[-1] == t[0]:
        raise DataError(f"{path}: line {line_no[1]}: input.time: column {col!r} does not advance")
    r_col = column_rate(t)
    if abs(r_col / rate - 1.0) > RATE_TOLERANCE:
        raise DataError(f"{path}: input.time: column {col!r} steps at {r_col:.6g} Hz, "
                        f"input.rate_hz is {rate:g} Hz (they must agree within "
                        f"{RATE_TOLERANCE:.0%})")
    seq = np.round((t - t[0]) * r_col).astype(np.int64)
    short = np.flatnonzero(np.diff(seq) < 1)
    if len(short):
        r = int(short[0]) + 1
        raise DataError(f"{path}: line {line_no[r]}: input.time: {t[r]!r} s is less than half a "
                        f"sample period (1/{r_col:.6g} s) after {t[r - 1]!r} s (line "
                        f"{line_no[r - 1]})")
    return seq
