"""The wire protocol: CRC and COBS against the spec, the doc's worked examples, and property
tests of the incremental deframer (any input, any split, damaged frames)."""

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from armcapd import wire

DOC = Path(__file__).resolve().parents[1] / "docs" / "wire-protocol.md"


def crc32_reference(data: bytes) -> int:
    """CRC-32 straight from the doc's parameters (reflected poly 0xEDB88320, init/xorout ~0)."""
    c = 0xFFFFFFFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = (c >> 1) ^ (0xEDB88320 if c & 1 else 0)
    return c ^ 0xFFFFFFFF


def hexbytes(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


# --- the spec ------------------------------------------------------------------------------

def test_crc_check_value():
    assert wire.crc32(b"123456789") == 0xCBF43926 == crc32_reference(b"123456789")


@settings(deadline=None)
@given(st.binary(max_size=300))
def test_crc_matches_reference(data):
    assert wire.crc32(data) == crc32_reference(data)


@settings(deadline=None)
@given(st.binary(max_size=1200))
def test_cobs_round_trip_has_no_zero_and_bounded_overhead(data):
    enc = wire.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert wire.cobs_decode(enc) == data


def test_cobs_long_runs():
    for n in (253, 254, 255, 508, 509):
        for data in (b"\x01" * n, b"\x01" * n + b"\x00", b"\x00" + b"\x01" * n):
            assert wire.cobs_decode(wire.cobs_encode(data)) == data


def test_worked_examples_from_the_doc():
    doc = DOC.read_text()
    line1 = "00  02 01  06 04 01 03 02 01  01  01  02 01  09 34 12 ff ff e7 55 48 53  00"
    line2 = "00 02 01 04 02 02 07 01 01 02 64 02 c8 09 2c 01 90 01 08 b0 03 f3 00"
    assert line1 in doc and line2 in doc
    examples = [(line1, 0x00010203, [[0x0000, 0x0001, 0x1234, 0xFFFF]]),
                (line2, 7, [[100, 200], [300, 400]])]
    for line, seq, counts in examples:
        assert wire.encode_frame(seq, np.array(counts)) == hexbytes(line)
        frames = wire.Deframer().feed(hexbytes(line))
        assert len(frames) == 1 and frames[0].seq == seq
        np.testing.assert_array_equal(frames[0].counts, counts)
        payload = wire.cobs_decode(hexbytes(line)[1:-1])
        assert int.from_bytes(payload[-4:], "little") == crc32_reference(payload[:-4])


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_doc_c_code_agrees(tmp_path):
    """The doc's C CRC and COBS encoder, compiled, produce what the host decodes."""
    code = "\n".join(re.findall(r"```c\n(.*?)```", DOC.read_text(), re.S))
    main = r"""
int main(void) { static uint8_t in[4096], out[4200];
  size_t n = fread(in, 1, sizeof in, stdin), m = cobs_encode(in, n, out);
  fwrite(out, 1, m, stdout); fprintf(stderr, "%08x", crc32(in, n)); return 0; }"""
    src = tmp_path / "fw.c"
    src.write_text("#include <stdint.h>\n#include <stddef.h>\n#include <stdio.h>\n" + code + main)
    subprocess.run(["cc", "-o", str(tmp_path / "fw"), str(src)], check=True)
    rng = np.random.default_rng(3)
    for n in (0, 1, 76, 253, 254, 255, 508, 1000):
        data = np.where(rng.random(n) < 0.2, 0, rng.integers(1, 256, n)).astype(np.uint8).tobytes()
        r = subprocess.run([str(tmp_path / "fw")], input=data, capture_output=True, check=True)
        assert wire.cobs_decode(r.stdout) == data
        assert int(r.stderr, 16) == crc32_reference(data)


def test_parse_rejects():
    good = wire.pack_payload(5, np.arange(6).reshape(2, 3))
    with pytest.raises(wire.ChecksumError):
        wire.parse_payload(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(wire.MalformedFrame, match="config says 4"):
        wire.parse_payload(good, n_channels=4)
    body = bytearray(good[:-4])
    body[0] = 2
    with pytest.raises(wire.MalformedFrame, match="version 2"):
        wire.parse_payload(bytes(body) + wire.crc32(bytes(body)).to_bytes(4, "little"))


# --- the deframer --------------------------------------------------------------------------

frame_st = st.tuples(
    st.integers(0, wire.SEQ_MODULUS - 1),
    st.integers(1, 4),                            # samples
).flatmap(lambda t: st.tuples(
    st.just(t[0]),
    st.lists(st.lists(st.integers(0, 0xFFFF), min_size=3, max_size=3), min_size=t[1], max_size=t[1])))

#: noise between frames: arbitrary bytes, often with zeros
noise_st = st.binary(max_size=40)


def stream_of(frames, noises):
    out = bytearray(noises[0])
    for (seq, counts), noise in zip(frames, noises[1:]):
        out += wire.encode_frame(seq, np.array(counts)) + noise
    return bytes(out)


def feed_split(data, cuts):
    d = wire.Deframer(n_channels=3)
    got = []
    prev = 0
    for c in sorted(cuts) + [len(data)]:
        got += d.feed(data[prev:c])
        prev = c
    return got, d


def as_tuples(frames):
    return [(f.seq, f.counts.tolist()) for f in frames]


@settings(deadline=None)
@given(st.lists(st.binary(max_size=200), max_size=20))
def test_any_byte_soup_never_raises(chunks):
    d = wire.Deframer(n_channels=32)
    for c in chunks:
        for f in d.feed(c):
            assert f.counts.shape[1] == 32
    assert 0 <= d.garbage_bytes <= d.bytes == sum(map(len, chunks))


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame_st, max_size=12).flatmap(
    lambda fr: st.tuples(st.just(fr), st.lists(noise_st, min_size=len(fr) + 1, max_size=len(fr) + 1))))
