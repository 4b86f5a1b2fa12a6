"""Native .armcap and CSV dumps: round trips, cut tails, damaged blocks, CSV errors with lines.

Ground truth is the data each test builds itself (random counts, its own seq and t).
"""

import json
import struct
import subprocess
import sys
import zlib

import msgpack
import numpy as np
import pytest

from armcapd import config, dumps
from armcapd.cli.convert import convert
from armcapd.errors import ArmcapError, DataError

CFG = config.load_default()
NCH = CFG.n_channels
RATE = CFG.rate_hz


def _data(n=2500, seed=0, gap_at=None, gap=0, seq0=1000):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 65536, (n, NCH), dtype=np.uint16)
    seq = seq0 + np.arange(n, dtype=np.int64)
    if gap_at is not None:
        seq[gap_at:] += gap
    return seq, counts


def _native(path, seq, counts, block=10, t0=0.0, markers=()):
    header = dumps.make_header(CFG, "test", t0, seq_first=int(seq[0]))
    with dumps.NativeWriter(path, header) as w:
        for a, b in dumps.block_bounds(seq, block):
            w.write_block(int(seq[a]), 5_000_000 + a, counts[a:b])
        for m in markers:
            w.write_marker(*m)
    return header


def _record_offsets(path):
    """(start, end) byte offsets of every record, read independently with msgpack."""
    data = path.read_bytes()
    unp = msgpack.Unpacker(raw=False)
    unp.feed(data)
    out, pos = [], 0
    for _ in unp:
        out.append((pos, unp.tell()))
        pos = unp.tell()
    return out


def test_native_round_trip_with_gap_and_markers(tmp_path):
    seq, counts = _data(gap_at=1234, gap=17)
    p = tmp_path / "a.armcap"
    _native(p, seq, counts, t0=12.5, markers=[(1500, "throw"), (2000, "still")])
    d = dumps.read(p)
    assert d.warnings == [] and d.dropped_tail_bytes == 0
    np.testing.assert_array_equal(d.seq, seq)
    np.testing.assert_array_equal(d.counts, counts)
    assert d.counts.dtype == np.uint16
    np.testing.assert_array_equal(d.t, 12.5 + (seq - seq[0]) / RATE)
    assert d.t_mono_ns[0] == 5_000_000 and np.all(np.diff(d.t_mono_ns) >= 0)
    assert d.markers == [(1500, "throw"), (2000, "still")]
    assert d.rate_hz == RATE and d.header["channels"] == NCH
    assert d.config is not None and d.config.raw == CFG.raw
    assert d.header["start_time"].endswith("+00:00")


def test_native_cut_anywhere_keeps_complete_blocks(tmp_path):
    seq, counts = _data(n=300)
    p = tmp_path / "full.armcap"
    _native(p, seq, counts)
    data = p.read_bytes()
    recs = _record_offsets(p)
    rng = np.random.default_rng(1)
    cuts = sorted(set(rng.integers(recs[1][0] + 1, len(data), 25).tolist()))
    for cut in cuts:
        q = tmp_path / f"cut{cut}.armcap"
        q.write_bytes(data[:cut])
        d = dumps.read(q)
        complete = [r for r in recs[1:] if r[1] <= cut]
        n_ok = 10 * len(complete)
        np.testing.assert_array_equal(d.counts, counts[:n_ok])
        np.testing.assert_array_equal(d.seq, seq[:n_ok])
        last_end = complete[-1][1] if complete else recs[0][1]
        assert d.dropped_tail_bytes == cut - last_end
        if cut > last_end:
            assert any("truncated tail" in w and str(cut - last_end) in w for w in d.warnings)


def test_native_bad_checksum_in_the_middle_is_skipped_and_named(tmp_path):
    seq, counts = _data(n=200)
    p = tmp_path / "a.armcap"
    _native(p, seq, counts)
    recs = _record_offsets(p)
    start, end = recs[1 + 7]             # block 7: samples 70..79
    data = bytearray(p.read_bytes())
    data[end - 30] ^= 0xFF               # a byte inside its counts
    p.write_bytes(bytes(data))
    d = dumps.read(p)
    keep = np.r_[0:70, 80:200]
    np.testing.assert_array_equal(d.seq, seq[keep])
    np.testing.assert_array_equal(d.counts, counts[keep])
    assert len(d.warnings) == 1 and f"byte {start}" in d.warnings[0] and "checksum" in d.warnings[0]


