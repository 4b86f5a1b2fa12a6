"""Conversion and low/high-range fusion: ADC counts -> SI units in each sensor's frame, and flags.

Counts -> volts (``adc.volts`` over ``0 .. 2^bits - 1``) -> the part's unit, ``(V - zero_v) /
v_per_unit`` (g or deg/s) -> SI (m/s^2, rad/s). A sensor's frame is its low-range gyroscope's
axes. Each high-range part is brought onto its low-range partner's axes by a :class:`Matching`
(low ~= M @ high + b); per axis the low part is used up to ``(margin - blend) * range``, the
matched high part from ``margin * range`` on, linearly blended in between. :class:`Corrections`
from calibration (biases, gains, the accelerometer onto the gyroscope's axes) are applied last.
Flags per sample and sensor: ``*_LOW_SAT`` where the high part contributes to an axis (a low
axis past the band's start, or on an ADC rail), ``*_HIGH_SAT`` where it does while one of its
axes is past ``fusion.saturation * range`` or on a rail (data invalid).
Nothing here knows of the arm. Sensor index 0 is the upper arm, 1 the forearm.
"""

from __future__ import annotations

import functools
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import flags as F
from .config import SENSORS
from .errors import ConfigError, DataError
from .fusion_kernels import (BIT_HI, BIT_LO, CH_HI, CH_LO, MAT_G, MAT_M, N_INT, N_PAR, OF_HI,
                             OF_LO, RNG_HI, RNG_LO, SC_HI, SC_LO, VEC_B, VEC_BIAS, convert_parts,
                             fuse)
from . import reconstruct as _rec
from .units import DEG, G

log = logging.getLogger("armcapd.fusion")

KINDS = ("acc", "gyro")
SI = {"acc": G, "gyro": DEG}                   # SI per g, per deg/s
SI_UNIT = {"acc": "m/s^2", "gyro": "rad/s"}
BITS = {"acc": (F.ACC_LOW_SAT, F.ACC_HIGH_SAT), "gyro": (F.GYRO_LOW_SAT, F.GYRO_HIGH_SAT)}

# Matching.fit: the gain fit needs this many samples, this excitation (the weakest direction's
# standard deviation, as a fraction of the low part's range) and this standard error of M;
# the offset is taken from at least FIT_MIN_STILL still samples, and modelled as piecewise
# linear in time (knots FIT_DRIFT_KNOT_S apart) while M is fitted.
FIT_MIN_SAMPLES = 1000
FIT_MIN_EXCITATION = 0.02
FIT_MAX_GAIN_SE = 5e-3
FIT_MIN_STILL = 200
FIT_DRIFT_KNOT_S = 10.0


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
    fit's report (samples used, residual, excitation, whether the gain was fitted).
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
            for ki, k in enumerate(KINDS):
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
            for ki, k in enumerate(KINDS):
                tk = _sensor_table(ts, k, source, f"matching.{s}")
                M[si, ki] = _array(tk, "M", (3, 3), f"matching.{s}.{k}", source)
                b[si, ki] = _array(tk, "b", (3,), f"matching.{s}.{k}", source)
                if "quality" in tk:
                    quality.setdefault(s, {})[k] = tk["quality"]
        return cls(M, b, quality)

    @classmethod
    def fit(cls, config, counts, still_mask=None) -> Matching:
        """Fit every sensor's and kind's M and b from a dump's counts (n, ch), offline.

        M is fitted by least squares of the high part on the low part (the less noisy one) over
        the samples where both are in range (the low part below ``(margin - blend) * range``),
        then inverted; b from the still samples (``still_mask`` (n,) or (n, 2) bool, or found
        from the low parts with the config's ``[still]`` thresholds), else from the intercept.
        With too few samples or too little excitation the gain is refused: M stays identity,
        only b is matched, and ``quality[...]["gain_fitted"]`` is False with the reason.
        """
        fu = Fusion(config)
        parts = fu.parts(counts)
        n = len(parts["acc_low"])
        still = _still(config, parts) if still_mask is None else np.asarray(still_mask, dtype=bool)
        if still.shape == (n,):
            still = np.repeat(still[:, None], 2, axis=1)
        if still.shape != (n, 2):
            raise ValueError(f"still_mask must be ({n},) or ({n}, 2), got {still.shape}")
        rails = _rails(config, counts)
        lo_frac = fu.lo_frac
        t = np.arange(n) / config.rate_hz
        M, b, quality = np.tile(np.eye(3), (2, 2, 1, 1)), np.zeros((2, 2, 3)), {}
        for si, s in enumerate(SENSORS):
            for ki, k in enumerate(KINDS):
                sens = config.sensors[s].parts
                low, high = parts[f"{k}_low"][:, si], parts[f"{k}_high"][:, si]
                r_lo = sens[f"{k}_low"].range * SI[k]
                r_hi = sens[f"{k}_high"].range * SI[k]
                ok = (np.all(np.abs(low) <= lo_frac * r_lo, axis=1)
                      & np.all(np.abs(high) < fu.sat_frac * r_hi, axis=1)
                      & ~rails[f"{k}_low"][:, si] & ~rails[f"{k}_high"][:, si])
                M[si, ki], b[si, ki], q = _fit_one(low[ok], high[ok], t[ok], still[ok, si],
                                                   _noise_cov(low, still[:, si]), r_lo)
                q = {"unit": SI_UNIT[k], **q}
                if not q["gain_fitted"]:
                    log.warning("matching %s %s: gain not fitted (%s)", s, k, q["reason"])
                quality.setdefault(s, {})[k] = q
        return cls(M, b, quality)


