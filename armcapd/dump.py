"""Dumps of raw ADC counts: the native ``.armcap`` format and the CSV dump (both contracts).

Native (see docs/dump-format.md): a msgpack stream, append-only; a header record, then
self-contained block and marker records, each with a CRC-32 over its fields. A cut tail is
dropped with a warning; a checksum-bad block is skipped with a warning naming its byte offset.

CSV: ``t,ch0,...,chN-1``, one row per sample, ``t`` in seconds, counts as integers; ``#`` lines
are comments (armcapd writes its header as one: ``# armcapd-header: {json}``).

Times: ``t`` (s) of a native sample is ``t0 + (seq - seq_first) / rate_hz``; ``t_mono_ns`` is
the host CLOCK_MONOTONIC (ns) when its block arrived.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
from numba import njit

from armcapd import config as _config
from armcapd.errors import ArmcapError, DataError

FORMAT = "armcap"
VERSION = 1
NATIVE_EXT = ".armcap"
CSV_EXT = ".csv"
CSV_HEADER_TAG = "# armcapd-header: "
FLUSH_S = 0.1   # the writer flushes at least this often
FSYNC_S = 1.0   # ... and fsyncs at least this often
CSV_BLOCK = 1000  # samples per native block when converting from CSV


# --- header ----------------------------------------------------------------------------

def make_header(config, driver: str, t0: float = 0.0, **extra) -> dict:
    """The header of a dump: format, rate, channels, bits, volts, the whole config, the driver,
    the start time (wall clock, ISO 8601 UTC), start_mono_ns and t0 (s, time of the first sample)."""
    adc = config.raw["adc"]
    header = {
        "type": "header", "format": FORMAT, "version": VERSION,
        "rate_hz": float(adc["rate_hz"]), "channels": int(adc["channels"]),
        "bits": int(adc["bits"]), "volts": [float(v) for v in adc["volts"]],
        "config": config.raw, "driver": driver,
        "start_time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds"),
        "start_mono_ns": time.monotonic_ns(), "t0": float(t0),
    }
    header.update(extra)
    return header


def _config_of(header, path, warn: list):
    """The header's config as a Config, or None (with a warning when it does not validate)."""
    raw = header.get("config")
    if not raw:
        return None
    try:
        return _config.from_dict(raw, f"{path} (header config)")
    except ArmcapError as e:
        warn.append(f"{path}: the header's config does not validate, Dump.config is None: {e}")
        return None


# --- the dump in memory ----------------------------------------------------------------

@dataclass
class Dump:
    """A dump read into memory.

    seq (n,) int64; counts (n, ch) uint16; t (n,) float64 s; t_mono_ns (n,) int64, host
    CLOCK_MONOTONIC when the sample's block arrived (None for CSV, which does not carry it);
    markers [(seq, label)]; warnings [str]; dropped_tail_bytes: bytes of a cut tail left unread.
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


def _kind(path) -> str:
    ext = Path(path).suffix.lower()
    if ext == NATIVE_EXT:
        return "native"
    if ext == CSV_EXT:
        return "csv"
    raise DataError(f"{path}: unknown dump format {ext!r} (expected {NATIVE_EXT} or {CSV_EXT})")


def read(path, config=None) -> Dump:
    """Read a native or CSV dump (by extension). ``config`` gives a foreign CSV its rate."""
    return _read_native(path) if _kind(path) == "native" else _read_csv(path, config)


def read_with_config(path, config_path=None):
    """The dump and the config it is to be read with: ``config_path`` (a TOML file) if given,
    else the config in the dump's header. Returns (Dump, Config)."""
    cfg = _config.load(config_path) if config_path else None
    d = read(path, config=cfg)
    cfg = cfg or d.config
    if cfg is None:
        raise ArmcapError(f"{path}: no config in the dump: give one with -c CFG")
    return d, cfg


