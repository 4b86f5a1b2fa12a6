"""A subscription flood against the running daemon: the longest gap in the pose stream and the
daemon's memory, quiet then during and after 100,000 distinct subscriptions from one XSUB.

    .venv/bin/python scripts/bench_subscription_flood.py [--n 100000]

The daemon is ``armcapd run`` on the synthetic rig (ipc endpoints in a temporary folder). The
gap is the longest wall time between two pose messages received (s); a quiet period of the same
length first is the baseline. Figures only: they depend on the machine's load.
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zmq

from armcapd import config
from armcapd.stream import control
from armcapd.stream.client import Subscriber


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def longest_gap(sub, seconds: float, during=None) -> float:
    """Longest wall time between two poses over ``seconds`` (s); ``during()`` runs first."""
    if during is not None:
        during()
    gap, last = 0.0, time.monotonic()
    end = last + seconds
    while time.monotonic() < end:
        if sub.recv(timeout=1.0) is None:
            continue
        now = time.monotonic()
        gap, last = max(gap, now - last), now
    return gap


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="subscriptions sent (default 100000)")
    ap.add_argument("--seconds", type=float, default=5.0, help="each measured period, s (default 5)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        pub, ctl = f"ipc://{d}/pub", f"ipc://{d}/ctl"
        raw = config.load_default().raw
        cfg = Path(d) / "rig.toml"
        cfg.write_text(config.dumps({**raw, "stream": {**raw["stream"], "pub": pub, "ctl": ctl}}))
        proc = subprocess.Popen([sys.executable, "-m", "armcapd", "run", "-c", str(cfg)],
                                stderr=subprocess.DEVNULL)
        ctx = zmq.Context()
        sub = Subscriber(pub, topics=("pose",), context=ctx)
        flood = ctx.socket(zmq.XSUB)
        flood.setsockopt(zmq.LINGER, 0)
        flood.setsockopt(zmq.SNDHWM, 0)
        try:
            if sub.wait_meta(timeout=180.0) is None:
                sys.exit("the daemon did not start")
            longest_gap(sub, 1.0)                              # settle
            rss0 = rss_mb(proc.pid)
            quiet = longest_gap(sub, args.seconds)
            rnd = random.Random(0)

            def send_flood():
                flood.connect(pub)
                for _ in range(args.n):
                    flood.send(b"\x01" + rnd.randbytes(16))
            flooded = longest_gap(sub, args.seconds, send_flood)
            rss1 = rss_mb(proc.pid)
            flood.close()
            after = longest_gap(sub, args.seconds)
            rss2 = rss_mb(proc.pid)
            st = control.request(ctl, "status", timeout=10.0, context=ctx)
        finally:
            sub.close()
            proc.terminate()
            proc.wait(timeout=30)
            ctx.destroy(linger=0)
    print(f"longest pose gap, ms: quiet {1e3 * quiet:.1f}, flood of {args.n} {1e3 * flooded:.1f} "
          f"({flooded / quiet:.1f}x quiet), after {1e3 * after:.1f}")
    print(f"daemon RSS, MB: before {rss0:.0f}, after the flood {rss1:.0f}, its sender gone {rss2:.0f}")
    print(f"status: subscriptions_held {st.get('subscriptions_held')}, "
          f"subscribers_dropped {st.get('subscribers_dropped')}, "
          f"subscriptions_refused {st.get('subscriptions_refused')}, lost {st['lost']}")


if __name__ == "__main__":
    main()
