"""The motion worker process, for real: ``armcapd run`` on the synthetic rig (real time) in a
subprocess, a subscriber in this one. Its worker killed with SIGKILL: the pose stream goes on
without a gap, the worker is restarted (``status``'s ``motions``) and corrects the motions after
it; ``reset-position`` still rebases the motions on the live position; SIGINT to the process group
(Ctrl-C) stops the daemon and its worker cleanly; a daemon killed outright leaves no worker (nor its endpoints' folder) behind."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zmq

from armcapd import config
from armcapd.stream import control, messages
from armcapd.stream.client import Subscriber

PY = sys.executable
STARTUP_S = 180.0   # a daemon subprocess's imports and warm-up on a busy machine
WAIT_S = 120.0      # the paper session's next corrected motion, on a busy machine


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def start(tmp_path):
    raw = config.load_default().raw
    pub, ctl = f"ipc://{tmp_path}/pub", f"ipc://{tmp_path}/ctl"
    raw = {**raw, "stream": {**raw["stream"], "pub": pub, "ctl": ctl, "hwm": 1_000_000}}
    cfg = tmp_path / "rig.toml"
    cfg.write_text(config.dumps(raw))
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([PY, "-m", "armcapd", "run", "-c", str(cfg)], stderr=log,
                            stdout=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            start_new_session=True)   # its own process group, as in a terminal
    return proc, pub, ctl


class Reader:
    """The subscriber's messages, the poses' seqs kept (for gaps), the last status and the
    motions."""

    def __init__(self, sub):
        self.sub, self.seqs, self.motions, self.status, self.sensor1 = sub, [], [], None, {}

    def until(self, cond, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            m = self.sub.recv(timeout=1.0)
            if m is None:
                continue
            topic, body = m
            if topic == "pose":
                self.seqs.append(body["seq"])
                self.sensor1[body["seq"]] = body["sensor1"]
            elif topic == "motion":
                self.motions.append(body)
            elif topic == "status":
                self.status = body
        return cond()


def worker(r):
    return r.status["motions"] if r.status else {}


def test_a_killed_worker_is_restarted_and_the_stream_goes_on(tmp_path):
    proc, pub, ctl = start(tmp_path)
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("pose", "motion", "status"), context=ctx, rcvhwm=1_000_000)
    r = Reader(sub)
    log = tmp_path / "daemon.log"
    try:
        assert r.until(lambda: r.motions and worker(r).get("worker") == "running",
                       STARTUP_S + WAIT_S), log.read_text()
        first = worker(r)["pid"]
        assert alive(first) and first != proc.pid
        os.kill(first, signal.SIGKILL)
        killed_at = r.seqs[-1]
        n_before = len(r.motions)
        # restarted (a new pid, warm), and correcting again: a motion wholly after the kill
        assert r.until(lambda: worker(r).get("restarts") == 1 and worker(r)["worker"] == "running"
                       and r.motions[-1]["seq0"] > killed_at, 2 * WAIT_S), (worker(r), log.read_text())
        second = worker(r)["pid"]
        assert second != first and alive(second) and not alive(first)
        assert proc.poll() is None
        # the stream went on meanwhile: every sample, none twice, well past the kill
        seqs = np.array(r.seqs)
        assert np.all(np.diff(seqs) == 1) and sub.lost == 0
        assert seqs[-1] - killed_at > 2000
        m = r.motions[-1]
        assert len(r.motions) > n_before and set(m) == set(messages.MOTION_KEYS)
        for key in messages.MOTION_VECTORS:
            x = np.array(m[key], float)
            assert x.shape == (m["seq1"] - m["seq0"] + 1, 3) and np.isfinite(x).all()
        # reset-position: the live position starts again at the origin (at seq k), and the
        # first motion after it goes on from the live position at its still's anchor, not from
        # the corrections before
        control.request(ctl, "reset_position", timeout=WAIT_S, context=ctx)
        reset_at = r.seqs[-1]
        assert r.until(lambda: r.motions[-1]["seq0"] > reset_at + 3000, 2 * WAIT_S), worker(r)
        k = next(k for k in range(reset_at + 1, reset_at + 3000)
                 if np.linalg.norm(r.sensor1[k]) < 1e-3)   # the origin again
        m = next(m for m in r.motions if m["seq0"] - 1 >= k)
        np.testing.assert_allclose(m["sensor1"][0], r.sensor1[m["seq0"] - 1], atol=0.01)
        os.killpg(proc.pid, signal.SIGINT)   # Ctrl-C: the daemon and its worker alike
        assert proc.wait(timeout=WAIT_S) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.close()
        ctx.destroy(linger=0)
    text = log.read_text()
    assert "motion worker (pid %d) exited (-9)" % first in text
    assert "Traceback" not in text
    assert not alive(second), "the daemon's end left its motion worker running"


def test_a_killed_daemon_leaves_no_worker(tmp_path):
    proc, pub, _ = start(tmp_path)
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("status",), context=ctx)
    r = Reader(sub)
    try:
        assert r.until(lambda: worker(r).get("worker") == "running", STARTUP_S), \
            (tmp_path / "daemon.log").read_text()
        pid = worker(r)["pid"]
        assert alive(pid)
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        folder = Path(args[args.index(b"armcapd.daemon.motion_worker") + 1].decode()
                      .removeprefix("ipc://")).parent
        assert folder.is_dir()
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.close()
        ctx.destroy(linger=0)
    deadline = time.monotonic() + WAIT_S
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(pid), "a motion worker outlived its daemon"
    assert not folder.exists()   # the daemon's endpoints, removed by its worker
