"""Latency, CPU and loss of the live pose stream at 1000 Hz.

Runs ``armcapd run`` (the synthetic rig, real time) in its own process and subscribes from
this one. Latency: host CLOCK_MONOTONIC at receipt minus the pose's ``t_mono_ns`` (its block's
arrival from the driver), as p50/p99/p99.9/max per window. CPU: the daemon's user+system time
over the run (with its motion worker process's), as a percentage of one core. Loss: samples missing from ``seq`` over the whole run.
Baselines, measured first in the same run: a bare ZeroMQ publisher process sending one small
message per millisecond to the same kind of subscriber; and the machine's own, a thread sleeping
1 ms at a time, ordinary and SCHED_FIFO: how often it wakes over 2 ms late. On this project's
VMs an ordinary one does so up to about once a second, 2-5 ms late, on an otherwise idle
machine (perf's sched_switch trace shows the VM's own threads, its memory reclaim's
``kdamond``/``idle-reclaim`` and its agent, holding a core for 2-125 ms), a SCHED_FIFO one
never: each such wake-up caught by an ordinary subscriber delays a whole block of poses, which
sets its p99.9 there, with motions or without; ``--subscriber-realtime`` takes it away.

Required (issue 4): median over the windows of p99 <= 1 ms and of p99.9 <= 3 ms, CPU <= 10 %
of one core, nothing lost.

Motions (issue 13): the daemon runs twice, with its motions corrected and published (the
default, ``[estimator] shoulder = "free"``) and without (``"fixed"``: nothing to correct), the
same windows each; the latency figures of both and their ratio, and how late each ``motion``
message comes after the still that closed it began (its first STILL pose's arrival).

    .venv/bin/python scripts/bench_latency.py                 # 3 x 20 s windows, 10 min in all
                                                              # (half with motions, half without)
    .venv/bin/python scripts/bench_latency.py --minutes 1     # a quick look
    .venv/bin/python scripts/bench_latency.py --realtime-priority 10   # daemon SCHED_FIFO

The subscriber (this process, ordinary scheduling) blocks in ``recv`` with a 100 ms timeout,
stamps each message as it comes off the socket and decodes once none is waiting.
``--realtime-priority`` sets the daemon's ``[daemon] realtime_priority`` (its acquisition and
ZeroMQ I/O threads SCHED_FIFO, if permitted; the daemon's status says whether it was).
``--subscriber-realtime N``, a diagnostic: this subscriber process (its thread and its ZeroMQ I/O
thread, for the baseline and the daemon alike) runs SCHED_FIFO N too, which shows how much of
the tail is the subscriber waiting for a core.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import psutil
import zmq

from armcapd import config
from armcapd.drivers.sim import DEFAULT_BLOCK
from armcapd.flags import STILL

REQ_P99_MS, REQ_P999_MS, REQ_CPU = 1.0, 3.0, 10.0
NOT_PERMITTED = 3   # the sleeper's exit status when SCHED_FIFO is refused


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bare_publisher(endpoint: str, seconds: float):
    """The baseline: one message of ``[pose, {seq, t_mono_ns}]`` per millisecond."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(endpoint)
    t0 = time.monotonic_ns()
    n = int(seconds * 1000)
    for seq in range(n):
        deadline = t0 + seq * 1_000_000
        wait = deadline - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        pub.send_multipart([b"pose", msgpack.packb({"seq": seq, "t_mono_ns": time.monotonic_ns()})])
    pub.close()
    ctx.term()


def figures(lat_ns: np.ndarray) -> dict:
    ms = lat_ns / 1e6
    return {"n": len(ms), "p50": np.percentile(ms, 50), "p99": np.percentile(ms, 99),
            "p99.9": np.percentile(ms, 99.9), "max": ms.max()}


def show(label, f):
    print(f"  {label:<12} n={f['n']:6d}  p50 {f['p50']:.3f} ms  p99 {f['p99']:.3f} ms  "
          f"p99.9 {f['p99.9']:.3f} ms  max {f['max']:.3f} ms", flush=True)


def motion_seq1(body: bytes) -> int:
    """A ``motion`` map's ``seq1``, its arrays skipped: decoding a motion of several seconds
    whole takes this subscriber tens of ms (0.25 s on a loaded machine), a stall that the
    poses waiting behind it would count as latency."""
    u = msgpack.Unpacker()
    u.feed(body)
    for _ in range(u.read_map_header()):
        if u.unpack() == "seq1":
            return u.unpack()
        u.skip()
    raise KeyError("seq1")


