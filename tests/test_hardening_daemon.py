"""A hostile or careless client against the real daemon (a subprocess replaying a still arm
in a loop, real sockets on loopback, real files): it answers, keeps streaming and keeps what
it recorded (issue 14, the daemon)."""

import os
import random
import resource
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq

from armcapd import config
from armcapd import dumps as dump
from armcapd.estimate.calibration import Calibration
from armcapd.stream import control
from armcapd.stream.client import Subscriber

from test_daemon import STARTUP_S, WAIT_S, still_counts

PY = sys.executable
RATE = 1000.0


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """(config path, dump path, CAL.json path, pub endpoint, ctl endpoint) of 3 s of the
    still arm; control on TCP (a raw connection can reach it)."""
    d = tmp_path_factory.mktemp("rig")
    cfg = config.load_default()
    path = d / "still.armcap"
    dump.write(path, dump.make_header(cfg, "sim", t0=5.0), 100, still_counts(cfg, int(3 * RATE)))
    cal = Calibration(E12=np.eye(3), e1=[0, 1, 0], e2=[0, 1, 0], L1=[0, 0, -1], L2=[0, 0, -1])
    cal.save(d / "cal.json")
    return cfg.raw, path, d / "cal.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_daemon(tmp_path, rig, *extra, preexec_fn=None):
    """A looping replay daemon: (process, pub endpoint, ctl endpoint)."""
    raw, path, cal = rig
    pub, ctl = f"ipc://{tmp_path}/pub", f"tcp://127.0.0.1:{free_port()}"
    cfg = tmp_path / "rig.toml"
    cfg.write_text(config.dumps({**raw, "stream": {**raw["stream"], "pub": pub, "ctl": ctl}}))
    proc = subprocess.Popen([PY, "-m", "armcapd", "run", "-c", str(cfg), "--calibration", str(cal),
                             "--replay", str(path), "--loop", *extra], cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn)
    return proc, pub, ctl


@pytest.fixture
def daemon(tmp_path, rig):
    """A running daemon and a subscriber that has its first pose: (proc, sub, ctl, ctx)."""
    proc, pub, ctl = start_daemon(tmp_path, rig)
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("pose", "status"), context=ctx)
    try:
        first = next(sub.poses(timeout=STARTUP_S), None)
        assert first is not None, proc.stderr.read() if proc.poll() is not None else "no pose"
        yield proc, sub, ctl, ctx
    finally:
        sub.close()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
        ctx.destroy(linger=0)


def next_seq(sub) -> int:
    m = next(sub.poses(timeout=WAIT_S), None)
    assert m is not None, "the stream stopped"
    return m["seq"]


def still_streaming(sub, proc):
    """Poses keep coming: the seq moves on by a second's worth."""
    s0 = next_seq(sub)
    deadline = time.monotonic() + WAIT_S
    while next_seq(sub) < s0 + 1000:
        assert time.monotonic() < deadline, "the stream stalled"
    assert proc.poll() is None


def ctl_error(ctl, ctx, cmd, **args) -> str:
    with pytest.raises(control.ControlError) as e:
        control.request(ctl, cmd, timeout=WAIT_S, context=ctx, **args)
    return str(e.value)


# -- 1. a recording that cannot be written ---------------------------------------------------
def test_record_start_into_a_missing_folder_is_refused(daemon, tmp_path):
    proc, sub, ctl, ctx = daemon
    err = ctl_error(ctl, ctx, "record_start", file=str(tmp_path / "missing" / "a.armcap"))
    assert "no folder" in err and "missing" in err
    assert err.count("record_start:") == 1                     # the prefix is not doubled
    st = control.request(ctl, "status", timeout=WAIT_S, context=ctx)
    assert st["recording"] is None
    still_streaming(sub, proc)
    rec = tmp_path / "ok.armcap"                               # a good path still records
    assert control.request(ctl, "record_start", file=str(rec), timeout=WAIT_S, context=ctx)["file"] == str(rec)
    err = ctl_error(ctl, ctx, "record_start", file=str(tmp_path / "b.armcap"))
    assert err == f"record_start: already recording to {rec}"
    control.request(ctl, "record_stop", timeout=WAIT_S, context=ctx)
    assert ctl_error(ctl, ctx, "record_stop") == "record_stop: not recording"
    assert len(dump.read(rec).seq) > 0