def write(path, header, seq, counts, t=None) -> None:
    """Write a whole dump, native or CSV by extension. ``seq``: (n,) int64, or the first seq
    (consecutive); ``t``: (n,) s, default the header's clock (:func:`canonical_t`). The header
    gets ``seq_first`` and ``t0`` of the first sample; a native file stores t per block only
    where it is off that clock."""
    counts = np.ascontiguousarray(counts, dtype=np.uint16)
    if np.isscalar(seq):
        seq = int(seq) + np.arange(len(counts), dtype=np.int64)
    seq = np.asarray(seq, dtype=np.int64)
    if seq.shape != (len(counts),) or (t is not None and np.shape(t) != seq.shape):
        raise ValueError("seq, counts and t differ in length")
    t = canonical_t(header, seq) if t is None else np.asarray(t, dtype=np.float64)
    header = dict(header)
    if len(seq):
        header["seq_first"], header["t0"] = int(seq[0]), float(t[0])
    if _kind(path) == "csv":
        _write_csv(path, header, counts, t)
        return
    own_t = None if np.array_equal(canonical_t(header, seq), t) else t
    with NativeWriter(path, header) as w:
        for a, b in block_bounds(seq, CSV_BLOCK):
            w.write_block(int(seq[a]), 0, counts[a:b], None if own_t is None else own_t[a:b])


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


# --- native ----------------------------------------------------------------------------

_I64x4 = struct.Struct("<qqqq")


def _block_crc(seq0, t_mono_ns, n, ch, counts: bytes, t: bytes | None) -> int:
    crc = zlib.crc32(_I64x4.pack(seq0, t_mono_ns, n, ch))
    crc = zlib.crc32(counts, crc)
    if t is not None:
        crc = zlib.crc32(t, crc)
    return crc


def _marker_crc(seq, label: str) -> int:
    return zlib.crc32(label.encode("utf-8"), zlib.crc32(struct.pack("<q", seq)))


def _pack_block(seq0, t_mono_ns, counts, t=None) -> bytes:
    counts = np.ascontiguousarray(counts, dtype="<u2")
    n, ch = counts.shape
    cb = counts.tobytes()
    rec = {"type": "block", "seq0": int(seq0), "t_mono_ns": int(t_mono_ns), "n": n, "ch": ch,
           "counts": cb}
    tb = None
    if t is not None:
        tb = np.ascontiguousarray(t, dtype="<f8").tobytes()
        rec["t"] = tb
    rec["crc"] = _block_crc(rec["seq0"], rec["t_mono_ns"], n, ch, cb, tb)
    return msgpack.packb(rec, use_bin_type=True)


#: how every block record begins (a fixmap, then the key "type" and the value "block"):
#: the reader resynchronises on it after a damaged record.
_BLOCK_SIG_TAIL = msgpack.packb("type") + msgpack.packb("block")


