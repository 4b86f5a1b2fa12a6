#!/usr/bin/env python3
"""Serial link benchmark: the real serial driver through a real pty against scripts/emulator.py
(a separate process), 1000 Hz x 32 channels.

Phase 1 (``--minutes``, default 10): a clean stream. Frames sent (the emulator's count, from the
first frame the driver received) vs received, lost, checksum errors, and every sample checked
against the emulator's ramp; arrival latency (host arrival time minus the sample period's end).

Phase 2: faults, ``--rounds`` rounds of garbage, drop, flip, stall and hang-up, one every
``--every`` s. Per fault: frames lost, and recovery = the first intact frame after the fault
(how many frames after the damaged one, and how long after the fault ended it arrived). The
baseline for the recovery times is phase 1's arrival latency, measured in the same run.

Phase 3: the same faults with the daemon (``armcapd run``, a subprocess) on the serial driver,
the emulator playing the synthetic rig, a subscriber (in this process) counting the poses.
Poses received vs samples sent; per fault, the longest gap between pose arrivals from the fault
to the next one, and recovery = the arrival of the first pose of a sample taken after the fault
ended, counted from its end; the daemon's status (gaps, lost) against the poses missing. The
baseline is this phase's own pose latency before the first fault (arrival minus the end of the
sample's period).

    .venv/bin/python scripts/bench_serial.py [--minutes 10] [--rounds 4] [--every 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from armcapd import config  # noqa: E402
from armcapd.drivers import base  # noqa: E402
from armcapd.estimate.calibration import Calibration  # noqa: E402
from armcapd.sim import synthesize  # noqa: E402
from armcapd.stream import control  # noqa: E402
from armcapd.stream.client import Subscriber  # noqa: E402
from emulator import ramp  # noqa: E402

FAULTS = ["garbage 64", "drop 1", "flip 1", "stall 0.3", "hangup 0.5"]


class Emulator:
    """scripts/emulator.py as a subprocess (``args``: its source; default the ramp, started at
    once; with ``--wait-start``, :meth:`send` ``start``)."""

    def __init__(self, link, *args):
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "emulator.py"),
                                      "--link", str(link), *(args or ("--channels", "32", "--rate", "1000"))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.path = self.proc.stdout.readline().strip()
        self.events: list[dict] = []
        self.started = None
        threading.Thread(target=self._read, daemon=True).start()
        if "--wait-start" not in args:
            self.wait("started")

    def _read(self):
        for line in self.proc.stdout:
            ev = json.loads(line)
            if ev["event"] == "started":
                self.started = ev
            self.events.append(ev)

    def send(self, cmd):
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def due_ns(self, seq):
        """When sample ``seq``'s period ended on the emulator's clock."""
        return self.started["t0_ns"] + (seq - self.started["start_seq"] + 1) * 1_000_000

    def wait(self, kind, timeout=10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ev in self.events:
                if ev["event"] == kind:
                    return ev
            time.sleep(0.05)
        raise RuntimeError(f"no {kind} event from the emulator")

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(10)


class Receiver:
    """Drives recv(); checks every sample against the ramp; keeps (seq0, n, t_ns) per block."""

    def __init__(self, drv, keep=False):
        self.drv, self.keep = drv, keep
        self.blocks: list[tuple[int, int, int]] = []
        self.samples = 0
        self.mismatched = 0
        self.first = self.last = None
        self.latency_ms: list[float] = []

    def run(self, seconds, emu=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            b = self.drv.recv(timeout=0.05)
            if b is None:
                continue
            n = len(b)
            self.mismatched += int(np.any(b.counts != ramp(b.seq0, n, b.counts.shape[1]), axis=1).sum())
            self.samples += n
            self.first = b.seq0 if self.first is None else self.first
            self.last = b.seq0 + n - 1
            if self.keep:
                self.blocks.append((b.seq0, n, b.t_mono_ns))
            if emu is not None:
                self.latency_ms.append((b.t_mono_ns - emu.due_ns(b.seq0 + n - 1)) * 1e-6)

    def drain(self, quiet=0.5):
        while True:
            before = self.samples
            self.run(quiet)
            if self.samples == before:
                return


def make_driver(port):
    raw = tomllib.loads(config.default_path().read_text())
    raw["driver"] = {"name": "serial", "options": {"port": port, "backoff_s": 0.02,
                                                   "backoff_max_s": 0.2}}
    return base.open_driver(config.from_dict(raw, "<bench>"))


def clean_phase(minutes, tmp):
    emu = Emulator(Path(tmp) / "tty-clean")
    drv = make_driver(emu.path)
    rx = Receiver(drv)
    t = time.monotonic()
    rx.run(minutes * 60.0, emu)
    emu.send("pause")
    totals = emu.wait("paused")
    rx.drain()
    wall = time.monotonic() - t
    drv.close()
    emu.close()
    sent = totals["last_sent_seq"] - rx.first + 1        # frames sent since the first one received
    lat = np.array(rx.latency_ms)
    return {
        "seconds": round(wall, 1), "frames_sent": sent, "frames_received": rx.samples,
        "frames_lost": sent - rx.samples, "gaps": drv.stats.gaps, "lost": drv.stats.lost,
        "checksum_errors": drv.stats.checksum_errors, "mismatched_samples": rx.mismatched,
        "latency_ms_p50": round(float(np.percentile(lat, 50)), 3),
        "latency_ms_p99": round(float(np.percentile(lat, 99)), 3),
        "latency_ms_max": round(float(lat.max()), 3),
    }


def fault_phase(rounds, every, tmp):
    emu = Emulator(Path(tmp) / "tty-faults")
    drv = make_driver(emu.path)
    rx = Receiver(drv, keep=True)
    rx.run(1.0)
    schedule = FAULTS * rounds
    for cmd in schedule:
        emu.send(cmd)
        rx.run(every)
    emu.send("pause")
    emu.wait("paused")
    rx.drain()
    drv.close()
    emu.close()
    events = emu.events
    faults = [e for e in events if e["event"] == "fault"]
    replugs = [e for e in events if e["event"] == "replug"]
    seq0 = np.array([b[0] for b in rx.blocks])
    ends = seq0 + np.array([b[1] for b in rx.blocks])
    t_ns = np.array([b[2] for b in rx.blocks])
    got = np.zeros(ends.max() + 1, bool)
    for s, e in zip(seq0, ends):
        got[s:e] = True
    rows = []
    for f in faults:
        kind, seq = f["kind"], f["seq"]
        ended = f["t_mono_ns"] + (int(f["arg"] * 1e9) if kind == "stall" else 0)
        if kind == "hangup":
            ended = min((r["t_mono_ns"] for r in replugs if r["t_mono_ns"] > f["t_mono_ns"]))
        # the first intact frame the device sent after the fault ended (or the damaged one's next)
        first_after = seq + 1 if kind in ("garbage", "drop", "flip") else seq
        if kind == "hangup":
            first_after = int(np.argmax(got[seq:])) + seq
        k = int(np.searchsorted(ends, first_after, side="right"))
        nxt = max(first_after, int(seq0[k]))
        rows.append({"kind": kind, "seq": seq, "frames_lost": int((~got[seq:nxt]).sum()),
                     "recovered_at_frame": nxt - seq,
                     "recovery_ms": round((int(t_ns[k]) - ended) * 1e-6, 2)})
    return {"faults": rows, "reconnects": drv.stats.reconnects, "gaps": drv.stats.gaps,
            "checksum_errors": drv.stats.checksum_errors, "mismatched_samples": rx.mismatched,
            "lost_while_disconnected": drv.stats.extra.get("lost_while_disconnected", 0)}


class PoseCounter(threading.Thread):
    """A subscriber in its own thread: each pose's arrival (CLOCK_MONOTONIC ns) and seq."""

    def __init__(self, endpoint):
        super().__init__(daemon=True)
        self.endpoint = endpoint
        self.arrival: list[int] = []
        self.seq: list[int] = []
        self.statuses = 0
        self.lost = 0
        self.ready, self.done = threading.Event(), threading.Event()

    def run(self):
        sub = Subscriber(self.endpoint, topics=("pose", "status"))
        self.ready.set()
        try:
            while not self.done.is_set():
                got = sub.recv(timeout=0.05)
                if got is None:
                    continue
                if got[0] == "pose":
                    self.arrival.append(time.monotonic_ns())
                    self.seq.append(got[1]["seq"])
                elif got[0] == "status":
                    self.statuses += 1
                self.lost = sub.lost
        finally:
            sub.close()

    def stop(self):
        self.done.set()
        self.join(5)


