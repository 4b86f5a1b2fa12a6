"""The numba kernel of fusion: counts -> SI, low/high blend, matching, corrections, flags.

A pure function on arrays, for whole recordings and for the live daemon's 1-10 sample blocks
alike. Its parameters come packed in two arrays (few arguments keep the per-call cost small);
:mod:`armcapd.fusion` builds them from the config.

``ints[s, k]`` (int64, sensor s = 0 upper arm / 1 forearm, kind k = 0 acc / 1 gyro):
``[chan_low x y z, chan_high x y z, flag_low_sat, flag_high_sat]``.

``par[s, k]`` (float64, SI: m/s^2 or rad/s), at the offsets below:
per part, value = counts * scale + offset (each part in its own axes); the parts' ranges; the
matching (low ~= M @ high + b); the corrections (out = G @ (fused - bias)).

``track[s, k]`` (float64, in and out): the high part's offset as it has drifted since the
matching, ``d`` (3, SI, in the low part's axes: low ~= M @ high + b + d), then the tracking's
gain per sample (0: off) and the quiet limit (a fraction of the low part's range): ``d``
follows ``low - (M @ high + b)`` on every sample whose low axes all read within the limit
(no rail, the high part not saturated), a first-order filter of that gain.
"""

import numpy as np
from numba import njit

# offsets into par[s, k]
SC_LO, OF_LO, SC_HI, OF_HI = 0, 3, 6, 9
RNG_LO, RNG_HI = 12, 13
MAT_M, VEC_B = 14, 23
MAT_G, VEC_BIAS = 26, 35
N_PAR = 38

# offsets into track[s, k]
TR_D, TR_GAIN, TR_QUIET = 0, 3, 4
N_TRACK = 5

# offsets into ints[s, k]
CH_LO, CH_HI, BIT_LO, BIT_HI = 0, 3, 6, 7
N_INT = 8


@njit(cache=True, nogil=True)
def fuse(counts, ints, par, lo_frac, hi_frac, sat_frac, cmax, track, acc, gyro, flags):
    """Fuse counts (n, ch) uint16 into acc, gyro (n, 2, 3) float64 and flags (n, 2) uint16,
    the high parts' drift tracked in ``track`` (2, 2, N_TRACK), in place (see the module's doc).

    Per axis the low part is used while |low| <= lo_frac * range_low, the matched high part from
    hi_frac * range_low on (or where the low channel sits on an ADC rail), linearly blended in
    between. A high part is saturated where an axis reaches sat_frac * range_high or a rail;
    the low bit is set where the high part contributes to any axis, the high bit where a
    saturated high part contributes. Outputs are written in place.
    """
    n = counts.shape[0]
    f = np.empty(3)
    lows = np.empty(3)
    hms = np.empty(3)
    for i in range(n):
        for s in range(2):
            fl = 0
            for k in range(2):
                r_lo = par[s, k, RNG_LO]
                a_lo = lo_frac * r_lo
                a_hi = hi_frac * r_lo
                inv_band = 1.0 / (a_hi - a_lo)
                lim_hi = sat_frac * par[s, k, RNG_HI]
                c0 = counts[i, ints[s, k, CH_HI]]
                c1 = counts[i, ints[s, k, CH_HI + 1]]
                c2 = counts[i, ints[s, k, CH_HI + 2]]
                h0 = c0 * par[s, k, SC_HI] + par[s, k, OF_HI]
                h1 = c1 * par[s, k, SC_HI + 1] + par[s, k, OF_HI + 1]
                h2 = c2 * par[s, k, SC_HI + 2] + par[s, k, OF_HI + 2]
                high_sat = (c0 == 0 or c0 == cmax or c1 == 0 or c1 == cmax or c2 == 0 or c2 == cmax
                            or abs(h0) >= lim_hi or abs(h1) >= lim_hi or abs(h2) >= lim_hi)
                used = False
                quiet = not high_sat
                a_q = track[s, k, TR_QUIET] * r_lo
                for j in range(3):
                    c = counts[i, ints[s, k, CH_LO + j]]
                    low = c * par[s, k, SC_LO + j] + par[s, k, OF_LO + j]
                    m = MAT_M + 3 * j
                    hm = (par[s, k, m] * h0 + par[s, k, m + 1] * h1 + par[s, k, m + 2] * h2
                          + par[s, k, VEC_B + j] + track[s, k, TR_D + j])
                    lows[j] = low
                    hms[j] = hm
                    a = abs(low)
                    if c == 0 or c == cmax or a > a_q:
                        quiet = False
                    if c == 0 or c == cmax or a >= a_hi:
                        v = hm
                        used = True
                    elif a <= a_lo:
                        v = low
                    else:
                        w = (a_hi - a) * inv_band
                        v = w * low + (1.0 - w) * hm
                        used = True
                    f[j] = v - par[s, k, VEC_BIAS + j]
                gain = track[s, k, TR_GAIN]
                if quiet and gain > 0.0:
                    for j in range(3):
                        track[s, k, TR_D + j] += gain * (lows[j] - hms[j])
                out = acc if k == 0 else gyro
                for j in range(3):
                    g = MAT_G + 3 * j
                    out[i, s, j] = par[s, k, g] * f[0] + par[s, k, g + 1] * f[1] + par[s, k, g + 2] * f[2]
                if used:
                    fl |= ints[s, k, BIT_LO]
                    if high_sat:
                        fl |= ints[s, k, BIT_HI]
            flags[i, s] = fl


@njit(cache=True, nogil=True)
def convert_parts(counts, chans, scale, offset, out):
    """Every part's values in its own axes: ``out[p, i, s, j] = counts[i, chans[p, s, j]] *
    scale[p, s, j] + offset[p, s, j]`` (p a part, s a sensor, j an axis); out (P, n, 2, 3)."""
    n = counts.shape[0]
    for p in range(chans.shape[0]):
        for i in range(n):
            for s in range(2):
                for j in range(3):
                    out[p, i, s, j] = counts[i, chans[p, s, j]] * scale[p, s, j] + offset[p, s, j]
