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

    .venv/bin/python scripts/bench_serial.py [--minutes 10] [--rounds 4] [--every 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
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
from emulator import ramp  # noqa: E402

FAULTS = ["garbage 64", "drop 1", "flip 1", "stall 0.3", "hangup 0.5"]


class Emulator:
    def __init__(self, link):
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "emulator.py"),
                                      "--link", str(link), "--channels", "32", "--rate", "1000"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.path = self.proc.stdout.readline().strip()
        self.started = json.loads(self.proc.stdout.readline())
        self.events: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.events.append(json.loads(line))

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
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-serial-") as tmp:
        clean = clean_phase(args.minutes, tmp)
        print("clean stream, 1000 Hz x 32 channels through a pty:")
        for k, v in clean.items():
            print(f"  {k:20s} {v}")
        faults = fault_phase(args.rounds, args.every, tmp)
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
    if args.json:
        Path(args.json).write_text(json.dumps({"clean": clean, "faults": faults, "summary": summary},
                                              indent=1))


if __name__ == "__main__":
    main()