class NativeWriter:
    """Append records to a ``.armcap`` file; flushes every FLUSH_S and fsyncs every FSYNC_S
    (checked on each write and on :meth:`poll`). The header goes out at once."""

    def __init__(self, path, header):
        self.path = str(path)
        try:
            self._f = open(self.path, "xb")
        except FileExistsError:
            raise ArmcapError(f"{self.path}: exists (armcapd never overwrites a recording)") from None
        except OSError as e:
            raise ArmcapError(f"{self.path}: cannot create: {e.strerror}") from None
        self.bytes_written = 0
        self.samples = 0
        self._append(msgpack.packb(dict(header, type="header"), use_bin_type=True))
        self._last_flush = self._last_sync = time.monotonic()
        self._dirty = False
        self.poll(force=True)

    def _append(self, data: bytes):
        self._f.write(data)
        self.bytes_written += len(data)
        self._dirty = True

    def write_block(self, seq0: int, t_mono_ns: int, counts, t=None):
        """One block: consecutive samples from ``seq0``; counts (n, ch) uint16."""
        self._append(_pack_block(seq0, t_mono_ns, counts, t))
        self.samples += len(counts)
        self.poll()

    def write_marker(self, seq: int, label: str):
        label = str(label)
        self._append(msgpack.packb({"type": "marker", "seq": int(seq), "label": label,
                                    "crc": _marker_crc(int(seq), label)}, use_bin_type=True))
        self.poll()

    def poll(self, force=False):
        """Flush if FLUSH_S has passed since the last flush, fsync if FSYNC_S has."""
        if self._f.closed:
            return
        now = time.monotonic()
        if self._dirty and (force or now - self._last_flush >= FLUSH_S):
            self._f.flush()
            self._last_flush = now
            if force or now - self._last_sync >= FSYNC_S:
                os.fsync(self._f.fileno())
                self._last_sync = now
                self._dirty = False

    def close(self):
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _read_native(path) -> Dump:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    unp = _OffsetUnpacker(data, 0)
    try:
        header = unp.unpack()
    except Exception:
        raise DataError(f"{path}: byte 0: not an armcapd native dump (no msgpack header)") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("type") != "header":
        raise DataError(f"{path}: byte 0: not an armcapd native dump (no {FORMAT} header)")
    missing = [k for k in ("version", "rate_hz", "channels", "bits") if not isinstance(header.get(k), (int, float))]
    if missing:
        raise DataError(f"{path}: byte 0: header without {', '.join(missing)}")
    if header["version"] > VERSION:
        raise DataError(f"{path}: format version {header['version']} is newer than this "
                        f"armcapd reads ({VERSION})")
    nch = int(header["channels"])
    warn: list[str] = []
    seq0s, ns, monos, counts_b, t_parts, markers = [], [], [], [], [], []
    size, pos, dropped = len(data), unp.tell(), 0
    while pos < size:
        start = pos
        try:
            rec = unp.unpack()
            end = unp.tell()
        except msgpack.OutOfData:
            if _next_block(data, start) is None:
                dropped = size - start
                warn.append(f"{path}: byte {start}: truncated tail, {dropped} bytes dropped "
                            f"(the file was cut mid-record)")
                break
            rec = None
        except Exception:
            rec = None
        problem = _check_record(rec, nch)
        if problem:
            # a well-formed record is skipped exactly; damaged bytes up to the next block
            resume = end if rec is not None else (_next_block(data, start) or size)
            what = (f" (block seq0={rec['seq0']}: its {rec['n']} samples become a gap)"
                    if isinstance(rec, dict) and isinstance(rec.get("seq0"), int)
                    and isinstance(rec.get("n"), int) else "")
            warn.append(f"{path}: byte {start}: {problem}; {resume - start} bytes skipped{what}")
            pos = resume
            unp = _OffsetUnpacker(data, pos)
            continue
        pos = end
        if rec["type"] == "block":
            seq0s.append(rec["seq0"])
            ns.append(rec["n"])
            monos.append(rec["t_mono_ns"])
            counts_b.append(rec["counts"])
            t_parts.append(rec.get("t"))
        else:
            markers.append((rec["seq"], rec["label"]))
    ns_a = np.array(ns, dtype=np.int64)
    total = int(ns_a.sum())
    starts = np.cumsum(ns_a) - ns_a
    seq = np.arange(total, dtype=np.int64) + np.repeat(np.array(seq0s, np.int64) - starts, ns_a)
    mono = np.repeat(np.array(monos, dtype=np.int64), ns_a)
    counts = np.frombuffer(b"".join(counts_b), dtype="<u2").reshape(-1, nch).astype(np.uint16)
    t = canonical_t(header, seq)
    if any(tp is not None for tp in t_parts):
        own = [None if tp is None else np.frombuffer(tp, "<f8") for tp in t_parts]
        t = np.concatenate([o if o is not None else t[s:s + k] for o, s, k in zip(own, starts, ns_a)])
    if total and np.any(np.diff(seq) <= 0):
        i = int(np.flatnonzero(np.diff(seq) <= 0)[0]) + 1
        raise DataError(f"{path}: sample {i}: seq {seq[i]} does not increase (after {seq[i - 1]})")
    cfg = _config_of(header, path, warn)
    return Dump(str(path), header, seq, counts, t, mono, markers, warn, dropped, cfg)


def _next_block(data, start) -> int | None:
    """Offset of the next block record's signature after ``start``, or None."""
    i = data.find(_BLOCK_SIG_TAIL, start + 2)
    return i - 1 if i >= 0 else None


class _OffsetUnpacker:
    """A msgpack Unpacker over ``data[base:]`` whose ``tell`` is an offset into ``data``."""

    def __init__(self, data, base):
        self._u = msgpack.Unpacker(raw=False, strict_map_key=False, max_buffer_size=0)
        self._u.feed(memoryview(data)[base:])
        self._base = base
        self.unpack = self._u.unpack

    def tell(self):
        return self._base + self._u.tell()


