"""Fusion throughput and per-call overhead.

One hour of 24-channel counts at 1000 Hz (slow motion with excursions past the low ranges)
through ``Fusion.convert`` (the numba kernel, split over a few threads) and through the kernel
alone on one thread, against a plain numpy implementation of the same
arithmetic measured in the same run; then the per-call cost of 1- and 10-sample blocks, the
live daemon's case, and how soon a fresh process (warm numba cache) has converted its first
block. Run: ``.venv/bin/python scripts/bench_fusion.py [--hours H]``.
"""

import argparse
import subprocess
import sys
import time
import timeit

import numpy as np

from armcapd import config
from armcapd.fusion import WORKERS, Corrections, Fusion, Matching
from armcapd.fusion_kernels import BIT_HI, BIT_LO, RNG_HI, RNG_LO

PARTS = ("acc_low", "acc_high", "gyro_low", "gyro_high")


def make_counts(cfg, n, seed=0):
    """Counts (n, 24): per channel a slow sinusoid around the part's zero, reaching 1.3x the
    low parts' range (so the blend and the high parts are exercised), with noise, clipped."""
    rng = np.random.default_rng(seed)
    v0, v1 = cfg.adc["volts"]
    cmax = (1 << cfg.adc["bits"]) - 1
    t = np.arange(n) / cfg.rate_hz
    counts = np.empty((n, 24), dtype=np.uint16)
    for s in config.SENSORS:
        for p in PARTS:
            part = cfg.sensors[s].parts[p]
            r_lo = cfg.sensors[s].parts[p.split("_")[0] + "_low"].range
            for j, ch in enumerate(part.channels):
                f = rng.uniform(0.2, 2.0)
                x = 1.3 * r_lo * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
                x = np.clip(x, -part.range, part.range)
                volts = part.zero_v[j] + x * part.v_per_unit[j]
                c = (volts - v0) / (v1 - v0) * cmax + rng.normal(0, 2.0, n)
                counts[:, ch] = np.clip(np.round(c), 0, cmax)
    return counts


def numpy_fuse(fu, counts):
    """The same fusion in plain vectorised numpy (whole arrays, no numba)."""
    out = {}
    flags = np.zeros((len(counts), 2), dtype=np.uint16)
    cmax = fu.cmax
    for ki, k in enumerate(("acc", "gyro")):
        (cl, sl, ol), (ch, sh, oh) = fu._lin[f"{k}_low"], fu._lin[f"{k}_high"]
        c_lo, c_hi = counts[:, cl], counts[:, ch]
        low = c_lo * sl + ol
        high = c_hi * sh + oh
        r_lo = fu.par[:, ki, RNG_LO][:, None]
        r_hi = fu.par[:, ki, RNG_HI][:, None]
        rail_lo = (c_lo == 0) | (c_lo == cmax)
        high_sat = np.any((c_hi == 0) | (c_hi == cmax) | (np.abs(high) >= fu.sat_frac * r_hi), axis=2)
        hm = np.einsum("sij,nsj->nsi", fu.matching.M[:, ki], high) + fu.matching.b[:, ki]
        a_lo, a_hi = fu.lo_frac * r_lo, fu.hi_frac * r_lo
        w = np.clip((a_hi - np.abs(low)) / (a_hi - a_lo), 0.0, 1.0)
        w[rail_lo] = 0.0
        f = w * low + (1 - w) * hm
        used = np.any(w < 1.0, axis=2)
        out[k] = np.einsum("sij,nsj->nsi", fu.corrections.gain[:, ki], f - fu.corrections.bias[:, ki])
        bit_lo, bit_hi = fu.ints[0, ki, BIT_LO], fu.ints[0, ki, BIT_HI]
        flags |= np.where(used, bit_lo, 0).astype(np.uint16)
        flags |= np.where(used & high_sat, bit_hi, 0).astype(np.uint16)
    return out["acc"], out["gyro"], flags


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        times.append(time.perf_counter() - t0)
    return min(times), res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = config.load_default()
    n = int(args.hours * 3600 * cfg.rate_hz)
    counts = make_counts(cfg, n)
    rng = np.random.default_rng(1)
    M = np.tile(np.eye(3), (2, 2, 1, 1)) + rng.normal(0, 0.01, (2, 2, 3, 3))
    gain = np.tile(np.eye(3), (2, 2, 1, 1)) + rng.normal(0, 0.01, (2, 2, 3, 3))
    fu = Fusion(cfg, Matching(M, rng.normal(0, 0.01, (2, 2, 3))),
                Corrections(gain, rng.normal(0, 0.01, (2, 2, 3))))
    fu.convert(counts[:10])                               # compile or load the cache

    t_nb, out = best(lambda: fu.convert(counts), args.repeat)
    pre = (np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2), dtype=np.uint16))
    fu.convert_into(counts, *pre)                         # touch the pages once
    t_into, _ = best(lambda: fu.convert_into(counts, *pre), args.repeat)
    del pre
    t_np, (acc, gyro, fl) = best(lambda: numpy_fuse(fu, counts), max(1, args.repeat - 1))
    agree = (np.allclose(out.acc, acc, atol=1e-9) and np.allclose(out.gyro, gyro, atol=1e-12)
             and np.array_equal(out.flags, fl))
    share = np.mean(out.flags > 0)
    print(f"fusion of {n:,} samples x 24 channels ({args.hours:g} h at {cfg.rate_hz:g} Hz; "
          f"some high part in use in {share:.0%} of them)")
    print(f"  numba  Fusion.convert : {t_nb:8.3f} s  {n / t_nb / 1e6:8.2f} M samples/s"
          f"  ({'under' if t_nb < args.hours else 'OVER'} 1 s per hour; {WORKERS} threads, new arrays)")
    print(f"  numba  convert_into   : {t_into:8.3f} s  {n / t_into / 1e6:8.2f} M samples/s"
          "  (one thread, into arrays already in memory: the kernel alone)")
    print(f"  plain numpy           : {t_np:8.3f} s  {n / t_np / 1e6:8.2f} M samples/s")
    print(f"  speed-up {t_np / t_nb:.1f}x; results agree: {agree}")

    print("per-call cost (best of 5 x 20000 calls):")
    bufs = (np.empty((10, 2, 3)), np.empty((10, 2, 3)), np.empty((10, 2), dtype=np.uint16))
    for m in (1, 10):
        blk = np.ascontiguousarray(counts[:m])
        for name, fn in (("Fusion.convert     ", lambda: fu.convert(blk)),
                         ("Fusion.convert_into", lambda: fu.convert_into(blk, *bufs))):
            t = min(timeit.repeat(fn, number=20000, repeat=5)) / 20000
            print(f"  {m:2d}-sample block, {name}: {t * 1e6:6.2f} us per call "
                  f"({t * 1e6 / m:5.2f} us per sample)")

    code = ("import time; t0 = time.perf_counter(); import numpy as np; from armcapd import config;"
            "from armcapd.fusion import Fusion; c = config.load_default();"
            "Fusion(c).convert(np.zeros((1, c.n_channels), np.uint16));"
            "print(time.perf_counter() - t0)")
    ready = min(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True).stdout) for _ in range(3))
    print(f"fresh process, import to first converted block (warm cache): {ready * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