def collect(sub, seconds, on_msg=None, motions=None):
    """Latencies (ns) of the pose messages received over ``seconds``; (lat, seqs). Each message
    is stamped as it comes off the socket; the messages waiting (a block's poses arrive
    together) are all taken before any is decoded. ``motions``: a list to which each motion
    message's lateness (s) after its still's first STILL pose is appended."""
    still_since = None    # (seq, arrival ns) of the first STILL pose of the still under way
    starts = []
    lat = np.empty(int(seconds * 1200) + 1000, np.int64)
    seqs = np.empty_like(lat)
    k = 0
    end = time.monotonic() + seconds
    recv, now, got = sub.recv_multipart, time.monotonic_ns, []
    while time.monotonic() < end:
        try:
            got.append((*recv(), now()))
            while True:
                got.append((*recv(zmq.NOBLOCK), now()))
        except zmq.Again:   # RCVTIMEO, or nothing more waiting
            pass
        for topic, body, t in got:
            if topic == b"motion" and motions is not None:
                seq1 = motion_seq1(body)
                began = [ts for s, ts in starts if s <= seq1]
                if began:
                    motions.append((t - began[-1]) / 1e9)
                continue
            if topic != b"pose":
                if topic == b"status" and on_msg is not None:
                    on_msg(msgpack.unpackb(body))
                continue
            m = msgpack.unpackb(body)
            if k == len(lat):
                lat, seqs = np.resize(lat, 2 * k), np.resize(seqs, 2 * k)
            lat[k], seqs[k] = t - m["t_mono_ns"], m["seq"]
            k += 1
            if m.get("flags", 0) & STILL:
                if still_since is None:
                    still_since = (m["seq"], t)
                    starts = starts[-20:] + [still_since]
            else:
                still_since = None
        got.clear()
    return lat[:k], seqs[:k]


def subscriber(ctx, endpoint):
    s = ctx.socket(zmq.SUB)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVHWM, 100000)
    s.setsockopt(zmq.RCVTIMEO, 100)
    for topic in (b"pose", b"status", b"meta", b"motion"):
        s.setsockopt(zmq.SUBSCRIBE, topic)
    s.connect(endpoint)
    return s


def baseline(ctx, seconds):
    ep = f"tcp://127.0.0.1:{free_port()}"
    sub = subscriber(ctx, ep)
    proc = subprocess.Popen([sys.executable, __file__, "--bare-publisher", ep, str(seconds + 1)])
    try:
        lat, _ = collect(sub, seconds + 1.5)
    finally:
        proc.wait(timeout=30)
        sub.close()
    return figures(lat[200:])   # the first 0.2 s: connection set-up


def oversleeps(seconds: float, late_ms: float = 2.0) -> dict:
    """The machine's own baseline: a thread sleeping 1 ms at a time for ``seconds``; ``n``
    sleeps, ``late`` those that woke over ``late_ms`` late, ``max_ms`` the latest. What an
    ordinary thread waits behind (the kernel's own threads, a VM's reclaim, other tenants)
    shows here as it does in a subscriber's tail."""
    n = late = 0
    worst = 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic()
        time.sleep(0.001)
        over = (time.monotonic() - t0) * 1e3 - 1.0
        n += 1
        late += over > late_ms
        worst = max(worst, over)
    return {"n": n, "late": late, "max_ms": worst}


def machine_baseline(seconds: float, fifo: int) -> str:
    """:func:`oversleeps` in a child process, ordinary and, where permitted, SCHED_FIFO ``fifo``
    (0: ordinary only), as one line."""
    parts = []
    for prio in (0, fifo) if fifo else (0,):
        out = subprocess.run([sys.executable, __file__, "--sleeper", str(seconds), str(prio)],
                             capture_output=True, text=True, timeout=seconds + 60)
        if out.returncode == NOT_PERMITTED:
            parts.append(f"SCHED_FIFO {prio}: not permitted")
            continue
        if out.returncode:
            raise SystemExit(f"the machine baseline's sleeper failed: {out.stderr.strip()}")
        r = json.loads(out.stdout)
        parts.append(f"{'SCHED_FIFO %d' % prio if prio else 'ordinary'} {r['late']} of {r['n']} "
                     f"woke > 2 ms late ({r['late'] * 60 / seconds:.0f}/min), latest "
                     f"{r['max_ms']:.2f} ms late")
    return "; ".join(parts)