def _check_record(rec, nch) -> str | None:
    """Why ``rec`` is not a usable record, or None."""
    if not isinstance(rec, dict):
        return "not a record (damaged bytes)"
    kind = rec.get("type")
    if kind == "block":
        try:
            cb, tb, n, ch = rec["counts"], rec.get("t"), rec["n"], rec["ch"]
            crc = _block_crc(rec["seq0"], rec["t_mono_ns"], n, ch, cb, tb)
        except KeyError as e:
            return f"block without field {e}"
        except (TypeError, struct.error):
            return "block with a field of the wrong type"
        if crc != rec.get("crc"):
            return "block checksum mismatch"
        if ch != nch or len(cb) != 2 * n * ch or (tb is not None and len(tb) != 8 * n):
            return f"block of {n}x{ch} samples does not match its data or the header's {nch} channels"
        return None
    if kind == "marker":
        seq, label = rec.get("seq"), rec.get("label")
        if not (isinstance(seq, int) and isinstance(label, str)) or rec.get("crc") != _marker_crc(seq, label):
            return "marker checksum mismatch"
        return None
    return f"unknown record type {kind!r}"


# --- CSV -------------------------------------------------------------------------------

@functools.cache
def _count_cells():
    """Every uint16 count's CSV cell ``digits,`` as (65536, 6) bytes and its length."""
    digits = np.array([str(v).encode() + b"," for v in range(65536)], dtype="S6")
    return digits.view(np.uint8).reshape(65536, 6), np.char.str_len(digits).astype(np.int64)


def _write_csv(path, header, counts, t):
    """Rows gathered from byte tables and masked to their lengths (vectorised)."""
    n, ch = counts.shape
    table, lens = _count_cells()
    try:
        f = open(path, "wb")
    except OSError as e:
        raise ArmcapError(f"{path}: cannot create: {e.strerror}") from None
    with f:
        f.write((CSV_HEADER_TAG + json.dumps(header, separators=(",", ":")) + "\n").encode())
        f.write(("t," + ",".join(f"ch{i}" for i in range(ch)) + "\n").encode())
        for a in range(0, n, 100_000):
            b = min(n, a + 100_000)
            ts = np.array([repr(float(x)).encode() + b"," for x in t[a:b]], dtype="S32")  # shortest exact
            tcell = ts.view(np.uint8).reshape(b - a, 32)
            tmask = np.arange(32) < np.char.str_len(ts)[:, None]
            c = counts[a:b]
            cells = table[c]                       # (m, ch, 6)
            cmask = np.arange(6) < lens[c][..., None]
            rows = np.concatenate([tcell, cells.reshape(b - a, -1)], axis=1)
            mask = np.concatenate([tmask, cmask.reshape(b - a, -1)], axis=1)
            out = rows[mask]
            out[np.cumsum(mask.sum(axis=1)) - 1] = ord("\n")   # each row's last comma
            f.write(out.tobytes())


