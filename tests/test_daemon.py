"""The daemon end to end: a replayed dump of a still, straight, hanging arm (analytic truth:
elbow 0 deg, both links straight down, the wrist 1.2 m below the shoulder) through the real
driver, fusion, estimator, sockets and subprocesses."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq

from armcapd import config as C
from armcapd import dumps as dump
from armcapd import flags
from armcapd import pose
from armcapd.estimate.calibration import Calibration
from armcapd.stream import control
from armcapd.stream.client import Subscriber

PY = sys.executable
RATE = 1000.0
#: waits on a busy machine (both cores taken), s: each ends as soon as what it waits for comes.
#: STARTUP_S: a daemon subprocess's imports and kernel warm-up before its first message; WAIT_S:
#: anything else (a reply, a process's exit, the next message of a running stream)
STARTUP_S = 180.0
WAIT_S = 60.0


def still_counts(cfg, n):
    """Counts of both sensors at rest with their z axes up (+1 g on z, no rotation)."""
    adc = cfg.adc
    v0, v1 = adc["volts"]
    cmax = (1 << adc["bits"]) - 1
    counts = np.zeros((n, cfg.n_channels), np.uint16)
    for s in cfg.sensors.values():
        for p in s.parts.values():
            reading = np.array([0.0, 0.0, 1.0]) if p.kind == "acc" else np.zeros(3)
            volts = p.zero_v + reading * p.v_per_unit
            counts[:, p.channels] = np.round((volts - v0) / (v1 - v0) * cmax).astype(np.uint16)
    return counts


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """(config raw dict, dump path, CAL.json path) of 3 s of the still arm."""
    d = tmp_path_factory.mktemp("rig")
    cfg = C.load_default()
    n = int(3 * RATE)
    path = d / "still.armcap"
    dump.write(path, dump.make_header(cfg, "sim", t0=5.0), 100, still_counts(cfg, n))
    cal = Calibration(E12=np.eye(3), e1=[0, 1, 0], e2=[0, 1, 0], L1=[0, 0, -1], L2=[0, 0, -1])
    cal_path = d / "cal.json"
    cal.save(cal_path)
    return cfg.raw, path, cal_path


def config_file(tmp_path, raw, pub, ctl):
    raw = {**raw, "stream": {**raw["stream"], "pub": pub, "ctl": ctl}}
    path = tmp_path / "rig.toml"
    path.write_text(C.dumps(raw))
    return path


def check_truth(m):
    """A pose map of the tared still arm against the analytic truth (to within the counts'
    rounding: half a count on a 1.5 V zero is 2e-4 g, a 2e-4 rad tilt)."""
    assert abs(m["elbow_deg"]) < 0.01
    np.testing.assert_allclose(m["upper"], [0, 0, -1], atol=1e-3)
    np.testing.assert_allclose(m["fore"], [0, 0, -1], atol=1e-3)
    np.testing.assert_allclose(m["sensor1"], [0, 0, 0], atol=1e-3)
    np.testing.assert_allclose(m["shoulder"], [0, 0, 0.3], atol=1e-3)
    np.testing.assert_allclose(m["elbow"], [0, 0, -0.3], atol=1e-3)
    np.testing.assert_allclose(m["wrist"], [0, 0, -0.9], atol=1e-3)
    E1 = np.array(m["E1"]).reshape(3, 3)
    np.testing.assert_allclose(E1 @ [0, 0, 1], [0, 0, 1], atol=1e-3)   # sensor z is up
    np.testing.assert_allclose(E1 @ E1.T, np.eye(3), atol=1e-9)


def test_replay_in_process_publishes_every_sample(tmp_path, rig):
    """Joined before the replay starts, a subscriber gets every sample's pose: seq and t
    exactly the dump's, nan and NO_TARE until the tare, then the truth; meta, imu, status."""
    from armcapd.daemon import open_daemon

    raw, path, cal_path = rig
    cfg_path = config_file(tmp_path, raw, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*")
    ctx = zmq.Context()
    d = open_daemon(config_path=cfg_path, calibration_path=cal_path, replay=path, speed="max",
                    record=str(tmp_path / "rec.armcap"), context=ctx)
    sub = Subscriber(d.pub.last_endpoint, topics=("pose", "imu", "status"), context=ctx)
    try:
        deadline = time.monotonic() + WAIT_S
        while sub.meta is None and time.monotonic() < deadline:
            d.pub.poll()
            sub.recv(timeout=0.01)
        assert sub.meta is not None and sub.meta["type"] == "MoCap"
        assert sub.meta["calibration"]["source"] == str(cal_path)
        assert {c["label"] for c in sub.meta["channels"]} == set(pose.COLUMNS) - {"t"}
        assert d.run() == 0
        got = {"pose": [], "imu": [], "status": []}
        for topic, m in sub.messages(timeout=5.0):   # all sent: what is still on its way
            got.setdefault(topic, []).append(m)
    finally:
        sub.close()
        ctx.destroy(linger=0)
    src = dump.read(path)
    poses = got["pose"]
    assert [m["seq"] for m in poses] == src.seq.tolist()
    assert [m["t"] for m in poses] == src.t.tolist()          # exactly the dump's t
    assert sub.lost == 0
    fl = np.array([m["flags"] for m in poses])
    untared = (fl & (flags.NO_TARE | flags.IN_TARE)) != 0
    assert untared[0] and not untared[-1]
    k = int(np.argmin(untared))                               # the first tared sample
    assert untared[:k].all() and not untared[k:].any()
    assert all(np.isnan(m["elbow_deg"]) and np.isnan(m["wrist"]).all() for m in poses[:k])
    for m in poses[k::250]:
        check_truth(m)
    imu = got["imu"]
    assert sum(m["n"] for m in imu) == len(src.seq)
    np.testing.assert_allclose(np.array(imu[0]["acc"])[:, :, 2], 9.80665, rtol=2e-3)
    rec = dump.read(tmp_path / "rec.armcap")                  # closed and readable
    np.testing.assert_array_equal(rec.seq, src.seq)
    np.testing.assert_array_equal(rec.counts, src.counts)


def start(args, tmp_path, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([PY, "-m", "armcapd", *args], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def ipc(tmp_path, name):
    return f"ipc://{tmp_path}/{name}"


def test_run_replay_exits_zero_at_the_end(tmp_path, rig):
    """``armcapd run --replay`` in a subprocess; ``armcapd tail --format csv`` and a
    client in other processes catch its poses; it exits 0 at the end of the file."""
    raw, path, cal_path = rig
    pub, ctl = ipc(tmp_path, "pub"), ipc(tmp_path, "ctl")
    cfg_path = config_file(tmp_path, raw, pub, ctl)
    ctx = zmq.Context()
    sub = Subscriber(pub, context=ctx)            # connects before the daemon binds
    tail = start(["tail", "--count", "20", "--format", "csv", "--endpoint", pub], tmp_path)
    proc = start(["run", "-c", str(cfg_path), "--calibration", str(cal_path), "--replay", str(path)],
                 tmp_path)
    try:
        poses = []
        for m in sub.poses(timeout=STARTUP_S):
            poses.append(m)
            if m["seq"] == 100 + 3000 - 1:
                break
        rc = proc.wait(timeout=WAIT_S)
        out, err = tail.communicate(timeout=WAIT_S)
    finally:
        for p in (proc, tail):
            if p.poll() is None:
                p.kill()
        sub.close()
        ctx.destroy(linger=0)
    log = proc.stderr.read()
    assert rc == 0, log
    assert "end of the replay" in log
    assert poses and poses[-1]["seq"] == 100 + 3000 - 1 and sub.lost == 0
    seqs = [m["seq"] for m in poses]
    assert seqs == list(range(seqs[0], seqs[-1] + 1))
    check_truth(poses[-1])
    assert tail.returncode == 0, err
    lines = out.splitlines()
    assert lines[0] == pose.CSV_HEADER and len(lines) == 21
    for line in lines[1:]:
        cells = line.split(",")
        assert len(cells) == len(pose.CSV_COLUMNS)
        flags_cell = cells.pop(pose.FLAGS)
        assert all(c == "nan" or len(c.split(".")[1]) == 6 for c in cells)
        assert int(flags_cell) >= 0


def test_sigint_stops_cleanly_with_recording_and_control(tmp_path, rig):
    """A looping replay recorded to a file: control commands from another process work, a
    marker lands in the recording, a malformed request is answered, and SIGINT stops the
    daemon with exit 0 and the recording closed and readable."""
    raw, path, cal_path = rig
    pub, ctl = ipc(tmp_path, "pub"), ipc(tmp_path, "ctl")
    cfg_path = config_file(tmp_path, raw, pub, ctl)
    rec = tmp_path / "session.armcap"
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("pose", "status"), context=ctx)
    proc = start(["run", "-c", str(cfg_path), "--calibration", str(cal_path), "--replay", str(path),
                  "--loop", "--record", str(rec)], tmp_path)
    try:
        st = None
        for topic, m in sub.messages(timeout=STARTUP_S):
            if topic == "status":
                st = m
                break
        assert st is not None, proc.stderr.read() if proc.poll() is not None else "no status"
        assert st["recording"] == str(rec) and st["calibration"]["source"] == str(cal_path)
        assert {"rate_hz", "samples", "gaps", "checksum_errors", "saturations", "subscribers",
                "cpu_percent", "tare"} <= set(st)
        assert st["subscribers"] >= 1
        late = Subscriber(pub, topics=("pose",), context=ctx)    # joins a running daemon
        t0 = time.monotonic()
        meta = late.wait_meta(timeout=1.0)
        waited = time.monotonic() - t0
        late.close()
        assert meta is not None and waited < 1.0 and meta["calibration"]["source"] == str(cal_path)
        reply = control.request(ctl, "marker", label="throw 1", timeout=WAIT_S, context=ctx)
        assert reply["recorded"] and reply["seq"] >= 100
        bad = ctx.socket(zmq.REQ)
        bad.setsockopt(zmq.LINGER, 0)
        bad.connect(ctl)
        bad.send(b"\xc1garbage")
        assert bad.poll(int(WAIT_S * 1000))
        assert b"not a msgpack" in bad.recv()
        bad.close()
        out = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--timeout",
                              str(WAIT_S), "status"], capture_output=True, text=True, timeout=2 * WAIT_S)
        assert out.returncode == 0 and "samples:" in out.stdout, out.stderr
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        ctx.destroy(linger=0)
    log = proc.stderr.read()
    assert rc == 0, log
    assert "SIGINT: stopping" in log and "recording closed" in log
    d = dump.read(rec)
    assert len(d.seq) > 0 and not d.warnings
    np.testing.assert_array_equal(np.diff(d.seq), 1)          # seq never resets across loops
    assert [label for _, label in d.markers] == ["throw 1"]
    assert d.seq[0] <= d.markers[0][0] <= d.seq[-1]


