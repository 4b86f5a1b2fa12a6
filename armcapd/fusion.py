"""Conversion and low/high-range fusion: ADC counts -> SI units in each sensor's frame, and flags.

Counts -> volts (``adc.volts`` over ``0 .. 2^bits - 1``) -> the part's unit, ``(V - zero_v) /
v_per_unit`` (g or deg/s) -> SI (m/s^2, rad/s). A sensor's frame is its low-range gyroscope's
axes. Each high-range part is brought onto its low-range partner's axes by a :class:`Matching`
(low ~= M @ high + b); per axis the low part is used up to ``(margin - blend) * range``, the
matched high part from ``margin * range`` on, linearly blended in between. In a stream
(:meth:`Fusion.step`: ``run``, ``process``) each high part's offset follows its low partner
(``[fusion] track_s``) while the low part reads below ``TRACK_QUIET`` of its range: a
high-range part drifts (its offset tens of times its low partner's), the matching is of the
calibration's day; without a matching nothing is tracked (the parts' gain and axis errors, not
their offsets, then tell them apart). :class:`Corrections`
from calibration (biases, gains, the accelerometer onto the gyroscope's axes) are applied last.
Flags per sample and sensor: ``*_LOW_SAT`` where the high part contributes to an axis (a low
axis past the band's start, or on an ADC rail), ``*_HIGH_SAT`` where it does while one of its
axes is past ``fusion.saturation * range`` or on a rail (data invalid).
Nothing here knows of the arm. Sensor index 0 is the upper arm, 1 the forearm.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import flags
from .config import SENSORS
from .errors import ConfigError, DataError
from .fusion_kernels import (BIT_HI, BIT_LO, CH_HI, CH_LO, MAT_G, MAT_M, N_INT, N_PAR, N_TRACK,
                             OF_HI, OF_LO, RNG_HI, RNG_LO, SC_HI, SC_LO, TR_GAIN, TR_QUIET, VEC_B,
                             VEC_BIAS, convert_parts, fuse)
from . import reconstruct as _rec
from .units import DEG, G

QUANTITIES = ("acc", "gyro")           # what each sensor measures, a low- and a high-range part each
SI = {"acc": G, "gyro": DEG}                   # SI per g, per deg/s
SI_UNIT = {"acc": "m/s^2", "gyro": "rad/s"}
BITS = {"acc": (flags.ACC_LOW_SAT, flags.ACC_HIGH_SAT), "gyro": (flags.GYRO_LOW_SAT, flags.GYRO_HIGH_SAT)}
#: the high parts' offsets are tracked on samples whose low axes all read below this fraction
#: of the low part's range (slow enough that the parts' different bandwidths do not show)
TRACK_QUIET = 0.25

@dataclass(frozen=True)
class Fused:
    """Fused samples: acc (n, 2, 3) m/s^2 specific force and gyro (n, 2, 3) rad/s, each in its
    sensor's frame; flags (n, 2) uint16 (:mod:`armcapd.flags` part bits)."""

    acc: np.ndarray
    gyro: np.ndarray
    flags: np.ndarray


# --- JSON helpers ------------------------------------------------------------------------

