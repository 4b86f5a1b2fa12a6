"""The converter's wire protocol (docs/wire-protocol.md): COBS-framed, CRC-checked sample frames.

A frame's payload, little-endian::

    u8  version        (1)
    u8  flags          (0; reserved)
    u8  n_channels     (1..255)
    u8  n_samples      (1..255)
    u32 seq            sequence number of the frame's first sample, wraps at 2^32
    u16 counts[n_samples][n_channels]
    u32 crc            CRC-32 (zlib / IEEE 802.3) of every byte before it

On the line a frame is ``00 COBS(payload) 00``: the COBS encoding holds no zero byte, so a zero
always marks a frame boundary and the receiver resynchronises at the next one. :class:`Deframer`
turns an arbitrary byte stream, cut at arbitrary places, back into frames and counts what it had
to throw away.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

VERSION = 1
DELIMITER = 0x00
HEADER = struct.Struct("<BBBBI")      # version, flags, n_channels, n_samples, seq
CRC = struct.Struct("<I")
SEQ_MODULUS = 1 << 32
#: the largest payload (header, counts and CRC) a receiver must accept, bytes
MAX_PAYLOAD = 4096
#: the largest COBS encoding of such a payload (one code byte per 254 data bytes, plus one)
MAX_ENCODED = MAX_PAYLOAD + MAX_PAYLOAD // 254 + 1


class CobsError(ValueError):
    """Bytes that are not a valid COBS encoding."""


class FrameError(ValueError):
    """A decoded frame the receiver cannot use."""


class ChecksumError(FrameError):
    """The frame was damaged in transit (CRC mismatch, or not valid COBS)."""


class MalformedFrame(FrameError):
    """The CRC holds but the content does not fit the protocol (version, sizes, channel count)."""


def crc32(data) -> int:
    """CRC-32 as zlib computes it: poly 0x04C11DB7 reflected (0xEDB88320), init and final XOR
    0xFFFFFFFF; ``crc32(b"123456789") == 0xCBF43926``."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result holds no zero byte and is at most
    ``len(data) + len(data) // 254 + 1`` long."""
    out = bytearray()
    pieces = bytes(data).split(b"\x00")
    for i, piece in enumerate(pieces):
        last = i == len(pieces) - 1
        while len(piece) >= 254:
            out.append(0xFF)
            out += piece[:254]
            piece = piece[254:]
            if last and not piece:
                return bytes(out)
        out.append(len(piece) + 1)
        out += piece
    return bytes(out)


def cobs_decode(enc: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raises CobsError on a zero byte or a code past the end."""
    out = bytearray()
    i, n = 0, len(enc)
    while i < n:
        code = enc[i]
        end = i + code
        if code == 0:
            raise CobsError(f"zero byte at offset {i} inside a COBS block")
        if end > n:
            raise CobsError(f"COBS code {code} at offset {i} runs past the end ({n} bytes)")
        block = enc[i + 1:end]
        if DELIMITER in block:
            raise CobsError(f"zero byte inside the COBS block at offset {i}")
        out += block
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``seq`` as on the wire (0 .. 2^32-1) and counts (n_samples, n_channels)."""

    seq: int
    counts: np.ndarray


def pack_payload(seq: int, counts) -> bytes:
    """The payload (header, counts, CRC) of a frame; counts (n_samples, n_channels) or (n_channels,)."""
    c = np.asarray(counts)
    if c.ndim == 1:
        c = c[None, :]
    n_samples, n_channels = c.shape
    if not (1 <= n_channels <= 255 and 1 <= n_samples <= 255):
        raise ValueError(f"a frame holds 1..255 samples of 1..255 channels, got {c.shape}")
    if c.min(initial=0) < 0 or c.max(initial=0) > 0xFFFF:
        raise ValueError("counts must fit in 16 bits")
    body = HEADER.pack(VERSION, 0, n_channels, n_samples, seq % SEQ_MODULUS) + c.astype("<u2").tobytes()
    if len(body) + CRC.size > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(body) + CRC.size} bytes exceeds {MAX_PAYLOAD}")
    return body + CRC.pack(crc32(body))


