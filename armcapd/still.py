"""The still statistic: one test, trailing (causal: the estimator kernel, the guided
calibration's steps) or centred (offline: the protocol's windows, the high/low matching fit, the
free-motion calibration's stills).

A sensor is still at a sample over a window of ``nwin`` samples when every rate in the window is
within ``gthr`` of what it reads at rest, ``|w - b| < gthr`` (rad/s), and the mean specific force
over the window is ``g_ref`` in magnitude within ``athr``, ``||mean f| - g_ref| < athr``
(m/s^2). The rest levels ``b`` (gyro bias) and ``g_ref`` are the caller's: the estimator's
tare (before it, the window's own mean rate), or
:func:`armcapd.estimate.windows.rest_levels` on uncalibrated data.

- trailing: the window ends at the sample, ``k - nwin + 1 .. k``; the first ``nwin - 1``
  samples have no full window and are not still. A trailing still run ``[a, b)`` is a still
  that began at ``a - nwin + 1`` (every sample of its first window was calm): causal users
  place a still (and the end of the motion before it) there, not where it was detected;
- centred: the window ``k - nwin // 2 .. k + nwin - nwin // 2 - 1``, which is the trailing
  window of sample ``k + centre_shift(nwin)``: a trailing still run ``[a, b)`` is the centred
  run ``[a - centre_shift(nwin), b - centre_shift(nwin))``. Samples whose window reaches past
  either end of the data are not still.

Arrays: gyro, acc (n, 2, 3) or (n, 3) (one sensor) in the sensor frames, SI; masks per sensor.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd.units import G


def centre_shift(nwin: int) -> int:
    """Samples from a centred window's sample to the last sample of its window."""
    return (int(nwin) - 1) // 2


@njit(cache=True, nogil=True, _nrt=False)
def rate_calm(w0, w1, w2, gthr2):
    """One sensor's rate deviation (w0, w1, w2) rad/s from its rest level below the threshold
    (gthr2 its square)."""
    return w0 * w0 + w1 * w1 + w2 * w2 < gthr2


@njit(cache=True, nogil=True, _nrt=False)
def gravity_level(s0, s1, s2, nwin, g_ref, athr):
    """The mean specific force (the sums s0, s1, s2 over nwin samples, m/s^2) within athr of
    g_ref in magnitude."""
    m0, m1, m2 = s0 / nwin, s1 / nwin, s2 / nwin
    return abs(math.sqrt(m0 * m0 + m1 * m1 + m2 * m2) - g_ref) < athr


@njit(cache=True, nogil=True)
def _trailing(gyro, acc, bias, g_ref, nwin, gthr, athr, out):
    n, ns = gyro.shape[0], gyro.shape[1]
    gthr2 = gthr * gthr
    for s in range(ns):
        calm = 0
        s0 = s1 = s2 = 0.0
        for k in range(n):
            w0, w1, w2 = gyro[k, s, 0] - bias[s, 0], gyro[k, s, 1] - bias[s, 1], gyro[k, s, 2] - bias[s, 2]
            calm = calm + 1 if rate_calm(w0, w1, w2, gthr2) else 0
            s0 += acc[k, s, 0]
            s1 += acc[k, s, 1]
            s2 += acc[k, s, 2]
            if k >= nwin:
                s0 -= acc[k - nwin, s, 0]
                s1 -= acc[k - nwin, s, 1]
                s2 -= acc[k - nwin, s, 2]
            out[k, s] = k >= nwin - 1 and calm >= nwin and gravity_level(s0, s1, s2, nwin,
                                                                         g_ref[s], athr)


def _args(gyro, acc, bias, g_ref):
    gyro = np.asarray(gyro, np.float64)
    one = gyro.ndim == 2
    gyro = np.ascontiguousarray(gyro[:, None] if one else gyro)
    acc = np.asarray(acc, np.float64)
    acc = np.ascontiguousarray(acc[:, None] if one else acc)
    ns = gyro.shape[1]
    bias = np.zeros((ns, 3)) if bias is None else np.asarray(bias, np.float64).reshape(ns, 3)
    g_ref = np.broadcast_to(np.asarray(g_ref, np.float64), (ns,)).copy()
    return gyro, acc, bias, g_ref, one


def trailing(gyro, acc, nwin, gthr, athr, bias=None, g_ref=G) -> np.ndarray:
    """(n, sensors) bool (or (n,) for (n, 3) inputs): each sensor still over the trailing
    window of ``nwin`` samples; gthr rad/s, athr m/s^2; ``bias`` (sensors, 3) rad/s and
    ``g_ref`` (scalar or (sensors,)) m/s^2 the rest levels."""
    gyro, acc, bias, g_ref, one = _args(gyro, acc, bias, g_ref)
    out = np.zeros(gyro.shape[:2], bool)
    _trailing(gyro, acc, bias, g_ref, max(int(nwin), 1), float(gthr), float(athr), out)
    return out[:, 0] if one else out


def centred(gyro, acc, nwin, gthr, athr, bias=None, g_ref=G) -> np.ndarray:
    """:func:`trailing` over the centred window (the same statistic, ``centre_shift(nwin)``
    samples earlier)."""
    tr = trailing(gyro, acc, nwin, gthr, athr, bias, g_ref)
    sh = centre_shift(max(int(nwin), 1))
    out = np.zeros_like(tr)
    out[:len(tr) - sh] = tr[sh:]
    return out