def _array(d, key, shape, path, source):
    where = f"{source}: {path}.{key}"
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"{where}: missing")
    try:
        a = np.array(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected numbers of shape {shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise DataError(f"{where}: expected finite numbers of shape {shape}, got {d[key]!r}")
    return a


def _sensor_table(d, s, source, path):
    if not isinstance(d, dict) or s not in d or not isinstance(d[s], dict):
        raise DataError(f"{source}: {path + '.' if path else ''}{s}: missing table")
    return d[s]


# --- matching ----------------------------------------------------------------------------

class Matching:
    """Each high-range part onto its low-range partner's axes: low ~= M @ high + b (SI).

    ``M[s, k]`` (3x3) and ``b[s, k]`` (3, m/s^2 or rad/s) for sensor s (0 upper arm, 1 forearm)
    and kind k (0 acc, 1 gyro); identity and zero by default. ``quality[sensor][kind]`` is the
    fit's report (samples used, residual, excitation, whether the gain was fitted); the fit is
    calibration's, :func:`armcapd.estimate.matching.fit`.
    """

    def __init__(self, M=None, b=None, quality=None):
        self.M = np.tile(np.eye(3), (2, 2, 1, 1)) if M is None else np.array(M, dtype=np.float64)
        self.b = np.zeros((2, 2, 3)) if b is None else np.array(b, dtype=np.float64)
        self.quality = quality or {}
        if self.M.shape != (2, 2, 3, 3) or self.b.shape != (2, 2, 3):
            raise ValueError("Matching: M must be (2, 2, 3, 3) and b (2, 2, 3)")

    def to_dict(self) -> dict:
        out = {"units": dict(SI_UNIT)}
        for si, s in enumerate(SENSORS):
            out[s] = {}
            for ki, k in enumerate(QUANTITIES):
                out[s][k] = {"M": self.M[si, ki].tolist(), "b": self.b[si, ki].tolist()}
                if s in self.quality and k in self.quality[s]:
                    out[s][k]["quality"] = self.quality[s][k]
        return out

    @classmethod
    def from_dict(cls, d, source="matching") -> Matching:
        """Read what :meth:`to_dict` wrote; a bad entry raises DataError naming its key."""
        M, b, quality = np.empty((2, 2, 3, 3)), np.empty((2, 2, 3)), {}
        for si, s in enumerate(SENSORS):
            ts = _sensor_table(d, s, source, "matching")
            for ki, k in enumerate(QUANTITIES):
                tk = _sensor_table(ts, k, source, f"matching.{s}")
                M[si, ki] = _array(tk, "M", (3, 3), f"matching.{s}.{k}", source)
                b[si, ki] = _array(tk, "b", (3,), f"matching.{s}.{k}", source)
                if "quality" in tk:
                    quality.setdefault(s, {})[k] = tk["quality"]
        return cls(M, b, quality)


# --- corrections -------------------------------------------------------------------------

class Corrections:
    """Calibration's corrections, applied after fusion, per sensor, in SI:
    ``gyro = gyro_gain @ (fused_gyro - gyro_bias)`` (rad/s) and
    ``acc = acc_gain @ (fused_acc - acc_bias)`` (m/s^2), where acc_gain also brings the
    accelerometer onto the gyroscope's axes. Identity and zero by default.

    Arrays: ``gain`` (2 sensors, 2 kinds acc/gyro, 3, 3), ``bias`` (2, 2, 3).
    """

    KEYS = {"acc": ("acc_gain", "acc_bias"), "gyro": ("gyro_gain", "gyro_bias")}

    def __init__(self, gain=None, bias=None):
        self.gain = np.tile(np.eye(3), (2, 2, 1, 1)) if gain is None else np.array(gain, dtype=np.float64)
        self.bias = np.zeros((2, 2, 3)) if bias is None else np.array(bias, dtype=np.float64)
        if self.gain.shape != (2, 2, 3, 3) or self.bias.shape != (2, 2, 3):
            raise ValueError("Corrections: gain must be (2, 2, 3, 3) and bias (2, 2, 3)")

    def to_dict(self) -> dict:
        out = {"units": {"acc_bias": "m/s^2", "gyro_bias": "rad/s"}}
        for si, s in enumerate(SENSORS):
            out[s] = {}
            for ki, k in enumerate(QUANTITIES):
                gk, bk = self.KEYS[k]
                out[s][gk] = self.gain[si, ki].tolist()
                out[s][bk] = self.bias[si, ki].tolist()
        return out

    @classmethod
    def from_dict(cls, d, source="corrections") -> Corrections:
        """Read what :meth:`to_dict` wrote; a bad entry raises DataError naming its key."""
        gain, bias = np.empty((2, 2, 3, 3)), np.empty((2, 2, 3))
        for si, s in enumerate(SENSORS):
            ts = _sensor_table(d, s, source, "corrections")
            for ki, k in enumerate(QUANTITIES):
                gk, bk = cls.KEYS[k]
                gain[si, ki] = _array(ts, gk, (3, 3), f"corrections.{s}", source)
                bias[si, ki] = _array(ts, bk, (3,), f"corrections.{s}", source)
        return cls(gain, bias)


# --- fusion ------------------------------------------------------------------------------

#: Fusion.convert splits a block of at least this many samples over WORKERS threads.
PARALLEL_MIN = 100_000
WORKERS = max(1, min(4, os.cpu_count() or 1))


@functools.cache
def _pool():
    return ThreadPoolExecutor(WORKERS, thread_name_prefix="fusion")


class Fusion:
    """Converts counts (n, ch) into fused SI samples per the config's channel map.

    Counts are uint16 (uint32 for a converter of more than 16 bits); other integer arrays are
    range-checked and converted. ``matching`` is ignored (identity) when the config's ``fusion.match`` is false.
    """

    def __init__(self, config, matching=None, corrections=None):
        fu = config.section("fusion")
        if fu["blend"] >= fu["margin"]:
            raise ConfigError(config.path, [f"fusion.blend ({fu['blend']}) must be below "
                                            f"fusion.margin ({fu['margin']})"])
        self.config = config
        self.matching = matching if matching is not None and fu["match"] else Matching()
        self.corrections = corrections or Corrections()
        self.lo_frac = fu["margin"] - fu["blend"]
        self.hi_frac = fu["margin"]
        self.sat_frac = fu["saturation"]
        adc = config.adc
        self.cmax = (1 << adc["bits"]) - 1
        self.count_dtype = np.uint16 if adc["bits"] <= 16 else np.uint32
        v0, v1 = adc["volts"]
        self.n_channels = int(max(p.channels.max() for s in SENSORS
                                  for p in config.sensors[s].parts.values())) + 1
        # per part: SI = counts * scale + offset
        self._lin = {}
        for p in ("acc_low", "acc_high", "gyro_low", "gyro_high"):
            si = SI[p.split("_")[0]]
            parts = [config.sensors[s].parts[p] for s in SENSORS]
            chans = np.array([q.channels for q in parts])
            scale = np.array([(v1 - v0) / self.cmax / q.v_per_unit * si for q in parts])
            offset = np.array([(v0 - q.zero_v) / q.v_per_unit * si for q in parts])
            self._lin[p] = (chans, scale, offset)
        self.ints, self.par = self._pack()
        #: the reconstruction's parameters and its state (carried over the blocks :meth:`step`
        #: fuses: one Fusion per stream of samples)
        self.rpar = _rec.make_params(self.corrections.gain @ self.matching.M,
                                     _rec.MAX_GAP if fu["reconstruct"] else 0, config.rate_hz)
        self.rstate = _rec.new_state()
        #: the high parts' drift, tracked over the blocks :meth:`step` fuses
        self.track = np.zeros((2, 2, N_TRACK))
        if fu["track_s"] > 0.0 and matching is not None and fu["match"]:
            self.track[:, :, TR_GAIN] = 1.0 / (fu["track_s"] * config.rate_hz)
        self.track[:, :, TR_QUIET] = TRACK_QUIET
        self._untracked = np.zeros((2, 2, N_TRACK))
        #: fuse()'s arguments between the counts and the outputs but the tracking's, then
        #: reconstruct()'s last two, then the tracking's (the stream's)
        self.kernel_args = (self.ints, self.par, self.lo_frac, self.hi_frac, self.sat_frac, self.cmax,
                            self.rpar, self.rstate, self.track)

    def _pack(self):
        ints = np.zeros((2, 2, N_INT), dtype=np.int64)
        par = np.zeros((2, 2, N_PAR))
        for si, s in enumerate(SENSORS):
            for ki, k in enumerate(QUANTITIES):
                parts = self.config.sensors[s].parts
                for pname, ch, sc, of, rg in ((f"{k}_low", CH_LO, SC_LO, OF_LO, RNG_LO),
                                              (f"{k}_high", CH_HI, SC_HI, OF_HI, RNG_HI)):
                    chans, scale, offset = self._lin[pname]
                    ints[si, ki, ch:ch + 3] = chans[si]
                    par[si, ki, sc:sc + 3] = scale[si]
                    par[si, ki, of:of + 3] = offset[si]
                    par[si, ki, rg] = parts[pname].range * SI[k]
                ints[si, ki, BIT_LO], ints[si, ki, BIT_HI] = BITS[k]
                par[si, ki, MAT_M:MAT_M + 9] = self.matching.M[si, ki].ravel()
                par[si, ki, VEC_B:VEC_B + 3] = self.matching.b[si, ki]
                par[si, ki, MAT_G:MAT_G + 9] = self.corrections.gain[si, ki].ravel()
                par[si, ki, VEC_BIAS:VEC_BIAS + 3] = self.corrections.bias[si, ki]
        return ints, par

    def _check(self, counts):
        if not (isinstance(counts, np.ndarray) and counts.dtype == self.count_dtype
                and counts.ndim == 2 and counts.flags.c_contiguous):
            a = np.asarray(counts)
            if a.ndim != 2 or a.dtype.kind not in "ui" or (a.size and (a.min() < 0 or a.max() > self.cmax)):
                raise DataError(f"counts must be (n, channels) integers in 0..{self.cmax}, "
                                f"got {a.dtype} of shape {a.shape}")
            counts = np.ascontiguousarray(a, dtype=self.count_dtype)
        if counts.shape[1] < self.n_channels:
            raise DataError(f"counts have {counts.shape[1]} channels, the config uses "
                            f"channels up to {self.n_channels - 1}")
        return counts

    def convert(self, counts) -> Fused:
        """Fuse counts (n, ch) into a :class:`Fused` (new arrays), with the matching as it is
        (nothing tracked: what the calibration fits see); a long recording is split over a
        few threads (the kernel releases the GIL)."""
        counts = self._check(counts)
        n = len(counts)
        out = Fused(np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2), dtype=np.uint16))
        if n < PARALLEL_MIN:
            self.convert_into(counts, out.acc, out.gyro, out.flags)
            return out
        edges = np.linspace(0, n, WORKERS + 1).astype(np.int64)
        jobs = [_pool().submit(self.convert_into, counts[a:b], out.acc[a:b], out.gyro[a:b],
                               out.flags[a:b]) for a, b in zip(edges[:-1], edges[1:])]
        for j in jobs:
            j.result()
        return out

    def step(self, counts) -> Fused:
        """:meth:`convert` with the high parts' drift tracked, then the reconstruction of
        clipped samples (:mod:`armcapd.reconstruct`), in stream order: the pipeline's fusion
        stage, for consecutive blocks of one stream."""
        counts = self._check(counts)
        n = len(counts)
        f = Fused(np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2), dtype=np.uint16))
        fuse(counts, *self.kernel_args[:6], self.track, f.acc, f.gyro, f.flags)
        _rec.reconstruct(counts, *self.kernel_args[:2], self.sat_frac, self.cmax, f.acc, f.gyro,
                         f.flags, self.rpar, self.rstate)
        return f

    def convert_into(self, counts, acc, gyro, flags):
        """Fuse counts (n, ch) of ``count_dtype``, C-contiguous, into preallocated acc, gyro (>= n, 2, 3)
        float64 and flags (>= n, 2) uint16, without checks or allocation (the live path)."""
        fuse(counts, *self.kernel_args[:6], self._untracked, acc, gyro, flags)

    def parts(self, counts) -> dict:
        """Each part's physical values, SI, in its own axes (no matching, blending or
        corrections): {"acc_low", "acc_high": (n, 2, 3) m/s^2, "gyro_low", "gyro_high": rad/s}."""
        counts = self._check(counts)
        names = list(self._lin)
        out = np.empty((len(names), len(counts), 2, 3))
        convert_parts(counts, *(np.array([self._lin[p][a] for p in names]) for a in range(3)), out)
        return dict(zip(names, out))