def test_ctl_commands_shutdown_and_errors(tmp_path, rig):
    """Control from other processes: load_calibration (a new meta reaches subscribers), tare
    (the pose is re-tared: IN_TARE again), record_start/record_stop (a readable recording);
    a bad calibration path is a clear error from ``ctl`` (exit 2); ``ctl shutdown`` stops the
    daemon (exit 0); ``ctl`` without a daemon times out with a clear error."""
    raw, path, cal_path = rig
    pub, ctl = ipc(tmp_path, "pub"), ipc(tmp_path, "ctl")
    cfg_path = config_file(tmp_path, raw, pub, ctl)
    ctx = zmq.Context()
    sub = Subscriber(pub, context=ctx)
    proc = start(["run", "-c", str(cfg_path), "--calibration", str(cal_path), "--replay", str(path),
                  "--loop"], tmp_path)
    try:
        assert sub.recv(timeout=STARTUP_S) is not None and sub.wait_meta(WAIT_S) is not None
        cal2 = tmp_path / "cal2.json"
        cal2.write_text(cal_path.read_text())
        reply = control.request(ctl, "load_calibration", path=str(cal2), timeout=WAIT_S, context=ctx)
        assert reply["calibration"]["source"] == str(cal2)
        deadline = time.monotonic() + WAIT_S
        while sub.meta["calibration"]["source"] != str(cal2) and time.monotonic() < deadline:
            sub.recv(timeout=0.1)
        assert sub.meta["calibration"]["source"] == str(cal2)
        for m in sub.poses(timeout=WAIT_S):          # tared again at the still after the load
            if not m["flags"] & (flags.NO_TARE | flags.IN_TARE):
                break
        control.request(ctl, "tare", timeout=WAIT_S, context=ctx)
        retared = False
        for m in sub.poses(timeout=WAIT_S):
            if m["flags"] & flags.IN_TARE:
                retared = True
                break
        assert retared
        part = tmp_path / "part.armcap"
        reply = control.request(ctl, "record_start", file=str(part), timeout=WAIT_S, context=ctx)
        assert reply["file"] == str(part)
        with pytest.raises(control.ControlError, match="already recording"):
            control.request(ctl, "record_start", file=str(tmp_path / "other.armcap"), timeout=WAIT_S,
                            context=ctx)
        for _ in zip(range(300), sub.poses(timeout=WAIT_S)):
            pass
        assert control.request(ctl, "record_stop", timeout=WAIT_S, context=ctx)["file"] == str(part)
        d = dump.read(part)
        assert len(d.seq) > 0 and not d.warnings
        np.testing.assert_array_equal(np.diff(d.seq), 1)
        bad = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--timeout", str(WAIT_S),
                              "load-calibration", "missing.json"], capture_output=True, text=True,
                             timeout=2 * WAIT_S, cwd=tmp_path)
        assert bad.returncode == 2 and "missing.json" in bad.stderr and "Traceback" not in bad.stderr
        ok = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--timeout", str(WAIT_S),
                             "shutdown"], capture_output=True, text=True, timeout=2 * WAIT_S)
        assert ok.returncode == 0, ok.stderr
        rc = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        ctx.destroy(linger=0)
    assert rc == 0, proc.stderr.read()
    gone = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--timeout", "0.3", "status"],
                          capture_output=True, text=True, timeout=WAIT_S)
    assert gone.returncode == 2 and "no reply from the daemon" in gone.stderr


