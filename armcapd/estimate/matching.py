"""The high/low matching fit: each high-range part onto its low-range partner's axes.

Fits the :class:`armcapd.fusion.Matching` fusion applies (``low ~= M @ high + b``, SI, per
sensor and kind) from a dump's counts, offline: M by least squares over the samples where both
parts are in range, b from the stills. Frames: each part's own axes (the low part's are the
sensor's frame for the gyroscope).
"""

from __future__ import annotations

import logging

import numpy as np

from armcapd.config import SENSORS
from armcapd.fusion import QUANTITIES, SI, SI_UNIT, Fusion, Matching
from armcapd.still import centred
from armcapd.units import DEG, G

from .windows import rest_levels

log = logging.getLogger("armcapd.matching")

# fit: the gain fit needs this many samples, this excitation (the weakest direction's
# standard deviation, as a fraction of the low part's range) and this standard error of M;
# the offset is taken from at least FIT_MIN_STILL still samples, and modelled as piecewise
# linear in time (knots FIT_DRIFT_KNOT_S apart) while M is fitted.
FIT_MIN_SAMPLES = 1000
FIT_MIN_EXCITATION = 0.02
FIT_MAX_GAIN_SE = 5e-3
FIT_MIN_STILL = 200
FIT_DRIFT_KNOT_S = 10.0


def fit(config, counts, still_mask=None, exclude=None) -> Matching:
    """Fit every sensor's and kind's M and b from a dump's counts (n, ch), offline.

    M is fitted by least squares of the high part on the low part (the less noisy one) over
    the samples where both are in range (the low part below ``(margin - blend) * range``),
    then inverted; b from the still samples (``still_mask`` (n,) or (n, 2) bool, or found
    from the low parts with the config's ``[still]`` thresholds), else from the intercept.
    With too few samples or too little excitation the gain is refused: M stays identity,
    only b is matched, and ``quality[...]["gain_fitted"]`` is False with the reason.
    ``exclude`` (n,) bool: samples left out of every fit (where a part saturated or clipped);
    ``quality[...]["left_out"]`` counts those that would have been used.
    """
    fu = Fusion(config)
    parts = fu.parts(counts)
    n = len(parts["acc_low"])
    still = _still(config, parts) if still_mask is None else np.asarray(still_mask, dtype=bool)
    if still.shape == (n,):
        still = np.repeat(still[:, None], 2, axis=1)
    if still.shape != (n, 2):
        raise ValueError(f"still_mask must be ({n},) or ({n}, 2), got {still.shape}")
    exclude = np.zeros(n, bool) if exclude is None else np.asarray(exclude, dtype=bool)
    if exclude.shape != (n,):
        raise ValueError(f"exclude must be ({n},), got {exclude.shape}")
    rails = _rails(config, counts)
    lo_frac = fu.lo_frac
    t = np.arange(n) / config.rate_hz
    M, b, quality = np.tile(np.eye(3), (2, 2, 1, 1)), np.zeros((2, 2, 3)), {}
    for si, s in enumerate(SENSORS):
        for ki, k in enumerate(QUANTITIES):
            sens = config.sensors[s].parts
            low, high = parts[f"{k}_low"][:, si], parts[f"{k}_high"][:, si]
            r_lo = sens[f"{k}_low"].range * SI[k]
            r_hi = sens[f"{k}_high"].range * SI[k]
            ok = (np.all(np.abs(low) <= lo_frac * r_lo, axis=1)
                  & np.all(np.abs(high) < fu.sat_frac * r_hi, axis=1)
                  & ~rails[f"{k}_low"][:, si] & ~rails[f"{k}_high"][:, si])
            left_out = int((ok & exclude).sum())
            ok &= ~exclude
            M[si, ki], b[si, ki], q = _fit_one(low[ok], high[ok], t[ok], still[ok, si],
                                               _noise_cov(low, still[:, si]), r_lo)
            q = {"unit": SI_UNIT[k], **q, "left_out": left_out}
            if not q["gain_fitted"]:
                log.warning("matching %s %s: gain not fitted (%s)", s, k, q["reason"])
            quality.setdefault(s, {})[k] = q
    return Matching(M, b, quality)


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
    """(n, 2) bool: each sensor still by its low parts, :func:`armcapd.still.centred` with the
    config's ``[still]`` thresholds about the rest levels :func:`.windows.rest_levels` finds."""
    st = config.section("still")
    nwin = max(1, int(round(st["window_s"] * config.rate_hz)))
    gyro, acc = parts["gyro_low"], parts["acc_low"]
    bias, g_ref = rest_levels(gyro, acc, config.rate_hz, st["window_s"])
    return centred(gyro, acc, nwin, st["gyro_dps"] * DEG, st["acc_g"] * G, bias, g_ref)