def cpu_s(proc) -> dict:
    """User+system CPU seconds of ``proc`` (role 0) and of each of its running children (role 1:
    the motion worker, and the kernels' warm-up child while it lives): {pid: (role, s)}."""
    out = {}
    for p in [proc, *proc.children(recursive=True)]:
        try:
            out[p.pid] = (int(p.pid != proc.pid), sum(p.cpu_times()[:2]))
        except psutil.NoSuchProcess:
            pass
    return out


def cpu_used(before: dict, after: dict) -> np.ndarray:
    """CPU seconds between two :func:`cpu_s` snapshots, [daemon, children]: each process's
    own difference (one that ended between them counts up to its last snapshot)."""
    out = np.zeros(2)
    for pid, (role, s) in after.items():
        out[role] += s - before.get(pid, (role, 0.0))[1]
    return out


def start_daemon(ctx, tmp: Path, env: dict, realtime: int = 0, block: int | None = None,
                 shoulder: str = "free"):
    """``armcapd run`` on the synthetic rig on free loopback ports, ``realtime`` its
    ``[daemon] realtime_priority``, ``block`` the sim driver's block (None: its default),
    ``shoulder`` its ``[estimator] shoulder`` ("fixed": no motions):
    (process, SUB socket, seconds from the spawn to the first pose)."""
    raw = config.load_default().raw
    pub_ep, ctl_ep = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    opts = {**raw["driver"]["options"], **({"block": block} if block else {})}
    raw = {**raw, "stream": {**raw["stream"], "pub": pub_ep, "ctl": ctl_ep},
           "daemon": {**raw["daemon"], "realtime_priority": realtime},
           "driver": {**raw["driver"], "options": opts},
           "estimator": {**raw.get("estimator", {}), "shoulder": shoulder}}
    cfg = tmp / "bench.toml"
    cfg.write_text(config.dumps(raw))
    sub = subscriber(ctx, pub_ep)
    t_spawn = time.monotonic()
    log = tmp / "daemon.log"
    daemon = subprocess.Popen([sys.executable, "-m", "armcapd", "run", "-c", str(cfg)],
                              stderr=open(log, "a"), env={**os.environ, **env})
    while time.monotonic() - t_spawn < 300:   # a loaded machine's imports and warm-up
        if sub.poll(100) and sub.recv_multipart()[0] == b"pose":
            return daemon, sub, time.monotonic() - t_spawn
        if daemon.poll() is not None:
            break
    stop_daemon(daemon, sub)
    raise SystemExit(f"no pose from the daemon; see {log}")


