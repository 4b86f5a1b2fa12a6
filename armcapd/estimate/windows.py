"""Still detection and the protocol's windows in a dump.

Works on fused SI data, (n, 2, 3) arrays in each sensor's frame (sensor 0 = upper arm):
gyro in rad/s, acc (specific force) in m/s^2. Windows are half-open sample ranges
``[start, stop)``; times in seconds from the first sample.

The protocol: the arm hanging still; the elbow locked and the arm turned about the shoulder;
the elbow flexed and extended with the upper arm still; throws; stills between them. Each
moving stretch between two stills is classified by what the two gyroscopes saw:

- ``elbow_flexion``: the upper arm (nearly) still, the forearm turning about one axis;
- ``locked_elbow``: both sensors turning at the same rate (|w1| = |w2| when E12 is fixed);
- ``throw``: anything else.

The ``static_hanging`` still is the one the flexion starts from (the extended, hanging pose),
else the first still.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G0 = 9.80665  # m/s^2

KINDS = ("static_hanging", "locked_elbow", "elbow_flexion", "throw", "still")


@dataclass(frozen=True)
class Window:
    """A stretch of samples ``[start, stop)`` of one kind (see ``KINDS``)."""

    kind: str
    start: int
    stop: int

    def seconds(self, rate_hz: float) -> tuple[float, float]:
        return self.start / rate_hz, self.stop / rate_hz

    def slice(self) -> slice:
        return slice(self.start, self.stop)

    def __len__(self):
        return self.stop - self.start


def _moving_mean(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving mean along axis 0 (edges use the samples available)."""
    width = max(int(width), 1)
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x], axis=0), axis=0)
    n = len(x)
    lo = np.clip(np.arange(n) - width // 2, 0, n)
    hi = np.clip(np.arange(n) + (width - width // 2), 0, n)
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def still_mask(gyro, acc, rate_hz, gyro_dps=6.0, acc_g=0.05, window_s=0.1, gyro_bias=None):
    """True where both sensors are still: over a centred window of ``window_s`` the mean |w|
    stays below ``gyro_dps`` and the mean ||a| - g| below ``acc_g`` (gyro rad/s, acc m/s^2)."""
    g = gyro if gyro_bias is None else gyro - gyro_bias
    w = int(round(window_s * rate_hz))
    wn = _moving_mean(np.linalg.norm(g, axis=2), w)
    an = _moving_mean(np.abs(np.linalg.norm(acc, axis=2) - G0), w)
    return np.all(wn < np.radians(gyro_dps), axis=1) & np.all(an < acc_g * G0, axis=1)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The ``[start, stop)`` runs of True in a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def stills(mask, rate_hz, min_s=1.0) -> list[tuple[int, int]]:
    """Still runs at least ``min_s`` long."""
    return [(a, b) for a, b in runs(mask) if (b - a) >= min_s * rate_hz]


def classify(gyro) -> str:
    """The kind of one moving stretch from its gyro data (n, 2, 3), rad/s, biases removed."""
    n1 = np.linalg.norm(gyro[:, 0], axis=1)
    n2 = np.linalg.norm(gyro[:, 1], axis=1)
    r1, r2 = np.sqrt(np.mean(n1 ** 2)), np.sqrt(np.mean(n2 ** 2))
    if r2 > 0 and r1 < 0.15 * r2:
        s = np.linalg.svd(gyro[:, 1], compute_uv=False)
        if s[1] < 0.2 * s[0]:
            return "elbow_flexion"
    if r1 > 0 and np.sqrt(np.mean((n1 - n2) ** 2)) < 0.1 * max(r1, r2):
        return "locked_elbow"
    return "throw"


def find(gyro, acc, rate_hz, gyro_dps=6.0, acc_g=0.05, window_s=0.1, min_s=1.0,
         min_motion_s=0.3) -> list[Window]:
    """Every still and every moving stretch between stills, classified, in time order.

    Gyro biases are taken as the median over the still samples before classifying. A
    moving stretch shorter than ``min_motion_s`` is left out (a twitch, not a motion).
    """
    mask = still_mask(gyro, acc, rate_hz, gyro_dps, acc_g, window_s)
    st = stills(mask, rate_hz, min_s)
    if not st:
        return []
    sel = np.zeros(len(gyro), bool)
    for a, b in st:
        sel[a:b] = True
    bias = np.median(gyro[sel], axis=0)
    out: list[Window] = []
    for i, (a, b) in enumerate(st):
        out.append(Window("still", a, b))
        stop = st[i + 1][0] if i + 1 < len(st) else len(gyro)
        if stop - b >= min_motion_s * rate_hz and (i + 1 < len(st)):
            out.append(Window(classify(gyro[b:stop] - bias), b, stop))
    # the hanging still: the one a flexion starts from, else the first still
    hang = next((j - 1 for j, w in enumerate(out) if w.kind == "elbow_flexion"
                 and j > 0 and out[j - 1].kind == "still"), 0)
    out[hang] = Window("static_hanging", out[hang].start, out[hang].stop)
    return out


def first(windows: list[Window], kind: str) -> Window | None:
    return next((w for w in windows if w.kind == kind), None)