def _fit_one(low, high, t, still, noise_cov, r_lo):
    """M, b and the report for one part pair: low, high (n, 3) SI where both are in range,
    t (n,) their times (s), still (n,) bool, noise_cov (3, 3) the low part's noise covariance."""
    n = len(low)
    q = {"samples": int(n), "still_samples": int(still.sum())}
    exc = float(np.sqrt(max(np.linalg.eigvalsh(np.cov(low.T) - noise_cov).min(), 0.0))) if n >= 4 else 0.0
    q["excitation"] = exc
    M = np.eye(3)
    reason = ""
    if n < FIT_MIN_SAMPLES:
        reason = f"{n} samples in range, {FIT_MIN_SAMPLES} needed"
    elif exc < FIT_MIN_EXCITATION * r_lo:
        reason = (f"excitation {exc:.4g} (weakest direction's std) below "
                  f"{FIT_MIN_EXCITATION * r_lo:.4g}: move about every axis")
    else:
        H, c, res = _gain_fit(low, high, t, noise_cov)
        se = float(np.sqrt(np.mean(res ** 2, axis=0)).max() / (np.sqrt(n) * exc))
        q["gain_se"] = se
        if se > FIT_MAX_GAIN_SE:
            reason = f"gain standard error {se:.2g} above {FIT_MAX_GAIN_SE:g}: too little excitation"
        else:
            M = np.linalg.inv(H)
            b_int = -M @ c
    q["gain_fitted"] = not reason
    if reason:
        q["reason"] = reason
    if still.sum() >= FIT_MIN_STILL:
        b = np.mean(low[still] - high[still] @ M.T, axis=0)
        q["offset_from"] = "still"
    elif not reason:
        b = b_int
        q["offset_from"] = "intercept"
    elif n:
        b = np.mean(low - high, axis=0)
        q["offset_from"] = "mean"
    else:
        b = np.zeros(3)
        q["offset_from"] = "none"
    if n:
        q["residual_rms"] = np.sqrt(np.mean((low - high @ M.T - b) ** 2, axis=0)).tolist()
    return M, b, q


def _gain_fit(low, high, t, noise_cov):
    """Least squares of high ~= H @ low + c(t), c piecewise linear in t with knots every
    FIT_DRIFT_KNOT_S (it absorbs both parts' bias drift, which would otherwise leak into H), the
    low part's noise covariance taken out of the normal equations (so that noise does not shrink
    H). Returns H (3, 3), the mean offset c (3,) and the residuals (n, 3)."""
    n = len(low)
    u = (t - t[0]) / FIT_DRIFT_KNOT_S
    j = np.floor(u).astype(np.int64)
    f = u - j
    K = int(j[-1]) + 2
    w0, w1 = 1.0 - f, f

    def onto_knots(x):                              # (n, m) -> (K, m): basis^T @ x
        return np.stack([np.bincount(j, x[:, a] * w0, K) + np.bincount(j + 1, x[:, a] * w1, K)
                         for a in range(x.shape[1])], axis=1)

    BB = np.diag(np.bincount(j, w0 * w0, K) + np.bincount(j + 1, w1 * w1, K))
    off = np.bincount(j, w0 * w1, K)[:-1]
    BB += np.diag(off, 1) + np.diag(off, -1)
    LB = onto_knots(low).T
    N = np.block([[low.T @ low - n * noise_cov, LB], [LB.T, BB]])
    R = np.vstack([low.T @ high, onto_knots(high)])
    sol = np.linalg.lstsq(N, R, rcond=None)[0]
    H, ck = sol[:3].T, sol[3:]
    c_t = w0[:, None] * ck[j] + w1[:, None] * ck[j + 1]
    return H, c_t.mean(axis=0), high - low @ H.T - c_t


