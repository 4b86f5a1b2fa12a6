"""The native ``.armcap`` dump (a contract, docs/dump-format.md): a msgpack stream, append-only;
a header record, then self-contained block and marker records, each with a CRC-32 over its
fields. A cut tail is dropped with a warning; a checksum-bad block is skipped with a warning
naming its byte offset. Counts are stored as the header's ``count_dtype`` (``<u2`` unless the
converter has more than 16 bits).
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from pathlib import Path

import msgpack
import numpy as np

from armcapd.dumps.base import (FORMAT, VERSION, Dump, block_bounds, canonical_t, check_header,
                                config_of, fit_counts, memory_dtype, stored_dtype)
from armcapd.errors import ArmcapError, DataError

SUFFIX = ".armcap"
FLUSH_S = 0.1   # the writer flushes at least this often
FSYNC_S = 1.0   # ... and fsyncs at least this often
WRITE_BLOCK = 1000  # samples per block when a whole dump is written (converted) at once

_I64x4 = struct.Struct("<qqqq")


def _block_crc(seq0, t_mono_ns, n, ch, counts: bytes, t: bytes | None) -> int:
    crc = zlib.crc32(_I64x4.pack(seq0, t_mono_ns, n, ch))
    crc = zlib.crc32(counts, crc)
    if t is not None:
        crc = zlib.crc32(t, crc)
    return crc


def _marker_crc(seq, label: str) -> int:
    return zlib.crc32(label.encode("utf-8"), zlib.crc32(struct.pack("<q", seq)))


def _pack_block(seq0, t_mono_ns, counts: np.ndarray, t=None) -> bytes:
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
    (checked on each write and on :meth:`poll`). The header goes out at once; its
    ``count_dtype`` (default ``<u2``) is the type every block's counts are stored as."""

    def __init__(self, path, header):
        self.path = str(path)
        self.dtype = stored_dtype(header, self.path)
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
        """One block: consecutive samples from ``seq0``; counts (n, ch) unsigned integers."""
        self._append(_pack_block(seq0, t_mono_ns, fit_counts(counts, self.dtype, self.path), t))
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


def write(path, header, seq, counts, t, markers=()):
    """A whole dump: blocks of up to WRITE_BLOCK samples split at gaps; t stored per block only
    where it is off the header's clock; each marker [(seq, label)] after the block holding its
    seq (before the first block if it is earlier), in the order given."""
    own_t = None if np.array_equal(canonical_t(header, seq), t) else t
    pending = list(markers)
    with NativeWriter(path, header) as w:
        for a, b in block_bounds(seq, WRITE_BLOCK):
            while pending and pending[0][0] < seq[a]:
                w.write_marker(*pending.pop(0))
            w.write_block(int(seq[a]), 0, counts[a:b], None if own_t is None else own_t[a:b])
        for m in pending:
            w.write_marker(*m)


def read(path, config=None) -> Dump:
    """Read a ``.armcap`` file (``config`` is not needed: the header carries everything)."""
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
    check_header(header, f"{path}: byte 0")
    if header["version"] > VERSION:
        raise DataError(f"{path}: format version {header['version']} is newer than this "
                        f"armcapd reads ({VERSION})")
    nch = int(header["channels"])
    stored = stored_dtype(header, path)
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
        problem = _check_record(rec, nch, stored.itemsize)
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
    counts = np.frombuffer(b"".join(counts_b), dtype=stored).reshape(-1, nch).astype(memory_dtype(stored))
    t = canonical_t(header, seq)
    if any(tp is not None for tp in t_parts):
        own = [None if tp is None else np.frombuffer(tp, "<f8") for tp in t_parts]
        t = np.concatenate([o if o is not None else t[s:s + k] for o, s, k in zip(own, starts, ns_a)])
    if total and np.any(np.diff(seq) <= 0):
        i = int(np.flatnonzero(np.diff(seq) <= 0)[0]) + 1
        raise DataError(f"{path}: sample {i}: seq {seq[i]} does not increase (after {seq[i - 1]})")
    cfg = config_of(header, path, warn)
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


def _check_record(rec, nch, itemsize) -> str | None:
    """Why ``rec`` is not a usable record, or None (counts of ``itemsize`` bytes each)."""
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
        if ch != nch or len(cb) != itemsize * n * ch or (tb is not None and len(tb) != 8 * n):
            return f"block of {n}x{ch} samples does not match its data or the header's {nch} channels"
        return None
    if kind == "marker":
        seq, label = rec.get("seq"), rec.get("label")
        if not (isinstance(seq, int) and isinstance(label, str)) or rec.get("crc") != _marker_crc(seq, label):
            return "marker checksum mismatch"
        return None
    return f"unknown record type {kind!r}"