def test_every_intact_frame_is_recovered(case):
    frames, noises = case
    got, d = feed_split(stream_of(frames, noises), [])
    assert as_tuples(got) == [(s, c) for s, c in frames]
    assert d.frames == len(frames)


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_split_gives_the_same_result(data):
    frames = data.draw(st.lists(frame_st, max_size=8))
    noises = data.draw(st.lists(noise_st, min_size=len(frames) + 1, max_size=len(frames) + 1))
    stream = stream_of(frames, noises)
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=30))
    whole, d1 = feed_split(stream, [])
    split, d2 = feed_split(stream, cuts)
    assert as_tuples(split) == as_tuples(whole)
    assert (d2.frames, d2.checksum_errors, d2.malformed, d2.garbage_bytes) == \
           (d1.frames, d1.checksum_errors, d1.malformed, d1.garbage_bytes)


@settings(deadline=None)
@given(st.lists(frame_st, min_size=3, max_size=8), st.data())
def test_a_damaged_frame_costs_only_itself(frames, data):
    lines = [bytearray(wire.encode_frame(s, np.array(c))) for s, c in frames]
    j = data.draw(st.integers(0, len(frames) - 1))
    kind = data.draw(st.sampled_from(["flip", "drop", "insert"]))
    # a position inside the frame's COBS bytes (index 0 and -1 are its delimiters); an insert
    # at index 1 would land before them, between two delimiters, leaving the frame intact
    pos = data.draw(st.integers(1 if kind != "insert" else 2, len(lines[j]) - 2))
    if kind == "flip":
        lines[j][pos] ^= 1 << data.draw(st.integers(0, 7))
    elif kind == "drop":
        del lines[j][pos]
    else:
        lines[j][pos:pos] = data.draw(st.binary(min_size=1, max_size=20))
    got, d = feed_split(b"".join(lines), [])
    assert as_tuples(got) == [(s, c) for i, (s, c) in enumerate(frames) if i != j]
    assert d.checksum_errors >= 1


def test_overlong_run_is_discarded_and_counted():
    d = wire.Deframer()
    good = wire.encode_frame(1, np.ones((1, 4)))
    got = d.feed(b"\x00" + b"\x07" * (wire.MAX_ENCODED + 10)) + d.feed(good)
    assert [f.seq for f in got] == [1]
    assert d.overlong == 1 and d.garbage_bytes >= wire.MAX_ENCODED


def test_bytes_before_the_first_delimiter_are_dropped():
    line = wire.encode_frame(9, np.arange(4).reshape(1, 4))
    d = wire.Deframer()
    assert d.feed(line[1:]) == []          # joined mid-stream: no delimiter seen before it
    assert [f.seq for f in d.feed(line)] == [9]