def encode_frame(seq: int, counts) -> bytes:
    """A frame as it goes on the line: ``00 COBS(payload) 00``."""
    return b"\x00" + cobs_encode(pack_payload(seq, counts)) + b"\x00"


def parse_payload(payload: bytes, n_channels: int | None = None) -> Frame:
    """Check and unpack a decoded payload; ``n_channels``, if given, is what the host expects."""
    if len(payload) < HEADER.size + 2 + CRC.size:
        raise ChecksumError(f"frame of {len(payload)} bytes is shorter than the smallest frame")
    body, (crc,) = payload[:-CRC.size], CRC.unpack(payload[-CRC.size:])
    if crc32(body) != crc:
        raise ChecksumError("CRC mismatch")
    version, _flags, nch, ns, seq = HEADER.unpack_from(body)
    if version != VERSION:
        raise MalformedFrame(f"protocol version {version}, expected {VERSION}")
    if nch == 0 or ns == 0 or len(body) != HEADER.size + 2 * nch * ns:
        raise MalformedFrame(f"{len(body)} bytes do not hold {ns} samples x {nch} channels")
    if n_channels is not None and nch != n_channels:
        raise MalformedFrame(f"frame has {nch} channels, the config says {n_channels}")
    counts = np.frombuffer(body, dtype="<u2", offset=HEADER.size).reshape(ns, nch).astype(np.uint16)
    return Frame(seq, counts)


class Deframer:
    """Incremental receiver: ``feed(bytes)`` returns the intact frames completed by those bytes.

    Never raises on any input. Bytes before the first delimiter are discarded (the receiver
    cannot know it started at a frame boundary). Counters: ``frames`` (accepted),
    ``checksum_errors`` (damaged frames), ``malformed`` (intact but unusable), ``overlong``
    (runs longer than any frame, discarded up to the next delimiter), ``garbage_bytes`` (bytes
    thrown away for any of these reasons), ``bytes`` (all bytes fed).
    """

    def __init__(self, n_channels: int | None = None):
        self.n_channels = n_channels
        self.frames = 0
        self.checksum_errors = 0
        self.malformed = 0
        self.overlong = 0
        self.garbage_bytes = 0
        self.bytes = 0
        self.last_error: str | None = None
        self._buf = bytearray()
        self._synced = False

    def resync(self):
        """Forget the partial frame and wait for the next delimiter (after a reconnect)."""
        self.garbage_bytes += len(self._buf)
        self._buf.clear()
        self._synced = False

    def feed(self, data) -> list[Frame]:
        data = bytes(data)
        self.bytes += len(data)
        parts = data.split(b"\x00")
        frames: list[Frame] = []
        if len(parts) > 1:
            if self._synced:
                self._buf += parts[0]
                self._take(bytes(self._buf), frames)
            else:
                self.garbage_bytes += len(self._buf) + len(parts[0])
                self._synced = True
            self._buf = bytearray()
            for chunk in parts[1:-1]:
                self._take(chunk, frames)
        self._buf += parts[-1]
        if len(self._buf) > MAX_ENCODED:
            if self._synced:
                self.overlong += 1
            self.garbage_bytes += len(self._buf)
            self._buf.clear()
            self._synced = False
        return frames

    def _take(self, chunk: bytes, frames: list):
        if not chunk:
            return
        if len(chunk) > MAX_ENCODED:
            self.overlong += 1
            self.garbage_bytes += len(chunk)
            return
        try:
            frames.append(parse_payload(cobs_decode(chunk), self.n_channels))
            self.frames += 1
            return
        except (CobsError, ChecksumError) as e:
            self.checksum_errors += 1
            self.last_error = f"damaged frame: {e}"
        except MalformedFrame as e:
            self.malformed += 1
            self.last_error = f"malformed frame: {e}"
        self.garbage_bytes += len(chunk)
