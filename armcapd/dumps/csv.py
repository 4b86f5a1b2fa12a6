"""The CSV dump (a contract, docs/dump-format.md): ``t,ch0,...,chN-1``, one row per sample,
``t`` in seconds, counts as decimal integers; ``#`` lines are comments (armcapd writes its
header as one: ``# armcapd-header: {json}``, then each marker as one before the column row:
``# armcapd-marker: {"seq": N, "label": "..."}``).

One grammar reads every row: :func:`_parse_body` (compiled) accepts a row or says which field
broke which rule; the messages below only put its finding into words. ``t`` is a decimal number
as :func:`scan_decimal` reads it (a compiled reader of CSV numbers can call it too), a count is
ASCII digits within ``0 .. 2^bits - 1``.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
from numba import njit

from armcapd.dumps.base import (FORMAT, VERSION, Dump, check_header, config_of, count_dtype,
                                fit_counts, memory_dtype, stored_dtype, width_fields)
from armcapd.errors import ArmcapError, DataError

SUFFIX = ".csv"
HEADER_TAG = "# armcapd-header: "
MARKER_TAG = "# armcapd-marker: "
#: rows formatted at once by the writer
WRITE_ROWS = 100_000

# what _parse_body found wrong with a row
BAD_T, T_ORDER, T_INFINITE, BAD_COUNT, COUNT_RANGE = 1, 2, 3, 4, 5


# --- writing ---------------------------------------------------------------------------

def _digit_cells(values: np.ndarray, width: int):
    """Each value's cell ``digits,`` as (n, width) bytes (zero-padded) and its length."""
    v = values.astype(np.uint64)
    nd = np.ones(len(v), np.int64)
    for k in range(1, width - 1):
        nd += v >= np.uint64(10 ** k)
    cells = np.zeros((len(v), width), np.uint8)
    for j in range(width - 1):
        p = nd - 1 - j                             # the power of ten of the j-th digit
        digit = (v // np.power(np.uint64(10), np.maximum(p, 0).astype(np.uint64))) % np.uint64(10)
        cells[:, j] = np.where(p >= 0, digit + ord("0"), 0)
    cells[np.arange(len(v)), nd] = ord(",")
    return cells, nd + 1


@functools.cache
def _count_table():
    """Every uint16 count's cell, (65536, 6) bytes and its length: rows are gathered from it."""
    return _digit_cells(np.arange(65536), 6)


def _count_cells(c: np.ndarray):
    """(m, ch, w) cells and (m, ch) lengths of counts ``c``: uint16 from the table, wider ones
    computed (up to 10 digits)."""
    if c.dtype == np.uint16:
        table, lens = _count_table()
        return table[c], lens[c]
    cells, lens = _digit_cells(c.ravel(), 11)
    return cells.reshape(*c.shape, 11), lens.reshape(c.shape)


def write(path, header, seq, counts, t, markers=()):
    """Rows gathered from byte cells and masked to their lengths (vectorised); ``seq`` is carried
    by the header's ``seq_first`` and the t column; markers [(seq, label)] as comment lines."""
    n, ch = counts.shape
    counts = fit_counts(counts, memory_dtype(stored_dtype(header, path)), path)
    try:
        f = open(path, "wb")
    except OSError as e:
        raise ArmcapError(f"{path}: cannot create: {e.strerror}") from None
    with f:
        f.write((HEADER_TAG + json.dumps(header, separators=(",", ":")) + "\n").encode())
        for s, label in markers:
            f.write((MARKER_TAG + json.dumps({"seq": s, "label": label}) + "\n").encode())
        f.write(("t," + ",".join(f"ch{i}" for i in range(ch)) + "\n").encode())
        for a in range(0, n, WRITE_ROWS):
            b = min(n, a + WRITE_ROWS)
            ts = np.array([repr(float(x)).encode() + b"," for x in t[a:b]], dtype="S32")  # shortest exact
            tcell = ts.view(np.uint8).reshape(b - a, 32)
            tmask = np.arange(32) < np.char.str_len(ts)[:, None]
            cells, lens = _count_cells(counts[a:b])      # (m, ch, w)
            cmask = np.arange(cells.shape[2]) < lens[..., None]
            rows = np.concatenate([tcell, cells.reshape(b - a, -1)], axis=1)
            mask = np.concatenate([tmask, cmask.reshape(b - a, -1)], axis=1)
            out = rows[mask]
            out[np.cumsum(mask.sum(axis=1)) - 1] = ord("\n")   # each row's last comma
            f.write(out.tobytes())


# --- reading ---------------------------------------------------------------------------

def read(path, config=None) -> Dump:
    """Read a CSV dump; ``config`` gives a foreign CSV (no armcapd header) its rate and bits."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read: {e.strerror}") from None
    warn: list[str] = []
    header: dict = {}
    markers: list = []
    # leading comments and the header line (after a UTF-8 byte-order mark, if any)
    pos, line_no, cols = (3 if data.startswith(b"\xef\xbb\xbf") else 0), 0, None
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line = data[pos:end].rstrip(b"\r")
        line_no += 1
        pos = end + 1
        if line.startswith(b"#"):
            text = line.decode("utf-8", "replace")
            if text.startswith(HEADER_TAG):
                try:
                    header = json.loads(text[len(HEADER_TAG):])
                except json.JSONDecodeError as e:
                    raise DataError(f"{path}: line {line_no}: armcapd header comment is not valid "
                                    f"JSON: {e}") from None
                if not isinstance(header, dict):
                    raise DataError(f"{path}: line {line_no}: armcapd header comment is not a JSON object")
                check_header(header, f"{path}: line {line_no}", required=())
            elif text.startswith(MARKER_TAG):
                markers.append(_marker(text[len(MARKER_TAG):], f"{path}: line {line_no}"))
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
                  "config": config.raw if config is not None else None, "driver": "csv",
                  **width_fields(bits)}
    header = dict(header, rate_hz=rate, t0=t0, seq_first=int(seq[0]) if len(seq) else 0)
    cfg = config_of(header, path, warn)
    return Dump(str(path), header, seq, counts, t, None, markers, warn, dropped, cfg)


def _marker(text: str, where: str) -> tuple[int, str]:
    """(seq, label) of a marker comment's JSON; DataError naming ``where`` otherwise."""
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"{where}: armcapd marker comment is not valid JSON: {e}") from None
    if (not isinstance(m, dict) or not isinstance(m.get("seq"), int) or isinstance(m.get("seq"), bool)
            or not isinstance(m.get("label"), str)):
        raise DataError(f"{where}: armcapd marker comment must be {{\"seq\": integer, \"label\": string}}")
    return m["seq"], m["label"]


