"""How long ``import armcapd.client`` takes in a fresh interpreter, against what it cannot avoid.

Each statement runs ``--runs`` times (default 5) in a fresh ``python -c``; printed: the median
wall time and the median CPU time (user + sys of the child: less disturbed by a busy machine),
for the bare interpreter, the client's own dependencies (pyzmq, msgpack: the baseline), numpy
(which a client loads only for ``as_array``), and the client; then the client's cost over the
baseline, and which heavy modules the client brings in (numba, numpy, zmq.auth, the config:
none expected). Target: the client's median wall time <= 0.2 s on
a quiet machine. A first run of each statement writes the bytecode (``__pycache__``, as an
installed package has it) even where PYTHONDONTWRITEBYTECODE is set: without it every run
would compile armcapd's sources again. Run: ``.venv/bin/python scripts/bench_import.py [--runs N]`` (the environment,
PYTHONPATH included, is passed on: point it at another checkout to measure that one).
"""

import argparse
import os
import statistics
import subprocess
import sys
import time

STATEMENTS = [
    ("interpreter", "pass"),
    ("zmq, msgpack", "import zmq, msgpack"),
    ("numpy, zmq, msgpack", "import numpy, zmq, msgpack"),
    ("armcapd.client", "import armcapd.client"),
]
HEAVY = ("numba", "numpy", "zmq.auth", "armcapd.config", "armcapd.estimate", "armcapd.fusion")


def timed(stmt: str, env=None) -> tuple[float, float]:
    """(wall s, child CPU s) of one ``python -c stmt``."""
    before = os.times()
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", stmt], check=True, env=env)
    wall = time.perf_counter() - t0
    after = os.times()
    return wall, (after.children_user - before.children_user) + (after.children_system - before.children_system)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    medians = {}
    print(f"{'statement':24s} {'wall median':>12s} {'cpu median':>11s}   (of {args.runs} runs)")
    for name, stmt in STATEMENTS:
        timed(stmt, {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"})
        runs = [timed(stmt) for _ in range(args.runs)]
        wall, cpu = (statistics.median(r[i] for r in runs) for i in (0, 1))
        medians[name] = (wall, cpu)
        print(f"{name:24s} {wall:10.3f} s {cpu:9.3f} s")
    (cw, cc), (bw, bc) = medians["armcapd.client"], medians["zmq, msgpack"]
    print(f"client over its dependencies: +{cw - bw:.3f} s wall ({cw / bw:.2f}x), "
          f"+{cc - bc:.3f} s cpu ({cc / bc:.2f}x)")
    probe = f"import sys, armcapd.client; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    heavy = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True)
    print(f"heavy modules the client imports: {heavy.stdout.strip() or 'none'}")
    print(f"target <= 0.2 s wall: {'met' if cw <= 0.2 else 'not met'} ({cw:.3f} s)")


if __name__ == "__main__":
    main()