def test_run_record_into_a_missing_folder_exits_2_before_streaming(tmp_path, rig):
    proc, pub, ctl = start_daemon(tmp_path, rig, "--record", str(tmp_path / "missing" / "a.armcap"))
    try:
        rc = proc.wait(timeout=STARTUP_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = proc.stderr.read()
    assert rc == 2, err
    # refused by the command's output check before the daemon is built (the folder named)
    assert "Traceback" not in err and "streaming on" not in err
    assert f"the folder {tmp_path / 'missing'} does not exist" in err


def _limit_file_size():
    """In the daemon's process: files may grow to 300 kB; past it a write fails with EFBIG
    (SIGXFSZ ignored, as Python does anyway)."""
    import signal
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))


def test_a_write_error_stops_the_recording_not_the_stream(tmp_path, rig):
    """A recording that hits the file size limit: closed with what it has (it reads to its
    last complete block), the reason on status and in the log, the stream goes on."""
    rec = tmp_path / "big.armcap"
    proc, pub, ctl = start_daemon(tmp_path, rig, "--record", str(rec), preexec_fn=_limit_file_size)
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("pose", "status"), context=ctx)
    try:
        st = None
        deadline = time.monotonic() + STARTUP_S
        for topic, m in sub.messages(timeout=STARTUP_S):
            if topic == "status" and m["recording_error"]:
                st = m
                break
            assert time.monotonic() < deadline and proc.poll() is None
        assert st is not None, proc.stderr.read() if proc.poll() is not None else "no status"
        assert st["recording"] is None and str(rec) in st["recording_error"]
        assert "too large" in st["recording_error"]              # EFBIG's strerror
        still_streaming(sub, proc)
        assert control.request(ctl, "status", timeout=WAIT_S, context=ctx)["recording_error"] == st["recording_error"]
        proc.terminate()
        rc = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        ctx.destroy(linger=0)
    log = proc.stderr.read()
    assert rc == 0, log
    assert "recording stopped" in log and "Traceback" not in log
    d = dump.read(rec)                                          # up to the last complete block
    assert 0 < rec.stat().st_size <= 300_000
    assert len(d.seq) > 1000
    np.testing.assert_array_equal(np.diff(d.seq), 1)
    np.testing.assert_array_equal(d.counts[0], dump.read(rig[1]).counts[0])


# -- 2. control never blocks acquisition ----------------------------------------------------
def test_load_calibration_refuses_what_is_not_a_regular_small_file(daemon, tmp_path):
    proc, sub, ctl, ctx = daemon
    fifo = tmp_path / "cal.fifo"
    os.mkfifo(fifo)
    assert "not a regular file" in ctl_error(ctl, ctx, "load_calibration", path=str(fifo))
    assert "not a regular file" in ctl_error(ctl, ctx, "load_calibration", path="/dev/zero")
    assert "not a regular file" in ctl_error(ctl, ctx, "load_calibration", path=str(tmp_path))
    big = tmp_path / "big.json"
    big.write_text(" " * 2_000_000)
    assert "over the 1000000" in ctl_error(ctl, ctx, "load_calibration", path=str(big))
    still_streaming(sub, proc)