def _noise_cov(x, still):
    """(3, 3) white-noise covariance of x (n, 3) from consecutive still samples (half the
    covariance of their differences); zero with fewer than FIT_MIN_STILL pairs."""
    pair = still[1:] & still[:-1]
    if pair.sum() < FIT_MIN_STILL:
        return np.zeros((3, 3))
    d = np.diff(x, axis=0)[pair]
    return d.T @ d / (2 * len(d))


def _rails(config, counts):
    """{part: (n, 2, 3) bool} where a channel sits on an ADC rail."""
    cmax = (1 << config.adc["bits"]) - 1
    out = {}
    for p in ("acc_low", "acc_high", "gyro_low", "gyro_high"):
        ch = np.array([config.sensors[s].parts[p].channels for s in SENSORS])
        c = counts[:, ch]
        out[p] = np.any((c == 0) | (c == cmax), axis=2)
    return out


def _still(config, parts):
    """(n, 2) bool: each sensor still by its low parts, over ``still.window_s``: the gyroscope's
    spread and its mean (less its bias: the median over the quiet samples) below
    ``still.gyro_dps``, and ||a| - 1 g| below ``still.acc_g``."""
    st = config.section("still")
    win = max(1, int(round(st["window_s"] * config.rate_hz)))

    def mean(x):                                   # centred moving mean along axis 0, edges held
        n, h = len(x), win // 2
        if n < win:
            return np.broadcast_to(x.mean(axis=0), x.shape)
        c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
        out = np.empty_like(x)
        out[h:n - win + h + 1] = (c[win:] - c[:-win]) / win
        out[:h] = out[h]
        out[n - win + h + 1:] = out[n - win + h]
        return out

    w = parts["gyro_low"]
    spread = np.sqrt(np.maximum(mean(w ** 2) - mean(w) ** 2, 0.0).sum(axis=2))
    quiet = ((spread < 0.5 * st["gyro_dps"] * DEG)
             & (mean(np.abs(np.linalg.norm(parts["acc_low"], axis=2) - G)) < st["acc_g"] * G))
    still = np.zeros_like(quiet)
    for i in range(2):
        if quiet[:, i].any():
            bias = np.median(w[quiet[:, i], i], axis=0)
            still[:, i] = quiet[:, i] & (np.linalg.norm(mean(w[:, i] - bias), axis=1)
                                         < st["gyro_dps"] * DEG)
    return still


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
            for ki, k in enumerate(KINDS):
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
            for ki, k in enumerate(KINDS):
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
        #: fuse()'s arguments between the counts and the outputs, then reconstruct()'s last two
        self.kernel_args = (self.ints, self.par, self.lo_frac, self.hi_frac, self.sat_frac, self.cmax,
                            self.rpar, self.rstate)

    def _pack(self):
        ints = np.zeros((2, 2, N_INT), dtype=np.int64)
        par = np.zeros((2, 2, N_PAR))
        for si, s in enumerate(SENSORS):
            for ki, k in enumerate(KINDS):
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
        """Fuse counts (n, ch) into a :class:`Fused` (new arrays); a long recording is split
        over a few threads (the kernel releases the GIL)."""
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
        """:meth:`convert`, then the reconstruction of clipped samples (:mod:`armcapd.reconstruct`),
        in stream order: the pipeline's fusion stage, for consecutive blocks of one stream."""
        counts = self._check(counts)
        f = self.convert(counts)
        _rec.reconstruct(counts, *self.kernel_args[:2], self.sat_frac, self.cmax, f.acc, f.gyro,
                         f.flags, self.rpar, self.rstate)
        return f

    def convert_into(self, counts, acc, gyro, flags):
        """Fuse counts (n, ch) of ``count_dtype``, C-contiguous, into preallocated acc, gyro (>= n, 2, 3)
        float64 and flags (>= n, 2) uint16, without checks or allocation (the live path)."""
        fuse(counts, *self.kernel_args[:6], acc, gyro, flags)

    def parts(self, counts) -> dict:
        """Each part's physical values, SI, in its own axes (no matching, blending or
        corrections): {"acc_low", "acc_high": (n, 2, 3) m/s^2, "gyro_low", "gyro_high": rad/s}."""
        counts = self._check(counts)
        names = list(self._lin)
        out = np.empty((len(names), len(counts), 2, 3))
        convert_parts(counts, *(np.array([self._lin[p][a] for p in names]) for a in range(3)), out)
        return dict(zip(names, out))
