"""What every dump format shares: the header, the count width, the sample clock, the Dump.

Times: ``t`` (s) of sample ``seq`` is ``origin_t + (seq - origin_seq) / rate_hz`` when the header
has the stream's time base (a recording), else ``t0 + (seq - seq_first) / rate_hz``;
``t_mono_ns`` is the host CLOCK_MONOTONIC (ns) when its block arrived.
"""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass, field

import numpy as np

from armcapd import config as _config
from armcapd.errors import ArmcapError, DataError

FORMAT = "armcap"
VERSION = 1
#: counts of a converter of more than 16 bits are stored as little-endian uint32; the header says
#: so in ``count_dtype`` (absent: uint16, so 16-bit files are as they always were)
WIDE_BITS = 16
COUNT_DTYPES = ("<u2", "<u4")


def count_dtype(bits: int) -> str:
    """The stored type of ``bits``-bit counts: ``"<u2"`` up to 16 bits, else ``"<u4"``."""
    return "<u2" if bits <= WIDE_BITS else "<u4"


def width_fields(bits: int) -> dict:
    """The header's count-width field for ``bits``-bit counts: none up to 16 bits."""
    return {} if bits <= WIDE_BITS else {"count_dtype": count_dtype(bits)}


def stored_dtype(header, path) -> np.dtype:
    """The header's stored count type (``count_dtype``, default ``<u2``); DataError if unknown."""
    name = header.get("count_dtype", "<u2")
    if name not in COUNT_DTYPES:
        raise DataError(f"{path}: header count_dtype {name!r} is not one of {', '.join(COUNT_DTYPES)}")
    return np.dtype(name)


def memory_dtype(stored: np.dtype) -> type:
    """Counts in memory: uint16 or uint32 in native byte order, as fusion takes them."""
    return np.uint16 if stored.itemsize == 2 else np.uint32


def fit_counts(counts, dtype, path) -> np.ndarray:
    """``counts`` as C-contiguous ``dtype``; ArmcapError, never a wrap, for a count it cannot hold."""
    counts = np.asarray(counts)
    dtype = np.dtype(dtype)
    if counts.dtype.kind != "u" or counts.dtype.itemsize > dtype.itemsize:
        top = np.iinfo(dtype).max
        if counts.size and (counts.min() < 0 or counts.max() > top):
            raise ArmcapError(f"{path}: counts {int(counts.min())}..{int(counts.max())} do not fit "
                              f"{dtype.str} (0..{top}): the header's bits are too few")
    return np.ascontiguousarray(counts, dtype=dtype)


def make_header(config, driver: str, t0: float = 0.0, **extra) -> dict:
    """The header of a dump: format, rate, channels, bits (and ``count_dtype`` beyond 16 bits),
    volts, the whole config, the driver, the start time (wall clock, ISO 8601 UTC),
    start_mono_ns and t0 (s, time of the first sample)."""
    adc = config.raw["adc"]
    header = {
        "type": "header", "format": FORMAT, "version": VERSION,
        "rate_hz": float(adc["rate_hz"]), "channels": int(adc["channels"]),
        "bits": int(adc["bits"]), "volts": [float(v) for v in adc["volts"]],
        "config": config.raw, "driver": driver,
        "start_time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds"),
        "start_mono_ns": time.monotonic_ns(), "t0": float(t0),
        **width_fields(int(adc["bits"])),
    }
    header.update(extra)
    return header


#: header fields: (the types they may have, a check of the value, what the check asks)
_FIELDS = {
    "version": ((int,), lambda v: v >= 1, "a version number from 1"),
    "rate_hz": ((int, float), lambda v: 0 < v <= 1e7, "a rate in Hz above 0, at most 1e7"),
    "channels": ((int,), lambda v: 1 <= v <= 1024, "a channel count from 1 to 1024"),
    "bits": ((int,), lambda v: 1 <= v <= 32, "a bit count from 1 to 32"),
    "t0": ((int, float), lambda v: abs(v) < 1e15, "a finite time in s"),
    "origin_t": ((int, float), lambda v: abs(v) < 1e15, "a finite time in s"),
    "origin_seq": ((int,), lambda v: abs(v) < 2**62, "a sample number"),
    "seq_first": ((int,), lambda v: abs(v) < 2**62, "a sample number"),
}


def check_header(header, where: str, required=("version", "rate_hz", "channels", "bits")) -> None:
    """DataError naming ``where`` (the file and the place of its header) for a header field of
    the wrong type or out of range, a missing ``required`` one, ``origin_seq`` without
    ``origin_t``, or a ``config`` that is not a table."""
    missing = [k for k in required if k not in header]
    if "origin_seq" in header and "origin_t" not in header:
        missing.append("origin_t (with origin_seq)")
    if missing:
        raise DataError(f"{where}: header without {', '.join(missing)}")
    for key, (types, ok, what) in _FIELDS.items():
        if key not in header:
            continue
        v = header[key]
        if isinstance(v, bool) or not isinstance(v, types) or v != v or not ok(v):
            raise DataError(f"{where}: header {key} = {v!r}: expected {what}")
    if header.get("config") is not None and not isinstance(header["config"], dict):
        raise DataError(f"{where}: header config: expected a table, got {type(header['config']).__name__}")


def config_of(header, path, warn: list):
    """The header's config as a Config, or None (with a warning when it does not validate).
    Its driver's options are not checked: they are those of the driver the file was made with."""
    raw = header.get("config")
    if not raw:
        return None
    try:
        return _config.from_dict(raw, f"{path} (header config)", check_driver=False)
    except ArmcapError as e:
        warn.append(f"{path}: the header's config does not validate, Dump.config is None: {e}")
        return None


@dataclass
class Dump:
    """A dump read into memory.

    seq (n,) int64; counts (n, ch) uint16 (uint32 for counts of more than 16 bits); t (n,)
    float64 s; t_mono_ns (n,) int64, host CLOCK_MONOTONIC when the sample's block arrived (None
    for CSV, which does not carry it); markers [(seq, label)]; warnings [str];
    dropped_tail_bytes: bytes of a cut tail left unread.
    """

    path: str
    header: dict
    seq: np.ndarray
    counts: np.ndarray
    t: np.ndarray
    t_mono_ns: np.ndarray | None
    markers: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    dropped_tail_bytes: int = 0
    config: object = None

    @property
    def rate_hz(self) -> float:
        return float(self.header["rate_hz"])

    @property
    def n_channels(self) -> int:
        return int(self.counts.shape[1])

    def __len__(self):
        return len(self.seq)


def block_bounds(seq, size):
    """(start, stop) index pairs of runs of consecutive seq, each at most ``size`` long."""
    breaks = np.flatnonzero(np.diff(seq) != 1) + 1
    edges = np.concatenate([[0], breaks, [len(seq)]])
    for a, b in zip(edges[:-1], edges[1:]):
        for s in range(int(a), int(b), size):
            yield s, min(s + size, int(b))


def canonical_t(header, seq) -> np.ndarray:
    """t (s) of the samples ``seq`` on the dump's clock: ``origin_t + (seq - origin_seq) /
    rate_hz`` when the header has the stream's time base (a recording), else
    ``t0 + (seq - seq_first) / rate_hz``."""
    rate = float(header["rate_hz"])
    if "origin_seq" in header:
        return float(header["origin_t"]) + (seq - int(header["origin_seq"])) / rate
    seq_first = header.get("seq_first", int(seq[0]) if len(seq) else 0)
    return float(header.get("t0", 0.0)) + (seq - seq_first) / rate