def test_run_rejects_replay_options_without_replay(tmp_path):
    out = subprocess.run([PY, "-m", "armcapd", "run", "--speed", "2"], capture_output=True,
                         text=True, timeout=WAIT_S)
    assert out.returncode == 2 and "--speed: only with --replay" in out.stderr


# --- systemd ---------------------------------------------------------------------------------

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARMCAPD = os.path.join(os.path.dirname(PY), "armcapd")


@pytest.mark.parametrize("unit, prefix, user", [
    ("armcapd.service", "/opt/armcapd/.venv/bin/armcapd", False),
    ("armcapd-user.service", "%h/armcapd/.venv/bin/armcapd", True),
])
def test_systemd_units_verify(tmp_path, unit, prefix, user):
    """``systemd-analyze verify`` accepts the units (with ExecStart pointed at this venv's
    armcapd, since verify checks that the command exists), without a warning about them."""
    import shutil

    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed (no systemd on this machine)")
    if not os.path.exists(ARMCAPD):
        pytest.skip(f"{ARMCAPD} is missing (armcapd not installed in this venv)")
    text = open(os.path.join(ROOT, "systemd", unit)).read()
    assert "Type=notify" in text and "WatchdogSec=" in text
    assert "MemoryDenyWriteExecute=yes" not in text and "PrivateDevices=yes" not in text
    assert prefix in text
    path = tmp_path / unit
    path.write_text(text.replace(prefix, ARMCAPD))
    env = dict(os.environ)
    cmd = ["systemd-analyze", "verify", str(path)]
    if user:
        run_dir = tmp_path / "run"
        run_dir.mkdir(mode=0o700)
        env["XDG_RUNTIME_DIR"] = str(run_dir)
        cmd.insert(1, "--user")
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    assert unit not in out.stdout + out.stderr, out.stderr


