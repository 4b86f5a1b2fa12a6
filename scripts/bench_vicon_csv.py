"""Peak memory and time of reading a large Nexus CSV export whose Devices section comes first.

    .venv/bin/python scripts/bench_vicon_csv.py [--mb 80] [--markers 40] [--channels 34]

Writes an export to a temporary folder: a Devices section at 1000 Hz (``--channels`` analog
columns), a row of commas, the Trajectories section at 100 Hz (``--markers`` markers, a few
occlusions), sized to about ``--mb`` MB. Then, each in a fresh interpreter, reads it with
(a) ``armcapd.evaluate.nexus_csv.read`` (streaming, only the Trajectories kept) and (b) the
baseline: the whole file as rows through ``list(csv.reader(f))``, the way the reader did before.
Prints each one's peak resident memory above the interpreter with numpy and armcapd imported
(``ru_maxrss``) and in all, its time, and the ratio of the increases.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import resource, sys, time
import numpy as np
from armcapd.evaluate import nexus_csv
def rss(): return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
base = rss(); t0 = time.perf_counter()
if sys.argv[1] == "streaming":
    take = nexus_csv.read(sys.argv[2])
    n = take.n_frames
else:
    import csv
    with open(sys.argv[2], newline="", encoding="utf-8-sig") as f:
        rows = list(csv.reader(f))
    n = len(rows)
print(f"{rss() - base:.1f} {time.perf_counter() - t0:.2f} {n} {rss():.1f}")
"""


def write_export(path: Path, mb: float, markers: int, channels: int) -> tuple[int, int]:
    """An export of about ``mb`` MB; returns (device rows, trajectory frames)."""
    rng = np.random.default_rng(0)
    per_s = 1000 * (4 + 10 * channels) + 100 * (8 + 30 * markers)      # bytes per second, about
    seconds = max(1, int(mb * 1e6 / per_s))
    with open(path, "w", newline="") as f:
        f.write("Devices\r\n1000\r\n,," + ",".join(f"Dev:Ch{i}" for i in range(channels)) + "\r\n")
        f.write("Frame,Sub Frame," + ",".join("V" for _ in range(channels)) + "\r\n,," + ",".join("V" * channels) + "\r\n")
        for k in range(seconds * 100):
            block = rng.normal(0.0, 1.0, (10, channels))
            f.write("".join(f"{k + 1},{s}," + ",".join(f"{v:.6f}" for v in row) + "\r\n" for s, row in enumerate(block)))
        f.write("," * (2 + channels) + "\r\n")
        f.write("Trajectories\r\n100\r\n,," + ",,,".join(f"Arm:M{i}" for i in range(markers)) + ",,\r\n")
        f.write("Frame,Sub Frame," + ",".join("X,Y,Z" for _ in range(markers)) + "\r\n")
        f.write(",," + ",".join("mm" for _ in range(3 * markers)) + "\r\n")
        for k in range(seconds * 100):
            p = rng.uniform(-1500.0, 1500.0, (markers, 3))
            cells = [",,," if (k // 50 + j) % 17 == 0 else ",".join(f"{v:.5f}" for v in p[j]) + ","
                     for j in range(markers)]
            f.write(f"{k + 1},0," + "".join(cells)[:-1] + "\r\n")
    return seconds * 1000, seconds * 100


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=80.0)
    ap.add_argument("--markers", type=int, default=40)
    ap.add_argument("--channels", type=int, default=34)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "export.csv"
        rows, frames = write_export(path, a.mb, a.markers, a.channels)
        size = path.stat().st_size / 1e6
        print(f"export: {size:.1f} MB, Devices {rows} rows x {a.channels} channels, "
              f"Trajectories {frames} frames x {a.markers} markers "
              f"({frames * a.markers * 3 * 8 / 1e6:.1f} MB as float64)")
        peaks = {}
        for how in ("streaming", "baseline"):
            out = subprocess.run([sys.executable, "-c", CHILD, how, str(path)], capture_output=True,
                                 text=True, check=True).stdout.split()
            peaks[how] = float(out[0])
            what = "nexus_csv.read (streaming)" if how == "streaming" else "list(csv.reader(f)) (baseline)"
            print(f"{what:<32} peak RSS {float(out[3]):7.1f} MB, +{peaks[how]:7.1f} MB over the imports, "
                  f"{float(out[1]):6.2f} s")
        print(f"increase over the imports, baseline / streaming: {peaks['baseline'] / max(peaks['streaming'], 0.1):.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