@njit(inline="always", nogil=True)
def scan_decimal(buf, pos):
    """The grammar's decimal number at ``buf[pos:]`` (uint8): ``[+-]`` digits with an optional
    ``.`` and fraction (one digit at least), then optionally ``(e|E)[+-]digits``.

    Returns (end, value, status): status 0, value exact (a mantissa of at most 15 digits and a
    power of ten within +-22: one correctly rounded operation); 1, valid text whose value needs
    a second look (``float(buf[pos:end])``, value nan); -1, not a number.
    """
    size = len(buf)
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
        return pos, np.nan, -1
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
            return pos, np.nan, -1
        exp10 += -e if eneg else e
    if ndig <= 15 and -22 <= exp10 <= 22:
        v = float(mant)
        v = v / 10.0 ** (-exp10) if exp10 < 0 else v * 10.0 ** exp10
        return pos, -v if neg else v, 0
    return pos, np.nan, 1


@njit(cache=True, nogil=True)
def _parse_body(buf, n_rows, nch, top, t_out, c_out, slow):
    """Parse ``n_rows`` lines ``t,c0,...`` of ``buf`` (uint8) into t_out (s) and c_out (counts).

    t by :func:`scan_decimal`; a row whose t needs a second look gets ``slow[r] = True`` (its
    text is valid, the caller converts it). Returns (row, problem, field) of the first row that
    breaks the grammar (problem BAD_T, T_ORDER, BAD_COUNT or COUNT_RANGE; field the channel), or
    (-1, 0, 0).
    """
    pos = 0
    size = len(buf)
    prev = -np.inf
    for r in range(n_rows):
        pos, v, status = scan_decimal(buf, pos)
        if status < 0 or pos >= size or buf[pos] != 44:
            return r, BAD_T, 0
        pos += 1
        if status == 0:
            if not v > prev:
                return r, T_ORDER, 0
            t_out[r] = v
            prev = v
        else:
            slow[r] = True
            t_out[r] = np.nan
            prev = -np.inf
        # counts: digits only
        for c in range(nch):
            cv = 0
            nd = 0
            while pos < size and 48 <= buf[pos] <= 57:
                if cv <= top:
                    cv = cv * 10 + (buf[pos] - 48)
                nd += 1
                pos += 1
            if nd == 0:
                return r, BAD_COUNT, c
            last = c == nch - 1
            if last and pos < size and buf[pos] == 13:
                pos += 1
            if pos >= size or buf[pos] != (10 if last else 44):
                return r, BAD_COUNT, c
            if cv > top:
                return r, COUNT_RANGE, c
            c_out[r, c] = cv
            pos += 1
    return -1, 0, 0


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
    counts = np.empty((n, nch), memory_dtype(np.dtype(count_dtype(bits))))
    slow = np.zeros(n, np.bool_)
    bad, problem, col = _parse_body(buf, n, nch, (1 << bits) - 1, t, counts, slow) if n else (-1, 0, 0)
    if bad < 0 and slow.any():
        # the parser checked these t cells' text; their value needs more than one rounding
        starts = np.concatenate([[0], np.flatnonzero(buf == 10)[:-1] + 1])
        for r in np.flatnonzero(slow):
            t[r] = float(body[starts[r]:body.index(b",", starts[r])])
        ok = np.isfinite(t)
        ok[1:] &= t[1:] > t[:-1]
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            problem = T_INFINITE if not np.isfinite(t[bad]) else T_ORDER
    if bad < 0:
        return t, counts
    line = body.split(b"\n", bad + 1)[bad].rstrip(b"\r").decode("utf-8", "replace")
    raise DataError(f"{path}: line {lineno(bad)}: "
                    f"{_say(line, nch, bits, problem, col, t[bad - 1] if bad else None)}")


def _say(line: str, nch: int, bits: int, problem: int, col: int, prev_t) -> str:
    """The parser's finding about one row, in words."""
    cells = line.split(",")
    if len(cells) != nch + 1:
        return f"expected {nch + 1} fields (t and {nch} channels), got {len(cells)}"
    if problem == BAD_T:
        return f"t is not a number: {cells[0]!r}"
    if problem == T_INFINITE:
        return f"t is not finite: {cells[0]!r}"
    if problem == T_ORDER:
        return f"t={cells[0]} does not increase (previous row: t={float(prev_t)!r})"
    if problem == BAD_COUNT:
        return f"ch{col} is not an integer count: {cells[col + 1]!r}"
    return f"ch{col} = {cells[col + 1]} is out of range 0..{(1 << bits) - 1} ({bits}-bit counts)"
