"""Cost per sample of the attitude stages (armcapd.estimate.attitude.run), aided and strapdown.

    .venv/bin/python scripts/bench_attitude.py [--seconds 600] [--rate 1000]

One sensor, a synthetic motion (rotation about a turning axis with rests and fast bursts, the
rates and specific force of a rigid sensor, no noise) of ``--seconds`` at ``--rate`` Hz; the
compiled driver ``run`` timed (best of 5) per sample, aided and strapdown, and their ratio;
beside them kernels.integrate_frames (the estimator's integration step alone) as the baseline.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from armcapd.estimate import attitude
from armcapd.estimate.rotation import integrate_frames
from armcapd.units import G


def motion(seconds, rate):
    """t (n,), gyro (n, 3) rad/s, acc (n, 3) m/s^2: 10 s of motion, 2 s at rest, repeated; a
    0.2 s burst at 1500 deg/s every 10 s."""
    n = int(seconds * rate)
    t = np.arange(n) / rate
    w = np.column_stack([np.sin(0.7 * t), 0.8 * np.cos(0.45 * t), 0.6 * np.sin(0.3 * t + 1)])
    w[(t % 12.0) > 10.0] = 0.0
    burst = (t % 10.0) < 0.2
    w[burst] = np.radians(1500.0) * np.array([0.6, 0.8, 0.0])
    E = integrate_frames(np.eye(3), np.ascontiguousarray(w), 1.0 / rate)
    acc = np.einsum("kji,j->ki", E, np.array([0.0, 0.0, G]))
    return t, np.ascontiguousarray(w), np.ascontiguousarray(acc)


def time_run(params, t, gyro, acc, repeats=5):
    n = len(t)
    best = np.inf
    for _ in range(repeats):
        E = np.eye(3).ravel().copy()
        state = attitude.new_state()
        q, c = np.empty((n, 4)), np.empty(n)
        r, h, b = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_), np.empty((n, 3))
        t0 = time.perf_counter()
        attitude.run(E, state, params, t, gyro, acc, q, c, r, h, b)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e9


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    args = ap.parse_args(argv)
    attitude.warm()
    t, gyro, acc = motion(args.seconds, args.rate)
    aided = time_run(attitude.make_params(), t, gyro, acc)
    nomb = time_run(attitude.make_params(motion_bias=False), t, gyro, acc)
    strap = time_run(attitude.make_params(aided=False), t, gyro, acc)
    base = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        integrate_frames(np.eye(3), gyro, 1.0 / args.rate)
        base = min(base, time.perf_counter() - t0)
    base = base / len(t) * 1e9
    print(f"{len(t)} samples at {args.rate:g} Hz, one sensor (quaternion output included)")
    print(f"  kernels.integrate_frames  {base:7.1f} ns/sample (baseline: the same step, no stages)")
    print(f"  strapdown                 {strap:7.1f} ns/sample")
    print(f"  aided, no motion bias     {nomb:7.1f} ns/sample ({nomb / strap:.2f}x strapdown)")
    print(f"  aided                     {aided:7.1f} ns/sample ({aided / strap:.2f}x strapdown, "
          f"+{aided - strap:.1f} ns)")


if __name__ == "__main__":
    main()
