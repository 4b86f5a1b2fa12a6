"""The daemon on the hardware drivers, with faults: ``armcapd run`` on the serial driver through a
real pty against scripts/emulator.py playing the synthetic rig (both subprocesses), and the daemon
in-process on the USB driver through the virtual pyusb backend (a backend object cannot cross a
process boundary). A subscriber in its own thread counts the poses while garbage, dropped bytes,
bit flips, a device FIFO overflow, a stall and a hang-up (unplug and re-plug) are injected.

Ground truth: the emulator's log of its faults (the damaged frame's seq, the skipped samples, the
samples taken while unplugged, the re-plug), the synthetic rig's phases (when the arm is still) and
its elbow angle at every sample."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import zmq

from armcapd import config, flags, wire
from armcapd.estimate.calibration import Calibration
from armcapd.sim import synthesize
from armcapd.stream import control
from armcapd.stream.client import Subscriber
from armcapd.units import G

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("emulator", ROOT / "scripts" / "emulator.py")
emulator = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(emulator)

SCENARIO, SEED = "paper", 0
START_SEQ = wire.SEQ_MODULUS - 3000          # the device's 32-bit counter wraps 3 s in
BYTE_FAULTS = [("garbage", 64), ("drop", 1), ("flip", 3)]
SKIP = 37                                    # samples a device FIFO overflow never sends
STALL_S = 0.3
HANGUP_S = 1.5                               # long enough for a status to see the link down
FAULT_EVERY_S = 1.0
#: after a fault ends, the next pose arrives within this (a bound for "keeps flowing", far
#: above the ms it takes, for a loaded 2-core machine; the figures are in bench_serial_daemon)
REACT_S = 2.0
UNTARED = flags.NO_TARE | flags.IN_TARE
VID, PID, SN = 0x1209, 0x0001, "ARM0007"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """(session, CAL.json path): the synthetic rig and its true calibration."""
    s = synthesize(SCENARIO, SEED)
    truth = s.info["calibration"]
    path = tmp_path_factory.mktemp("cal") / "cal.json"
    Calibration.from_dict({k: np.asarray(truth[k]).tolist() for k in ("E12", "e1", "e2", "L1", "L2")},
                          "the synthetic rig's").save(path)
    return s, path


def rig_config(driver: dict, pub: str, ctl: str) -> dict:
    raw = tomllib.loads(config.default_path().read_text())
    raw["driver"] = driver
    raw["stream"] = {**raw.get("stream", {}), "pub": pub, "ctl": ctl}
    return raw


class Counter(threading.Thread):
    """A Subscriber in its own thread: each pose's arrival (CLOCK_MONOTONIC ns), seq, flags and
    elbow angle; the statuses."""

    def __init__(self, endpoint, ctx):
        super().__init__(daemon=True)
        self.endpoint, self.ctx = endpoint, ctx
        self.arrival, self.seq, self.flags, self.elbow = [], [], [], []
        self.statuses = []
        self.lost = None
        self.ready, self.subscribed, self.done = threading.Event(), threading.Event(), threading.Event()

    def run(self):
        sub = Subscriber(self.endpoint, topics=("pose", "status"), context=self.ctx)
        self.ready.set()
        try:
            while not self.done.is_set():
                got = sub.recv(timeout=0.05)
                if got is None:
                    continue
                topic, m = got
                if topic == "meta":
                    self.subscribed.set()
                elif topic == "pose":
                    self.arrival.append(time.monotonic_ns())
                    self.seq.append(m["seq"])
                    self.flags.append(m["flags"])
                    self.elbow.append(m["elbow_deg"])
                elif topic == "status":
                    self.statuses.append(m)
            self.lost = sub.lost
        finally:
            sub.close()

    def wait_for(self, pred, timeout, what):
        """Wait until ``pred(self)`` holds."""
        end = time.monotonic() + timeout
        while not pred(self):
            assert time.monotonic() < end, f"timed out waiting for {what}"
            time.sleep(0.02)

    def stop(self):
        self.done.set()
        self.join(5)


def tared_after(seq0):
    """A predicate: a tared pose arrived with seq > seq0."""
    def pred(c):
        n = len(c.seq)
        return any(c.seq[i] > seq0 and not c.flags[i] & UNTARED for i in range(max(0, n - 200), n))
    return pred


def exercise(counter, inject, status, events):
    """Once tared (in the rig's first still): the hang-up, then, once re-tared (in that still,
    or the next one), every other fault in turn. Returns the driver states ``status`` saw while
    unplugged and the final status."""
    counter.wait_for(tared_after(-1), 60.0, "the first tare")
    inject("hangup", HANGUP_S)
    states = []
    end = time.monotonic() + HANGUP_S
    while time.monotonic() < end:
        states.append(status()["driver_state"])
        time.sleep(0.1)
    hang = next(e for e in list(events) if e["event"] == "fault" and e["kind"] == "hangup")
    counter.wait_for(tared_after(hang["seq"]), 60.0, "the re-tare after the reconnect")
    for kind, arg in BYTE_FAULTS + [("skip", SKIP), ("stall", STALL_S)]:
        inject(kind, arg)
        time.sleep(FAULT_EVERY_S)
    return states, status()


def check_run(counter, events, states, st, session):
    """The pose stream against the emulator's fault log and the rig's truth; the status against
    the stream."""
    seq = np.array(counter.seq)
    arrival = np.array(counter.arrival)
    fl = np.array(counter.flags)
    assert len(seq) > 5000 and np.all(np.diff(seq) > 0), "poses in order, none repeated"
    assert seq[0] == START_SEQ and seq[-1] > wire.SEQ_MODULUS, "from the first sample, across the wrap"
    faults = {e["kind"]: e for e in events if e["event"] == "fault"}
    replug = next(e for e in events if e["event"] == "replug")
    missing = np.setdiff1d(np.arange(seq[0], seq[-1] + 1), seq)
    # the byte faults cost exactly the damaged frame, the FIFO overflow exactly its samples
    expected = {faults[k]["seq"] for k, _ in BYTE_FAULTS}
    expected |= set(range(faults["skip"]["seq"], faults["skip"]["seq"] + SKIP))
    assert expected <= set(missing.tolist())
    # the hang-up: one run of samples, from what was on its way at the unplug to the reopen
    hung = np.setdiff1d(missing, sorted(expected))
    h, r = faults["hangup"]["seq"], replug["seq"]
    assert len(hung) and np.all(np.diff(hung) == 1), "nothing else lost but the hang-up's run"
    assert seq[0] < hung[0] <= h and r - 1 <= hung[-1] < r + REACT_S * session.rate_hz
    assert hung[-1] < min(faults[k]["seq"] for k in faults if k != "hangup")
    # the status tells the truth: every gap and every lost sample, the reconnect's included
    runs = 1 + int(np.count_nonzero(np.diff(missing) > 1))
    assert st["lost"] == len(missing) == counter.lost
    assert st["gaps"] == runs == len(BYTE_FAULTS) + 2
    assert st["checksum_errors"] >= len(BYTE_FAULTS) and st["reconnects"] == 1
    assert "disconnected" in states and st["driver_state"] == "connected"
    # the stream keeps flowing: after each fault ends, poses within REACT_S
    ends = {k: faults[k]["t_mono_ns"] for k, _ in BYTE_FAULTS + [("skip", 0)]}
    ends["stall"] = faults["stall"]["t_mono_ns"] + int(STALL_S * 1e9)
    ends["hangup"] = replug["t_mono_ns"]
    for kind, t_end in ends.items():
        after = faults[kind]["seq"] + (1 if kind in dict(BYTE_FAULTS) else 0)
        if kind == "hangup":
            after = r
        first = int(np.searchsorted(seq, after))
        assert first < len(seq), f"no pose after the {kind}"
        assert arrival[first] - t_end < REACT_S * 1e9, f"{kind}: the stream did not resume in time"
    assert np.diff(arrival).max() < (HANGUP_S + REACT_S) * 1e9
    # tare: lost at the reconnect only, retaken at a still, kept through every other fault
    tared0 = int(np.argmax(~(fl & UNTARED).astype(bool)))
    k_hang = int(np.searchsorted(seq, hung[-1]))
    assert not np.any(fl[tared0:k_hang] & UNTARED)
    assert fl[k_hang] & flags.NO_TARE and fl[k_hang] & flags.RECONNECTED
    retared = k_hang + int(np.argmax(~(fl[k_hang:] & UNTARED).astype(bool)))
    assert retared > k_hang and np.all(fl[k_hang:retared] & UNTARED)
    assert not np.any(fl[retared:] & UNTARED), "the tare survives every fault but the reconnect"
    assert not np.any(fl[retared:] & flags.RECONNECTED)
    rows = (seq - START_SEQ) % len(session.counts)
    t_re = rows[retared] / session.rate_hz
    assert any(("still" in name or "static" in name) and a <= t_re <= b
               for name, a, b in session.info["phases"]), f"re-tared at t = {t_re} s: not in a still"
    assert st["tare"] == "tared" and st["estimator"]["tares"] == 2
    # the poses are right after either tare: in the stills, the elbow angle against the rig's
    # truth, within what the accelerometers' own errors allow
    tared = np.zeros(len(seq), bool)
    tared[tared0:k_hang] = tared[retared:] = True
    still = np.zeros(len(session.counts), bool)
    for name, a, b in session.info["phases"]:
        if "still" in name or "static" in name:
            still[int(a * session.rate_hz):int(b * session.rate_hz)] = True
    good = np.flatnonzero(tared & still[rows])
    assert np.any(good < k_hang) and np.any(good > retared), "stills after both tares"
    err = np.abs(np.array(counter.elbow)[good] - session.truth["elbow_deg"][rows[good]])
    bound = tilt_error_deg(session, rows[good]) + 0.1
    print(f"poses {len(seq)}, lost {len(missing)} in {runs} gaps (hang-up {len(hung)}), longest "
          f"pose gap {np.diff(arrival).max() * 1e-6:.0f} ms, re-tared at t = {t_re:.3f} s, elbow "
          f"error in the stills max {err.max():.2f} deg (bound {bound.min():.2f} deg)")
    assert np.all(err < bound)


def tilt_error_deg(session, rows):
    """At rest, the elbow angle can be off by the sum of the two sensors' tilt errors: the angle
    between what each low-range accelerometer reads (its true bias, drift, gain and axes) and
    the true specific force, deg."""
    total = np.zeros(len(rows))
    for k, sensor in enumerate(("upper_arm", "forearm")):
        p = session.parts[sensor]["acc_low"]
        x = session.truth["acc"][rows, k] / G
        m = p.bias + p.drift_path[rows] + (1 + p.scale) * (x @ p.A.T)
        cos = np.sum(m * x, 1) / np.linalg.norm(m, axis=1) / np.linalg.norm(x, axis=1)
        total += np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return total


def test_serial_daemon_subprocess_keeps_streaming_through_faults(tmp_path, rig):
    session, cal_path = rig
    emu_proc = subprocess.Popen(
        [sys.executable, str(ROOT / "scripts" / "emulator.py"), "--link", str(tmp_path / "ttyEMU"),
         "--scenario", SCENARIO, "--seed", str(SEED), "--start-seq", str(START_SEQ), "--wait-start"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    port = emu_proc.stdout.readline().strip()
    events = []

    def read_events():
        for line in emu_proc.stdout:
            events.append(json.loads(line))
    threading.Thread(target=read_events, daemon=True).start()

    def inject(kind, arg):
        emu_proc.stdin.write(f"{kind} {arg}\n")
        emu_proc.stdin.flush()

    pub, ctl = f"ipc://{tmp_path}/pub", f"ipc://{tmp_path}/ctl"
    cfg = tmp_path / "serial.toml"
    cfg.write_text(config.dumps(rig_config(
        {"name": "serial", "options": {"port": port, "backoff_s": 0.02, "backoff_max_s": 0.2}}, pub, ctl)))
    ctx = zmq.Context()
    counter = Counter(pub, ctx)
    counter.start()
    counter.ready.wait(30)
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "armcapd", "run", "-c", str(cfg), "--calibration",
                             str(cal_path)], cwd=tmp_path, stdout=log, stderr=log,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        counter.wait_for(lambda c: c.statuses, 180.0, "the daemon's first status")
        assert counter.statuses[0]["driver_state"] == "connected" and counter.statuses[0]["samples"] == 0
        inject("start", "")                  # the device starts sampling: the host gets row 0 on
        states, st = exercise(counter, inject, lambda: control.request(ctl, "status", context=ctx),
                              events)
        assert proc.poll() is None, "the daemon stays up"
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        counter.stop()
        if proc.poll() is None:
            proc.kill()
        emu_proc.stdin.close()
        emu_proc.wait(60)
        ctx.destroy(linger=0)
        log.close()
    text = (tmp_path / "daemon.log").read_text()
    assert rc == 0, text
    assert "reconnected: tare lost" in text
    check_run(counter, events, states, st, session)


def test_usb_daemon_in_process_keeps_streaming_through_faults_and_replug(rig):
    from armcapd.daemon import Daemon, make_fusion
    from armcapd.drivers import base
    from armcapd.estimate.estimator import Estimator
    from armcapd.pipeline import Pipeline

    session, cal_path = rig
    raw = rig_config({"name": "usb", "options": {"vid": VID, "pid": PID, "serial_number": SN,
                                                 "backoff_s": 0.02, "backoff_max_s": 0.2}},
                     "tcp://127.0.0.1:*", "tcp://127.0.0.1:*")
    cfg = config.from_dict(raw, "<usb>")
    cal = Calibration.load(cal_path)
    fusion, est = make_fusion(cfg, cal), Estimator(cfg, cal)
    src = emulator.FrameSource(emulator.looped(session.counts, START_SEQ), cfg.n_channels,
                               session.rate_hz, START_SEQ)
    be = emulator.VirtualUsbBackend(src, vid=VID, pid=PID, serial_number=SN)   # sampling from now
    ctx = zmq.Context()
    d = Daemon(cfg, base.open_driver(cfg, backend=be), Pipeline(fusion, est),
               {**cal.to_dict(), "source": str(cal_path)}, load_calibration=None,
               recorder_factory=None, context=ctx)
    ctl = d.ctl.last_endpoint
    counter = Counter(d.pub.last_endpoint, ctx)
    counter.start()
    counter.ready.wait(30)
    out = {}

    def script():
        try:
            out["result"] = exercise(counter, be.inject,
                                     lambda: control.request(ctl, "status", context=ctx), src.events)
        except BaseException as e:
            out["error"] = e
        finally:
            try:
                control.request(ctl, "shutdown", context=ctx)
            except control.ControlError:
                d.stopping = True

    while not counter.subscribed.is_set():   # subscribed before the first pose goes out
        d.pub.poll()
        time.sleep(0.01)
    worker = threading.Thread(target=script)
    worker.start()
    try:
        assert d.run() == 0                  # signal handlers: the daemon runs in the main thread
        worker.join(30)
    finally:
        counter.stop()
        ctx.destroy(linger=0)
    if "error" in out:
        raise out["error"]
    states, st = out["result"]
    assert be.unsent > 0
    check_run(counter, src.events, states, st, session)
