"""Time sync of a Vicon take with the pose rows, by cross-correlating motion both sides see.

The signals: the squared angular speeds of the upper-arm and forearm directions, |d/dt u|^2
((rad/s)^2), from the pose's unit vectors and from the markers. They depend on neither side's
heading, nor on a constant error of a segment's direction (a calibration error), and marker noise
only adds a constant to them (to a speed, |d/dt u|, it adds a bias that changes its shape).
Signals of the elbow angle are not used: its estimate's errors grow with its rate, which looks
like a time shift.

The take's frame k is at ``start + offset + k / rate`` on the dump's clock; ``offset`` is searched
within ``+-search_s`` of 0 over the pose rows' span: on a 2 ms grid first (FFT), then refined to
the vertex of a parabola fitted to the exact correlation over +-4 ms around the peak (the
correlation is rough on the scale of the pose rows, where interpolation meets the frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.errors import DataError

from .metrics import unit
from .resample import at_times, fill_short_gaps

COARSE_S = 0.002
FINE_HALF_S = 0.004    # the parabola is fitted over +-this around the peak,
FINE_STEP_S = 0.00025  # at this step
SMOOTH_S = 0.01     # both sides' signals are smoothed alike (Gaussian, sigma in s)
MIN_OVERLAP = 0.5   # of the pose rows: a lag seeing less of them is not a candidate
POOR_R = 0.5        # a sync correlating less than this is reported as poor


@dataclass(frozen=True)
class Sync:
    """offset_s: the take's first frame is at ``start + offset_s`` on the dump's clock; r: the
    correlation there (mean over the signals); n: the pose rows compared; warning: why the sync
    may be wrong (a low r, or the offset at the edge of the search), None when it looks right."""

    offset_s: float
    r: float
    n: int
    warning: str | None = None


def window_frames(rate_hz: float, sigma_s=SMOOTH_S) -> int:
    """The length (frames) of :func:`smooth`'s kernel at ``rate_hz``."""
    return 2 * max(1, int(np.ceil(3 * sigma_s * rate_hz))) + 1


def smooth(x: np.ndarray, rate_hz: float, sigma_s=SMOOTH_S) -> np.ndarray:
    """Gaussian smoothing (sigma in s) of the columns of ``x`` (n, c) sampled at ``rate_hz``;
    nan cells are left out of the weights (and stay nan)."""
    half = window_frames(rate_hz, sigma_s) // 2
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / (sigma_s * rate_hz)) ** 2)
    ok = np.isfinite(x)
    out = np.empty_like(x, dtype=float)
    n = len(x)
    for j in range(x.shape[1]):
        w = np.convolve(ok[:, j].astype(float), k)[half:half + n]
        out[:, j] = np.convolve(np.where(ok[:, j], x[:, j], 0.0), k)[half:half + n] / np.where(w > 0, w, 1.0)
    out[~ok] = np.nan
    return out


def motion_signals(upper: np.ndarray, fore: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 2): the squared angular speed of the upper and fore directions (unit vectors (n, 3) at
    times t (n,) s, about evenly spaced), (rad/s)^2, smoothed over SMOOTH_S."""
    sq = np.column_stack([np.sum(np.gradient(v, t, axis=0) ** 2, axis=1) for v in (upper, fore)])
    return smooth(sq, 1.0 / np.median(np.diff(t)))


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
        raise DataError(_no_candidate(t, len(take_sig), rate_hz, start_s, search_s, grid))
    offset = grid[np.nanargmax(coarse)]
    for _ in range(2):   # a parabola through r near the peak (r is rough on the scale of the rows)
        fine = offset + np.arange(-FINE_HALF_S, FINE_HALF_S + FINE_STEP_S / 2, FINE_STEP_S)
        fine = fine[np.abs(fine) <= search_s]
        r = np.array([r_at(o) for o in fine])
        ok = np.isfinite(r)
        c2, c1, _ = np.polyfit(fine[ok] - offset, r[ok], 2) if ok.sum() >= 3 else (0.0, 0.0, 0.0)
        vertex = -c1 / (2 * c2) if c2 < 0 else np.inf
        offset = offset + vertex if abs(vertex) <= FINE_HALF_S else fine[ok][np.argmax(r[ok])]
    r = float(r_at(offset))
    warning = None
    if abs(offset) > search_s - FINE_HALF_S:
        warning = (f"the time offset found, {offset:+.3f} s, is at the edge of the search (+-{search_s:g} s "
                   f"of --vicon-start {start_s:g} s): the right one may be outside it (--search, --vicon-start)")
    elif not r >= POOR_R:
        warning = (f"the time sync is poor (correlation r = {r:.2f}, below {POOR_R:g}): the take may not "
                   "show this motion, or the markers may be the wrong ones")
    return Sync(float(offset), r, int(len(t)), warning)


def _no_candidate(t, n_frames, rate_hz, start_s, search_s, grid) -> str:
    """Why no offset was a candidate: no overlap at all, too little of it, or markers not seen."""
    inside = (np.searchsorted(t, start_s + grid + (n_frames - 1) / rate_hz, side="right")
              - np.searchsorted(t, start_s + grid, side="left"))
    cover = inside.max() / len(t)   # of the pose rows, in the take's span at the best offset
    where = f"within +-{search_s:g} s of --vicon-start {start_s:g} s"
    if cover == 0:
        return f"time sync: the take does not overlap the pose rows {where}"
    if cover < MIN_OVERLAP:
        return (f"time sync: the take ({(n_frames - 1) / rate_hz:.2f} s) covers at most {100 * cover:.0f} % "
                f"of the pose rows ({t[-1] - t[0]:.2f} s) at any offset {where}; the sync needs "
                f"{100 * MIN_OVERLAP:.0f} % (cut the pose rows to the take, or move --vicon-start)")
    return ("time sync: the shoulder, elbow and wrist markers are seen together in too few of the frames "
            f"over the pose rows (at most {100 * MIN_OVERLAP:.0f} % of the rows needed) {where}")