def daemon_phase(rounds, every, tmp, scenario="paper"):
    """Phase 3: the faults with ``armcapd run`` on the serial driver (module doc)."""
    tmp = Path(tmp)
    session = synthesize(scenario, 0)
    truth = session.info["calibration"]
    cal = tmp / "cal.json"
    Calibration.from_dict({k: np.asarray(truth[k]).tolist() for k in ("E12", "e1", "e2", "L1", "L2")},
                          "bench").save(cal)
    emu = Emulator(tmp / "tty-daemon", "--scenario", scenario, "--wait-start")
    raw = tomllib.loads(config.default_path().read_text())
    raw["driver"] = {"name": "serial", "options": {"port": emu.path, "backoff_s": 0.02,
                                                   "backoff_max_s": 0.2}}
    pub, ctl = f"ipc://{tmp}/pub", f"ipc://{tmp}/ctl"
    raw["stream"] = {**raw.get("stream", {}), "pub": pub, "ctl": ctl}
    cfg = tmp / "bench-serial.toml"
    cfg.write_text(config.dumps(raw))
    rx = PoseCounter(pub)
    rx.start()
    rx.ready.wait(5)
    log = open(tmp / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "armcapd", "run", "-c", str(cfg), "--calibration",
                             str(cal)], stdout=log, stderr=log)
    try:
        end = time.monotonic() + 60
        while not rx.statuses:
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"the daemon did not start: see {tmp / 'daemon.log'}")
            time.sleep(0.05)
        emu.send("start")
        time.sleep(max(every, 2.0))
        baseline_until = len(rx.seq)
        for cmd in FAULTS * rounds:
            emu.send(cmd)
            time.sleep(every)
        emu.send("pause")
        totals = emu.wait("paused")
        end = time.monotonic() + 5
        while (not rx.seq or rx.seq[-1] < totals["last_sent_seq"]) and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)
        status = control.request(ctl, "status")
        up = proc.poll() is None
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(15)
    finally:
        rx.stop()
        if proc.poll() is None:
            proc.kill()
        emu.close()
        log.close()
    seq, arrival = np.array(rx.seq), np.array(rx.arrival)
    due = np.array([emu.due_ns(q) for q in seq[:baseline_until]])
    lat = (arrival[:baseline_until] - due) * 1e-6
    missing = int(seq[-1] - seq[0] + 1 - len(seq))
    events = emu.events
    faults = [e for e in events if e["event"] == "fault"]
    replugs = [e for e in events if e["event"] == "replug"]
    rows = []
    for i, f in enumerate(faults):
        kind, fseq = f["kind"], f["seq"]
        t_end, after = f["t_mono_ns"], fseq + 1               # a byte fault: the next frame
        if kind == "stall":
            t_end, after = f["t_mono_ns"] + int(f["arg"] * 1e9), fseq
        elif kind == "hangup":
            replug = min((r for r in replugs if r["t_mono_ns"] > f["t_mono_ns"]),
                         key=lambda r: r["t_mono_ns"])
            t_end, after = replug["t_mono_ns"], replug["seq"]
        nxt = faults[i + 1]["t_mono_ns"] if i + 1 < len(faults) else arrival[-1]
        # from the last pose before the fault to the last one before the next fault
        i0 = max(0, int(np.searchsorted(arrival, f["t_mono_ns"])) - 1)
        window = arrival[i0:int(np.searchsorted(arrival, nxt, side="right"))]
        k = int(np.searchsorted(seq, after))
        until = faults[i + 1]["seq"] if i + 1 < len(faults) else seq[-1] + 1
        span = seq[(seq >= fseq) & (seq < until)]
        rows.append({"kind": kind, "seq": fseq,
                     "samples_lost": int(until - fseq - len(span)),
                     "longest_pose_gap_ms": round(float(np.diff(window).max()) * 1e-6, 2),
                     "recovery_ms": round((int(arrival[k]) - t_end) * 1e-6, 2)})
    return {"samples_generated": totals["generated"], "samples_unsent": totals["unsent"],
            "samples_sent": totals["sent"], "poses_received": len(seq), "poses_missing": missing,
            "status_lost": status["lost"], "status_gaps": status["gaps"],
            "subscriber_lost": rx.lost, "checksum_errors": status["checksum_errors"],
            "reconnects": status["reconnects"], "tare": status["tare"],
            "tares": status["estimator"]["tares"], "daemon_up_throughout": up, "daemon_exit": rc,
            "pose_latency_ms_p50": round(float(np.percentile(lat, 50)), 3),
            "pose_latency_ms_p99": round(float(np.percentile(lat, 99)), 3),
            "faults": rows}


