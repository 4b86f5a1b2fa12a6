"""How far the default ``armcapd run`` (the synthetic rig, its whole true calibration) strays
from the rig's true position over ``--minutes`` of its stream (default 10, real time).

Runs ``armcapd run`` (the shipped config, its endpoints moved to ipc sockets in a temporary
folder) in a subprocess, subscribes from this one, and compares every published sensor1 with
the rig's truth. The synthetic rig repeats its session; two truths are given: ``per session``
(each repeat starts from the origin again, as the session's own truth does) and ``continuing``
(each repeat starts where the last ended, turned as it ended: the counts are the same either
way, the IMUs cannot tell). Baseline in the same run: the same stream's positions before the
first correction (the first motion), and at the end of the first session.

    .venv/bin/python scripts/bench_default_rig.py [--minutes 10] [--speed 1]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from armcapd import config
from armcapd import flags
from armcapd import sim
from armcapd.stream.client import Subscriber


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def truths(session, seq):
    """sensor1's truth (len(seq), 3) per session and continuing (see the module's doc)."""
    tr = session.truth["sensor1"]
    n = len(tr)
    R = session.truth["E1"][-1] @ session.truth["E1"][0].T
    yaw = np.arctan2(R[1, 0], R[0, 0])
    loop, j = seq // n, seq % n
    per = tr[j]
    starts = [np.zeros(3)]
    for L in range(1, int(loop.max()) + 2):
        starts.append(starts[-1] + rz((L - 1) * yaw) @ tr[-1])
    cont = np.array([starts[L] + rz(L * yaw) @ tr[k] for L, k in zip(loop, j)])
    return per, cont, np.degrees(yaw)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=1.0, help="the rig's pace (x real time)")
    args = ap.parse_args(argv)
    cfg = config.load_default()
    session = sim.synthesize(cfg.raw["driver"]["options"]["scenario"],
                             cfg.raw["driver"]["options"].get("seed", 0))
    rate = cfg.rate_hz
    total = int(args.minutes * 60 * rate)
    with tempfile.TemporaryDirectory() as tmp:
        pub = f"ipc://{tmp}/pub"
        raw = {**cfg.raw, "stream": {**cfg.raw["stream"], "pub": pub, "ctl": f"ipc://{tmp}/ctl",
                                     "hwm": 1_000_000},
               "driver": {**cfg.raw["driver"], "options": {**cfg.raw["driver"]["options"],
                                                           "speed": args.speed}}}
        path = Path(tmp) / "default.toml"
        path.write_text(config.dumps(raw))
        sub = Subscriber(pub, topics=("pose",), rcvhwm=1_000_000)
        proc = subprocess.Popen([sys.executable, "-m", "armcapd", "run", "-c", str(path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        seq = np.full(total, -1, np.int64)
        pos = np.full((total, 3), np.nan)
        fl = np.zeros(total, np.int64)
        k = 0
        t0 = time.monotonic()
        try:
            while k < total and proc.poll() is None:
                got = sub.recv(timeout=1.0)
                if got is None or got[0] != "pose":
                    continue
                m = got[1]
                seq[k], pos[k], fl[k] = m["seq"], m["sensor1"], m["flags"]
                k += 1
        finally:
            proc.terminate()
            proc.wait(timeout=60)
            sub.close()
    seq, pos, fl = seq[:k], pos[:k], fl[:k]
    tared = (fl & (flags.NO_TARE | flags.IN_TARE)) == 0
    per, cont, yaw = truths(session, seq)
    n = len(session.t)
    print(f"{k} poses ({k / rate / 60:.2f} min of stream, {time.monotonic() - t0:.0f} s wall), "
          f"lost {sub.lost}; the session: {n / rate:.1f} s, ends turned {yaw:.2f} deg")
    settled = tared & ((fl & flags.PROVISIONAL) == 0)
    print(f"rows not PROVISIONAL (corrected, or stills after a correction): "
          f"{settled.sum() / max(tared.sum(), 1):.0%} of the tared ones")
    for name, ref in (("per session", per), ("continuing", cont)):
        es = np.linalg.norm(pos - ref, axis=1)[settled]
        if len(es):
            print(f"sensor1 not PROVISIONAL vs the truth {name}: max {es.max():.3f} m, "
                  f"RMS {np.sqrt(np.mean(es ** 2)):.3f} m")
        e = np.linalg.norm(pos - ref, axis=1)[tared]
        first = np.linalg.norm(pos - ref, axis=1)[tared & (seq < n)]
        print(f"sensor1 vs the truth {name}: max {e.max():.3f} m (first session {first.max():.3f} m),"
              f" at the end {e[-1]:.3f} m, RMS {np.sqrt(np.mean(e ** 2)):.3f} m")
        mins = np.arange(1, int(seq[-1] / rate / 60) + 1)
        by_min = [np.linalg.norm(pos - ref, axis=1)[tared & (seq < m * 60 * rate)].max() for m in mins]
        print("  max up to minute " + ", ".join(f"{m}: {v:.2f}" for m, v in zip(mins, by_min)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