def _read_csv(path, config=None) -> Dump:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    warn: list[str] = []
    header: dict = {}
    # leading comments and the header line
    pos, line_no, cols = 0, 0, None
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line = data[pos:end].rstrip(b"\r")
        line_no += 1
        pos = end + 1
        if line.startswith(b"#"):
            text = line.decode("utf-8", "replace")
            if text.startswith(CSV_HEADER_TAG):
                try:
                    header = json.loads(text[len(CSV_HEADER_TAG):])
                except json.JSONDecodeError as e:
                    raise DataError(f"{path}: line {line_no}: armcapd header comment is not valid "
                                    f"JSON: {e}") from None
            continue
        cols = line.decode("utf-8", "replace").split(",")
        break
    if cols is None:
        raise DataError(f"{path}: no header line 't,ch0,ch1,...' found")
    nch = len(cols) - 1
    want = ["t"] + [f"ch{i}" for i in range(nch)]
    if [c.strip() for c in cols] != want or nch < 1:
        raise DataError(f"{path}: line {line_no}: header must be 't,ch0,ch1,...,chN-1', "
                        f"got {','.join(cols)[:80]!r}")
    first_data_line = line_no + 1
    body = data[pos:]
    if body and not body.endswith(b"\n"):
        cut = body.rfind(b"\n") + 1
        n_lines = body.count(b"\n", 0, cut)
        warn.append(f"{path}: line {first_data_line + n_lines}: truncated tail (no newline at the "
                    f"end), {len(body) - cut} bytes dropped")
        dropped = len(body) - cut
        body = body[:cut]
    else:
        dropped = 0
    # physical line numbers of the data rows (comments in the body are dropped)
    line_of = None
    if b"#" in body:
        lines = body.split(b"\n")[:-1]
        keep = [i for i, ln in enumerate(lines) if not ln.startswith(b"#")]
        line_of = np.array(keep, dtype=np.int64) + first_data_line
        body = b"".join(lines[i] + b"\n" for i in keep)
    lineno = (lambda r: int(line_of[r])) if line_of is not None else (lambda r: first_data_line + r)
    bits = int(header.get("bits") or (config.raw["adc"]["bits"] if config is not None else 16))
    t, counts = _parse_rows(path, body, nch, bits, lineno)
    # rate: the armcapd header, else the config, else the t column
    if "rate_hz" in header:
        rate = float(header["rate_hz"])
    elif config is not None:
        rate = float(config.rate_hz)
    elif len(t) > 1:
        rate = _rate_of(t)
    else:
        raise DataError(f"{path}: cannot tell the sampling rate (one row, no armcapd header, no config)")
    if header.get("channels", nch) != nch:
        raise DataError(f"{path}: header comment says {header['channels']} channels, the table has {nch}")
    t0 = float(t[0]) if len(t) else float(header.get("t0", 0.0))
    seq = int(header.get("seq_first", 0)) + np.round((t - t0) * rate).astype(np.int64)
    if len(seq) > 1 and np.any(np.diff(seq) <= 0):
        r = int(np.flatnonzero(np.diff(seq) <= 0)[0]) + 1
        raise DataError(f"{path}: line {lineno(r)}: t={float(t[r])!r} is less than one sample period "
                        f"(1/{rate:g} s) after the row before")
    if not header:
        header = {"type": "header", "format": FORMAT, "version": VERSION, "rate_hz": rate,
                  "channels": nch, "bits": bits,
                  "volts": list(config.raw["adc"]["volts"]) if config is not None else None,
                  "config": config.raw if config is not None else None, "driver": "csv"}
    header = dict(header, rate_hz=rate, t0=t0, seq_first=int(seq[0]) if len(seq) else 0)
    cfg = _config_of(header, path, warn)
    return Dump(str(path), header, seq, counts, t, None, [], warn, dropped, cfg)


@njit(cache=True, nogil=True)
def _parse_body(buf, n_rows, nch, top, t_out, c_out, slow):
    """Parse ``n_rows`` lines ``t,c0,...`` of ``buf`` (uint8) into t_out (s) and c_out (counts).

    t is exact where its decimal mantissa has at most 15 digits and its power of ten is within
    +-22 (one correctly rounded operation); other rows get ``slow[r] = True`` and are parsed by
    the caller. Returns the index of the first malformed row, or -1.
    """
    pos = 0
    size = len(buf)
    prev = -np.inf
    for r in range(n_rows):
        # t: [+-]digits[.digits][(e|E)[+-]digits]
        neg = False
        if pos < size and (buf[pos] == 45 or buf[pos] == 43):
            neg = buf[pos] == 45
            pos += 1
        mant = 0
        ndig = 0
        nseen = 0
        exp10 = 0
        while pos < size and 48 <= buf[pos] <= 57:
            if ndig < 18:
                mant = mant * 10 + (buf[pos] - 48)
                if mant > 0:
                    ndig += 1
            else:
                exp10 += 1
                ndig += 1
            nseen += 1
            pos += 1
        if pos < size and buf[pos] == 46:
            pos += 1
            while pos < size and 48 <= buf[pos] <= 57:
                if ndig < 18:
                    mant = mant * 10 + (buf[pos] - 48)
                    exp10 -= 1
                    if mant > 0:
                        ndig += 1
                else:
                    ndig += 1
                nseen += 1
                pos += 1
        if nseen == 0:
            return r
        if pos < size and (buf[pos] == 101 or buf[pos] == 69):
            pos += 1
            eneg = False
            if pos < size and (buf[pos] == 45 or buf[pos] == 43):
                eneg = buf[pos] == 45
                pos += 1
            e = 0
            ne = 0
            while pos < size and 48 <= buf[pos] <= 57:
                if e < 10000:
                    e = e * 10 + (buf[pos] - 48)
                ne += 1
                pos += 1
            if ne == 0:
                return r
            exp10 += -e if eneg else e
        if pos >= size or buf[pos] != 44:
            return r
        pos += 1
        if ndig <= 15 and -22 <= exp10 <= 22:
            v = float(mant)
            v = v / 10.0 ** (-exp10) if exp10 < 0 else v * 10.0 ** exp10
            v = -v if neg else v
            if not v > prev:
                return r
            t_out[r] = v
            prev = v
        else:
            slow[r] = True
            t_out[r] = np.nan
            prev = -np.inf
        # counts: digits only
        for c in range(nch):
            v = 0
            nd = 0
            while pos < size and 48 <= buf[pos] <= 57:
                if v <= top:
                    v = v * 10 + (buf[pos] - 48)
                nd += 1
                pos += 1
            if nd == 0 or v > top:
                return r
            c_out[r, c] = v
            if c < nch - 1:
                if pos >= size or buf[pos] != 44:
                    return r
                pos += 1
        if pos < size and buf[pos] == 13:
            pos += 1
        if pos >= size or buf[pos] != 10:
            return r
        pos += 1
    return -1