def summarise(rows):
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        rs = [r for r in rows if r["kind"] == kind]
        out[kind] = {"n": len(rs),
                     "frames_lost": sorted({r["frames_lost"] for r in rs}),
                     "recovered_at_frame": sorted({r["recovered_at_frame"] for r in rs}),
                     "recovery_ms_max": max(r["recovery_ms"] for r in rs),
                     "recovery_ms_median": float(np.median([r["recovery_ms"] for r in rs]))}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="length of the clean phase")
    p.add_argument("--rounds", type=int, default=4, help="rounds of the five faults")
    p.add_argument("--every", type=float, default=2.0, help="seconds between faults")
    p.add_argument("--json", help="write the figures here too")
    p.add_argument("--no-daemon", action="store_true", help="skip phase 3 (the daemon)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-serial-") as tmp:
        clean = clean_phase(args.minutes, tmp)
        print("clean stream, 1000 Hz x 32 channels through a pty:")
        for k, v in clean.items():
            print(f"  {k:20s} {v}")
        faults = fault_phase(args.rounds, args.every, tmp)
        d = None if args.no_daemon else daemon_phase(args.rounds, args.every, tmp)
    summary = summarise(faults["faults"])
    base_ms = clean["latency_ms_p99"]
    print(f"faults ({args.rounds} rounds, one every {args.every} s); recovery = arrival of the first "
          f"intact frame after the fault ended; baseline = clean p99 latency {base_ms} ms:")
    for kind, s in summary.items():
        print(f"  {kind:8s} n={s['n']}  frames lost {s['frames_lost']}  recovered at frame "
              f"{s['recovered_at_frame']} after the fault  recovery median {s['recovery_ms_median']:.2f} ms"
              f"  max {s['recovery_ms_max']:.2f} ms ({s['recovery_ms_max'] / max(base_ms, 1e-3):.1f}x baseline)")
    print(f"  reconnects {faults['reconnects']}, checksum errors {faults['checksum_errors']}, "
          f"mismatched samples {faults['mismatched_samples']}, "
          f"lost while disconnected {faults['lost_while_disconnected']}")
    if d is not None:
        base_ms = d["pose_latency_ms_p99"]
        print(f"the daemon (armcapd run, serial driver, synthetic rig) through the same faults: "
              f"{d['poses_received']} poses received of {d['samples_generated']} samples taken "
              f"({d['samples_sent']} sent, {d['samples_unsent']} taken while unplugged), "
              f"{d['poses_missing']} missing; status lost {d['status_lost']} in {d['status_gaps']} "
              f"gaps, subscriber lost {d['subscriber_lost']}; {d['reconnects']} reconnects, "
              f"{d['checksum_errors']} checksum errors, tares {d['tares']} (now {d['tare']}); daemon up "
              f"throughout {d['daemon_up_throughout']}, exit {d['daemon_exit']}; pose latency before "
              f"the faults p50 {d['pose_latency_ms_p50']} ms, p99 {base_ms} ms (baseline):")
        for kind in dict.fromkeys(r["kind"] for r in d["faults"]):
            rs = [r for r in d["faults"] if r["kind"] == kind]
            gap = max(r["longest_pose_gap_ms"] for r in rs)
            rec = [r["recovery_ms"] for r in rs]
            print(f"  {kind:8s} n={len(rs)}  samples lost {sorted({r['samples_lost'] for r in rs})}  "
                  f"longest pose gap {gap:.1f} ms  recovery median {np.median(rec):.2f} ms  max "
                  f"{max(rec):.2f} ms ({max(rec) / max(base_ms, 1e-3):.1f}x baseline)")
    if args.json:
        Path(args.json).write_text(json.dumps({"clean": clean, "faults": faults, "summary": summary,
                                               "daemon": d}, indent=1))


if __name__ == "__main__":
    main()