def test_native_damaged_record_structure_resynchronises(tmp_path):
    seq, counts = _data(n=200)
    p = tmp_path / "a.armcap"
    _native(p, seq, counts)
    recs = _record_offsets(p)
    start, end = recs[1 + 3]             # block 3: samples 30..39
    data = bytearray(p.read_bytes())
    data[start:start + 12] = b"\xc1" * 12   # 0xc1 is never used in msgpack
    p.write_bytes(bytes(data))
    d = dumps.read(p)
    keep = np.r_[0:30, 40:200]
    np.testing.assert_array_equal(d.seq, seq[keep])
    np.testing.assert_array_equal(d.counts, counts[keep])
    assert any(f"byte {start}" in w for w in d.warnings)


def test_not_a_dump_names_the_file(tmp_path):
    p = tmp_path / "x.armcap"
    p.write_bytes(b"hello world")
    with pytest.raises(DataError, match=r"x\.armcap.*byte 0"):
        dumps.read(p)
    with pytest.raises(DataError, match="unknown dump format"):
        dumps.read(tmp_path / "x.bin")


def test_native_csv_native_is_bit_exact(tmp_path):
    seq, counts = _data(gap_at=900, gap=3, seq0=77)
    a = tmp_path / "a.armcap"
    _native(a, seq, counts, t0=3.25)
    d1 = dumps.read(a)
    c = tmp_path / "a.csv"
    dumps.write(c, d1.header, d1.seq, d1.counts)
    d2 = dumps.read(c)
    np.testing.assert_array_equal(d2.seq, seq)
    np.testing.assert_array_equal(d2.counts, counts)
    np.testing.assert_array_equal(d2.t, d1.t)
    b = tmp_path / "b.armcap"
    dumps.write(b, d2.header, d2.seq, d2.counts)
    d3 = dumps.read(b)
    np.testing.assert_array_equal(d3.seq, seq)
    np.testing.assert_array_equal(d3.counts, counts)
    np.testing.assert_array_equal(d3.t, d1.t)
    assert d3.header == d1.header
    assert d3.config.raw == CFG.raw


def test_csv_native_csv_is_bit_exact_with_its_own_t(tmp_path):
    """A foreign CSV (jittered t, no header comment): through native and back, same bytes."""
    n, ch = 500, 4
    rng = np.random.default_rng(3)
    t = 100.0 + np.arange(n) / 1000 + rng.uniform(-2e-4, 2e-4, n)   # jittered time stamps
    counts = rng.integers(0, 65536, (n, ch))
    lines = ["# a comment", "t," + ",".join(f"ch{i}" for i in range(ch))]
    lines += [repr(float(ti)) + "," + ",".join(str(v) for v in row) for ti, row in zip(t, counts)]
    src = tmp_path / "foreign.csv"
    src.write_text("\n".join(lines) + "\n")
    d = dumps.read(src)
    np.testing.assert_array_equal(d.t, t)
    np.testing.assert_array_equal(d.seq, np.round((t - t[0]) * d.rate_hz).astype(np.int64))
    assert d.t_mono_ns is None
    for a, b in (("foreign.csv", "mid.armcap"), ("mid.armcap", "back.csv"), ("back.csv", "mid2.armcap"),
                 ("mid2.armcap", "back2.csv")):
        convert(tmp_path / a, tmp_path / b)
    back = dumps.read(tmp_path / "back.csv")
    np.testing.assert_array_equal(back.t, t)
    np.testing.assert_array_equal(back.counts, counts)
    np.testing.assert_array_equal(back.seq, d.seq)
    assert (tmp_path / "back.csv").read_bytes() == (tmp_path / "back2.csv").read_bytes()


