"""The numba kernel of fusion: counts -> SI, low/high blend, matching, corrections, flags.

A pure function on arrays, for whole recordings and for the live daemon's 1-10 sample blocks
alike. Its parameters come packed in two arrays (few arguments keep the per-call cost small);
:mod:`armcapd.fusion` builds them from the config.

``ints[s, k]`` (int64, sensor s = 0 upper arm / 1 forearm, kind k = 0 acc / 1 gyro):
``[chan_low x y z, chan_high x y z, flag_low_sat, flag_high_sat]``.

``par[s, k]`` (float64, SI: m/s^2 or rad/s), at the offsets below:
per part, value = counts * scale + offset (each part in its own axes); the parts' ranges; the
matching (low ~= M @ high + b); the corrections (out = G @ (fused - bias)).
"""

import numpy as np
from numba import njit

# offsets into par[s, k]
SC_LO, OF_LO, SC_HI, OF_HI = 0, 3, 6, 9
RNG_LO, RNG_HI = 12, 13
MAT_M, VEC_B = 14, 23
MAT_G, VEC_BIAS = 26, 35
N_PAR = 38

# offsets into ints[s, k]
CH_LO, CH_HI, BIT_LO, BIT_HI = 0, 3, 6, 7
N_INT = 8


@njit(cache=True, nogil=True)
def fuse(counts, ints, par, lo_frac, hi_frac, sat_frac, cmax, acc, gyro, flags):
    """Fuse counts (n, ch) uint16 into acc, gyro (n, 2, 3) float64 and flags (n, 2) uint16.

    Per axis the low part is used while |low| <= lo_frac * range_low, the matched high part from
    hi_frac * range_low on (or where the low channel sits on an ADC rail), linearly blended in
    between. A high part is saturated where an axis reaches sat_frac * range_high or a rail;
    the low bit is set where the high part contributes to any axis, the high bit where a
    saturated high part contributes. Outputs are written in place.
    """
    n = counts.shape[0]
    low = np.empty(3)
    hm = np.empty(3)
    f = np.empty(3)
    for i in range(n):
        for s in range(2):
            fl = 0
            for k in range(2):
                p = par[s, k]
                q = ints[s, k]
                r_lo = p[RNG_LO]
                lim_hi = sat_frac * p[RNG_HI]
                high_sat = False
                rail_lo = 0
                for j in range(3):
                    c = counts[i, q[CH_LO + j]]
                    low[j] = c * p[SC_LO + j] + p[OF_LO + j]
                    if c == 0 or c == cmax:
                        rail_lo |= 1 << j
                    c = counts[i, q[CH_HI + j]]
                    h = c * p[SC_HI + j] + p[OF_HI + j]
                    f[j] = h
                    if c == 0 or c == cmax or abs(h) >= lim_hi:
                        high_sat = True
                for j in range(3):
                    m = MAT_M + 3 * j
                    hm[j] = p[m] * f[0] + p[m + 1] * f[1] + p[m + 2] * f[2] + p[VEC_B + j]
                used = False
                a_lo = lo_frac * r_lo
                a_hi = hi_frac * r_lo
                for j in range(3):
                    a = abs(low[j])
                    if (rail_lo >> j) & 1 or a >= a_hi:
                        f[j] = hm[j]
                        used = True
                    elif a <= a_lo:
                        f[j] = low[j]
                    else:
                        w = (a_hi - a) / (a_hi - a_lo)
                        f[j] = w * low[j] + (1.0 - w) * hm[j]
                        used = True
                out = acc if k == 0 else gyro
                for j in range(3):
                    f[j] -= p[VEC_BIAS + j]
                for j in range(3):
                    g = MAT_G + 3 * j
                    out[i, s, j] = p[g] * f[0] + p[g + 1] * f[1] + p[g + 2] * f[2]
                if used:
                    fl |= q[BIT_LO]
                    if high_sat:
                        fl |= q[BIT_HI]
            flags[i, s] = fl
