"""Replay pacing and dump reading speed.

Pacing: a dump replayed by the sim driver; each block's arrival (its t_mono_ns) against its
deadline start + (t_last_sample - t_first) / speed. Prints mean, p99 and max lateness, the
drift (mean lateness of the last 50 blocks minus the first 50) and the end-to-end lateness (the
last block's), next to the baseline of this machine in this run: how late time.sleep(1 ms)
wakes up.

Reading: native (10-sample blocks, as recorded) and CSV dumps of N minutes x 32 channels at
1 kHz, written and read back (s, MB/s, and the read time scaled to one hour).

    .venv/bin/python scripts/bench_replay.py                 # 60 s at speed 1, 600 s at speed 10
    .venv/bin/python scripts/bench_replay.py --quick         # 10 s at 1, 60 s at 10
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from armcapd import config
from armcapd import dumps as dump
from armcapd.drivers.base import EndOfStream, get_driver_class


def sleep_baseline(n=500):
    late = []
    for _ in range(n):
        t = time.monotonic_ns()
        time.sleep(0.001)
        late.append((time.monotonic_ns() - t) / 1e6 - 1.0)
    return np.array(late)


def pacing(cfg, path, speed):
    d = dump.read(path)
    drv = get_driver_class("sim")(cfg, source=str(path), speed=speed).open()
    late = []
    start = time.monotonic_ns()
    try:
        while True:
            b = drv.recv(1.0)
            if b is None:
                continue
            k = b.seq0 - d.seq[0] + len(b) - 1
            late.append((b.t_mono_ns - start) / 1e6 - (d.t[k] - d.t[0]) / speed * 1e3)
    except EndOfStream:
        pass
    finally:
        drv.close()
    return np.array(late)


def row(name, late_ms):
    return (f"{name:<28} {len(late_ms):>7} {late_ms.mean():>9.3f} {np.percentile(late_ms, 99):>9.3f} "
            f"{late_ms.max():>9.3f} {late_ms[-50:].mean() - late_ms[:50].mean():>+10.3f} "
            f"{late_ms[-1]:>+9.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter files (10 s and 60 s)")
    ap.add_argument("--read-minutes", type=float, default=10.0, help="size of the read test, minutes")
    args = ap.parse_args()
    cfg = config.load_default()
    nch = cfg.n_channels
    rng = np.random.default_rng(0)
    runs = [(10.0, 1.0), (60.0, 10.0)] if args.quick else [(60.0, 1.0), (600.0, 10.0)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = sleep_baseline()
        print(f"{'replay (block = 10 samples)':<28} {'blocks':>7} {'mean ms':>9} {'p99 ms':>9} "
              f"{'max ms':>9} {'drift ms':>10} {'end ms':>9}")
        print(row("baseline: sleep(1 ms)", base))
        for seconds, speed in runs:
            n = int(seconds * cfg.rate_hz)
            p = tmp / f"r{seconds:g}.armcap"
            dump.write(p, dump.make_header(cfg, "bench"), 0, rng.integers(0, 65536, (n, nch), dtype=np.uint16))
            late = pacing(cfg, p, speed)
            print(row(f"{seconds:g} s file at speed {speed:g}", late))
        print("(drift: mean lateness of the last 50 blocks minus that of the first 50; "
              "end: lateness of the last block, i.e. end-to-end)")

        n = int(args.read_minutes * 60 * cfg.rate_hz)
        counts = rng.integers(0, 4096, (n, nch), dtype=np.uint16) + 30000
        header = dump.make_header(cfg, "bench")
        print(f"\nreading {args.read_minutes:g} min x {nch} ch at {cfg.rate_hz:g} Hz "
              f"(scaled to one hour in the last column)")
        for ext in (".armcap", ".csv"):
            p = tmp / f"read{ext}"
            t = time.perf_counter()
            if ext == ".armcap":                      # as the recorder writes: 10-sample blocks
                with dump.NativeWriter(p, header) as wr:
                    for a in range(0, n, 10):
                        wr.write_block(a, 0, counts[a:a + 10])
            else:
                dump.write(p, header, 0, counts)
            w = time.perf_counter() - t
            dump.read(p)                              # numba's cache warm-up on a first run
            t = time.perf_counter()
            d = dump.read(p)
            r = time.perf_counter() - t
            assert (d.counts == counts).all()
            mb = p.stat().st_size / 1e6
            print(f"  {ext:<8} {mb:8.1f} MB  write {w:6.2f} s  read {r:6.2f} s ({mb / r:6.0f} MB/s)"
                  f"  hour: read {r * 60 / args.read_minutes:6.1f} s")


if __name__ == "__main__":
    main()
