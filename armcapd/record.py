"""The raw recorder: driver blocks into native ``.armcap`` files, with rotation.

The first file is ``FILE`` itself; after a rotation (``rotate_mb`` of data, or ``rotate_s`` of
samples) the next files are ``STEM-001.armcap``, ``STEM-002.armcap``, ... beside it, each a
complete dump with its own header (``t0`` = time of its first sample on the stream's clock,
``seq_first``, ``part`` = 0, 1, 2, ..., and the stream's time base ``origin_t``, ``origin_seq``,
so that every part's t is bit for bit the stream's). A file is created, and its header written, when the
first block arrives; the writer flushes every 100 ms and fsyncs every second.
"""

from __future__ import annotations

import os
from pathlib import Path

from armcapd import dumps
from armcapd.errors import ArmcapError


def part_path(path: Path, part: int) -> Path:
    """The name of rotation part ``part`` (0 is ``path`` itself)."""
    return path if part == 0 else path.with_name(f"{path.stem}-{part:03d}{path.suffix}")


class Recorder:
    """Write driver blocks to ``path`` (``.armcap``), rotating by size (MB) or duration (s of
    samples); ``rotate_mb``/``rotate_s`` default to the config's ``[record]`` (0: never).
    ``clock`` (the driver: its ``t0`` and ``seq_origin``, read at the first block) is the
    stream's time base ``t = t0 + (seq - seq_origin) / rate_hz``; without it the first sample
    recorded is t = 0.
    """

    def __init__(self, path, config, driver_name: str, rotate_mb=None, rotate_s=None, clock=None):
        self.path = Path(path)
        if self.path.suffix != dumps.NATIVE_EXT:
            raise ArmcapError(f"{self.path}: a recording must end in {dumps.NATIVE_EXT}")
        if self.path.exists():
            raise ArmcapError(f"{self.path}: exists (armcapd never overwrites a recording)")
        folder = self.path.parent
        if not folder.is_dir():
            raise ArmcapError(f"{self.path}: no folder {folder}")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ArmcapError(f"{self.path}: folder {folder} is not writable")
        sec = config.section("record")
        self.rotate_bytes = 1e6 * (sec["rotate_mb"] if rotate_mb is None else rotate_mb)
        self.rotate_s = sec["rotate_s"] if rotate_s is None else rotate_s
        if self.rotate_bytes < 0 or self.rotate_s < 0:
            raise ArmcapError("rotate_mb and rotate_s must be >= 0 (0: never rotate)")
        self.config = config
        self.driver_name = driver_name
        self.clock = clock
        self.files: list[Path] = []
        self.samples = self.gaps = self.lost = 0
        self._writer: dumps.NativeWriter | None = None
        self._pending_markers: list[tuple[int, str]] = []
        self._origin = None  # (t0, seq_origin)
        self._file_seq_first = self._next_seq = None

    def _open_part(self, seq0: int):
        if self._origin is None:
            origin = getattr(self.clock, "seq_origin", None)
            self._origin = ((float(self.clock.t0), int(origin)) if origin is not None else (0.0, int(seq0)))
        origin_t, origin_seq = self._origin
        t0 = origin_t + (seq0 - origin_seq) / self.config.rate_hz
        path = part_path(self.path, len(self.files))
        header = dumps.make_header(self.config, self.driver_name, t0, seq_first=int(seq0),
                                  part=len(self.files), origin_t=origin_t, origin_seq=origin_seq)
        self._writer = dumps.NativeWriter(path, header)
        self.files.append(path)
        self._file_seq_first = seq0
        for m in self._pending_markers:
            self._writer.write_marker(*m)
        self._pending_markers.clear()

    def _rotation_due(self, seq0: int) -> bool:
        w = self._writer
        return ((self.rotate_bytes > 0 and w.bytes_written >= self.rotate_bytes)
                or (self.rotate_s > 0 and (seq0 - self._file_seq_first) / self.config.rate_hz >= self.rotate_s))

    def write(self, block):
        """Append one :class:`armcapd.drivers.base.Block`."""
        if self._writer is None:
            self._open_part(block.seq0)
        elif self._rotation_due(block.seq0):
            self._writer.close()
            self._open_part(block.seq0)
        if self._next_seq is not None and block.seq0 != self._next_seq:
            self.gaps += 1
            self.lost += max(0, block.seq0 - self._next_seq)
        self._next_seq = block.seq0 + len(block.counts)
        self._writer.write_block(block.seq0, block.t_mono_ns, block.counts)
        self.samples += len(block.counts)

    def marker(self, seq: int, label: str):
        """A labelled marker at sample ``seq`` (kept until the first file exists)."""
        if self._writer is None:
            self._pending_markers.append((int(seq), str(label)))
        else:
            self._writer.write_marker(seq, label)

    def poll(self):
        """Flush/fsync if due (call this while no blocks arrive)."""
        if self._writer is not None:
            self._writer.poll()

    def close(self):
        if self._writer is not None:
            self._writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def summary(self) -> str:
        rate = self.config.rate_hz
        files = ", ".join(str(f) for f in self.files) or "none (no samples arrived)"
        return (f"{self.samples} samples ({self.samples / rate:.3f} s at {rate:g} Hz), "
                f"{self.gaps} gap(s) ({self.lost} samples lost), {len(self.files)} file(s): {files}")