def stop_daemon(daemon, sub) -> int:
    if daemon.poll() is None:
        daemon.send_signal(signal.SIGINT)
    rc = daemon.wait(timeout=30)
    sub.close()
    return rc


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="whole run, for the loss count")
    ap.add_argument("--window", type=float, default=20.0, help="latency window, s")
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--baseline", type=float, default=20.0, help="bare ZeroMQ baseline, s")
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                    help="the daemon's [daemon] realtime_priority (SCHED_FIFO; 0: ordinary)")
    ap.add_argument("--block", type=int, help="samples per block of the sim driver (default: its own)")
    ap.add_argument("--subscriber-realtime", type=int, default=0, metavar="N",
                    help="diagnostic: run this subscriber SCHED_FIFO N as well (0: ordinary)")
    ap.add_argument("--skip-cold-start", action="store_true",
                    help="no cold start (an empty numba cache) first: a loaded machine's takes minutes")
    ap.add_argument("--bare-publisher", nargs=2, metavar=("ENDPOINT", "SECONDS"), help=argparse.SUPPRESS)
    ap.add_argument("--sleeper", nargs=2, metavar=("SECONDS", "FIFO"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bare_publisher:
        bare_publisher(args.bare_publisher[0], float(args.bare_publisher[1]))
        return 0
    if args.sleeper:
        if int(args.sleeper[1]):
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(args.sleeper[1])))
            except PermissionError:
                return NOT_PERMITTED
        print(json.dumps(oversleeps(float(args.sleeper[0]))))
        return 0

    ctx = zmq.Context()
    if args.subscriber_realtime:   # before the first socket starts the I/O thread
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,   # not the daemon
                              os.sched_param(args.subscriber_realtime))
        ctx.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)
        ctx.set(zmq.THREAD_PRIORITY, args.subscriber_realtime)
    print(f"bench_latency: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, subscriber "
          f"{'SCHED_FIFO %d' % args.subscriber_realtime if args.subscriber_realtime else 'ordinary'}",
          flush=True)
    print(f"baseline: bare ZeroMQ PUB -> SUB, tcp loopback, 1000 msg/s, {args.baseline:g} s", flush=True)
    base = baseline(ctx, args.baseline)
    show("zmq alone", base)
    print(f"machine: a thread sleeping 1 ms at a time, {args.baseline / 2:g} s: "
          f"{machine_baseline(args.baseline / 2, args.realtime_priority or 10)}", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="bench_latency_"))
    cold = tmp / "numba-cache"
    cold.mkdir()
    cold_first = float("nan")
    if not args.skip_cold_start:
        daemon, sub, cold_first = start_daemon(ctx, tmp, {"NUMBA_CACHE_DIR": str(cold)})
        stop_daemon(daemon, sub)
        print(f"cold start: first pose {cold_first:.2f} s after `armcapd run` started, with an "
              f"empty NUMBA_CACHE_DIR (required <= 10 s)", flush=True)
    runs = {}
    for shoulder in ("free", "fixed"):
        runs[shoulder] = measure(ctx, tmp, args, shoulder)
    ctx.term()
    ok = args.skip_cold_start or cold_first <= 10.0
    for shoulder, r in runs.items():
        what = "with motions" if shoulder == "free" else "without motions (shoulder fixed)"
        print(f"\nsummary {what}, over {r['wall']:.0f} s ({r['n']} poses, seq {r['seq0']}..{r['seq1']}):")
        print(f"  median p99   {r['p99']:.3f} ms (required <= {REQ_P99_MS} ms; "
              f"{r['p99'] / base['p99']:.1f}x zmq alone)")
        print(f"  median p99.9 {r['p999']:.3f} ms (required <= {REQ_P999_MS} ms; "
              f"{r['p999'] / base['p99.9']:.1f}x zmq alone)")
        print(f"  max          {r['max']:.3f} ms")
        print(f"  daemon CPU   {r['cpu']:.1f} % of one core (required <= {REQ_CPU} %): the daemon "
              f"{r['cpu_split'][0]:.1f} %, its motion worker {r['cpu_split'][1]:.1f} %")
        print(f"  per block    daemon {r['per_block'][0]:.0f} us, worker {r['per_block'][1]:.0f} us "
              f"of CPU per block of {r['block']} samples (load average {r['load'][0]:.2f}"
              f"..{r['load'][1]:.2f} over the run)")
        print(f"  lost         {r['lost']} samples, seq going back {r['back']} times (required: 0)")
        print(f"  daemon exit  {r['rc']} (SIGINT)")
        if r["worker"]:   # the daemon's status: its motion worker process
            w = r["worker"]
            print(f"  motion worker {w.get('worker')}, {w.get('restarts')} restarts, "
                  f"{w.get('published')} motions published, {w.get('dropped_blocks')} blocks dropped")
        ok = ok and r["p99"] <= REQ_P99_MS and r["p999"] <= REQ_P999_MS and r["cpu"] <= REQ_CPU \
            and r["lost"] == 0 and r["back"] == 0 and r["rc"] == 0
    on, off = runs["free"], runs["fixed"]
    late = np.array(on["late"])
    print(f"\nwith / without motions: median p99 {on['p99'] / off['p99']:.2f}x, median p99.9 "
          f"{on['p999'] / off['p999']:.2f}x, CPU {on['cpu'] / max(off['cpu'], 1e-9):.2f}x; CPU per "
          f"block {on['per_block'].sum():.0f} us vs {off['per_block'].sum():.0f} us (daemon "
          f"{on['per_block'][0]:.0f} vs {off['per_block'][0]:.0f} us)")
    if len(late):   # the still's first STILL pose received -> its motion message received
        print(f"motion messages: {len(late)}, each after its still began by: median "
              f"{np.median(late):.3f} s, max {late.max():.3f} s (each, in order: " +
              ", ".join(f"{x:.3f}" for x in late) + " s)")
    else:
        print("motion messages: none received")
        ok = False
    print(f"  cold start   {cold_first:.2f} s to the first pose (required <= 10 s)")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