def test_convert_cli_csv_to_native_and_back_same_bytes(tmp_path):
    seq, counts = _data(n=1200, gap_at=600, gap=5)
    a = tmp_path / "a.armcap"
    _native(a, seq, counts, t0=1.0)
    run = lambda *a: subprocess.run([sys.executable, "-m", "armcapd", "convert", *a],  # noqa: E731
                                    cwd=tmp_path, capture_output=True, text=True)
    assert run("a.armcap", "a.csv").returncode == 0
    assert run("a.csv", "b.armcap").returncode == 0
    assert run("b.armcap", "b.csv").returncode == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    text = (tmp_path / "a.csv").read_text().splitlines()
    assert text[0].startswith("# armcapd-header: ")
    assert json.loads(text[0][len("# armcapd-header: "):])["config"] == CFG.raw
    assert text[1] == "t," + ",".join(f"ch{i}" for i in range(NCH))
    assert text[2].split(",")[1:] == [str(v) for v in counts[0]]
    r = run("a.csv", "b.armcap")
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr


def test_convert_keeps_markers_both_ways(tmp_path):
    """A recording's markers survive native -> CSV -> native, as `#` lines before the column
    row (the header row and the data rows as without markers)."""
    seq, counts = _data(n=1200, gap_at=600, gap=5)
    marks = [(int(seq[0]) - 3, "before"), (int(seq[100]), "throw 1"), (int(seq[100]), 'say "go",\nnow'),
             (int(seq[-1]), "last"), (int(seq[-1]) + 50, "after")]
    _native(tmp_path / "a.armcap", seq, counts, t0=1.0, markers=marks)
    _native(tmp_path / "plain.armcap", seq, counts, t0=1.0)
    run = lambda *a: subprocess.run([sys.executable, "-m", "armcapd", "convert", *a],  # noqa: E731
                                    cwd=tmp_path, capture_output=True, text=True)
    for a, b in (("a.armcap", "a.csv"), ("a.csv", "b.armcap"), ("b.armcap", "b.csv"),
                 ("plain.armcap", "plain.csv")):
        r = run(a, b)
        assert r.returncode == 0, r.stderr
    assert "5 markers" in run("b.armcap", "c.csv").stdout
    for name in ("a.armcap", "a.csv", "b.armcap", "b.csv"):
        d = dumps.read(tmp_path / name)
        assert d.markers == marks, name
        np.testing.assert_array_equal(d.counts, counts)
        np.testing.assert_array_equal(d.seq, seq)
    with_m = (tmp_path / "a.csv").read_text().splitlines()
    without = (tmp_path / "plain.csv").read_text().splitlines()
    assert [ln for ln in with_m if not ln.startswith("# armcapd-marker: ")][1:] == without[1:]  # header: own start_time
    assert sum(ln.startswith("# armcapd-marker: ") for ln in with_m[1:6]) == 5
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_csv_marker_comment_that_is_not_a_marker_names_its_line(tmp_path):
    p, _ = _csv(tmp_path, GOOD, comments=("# made by a test", '# armcapd-marker: {"seq": "x"}'))
    with pytest.raises(DataError, match=r"x\.csv: line 2: armcapd marker comment"):
        dumps.read(p)


def _csv(tmp_path, rows, comments=("# made by a test",), name="x.csv", end="\n"):
    head = list(comments) + ["t,ch0,ch1,ch2"]
    p = tmp_path / name
    p.write_text("\n".join(head + rows) + end)
    return p, len(head)


GOOD = [f"{k / 1000!r},{k},{2 * k},{65535 - k}" for k in range(10)]


@pytest.mark.parametrize("bad,what", [
    ("0.0045,1,2", "expected 4 fields"),
    ("0.0045,1,x,3", "ch1 is not an integer"),
    ("abc,1,2,3", "t is not a number"),
    ("0.0045,1,65536,3", "out of range 0..65535"),
    ("0.0045,1,-1,3", "ch1 is not an integer"),
    ("0.0045,1,2.5,3", "ch1 is not an integer"),
    ("0.0001,1,2,3", "does not increase"),
    ("0.0045,1,,3", "ch1 is not an integer"),
])
def test_csv_bad_row_names_its_physical_line(tmp_path, bad, what):
    rows = GOOD[:5] + [bad] + GOOD[6:]
    p, nhead = _csv(tmp_path, rows, comments=("# one", "# two"))
    with pytest.raises(DataError) as e:
        dumps.read(p, CFG)
    msg = str(e.value)
    assert f"{p}: line {nhead + 6}:" in msg and what in msg, msg


