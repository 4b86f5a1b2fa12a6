"""The pose map as bytes: a block's pose messages packed in one compiled call (numba).

The bytes are standard msgpack, the map of :mod:`armcapd.stream.messages` (keys in
``POSE_KEYS`` order), as ``messages.unpackb`` reads them back; only the live path (the
pipeline, and what warms it) imports this module.
"""

from __future__ import annotations

import sys

import numpy as np
from numba import njit

from armcapd import pose

from .messages import POSE_KEYS, POSE_VECTORS, SCHEMA_VERSION, fixstr


class _PoseTemplate:
    """The pose map as fixed msgpack bytes (a map16 in POSE_KEYS order; integers as uint64 0xcf,
    floats as float64 0xcb, vectors as fixarrays), filled for a whole block with numpy."""

    def __init__(self):
        n = len(POSE_KEYS)        # a fixmap holds up to 15 pairs, a map16 up to 65535
        out = bytearray([0x80 | n] if n < 16 else [0xDE, n >> 8, n & 0xFF])
        floats = []                # (byte offset, row column)
        ints = {}                  # key -> byte offset
        for key in POSE_KEYS:
            out += fixstr(key)
            if key == "v":
                out.append(SCHEMA_VERSION)
            elif key in ("seq", "t_mono_ns", "flags"):
                out.append(0xCF)
                ints[key] = len(out)
                out += bytes(8)
            elif key in ("t", "elbow_deg"):
                out.append(0xCB)
                floats.append((len(out), pose.T if key == "t" else pose.ELBOW))
                out += bytes(8)
            else:
                sl = POSE_VECTORS[key]
                out.append(0x90 | (sl.stop - sl.start))
                for c in range(sl.start, sl.stop):
                    out.append(0xCB)
                    floats.append((len(out), c))
                    out += bytes(8)
        self.template = np.frombuffer(bytes(out), np.uint8).copy()
        self.float_off, self.cols = (np.array(x, np.int64) for x in zip(*floats))
        self.int_off = np.array([ints["seq"], ints["t_mono_ns"], ints["flags"]], np.int64)

    def pack(self, seq0, t, t_mono_ns, rows) -> list[bytes]:
        buf = np.empty((len(rows), len(self.template)), np.uint8)
        fill_poses(self.template, self.float_off, self.cols, self.int_off, rows, t, seq0,
                   t_mono_ns, buf)
        return [r.tobytes() for r in buf]


_SWAP = sys.byteorder == "little"   # msgpack numbers are big-endian


@njit(cache=True, nogil=True)
def fill_poses(template, float_off, cols, int_off, rows, t, seq0, t_mono_ns, out):
    """out[k] = template with sample k's values written big-endian at their offsets: the
    floats rows[k, cols] (t[k] in place of the first, the t column), then seq0 + k,
    t_mono_ns and the integer flags."""
    f = np.empty(1, np.float64)
    fb = f.view(np.uint8)
    u = np.empty(1, np.uint64)
    ub = u.view(np.uint8)
    for k in range(out.shape[0]):
        for b in range(template.shape[0]):   # element loops: a slice assignment costs ~2 s of compile
            out[k, b] = template[b]
        for j in range(float_off.shape[0]):
            f[0] = t[k] if j == 0 else rows[k, cols[j]]
            o = float_off[j]
            for b in range(8):
                out[k, o + b] = fb[7 - b] if _SWAP else fb[b]
        for j in range(3):
            u[0] = (np.uint64(seq0 + k) if j == 0 else np.uint64(t_mono_ns) if j == 1
                    else np.uint64(rows[k, pose.FLAGS]))   # all uint64: exact
            o = int_off[j]
            for b in range(8):
                out[k, o + b] = ub[7 - b] if _SWAP else ub[b]


_POSE_TEMPLATE = _PoseTemplate()
assert _POSE_TEMPLATE.cols[0] == pose.T
#: fill_poses()'s template arguments (template, float offsets, columns, int offsets)
POSE_PACKER = (_POSE_TEMPLATE.template, _POSE_TEMPLATE.float_off, _POSE_TEMPLATE.cols,
               _POSE_TEMPLATE.int_off)


class PoseBuffer:
    """Packed pose maps of one block at a time, in a buffer allocated once (the live path).

    :meth:`fill` writes the block's maps exactly as :func:`pack_poses` makes them; ``bodies[k]``
    is a memoryview of map k, valid until the next :meth:`fill` (ZeroMQ copies what it sends).
    The buffer grows when a block is longer than any before.
    """

    def __init__(self, capacity: int = 16):
        self._alloc(capacity)

    def _alloc(self, capacity):
        self.buf = np.empty((capacity, len(_POSE_TEMPLATE.template)), np.uint8)
        self.bodies = [memoryview(r) for r in self.buf]

    def fill(self, seq0: int, t: np.ndarray, t_mono_ns: int, rows: np.ndarray) -> list:
        """Pack a block (``t`` float64 (n,) s, ``rows`` float64 (n, pose.WIDTH), both
        C-contiguous); returns the n bodies."""
        n = len(rows)
        if n > len(self.buf):
            self._alloc(n)
        fill_poses(*POSE_PACKER, rows, t, seq0, t_mono_ns, self.buf[:n])
        return self.bodies[:n]


def pack_poses(seq0: int, t, t_mono_ns: int, rows: np.ndarray) -> list[bytes]:
    """The packed pose maps of a block: sample k is ``seq0 + k`` at time ``t[k]`` (s).

    ``rows``: (n, pose.WIDTH) float64 in the pose.py layout (its ``t`` column is not used:
    ``t`` is the stream's clock, the driver's ``t_of(seq)``). Standard msgpack, built for the
    whole block at once (no per-sample Python work but the final bytes).
    """
    return _POSE_TEMPLATE.pack(int(seq0), np.ascontiguousarray(t, np.float64), int(t_mono_ns), rows)