def _rate_of(t) -> float:
    """Sampling rate (Hz) from a t column: the mean step when no step exceeds 1.5 times the
    median step (jittered stamps), else the median step (a file with gaps)."""
    dt = np.diff(t)
    med = float(np.median(dt))
    if np.all(dt < 1.5 * med):
        return float((len(t) - 1) / (t[-1] - t[0]))
    return 1.0 / med


def _parse_rows(path, body: bytes, nch: int, bits: int, lineno):
    """Parse the data rows (numba); on failure name the first bad row, with its line."""
    buf = np.frombuffer(body, dtype=np.uint8)
    n = body.count(b"\n")
    t = np.empty(n, np.float64)
    counts = np.empty((n, nch), np.uint16)
    slow = np.zeros(n, np.bool_)
    bad = _parse_body(buf, n, nch, (1 << bits) - 1, t, counts, slow) if n else -1
    if bad < 0 and slow.any():
        idx = np.flatnonzero(slow)
        starts = np.concatenate([[0], np.flatnonzero(buf == 10)[:-1] + 1])
        for r in idx:
            end = body.index(b",", starts[r])
            t[r] = float(body[starts[r]:end])
        ok = np.isfinite(t)
        ok[1:] &= t[1:] > t[:-1]
        bad = int(np.flatnonzero(~ok)[0]) if not ok.all() else -1
    if bad < 0:
        return t, counts
    lines = body.split(b"\n", bad + 1)
    line = lines[bad].rstrip(b"\r").decode("utf-8", "replace")
    prev_t = float(lines[bad - 1].split(b",", 1)[0]) if bad > 0 else None
    msg = _row_problem(line, nch, bits, prev_t) or f"cannot be parsed: {line[:80]!r}"
    raise DataError(f"{path}: line {lineno(bad)}: {msg}")


def _row_problem(line: str, nch: int, bits: int, prev_t) -> str | None:
    """What is wrong with one data row, in words (None: nothing found)."""
    cells = line.split(",")
    if len(cells) != nch + 1:
        return f"expected {nch + 1} fields (t and {nch} channels), got {len(cells)}"
    try:
        t = float(cells[0])
    except ValueError:
        return f"t is not a number: {cells[0]!r}"
    if not np.isfinite(t):
        return f"t is not finite: {cells[0]!r}"
    if prev_t is not None and not t > prev_t:
        return f"t={cells[0]} does not increase (previous row: t={prev_t!r})"
    top = (1 << bits) - 1
    for i, cell in enumerate(cells[1:]):
        if not (cell.isascii() and cell.isdigit()):
            return f"ch{i} is not an integer count: {cell!r}"
        if int(cell) > top:
            return f"ch{i} = {cell} is out of range 0..{top} ({bits}-bit counts)"
    return None