def test_csv_comment_between_rows_counts_as_a_line(tmp_path):
    rows = GOOD[:3] + ["# note"] + GOOD[3:6] + ["0.0061,1,2,99999"]
    p, nhead = _csv(tmp_path, rows)
    with pytest.raises(DataError, match=rf"line {nhead + 8}:.*out of range"):
        dumps.read(p, CFG)


def test_csv_truncated_tail_is_a_warning(tmp_path):
    p, nhead = _csv(tmp_path, GOOD + ["0.010,1,2"], end="")
    d = dumps.read(p, CFG)
    assert len(d) == 10
    np.testing.assert_array_equal(d.counts[:, 0], np.arange(10))
    assert len(d.warnings) == 1 and "truncated tail" in d.warnings[0]
    assert f"line {nhead + 11}" in d.warnings[0] and d.dropped_tail_bytes == len("0.010,1,2")


def test_csv_rate_from_config_or_from_t(tmp_path):
    p, _ = _csv(tmp_path, [f"{k / 500!r},1,2,3" for k in range(20)])
    assert dumps.read(p).rate_hz == pytest.approx(500.0)
    d = dumps.read(p, CFG)
    assert d.rate_hz == RATE
    np.testing.assert_array_equal(d.seq, 2 * np.arange(20))   # 500 Hz rows on a 1 kHz clock


