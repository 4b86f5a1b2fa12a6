"""Time sync of a Vicon take with the pose rows, by cross-correlating motion both sides see.

The signals do not depend on either side's frame: the elbow angle and the angular speed of the
upper-arm and forearm directions (deg, deg/s), from the pose's unit vectors and from the markers.
The take's frame k is at ``start + offset + k / rate`` on the dump's clock; ``offset`` is searched
within ``+-search_s`` of 0 over the pose rows' span: on a 2 ms grid first, then refined by a
golden-section search on the exact correlation to 10 us.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.errors import DataError

from .resample import at_times, fill_short_gaps

COARSE_S = 0.002
TOL_S = 1e-5
MIN_OVERLAP = 0.5   # of the pose rows: a lag seeing less of them is not a candidate


@dataclass(frozen=True)
class Sync:
    """offset_s: the take's first frame is at ``start + offset_s`` on the dump's clock; r: the
    correlation there (mean over the signals); n: the pose rows compared."""

    offset_s: float
    r: float
    n: int


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def elbow_deg(upper: np.ndarray, fore: np.ndarray) -> np.ndarray:
    """The angle between the upper-arm and forearm directions (0: arm straight), deg."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(upper, fore), axis=-1),
                                 np.einsum("ij,ij->i", upper, fore)))


def motion_signals(upper: np.ndarray, fore: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3): the elbow angle (deg) and the angular speed of the upper and fore directions (deg/s)."""
    out = np.empty((len(t), 3))
    out[:, 0] = elbow_deg(upper, fore)
    for j, v in enumerate((upper, fore)):
        out[:, j + 1] = np.degrees(np.linalg.norm(np.gradient(v, t, axis=0), axis=1))
    return out


def marker_signals(shoulder, elbow, wrist, rate_hz, max_gap_s) -> np.ndarray:
    """motion_signals of a take's markers, per frame (short gaps bridged, long ones nan)."""
    s, e, w = (fill_short_gaps(p, rate_hz, max_gap_s) for p in (shoulder, elbow, wrist))
    return motion_signals(unit(e - s), unit(w - e), np.arange(len(s)) / rate_hz)


def _corr(a: np.ndarray, b: np.ndarray, min_n: int) -> float:
    """Mean over columns of Pearson's r of a and b (n, c), over rows where both are finite."""
    rs = []
    for j in range(a.shape[1]):
        ok = np.isfinite(a[:, j]) & np.isfinite(b[:, j])
        if ok.sum() < min_n:
            return np.nan
        x, y = a[ok, j] - a[ok, j].mean(), b[ok, j] - b[ok, j].mean()
        den = np.sqrt((x * x).sum() * (y * y).sum())
        if den > 0:
            rs.append((x * y).sum() / den)
    return float(np.mean(rs)) if rs else np.nan


def _xcorr(a: np.ndarray, b: np.ndarray, n_lags: int) -> np.ndarray:
    """``sum_i a[i] * b[i + k]`` for k = 0 .. n_lags - 1 (len(b) = len(a) + n_lags - 1), by FFT."""
    size = 1 << int(np.ceil(np.log2(len(a) + len(b))))
    return np.fft.irfft(np.conj(np.fft.rfft(a, size)) * np.fft.rfft(b, size), size)[:n_lags]


def _coarse(t, pose_sig, take_sig, rate_hz, start_s, search_s):
    """Mean Pearson r over the signals at every COARSE_S step of the offset in +-search_s: the pose
    rows put on a COARSE_S grid, the take evaluated once on the same grid, the sums over the
    overlap (nan cells left out) by FFT cross-correlation."""
    h = COARSE_S
    m = int(round(search_s / h))
    idx = np.round((t - t[0]) / h).astype(np.int64)
    n = idx[-1] + 1
    tau = t[0] - start_s - search_s + np.arange(n + 2 * m) * h     # take time of grid cell j
    take_grid = at_times(take_sig, rate_hz, tau, 0.0)
    rs = []
    for j in range(pose_sig.shape[1]):
        x = np.full(n, np.nan)
        x[idx] = pose_sig[:, j]
        y = take_grid[:, j]
        a, b = np.isfinite(x), np.isfinite(y)
        if not b.any():
            rs.append(np.full(2 * m + 1, np.nan))
            continue
        x = np.where(a, (x - np.nanmean(x)) / (np.nanstd(x) or 1.0), 0.0)
        y = np.where(b, (y - np.nanmean(y)) / (np.nanstd(y) or 1.0), 0.0)
        a, b = a.astype(float), b.astype(float)
        cnt, sx, sy = _xcorr(a, b, 2 * m + 1), _xcorr(x, b, 2 * m + 1), _xcorr(a, y, 2 * m + 1)
        sxx, syy, sxy = _xcorr(x * x, b, 2 * m + 1), _xcorr(a, y * y, 2 * m + 1), _xcorr(x, y, 2 * m + 1)
        var = (cnt * sxx - sx * sx) * (cnt * syy - sy * sy)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = (cnt * sxy - sx * sy) / np.sqrt(var)
        r[(np.round(cnt) < MIN_OVERLAP * a.sum()) | ~(var > 1e-9 * cnt ** 4)] = np.nan
        rs.append(r)
    rs = np.array(rs)
    seen = np.isfinite(rs).sum(axis=0)
    mean_r = np.where(seen > 0, np.nansum(rs, axis=0) / np.maximum(seen, 1), np.nan)
    # grid cell i + k of the take meets pose cell i at offset search_s - k h
    return search_s - np.arange(2 * m + 1) * h, mean_r


def find_offset(t: np.ndarray, pose_sig: np.ndarray, take_sig: np.ndarray, rate_hz: float,
                start_s=0.0, search_s=1.0) -> Sync:
    """The offset (s) maximising the correlation of ``pose_sig`` (n, c) at pose times ``t`` with
    ``take_sig`` (frames, c) at ``rate_hz`` whose frame 0 is nominally at ``start_s``."""
    rows = np.isfinite(pose_sig).all(axis=1)
    if rows.sum() < 10:
        raise DataError("time sync: fewer than 10 pose rows with a pose")
    t, pose_sig = t[rows], pose_sig[rows]
    min_n = int(MIN_OVERLAP * len(t))

    def r_at(offset):
        return _corr(pose_sig, at_times(take_sig, rate_hz, t - start_s - offset, 0.0), min_n)

    grid, coarse = _coarse(t, pose_sig, take_sig, rate_hz, start_s, search_s)
    if not np.isfinite(coarse).any():
        raise DataError("time sync: the take does not overlap the pose rows within "
                        f"+-{search_s:g} s of --vicon-start {start_s:g} s")
    best = grid[np.nanargmax(coarse)]
    a, b = max(best - COARSE_S, -search_s), min(best + COARSE_S, search_s)
    g = (np.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    rc, rd = r_at(c), r_at(d)
    while b - a > TOL_S:
        if np.nan_to_num(rc, nan=-2) > np.nan_to_num(rd, nan=-2):
            b, d, rd = d, c, rc
            c = b - g * (b - a)
            rc = r_at(c)
        else:
            a, c, rc = c, d, rd
            d = a + g * (b - a)
            rd = r_at(d)
    offset = (a + b) / 2
    return Sync(float(offset), float(r_at(offset)), int(len(t)))