def test_a_huge_request_is_refused_and_not_logged(daemon):
    proc, sub, ctl, ctx = daemon
    err = ctl_error(ctl, ctx, "marker", label="x" * 10_000_000)
    assert "over the 65536 allowed" in err
    control.request(ctl, "marker", label="y" * 50_000, timeout=WAIT_S, context=ctx)   # under 64 kB
    still_streaming(sub, proc)
    proc.terminate()
    proc.wait(timeout=WAIT_S)
    log = proc.stderr.read()
    assert "x" * 1000 not in log and "y" * 201 not in log and "y" * 200 in log
    assert len(log) < 20_000


# -- 4. a garbled control connection ---------------------------------------------------------
def test_garbage_on_the_control_port_costs_nobody_a_reply(daemon):
    proc, sub, ctl, ctx = daemon
    host, port = ctl.removeprefix("tcp://").rsplit(":", 1)
    rnd = random.Random(14)
    with socket.create_connection((host, int(port)), timeout=WAIT_S) as raw:
        try:
            raw.sendall(bytes(rnd.getrandbits(8) for _ in range(100_000)))
        except OSError:
            pass                                                # the daemon may hang up on it
        st = control.request(ctl, "status", timeout=WAIT_S, context=ctx)
    assert st["ok"] and st["recording"] is None
    for _ in range(3):                                          # and every request after
        assert control.request(ctl, "status", timeout=WAIT_S, context=ctx)["ok"]
    still_streaming(sub, proc)


# -- 5. status tells the truth ---------------------------------------------------------------
def test_status_rate_is_the_streams(daemon):
    """A replay paced at 1000 Hz: every status from the first on says 1000 Hz to within 5 %
    (counting a period's samples against its wall time said 900 to 1100)."""
    proc, sub, ctl, ctx = daemon
    rates = []
    for topic, m in sub.messages(timeout=WAIT_S):
        if topic == "status" and m["seq"] is not None:
            rates.append(m["rate_hz"])
            if len(rates) == 8:
                break
    assert len(rates) == 8
    assert all(950 < r < 1050 for r in rates), rates


# -- 3. a subscription flood -------------------------------------------------------------------
def rss_kb(pid) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_a_subscription_flood_is_refused_counted_and_its_sender_dropped(daemon, tmp_path):
    """100,000 distinct subscriptions from one XSUB: the daemon holds only the topics'
    prefixes, refuses and counts the rest, shuts the flooding connection down (libzmq keeps a
    record of every subscription a peer sends: what one connection can make it hold is
    bounded), does not grow with them, and keeps streaming to a subscriber that joins meanwhile."""
    from armcapd.stream.publish import GRANTED, REFUSED_PER_PEER

    proc, sub, ctl, ctx = daemon
    before = rss_kb(proc.pid)
    flood = ctx.socket(zmq.XSUB)
    flood.setsockopt(zmq.LINGER, 0)
    flood.setsockopt(zmq.SNDHWM, 0)
    flood.connect(f"ipc://{tmp_path}/pub")
    rnd = random.Random(3)
    n = 100_000
    for _ in range(n):
        flood.send(b"\x01" + rnd.randbytes(16))
    deadline = time.monotonic() + 4 * WAIT_S
    while True:
        st = control.request(ctl, "status", timeout=WAIT_S, context=ctx)
        if st["subscribers_dropped"] >= 1:
            break
        assert time.monotonic() < deadline, st
        time.sleep(0.2)
    assert st["subscriptions_refused"] > REFUSED_PER_PEER
    assert 0 < st["subscriptions_held"] <= len(GRANTED)
    late = Subscriber(f"ipc://{tmp_path}/pub", context=ctx)    # joins while the flooder retries
    try:
        assert late.wait_meta(timeout=WAIT_S) is not None
        assert late.recv(timeout=WAIT_S) is not None
    finally:
        late.close()
    still_streaming(sub, proc)
    flood.close()
    still_streaming(sub, proc)
    grown_mb = (rss_kb(proc.pid) - before) / 1024
    assert grown_mb < 30, f"the daemon grew by {grown_mb:.0f} MB"     # 95 MB when it held them all