def test_csv_cli_error_has_no_traceback(tmp_path):
    p, nhead = _csv(tmp_path, GOOD[:2] + ["0.005,1,2,3,4"] + GOOD[3:])
    r = subprocess.run([sys.executable, "-m", "armcapd", "convert", str(p), str(tmp_path / "o.armcap")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"line {nhead + 3}" in r.stderr and "expected 4 fields" in r.stderr


def test_lost_first_block_keeps_the_clock_through_conversion(tmp_path):
    seq, counts = _data(n=100)
    p = tmp_path / "a.armcap"
    _native(p, seq, counts, t0=4.0)
    start, end = _record_offsets(p)[1]              # block 0
    data = bytearray(p.read_bytes())
    data[end - 20] ^= 0x55
    p.write_bytes(bytes(data))
    d = dumps.read(p)
    np.testing.assert_array_equal(d.t, 4.0 + (seq[10:] - seq[0]) / RATE)
    dumps.write(tmp_path / "a.csv", d.header, d.seq, d.counts, d.t)
    c = dumps.read(tmp_path / "a.csv")
    dumps.write(tmp_path / "b.armcap", c.header, c.seq, c.counts, c.t)
    b = dumps.read(tmp_path / "b.armcap")
    for x in (c, b):
        np.testing.assert_array_equal(x.seq, seq[10:])
        np.testing.assert_array_equal(x.t, d.t)
        np.testing.assert_array_equal(x.counts, counts[10:])


def test_invalid_header_config_is_a_warning_not_a_crash(tmp_path):
    seq, counts = _data(n=20)
    header = dict(dumps.make_header(CFG, "test"), config=dict(CFG.raw, bogus_key=1))
    dumps.write(tmp_path / "a.armcap", header, seq, counts)
    d = dumps.read(tmp_path / "a.armcap")
    assert d.config is None and len(d) == 20
    assert len(d.warnings) == 1 and "bogus_key" in d.warnings[0]


def test_read_with_config_takes_the_file_or_the_header_and_names_a_missing_one(tmp_path):
    foreign = tmp_path / "foreign.csv"
    foreign.write_text("t," + ",".join(f"ch{i}" for i in range(32)) + "\n"
                       + "".join(f"{k / 1000:.3f}," + ",".join(["32768"] * 32) + "\n" for k in range(5)))
    with pytest.raises(ArmcapError, match=f"{foreign}: no config in the dump"):
        dumps.read_with_config(foreign)
    d, cfg = dumps.read_with_config(foreign, config.default_path())
    assert cfg.path == str(config.default_path()) and len(d.seq) == 5
    native = tmp_path / "own.armcap"
    dumps.write(native, dumps.make_header(config.load_default(), "test"), 0, d.counts)
    d2, cfg2 = dumps.read_with_config(native)
    assert cfg2.raw == config.load_default().raw and np.array_equal(d2.counts, d.counts)


@pytest.mark.parametrize("bad,what", [
    ("1_0.5,1,2,3", "t is not a number: '1_0.5'"),        # float() reads it; the grammar does not
    (" 0.0045,1,2,3", "t is not a number: ' 0.0045'"),
    ("inf,1,2,3", "t is not a number: 'inf'"),
    ("nan,1,2,3", "t is not a number: 'nan'"),
    ("0.0045e,1,2,3", "t is not a number"),
    ("1e400,1,2,3", "t is not finite: '1e400'"),          # valid text, beyond float64
    ("0.00400000000000000001,1,2,3", "does not increase"),  # 20 digits: converted apart, same rule
    ("0.0045,1,\u0661,3", "ch1 is not an integer count"),  # a digit, but not an ASCII one
    ("0.0045,1,2,3 ", "ch2 is not an integer count: '3 '"),
])
def test_csv_one_grammar_decides_every_row(tmp_path, bad, what):
    rows = GOOD[:5] + [bad] + GOOD[6:]
    p, nhead = _csv(tmp_path, rows)
    with pytest.raises(DataError) as e:
        dumps.read(p, CFG)
    assert f"line {nhead + 6}: " in str(e.value) and what in str(e.value), str(e.value)


def test_csv_grammar_accepts_its_forms(tmp_path):
    ts = ["+.5", "0.6", "7e-1", "8.E-1", "0.9000000000000000000001", "1.0e0"]
    p, _ = _csv(tmp_path, [f"{t},1,2,3" for t in ts])
    d = dumps.read(p, CFG)
    np.testing.assert_array_equal(d.t, [0.5, 0.6, 0.7, 0.8, 0.9, 1.0])


# --- the documented native format, byte for byte ----------------------------------------

def _documented_block(seq0, t_mono_ns, counts, fmt="<H"):
    """A block record built from docs/dump-format.md, not by armcapd's writer."""
    n, ch = counts.shape
    cb = struct.pack("<" + fmt[1] * (n * ch), *counts.ravel().tolist())
    crc = zlib.crc32(cb, zlib.crc32(struct.pack("<qqqq", seq0, t_mono_ns, n, ch)))
    # the keys in the documented order (msgpack keeps a dict's order)
    return msgpack.packb({"type": "block", "seq0": seq0, "t_mono_ns": t_mono_ns, "n": n, "ch": ch,
                          "counts": cb, "crc": crc}, use_bin_type=True)


def _fixed_header(cfg, **extra):
    adc = cfg.raw["adc"]
    return {"type": "header", "format": "armcap", "version": 1, "rate_hz": float(adc["rate_hz"]),
            "channels": adc["channels"], "bits": adc["bits"], "volts": list(adc["volts"]),
            "config": cfg.raw, "driver": "test", "start_time": "2026-12-14T21:00:00.123456+00:00",
            "start_mono_ns": 123456789, "t0": 0.5, "seq_first": 40, **extra}


def test_16_bit_files_are_the_documented_bytes(tmp_path):
    seq, counts = _data(n=23, seq0=40)
    header = _fixed_header(CFG)
    expected = msgpack.packb(header, use_bin_type=True)
    expected += _documented_block(40, 7_000, counts[:10]) + _documented_block(50, 9_000, counts[10:])
    p = tmp_path / "w.armcap"
    with dumps.NativeWriter(p, header) as w:
        w.write_block(40, 7_000, counts[:10])
        w.write_block(50, 9_000, counts[10:])
    assert p.read_bytes() == expected
    whole = tmp_path / "whole.armcap"           # a converted dump: one block of <= 1000, t_mono_ns 0
    dumps.write(whole, header, seq, counts)
    assert whole.read_bytes() == msgpack.packb(header, use_bin_type=True) + _documented_block(40, 0, counts)
    assert "count_dtype" not in dumps.make_header(CFG, "test")


def _cfg_bits(bits):
    raw = json.loads(json.dumps(CFG.raw))
    raw["adc"]["bits"] = bits
    return config.from_dict(raw, f"<{bits}-bit>")


def test_wide_counts_are_stored_wide_and_survive_every_conversion(tmp_path):
    cfg = _cfg_bits(24)
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 1 << 24, (300, NCH)).astype(np.uint32)
    counts[0, :3] = [70000, 65536, (1 << 24) - 1]
    header = dumps.make_header(cfg, "test", seq_first=0)
    assert header["count_dtype"] == "<u4"
    a = tmp_path / "a.armcap"
    with dumps.NativeWriter(a, header) as w:
        for s in range(0, 300, 7):
            w.write_block(s, 0, counts[s:s + 7])
    d = dumps.read(a)
    assert d.counts.dtype == np.uint32 and d.warnings == []
    np.testing.assert_array_equal(d.counts, counts)
    # the stored bytes are the documented <u4, read apart from our reader
    rec = list(msgpack.Unpacker(open(a, "rb"), raw=False))[1]
    assert np.frombuffer(rec["counts"], "<u4")[:3].tolist() == [70000, 65536, (1 << 24) - 1]
    convert(a, tmp_path / "a.csv")
    row = (tmp_path / "a.csv").read_text().splitlines()[2].split(",")
    assert row[1:4] == ["70000", "65536", "16777215"]
    c = dumps.read(tmp_path / "a.csv")
    np.testing.assert_array_equal(c.counts, counts)
    convert(tmp_path / "a.csv", tmp_path / "b.armcap")
    b = dumps.read(tmp_path / "b.armcap")
    np.testing.assert_array_equal(b.counts, counts)
    assert b.header["count_dtype"] == "<u4" and b.counts.dtype == np.uint32
    convert(tmp_path / "b.armcap", tmp_path / "b.csv")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_a_count_too_wide_for_the_file_is_refused_never_wrapped(tmp_path):
    p = tmp_path / "a.armcap"
    ok = np.full((5, NCH), 1000, np.uint32)
    with dumps.NativeWriter(p, dumps.make_header(CFG, "test")) as w:
        w.write_block(0, 0, ok)
        bad = ok.copy()
        bad[2, 4] = 70000
        with pytest.raises(ArmcapError, match="70000 do not fit <u2"):
            w.write_block(5, 0, bad)
        w.write_block(10, 0, ok)
    d = dumps.read(p)
    assert d.warnings == [] and d.seq.tolist() == list(range(5)) + list(range(10, 15))
    assert 4464 not in d.counts
    with pytest.raises(ArmcapError, match="do not fit"):
        dumps.write(tmp_path / "b.csv", dumps.make_header(CFG, "test"), 0, bad)


def test_an_old_wide_file_without_count_dtype_reads_as_before(tmp_path):
    cfg = _cfg_bits(24)
    header = _fixed_header(cfg)                  # what armcapd wrote before count_dtype: <u2
    counts = np.arange(2 * NCH, dtype=np.uint16).reshape(2, NCH)
    p = tmp_path / "old.armcap"
    p.write_bytes(msgpack.packb(header, use_bin_type=True) + _documented_block(40, 1, counts))
    d = dumps.read(p)
    assert d.warnings == [] and d.counts.dtype == np.uint16
    np.testing.assert_array_equal(d.counts, counts)


def test_csv_of_24_bit_counts_checks_their_range(tmp_path):
    cfg = _cfg_bits(24)
    rows = [f"{k / 1000!r},{70000 + k},16777215,0" for k in range(5)]
    p, nhead = _csv(tmp_path, rows + ["0.005,1,16777216,3"])
    with pytest.raises(DataError, match=rf"line {nhead + 6}: ch1 = 16777216 is out of range 0..16777215 \(24-bit"):
        dumps.read(p, cfg)
    p, _ = _csv(tmp_path, rows, name="ok.csv")
    d = dumps.read(p, cfg)
    assert d.counts.dtype == np.uint32 and d.counts[:, 0].tolist() == [70000 + k for k in range(5)]
    assert d.header["count_dtype"] == "<u4"


def test_input_format_dispatch(tmp_path):
    seq, counts = _data(n=50)
    p = tmp_path / "a.armcap"
    _native(p, seq, counts)
    np.testing.assert_array_equal(dumps.read_input(p, CFG).counts, counts)   # "counts": by suffix
    np.testing.assert_array_equal(dumps.read_input(p).counts, counts)
    other = config.Config("other.toml", {**CFG.raw, "input": {"format": "tea-leaves"}}, CFG.sensors)
    with pytest.raises(ArmcapError, match="input.format: unknown 'tea-leaves' .known: counts"):
        dumps.read_input(p, other)