def test_sd_notify_ready_watchdog_stopping(tmp_path, rig):
    """Under a real datagram socket as $NOTIFY_SOCKET, the daemon sends READY=1 (once the
    driver is open and the kernels warm), WATCHDOG=1 while samples flow, and STOPPING=1."""
    import socket

    raw, path, cal_path = rig
    pub, ctl = ipc(tmp_path, "pub"), ipc(tmp_path, "ctl")
    cfg_path = config_file(tmp_path, raw, pub, ctl)
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(tmp_path / "notify"))
    ns.settimeout(STARTUP_S)
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "3000000"}
    proc = subprocess.Popen([PY, "-m", "armcapd", "run", "-c", str(cfg_path), "--calibration",
                             str(cal_path), "--replay", str(path), "--loop"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        got = []
        while not any("WATCHDOG=1" in g for g in got):
            got.append(ns.recv(4096).decode())
        assert got[0].splitlines()[0] == "READY=1" and "STATUS=streaming on " + pub in got[0]
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in got[-1]:
            got.append(ns.recv(4096).decode())
        assert proc.wait(timeout=WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        ns.close()
    assert "SIGTERM: stopping" in proc.stderr.read()


def test_seq_never_resets_when_a_device_restarts_its_count(tmp_path, rig):
    """A driver (a real Driver subclass) whose device comes back counting from 0 again: the
    published seq and t go on by one sample, the estimator is told (RECONNECTED, re-tare)."""
    from armcapd.daemon import Daemon, make_fusion
    from armcapd.drivers.base import Block, Driver, EndOfStream, now_ns
    from armcapd.estimate.estimator import Estimator
    from armcapd.pipeline import Pipeline

    raw, _, cal_path = rig
    cfg = C.from_dict({**raw, "stream": {**raw["stream"], "pub": "tcp://127.0.0.1:*",
                                         "ctl": "tcp://127.0.0.1:*"}})
    counts = still_counts(cfg, 1000)

    class Restarting(Driver):
        name = "restarting"

        def __init__(self, config):
            super().__init__(config)
            self.todo = [(0, counts[:500]), (500, counts[500:]), (0, counts)]

        def _recv_internal(self, timeout):
            if not self.todo:
                raise EndOfStream("done")
            seq0, c = self.todo.pop(0)
            if seq0 == 0 and self.stats.blocks:
                self.mark_reconnected()
            return Block(seq0, now_ns(), c)

    cal = Calibration.load(cal_path)
    drv = Restarting(cfg).open()
    ctx = zmq.Context()
    d = Daemon(cfg, drv, Pipeline(make_fusion(cfg, cal), Estimator(cfg, cal)), {"source": str(cal_path)},
               load_calibration=None, recorder_factory=None, context=ctx)
    sub = Subscriber(d.pub.last_endpoint, context=ctx)
    try:
        deadline = time.monotonic() + WAIT_S
        while sub.meta is None and time.monotonic() < deadline:
            d.pub.poll()
            sub.recv(timeout=0.01)
        assert d.run() == 0
        poses = list(sub.poses(timeout=5.0))   # all sent: what is still on its way
    finally:
        sub.close()
        ctx.destroy(linger=0)
    assert [m["seq"] for m in poses] == list(range(2000))
    np.testing.assert_allclose(np.diff([m["t"] for m in poses]), 1 / RATE, rtol=1e-9)
    fl = np.array([m["flags"] for m in poses])
    assert not fl[999] & flags.NO_TARE and fl[1000] & (flags.NO_TARE | flags.RECONNECTED)


def test_endpoint_in_use_is_a_clear_error(tmp_path, rig):
    from armcapd.daemon import open_daemon
    from armcapd.stream.publish import StreamError

    raw, path, cal_path = rig
    ctx = zmq.Context()
    taken = ctx.socket(zmq.PUB)
    taken.setsockopt(zmq.LINGER, 0)
    port = taken.bind_to_random_port("tcp://127.0.0.1")
    try:
        for pub, ctl in ((f"tcp://127.0.0.1:{port}", "tcp://127.0.0.1:*"),
                         ("tcp://127.0.0.1:*", f"tcp://127.0.0.1:{port}")):
            cfg_path = config_file(tmp_path, raw, pub, ctl)
            with pytest.raises(StreamError, match=f"127.0.0.1:{port}"):
                open_daemon(config_path=cfg_path, calibration_path=cal_path, replay=path, context=ctx)
        out = subprocess.run([PY, "-m", "armcapd", "run", "-c", str(cfg_path), "--calibration",
                              str(cal_path), "--replay", str(path)], capture_output=True, text=True,
                             timeout=STARTUP_S)
        assert out.returncode == 2 and f"127.0.0.1:{port}" in out.stderr
        assert "Traceback" not in out.stderr
    finally:
        taken.close()
        ctx.destroy(linger=0)


def test_replay_needs_a_calibration_and_a_readable_one(tmp_path, rig):
    from armcapd.daemon import open_daemon
    from armcapd.errors import ArmcapError

    raw, path, _ = rig
    with pytest.raises(ArmcapError, match="--calibration CAL.json"):
        open_daemon(replay=path)
    with pytest.raises(ArmcapError, match="nope.json: cannot read"):
        open_daemon(replay=path, calibration_path=tmp_path / "nope.json")


def test_killed_and_restarted_daemon(tmp_path, rig):
    """A daemon killed outright (SIGKILL) and started again: the same subscriber reconnects on
    its own, gets the new daemon's meta at once, and counts the restart (seq goes back)."""
    raw, path, cal_path = rig
    pub, ctl = ipc(tmp_path, "pub"), ipc(tmp_path, "ctl")
    cfg_path = config_file(tmp_path, raw, pub, ctl)
    args = ["run", "-c", str(cfg_path), "--calibration", str(cal_path), "--replay", str(path), "--loop"]
    ctx = zmq.Context()
    sub = Subscriber(pub, context=ctx)
    procs = []
    try:
        for k in range(2):
            procs.append(start(args, tmp_path))
            sub.meta = None
            got = []
            for m in sub.poses(timeout=STARTUP_S):
                if sub.meta is None:     # the killed daemon's last poses, still queued here
                    continue
                got.append(m["seq"])
                if len(got) == 1500:
                    break
            assert len(got) == 1500 and sub.meta is not None
            assert got == list(range(got[0], got[0] + 1500))
            if k == 0:
                procs[0].kill()
                procs[0].wait(timeout=WAIT_S)    # its ipc files stay behind; the new one binds anyway
        assert sub.restarts == 1
        assert control.request(ctl, "shutdown", timeout=WAIT_S, context=ctx)["stopping"]
        assert procs[1].wait(timeout=WAIT_S) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        sub.close()
        ctx.destroy(linger=0)