def measure(ctx, tmp, args, shoulder):
    """One daemon's windows and loss run (``shoulder``: its [estimator] shoulder)."""
    daemon, sub, first = start_daemon(ctx, tmp, {}, args.realtime_priority, args.block, shoulder)
    block = args.block or DEFAULT_BLOCK
    print(f"daemon: `armcapd run` (synthetic rig, 1000 Hz, blocks of {block}, realtime_priority "
          f"{args.realtime_priority}, shoulder {shoulder}), first pose {first:.2f} s after start "
          f"(warm cache)", flush=True)
    proc = psutil.Process(daemon.pid)
    total = args.minutes * 60.0
    late, worker = [], {}
    try:
        t_warm = time.monotonic()   # the worker's start-up and warm-up are not in the figures
        while shoulder == "free" and worker.get("worker") != "running" \
                and time.monotonic() - t_warm < 300:
            collect(sub, 1.0, lambda st: worker.update(st.get("motions") or {}))
        if shoulder == "free":
            print(f"  motion worker {worker.get('worker')} {time.monotonic() - t_warm:.1f} s later",
                  flush=True)
        cpu0, wall0, loads = cpu_s(proc), time.monotonic(), []
        rows, all_seqs = [], []
        for w in range(args.windows):
            c0, t0 = cpu_s(proc), time.monotonic()
            lags, rt = [], set()
            lat, seqs = collect(sub, args.window, lambda st: (lags.append(st["publish_lag_ms"]),
                                                              rt.add(st.get("realtime_priority")),
                                                              worker.update(st.get("motions") or {})),
                                late)
            used, dt = cpu_used(c0, cpu_s(proc)), time.monotonic() - t0
            f = figures(lat)
            f["cpu"] = 100.0 * used.sum() / dt
            loads.append(os.getloadavg()[0])
            rows.append(f)
            all_seqs.append(seqs)
            show(f"window {w + 1}", f)
            inside = (f"mean {np.mean([x['mean'] for x in lags]):.3f} ms, max "
                      f"{max(x['max'] for x in lags):.3f} ms" if lags else "n/a")
            per = 1e6 * used / max(len(seqs) / block, 1)
            print(f"  {'':<12} CPU {f['cpu']:.1f} % of one core (daemon {100 * used[0] / dt:.1f}, "
                  f"worker {100 * used[1] / dt:.1f}), per block of {block}: daemon {per[0]:.0f} us, "
                  f"worker {per[1]:.0f} us; load {loads[-1]:.2f}; in the daemon (block arrival "
                  f"-> poses sent): {inside}; SCHED_FIFO in force: {sorted(rt, key=str)}", flush=True)
        rest = total / 2 - (time.monotonic() - wall0)
        if rest > 0:
            print(f"loss run: {rest:.0f} s more", flush=True)
            _, seqs = collect(sub, rest, None, late)
            all_seqs.append(seqs)
        used, wall = cpu_used(cpu0, cpu_s(proc)), time.monotonic() - wall0
        loads.append(os.getloadavg()[0])
    finally:
        rc = stop_daemon(daemon, sub)
    seqs = np.concatenate(all_seqs)
    d = np.diff(seqs)
    return {"p99": float(np.median([r["p99"] for r in rows])),
            "p999": float(np.median([r["p99.9"] for r in rows])),
            "max": max(r["max"] for r in rows), "cpu": 100.0 * used.sum() / wall,
            "cpu_split": 100.0 * used / wall, "per_block": 1e6 * used / max(len(seqs) / block, 1),
            "block": block, "load": (min(loads), max(loads)), "wall": wall, "n": len(seqs),
            "seq0": int(seqs[0]), "seq1": int(seqs[-1]), "lost": int(np.sum(d[d > 1] - 1)),
            "back": int(np.sum(d < 1)), "rc": rc, "late": late, "worker": worker}


if __name__ == "__main__":
    sys.exit(main())
