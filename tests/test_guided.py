"""Guided calibration (``armcapd calibrate --live``) against a real, uncalibrated daemon
subprocess on the synthetic rig, which performs the protocol by itself (4x real time): the
saved CAL.json against the rig's true calibration at issue 3's limits, loaded into the daemon;
a step too weak for the config asked again, then refused with the daemon left as it was. The
steps' windows, in process on the rig's session, against where its true rates cross the still
threshold."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from armcapd import config
from armcapd import dumps as dump
from armcapd import flags
from armcapd.estimate import fit
from armcapd.estimate.guided import Guide
from armcapd.estimate.windows import runs
from armcapd.fusion import Fusion
from armcapd.sim import synthesize
from armcapd.stream import control
from armcapd.stream.client import Subscriber

PY = sys.executable
SPEED = 4.0


def rig_config(tmp_path, speed=SPEED, **guided):
    raw = config.load_default().raw
    raw = {**raw, "stream": {**raw["stream"], "pub": f"ipc://{tmp_path}/pub", "ctl": f"ipc://{tmp_path}/ctl"},
           "driver": {"name": "sim", "options": {"scenario": "paper", "seed": 0, "speed": speed}},
           "guided": {**raw.get("guided", {}), **guided}}
    path = tmp_path / "rig.toml"
    path.write_text(config.dumps(raw))
    return path, raw["stream"]["pub"], raw["stream"]["ctl"]


def armcapd(args, tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([PY, "-m", "armcapd", *args], cwd=tmp_path, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.fixture
def daemon(tmp_path):
    """Yields a function that starts the uncalibrated daemon on the rig; the rig starts once
    one subscriber (the calibration) has the meta, so that it sees the session from its start."""
    procs = []

    def start(cfg):
        p = armcapd(["run", "-c", str(cfg), "--uncalibrated", "--wait-subscribers", "1"], tmp_path)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=60)


def shutdown(ctl, proc):
    control.request(ctl, "shutdown", timeout=60)
    assert proc.wait(timeout=60) == 0


def test_guided_calibration_matches_the_rigs_truth_and_is_loaded(tmp_path, daemon):
    cfg, pub, ctl = rig_config(tmp_path)
    out = tmp_path / "cal.json"
    flow = armcapd(["calibrate", "--live", "-c", str(cfg), "--yes", "--timeout", "180", "-o", str(out)],
                   tmp_path)
    proc = daemon(cfg)
    stdout, stderr = flow.communicate(timeout=300)
    assert flow.returncode == 0, stdout + stderr
    lines = stdout.splitlines()
    assert "\r" not in stdout and "\x1b" not in stdout          # not a terminal: plain lines
    for i, title in enumerate(("hanging still", "shoulder rotation", "still", "elbow flexion", "still")):
        assert any(line.startswith(f"step {i + 1}/5, {title}") for line in lines), stdout
    assert sum(line.startswith("  ok:") for line in lines) == 5 and "repeat:" not in stdout, stdout
    assert f"loaded into the daemon: {out}" in lines

    rig = synthesize("paper", 0)
    truth = rig.info["calibration"]
    cal = json.loads(out.read_text())
    assert fit.rotation_angle_deg(np.array(cal["E12"]).T @ np.array(truth["E12"])) <= 0.5
    for k, limit in (("e1", 0.5), ("e2", 0.5), ("L1", 2.0), ("L2", 2.0)):
        assert fit.angle_deg(cal[k], truth[k]) <= limit, (k, cal[k], truth[k])

    # the daemon reports it, its meta carries it, and it tares with it
    st = control.request(ctl, "status", timeout=60)
    assert st["calibration"]["source"] == str(out) and st["recording"] is None
    assert st["estimator"]["calibrated"]
    with Subscriber(pub, topics=("pose",)) as sub:
        meta = sub.wait_meta(timeout=60)
        assert meta["calibration"]["E12"] == cal["E12"]
        tared = [m for _, m in zip(range(2000), (m for m in sub.poses(timeout=60)
                                                  if not np.isnan(m["elbow_deg"])))]
    assert len(tared) == 2000
    # the rig repeats its session: sample seq is the session's sample seq mod its length
    true_elbow = rig.truth["elbow_deg"][np.array([m["seq"] for m in tared]) % len(rig.t)]
    err = np.array([m["elbow_deg"] for m in tared]) - true_elbow
    assert np.sqrt(np.mean(err ** 2)) < 0.5, err
    # the session the fit used is on disk, on the stream's clock
    (rec_path,) = tmp_path.glob("cal-session-*.armcap")
    assert f"recording the session to {rec_path}" in lines
    rec = dump.read(rec_path)
    a, b = cal["quality"]["windows_s"]["locked_elbow"]
    assert rec.t[0] <= a < b <= rec.t[-1]
    shutdown(ctl, proc)


class Feed:
    """The rig's session as the daemon's uncalibrated ``imu`` maps, ``block`` samples each."""

    def __init__(self, session, block=20):
        self.s, self.block, self.k = session, block, 0
        self.fu = Fusion(session.config).convert(session.counts)

    def imu(self):
        k, b = self.k, self.block
        self.k += b
        return {"seq": k, "n": b, "t": self.s.t[k:k + b], "gyro": self.fu.gyro[k:k + b],
                "acc": self.fu.acc[k:k + b]}

    def drain(self):
        pass


class Quiet:
    yes = True

    def line(self, text):
        pass

    def ready(self):
        pass

    def progress(self, frac, text):
        pass


def test_step_windows_start_and_end_where_the_true_rates_cross_the_still_threshold():
    """Each still step's window begins where the still began, a motion's ends there: the
    samples where the rig's true rates (either sensor) reach the still threshold are the
    flexion's window to within 10 ms, and each still step begins within 10 ms of the end of
    the rotation or flexion before it (the still is detected a window, 100 ms, later)."""
    rig = synthesize("paper", 0)
    guide = Guide(rig.config, Feed(rig), Quiet())
    guide.run_steps()
    rate = rig.rate_hz
    gthr = np.radians(rig.config.section("still")["gyro_dps"])
    moving = (np.linalg.norm(rig.truth["gyro"], axis=2) >= gthr).any(axis=1)
    spans = runs(moving)
    phases = {k: (a * rate, b * rate) for k, a, b in rig.info["phases"][:4]}

    def within(kind):     # the first and past the last truly moving sample of a phase
        a, b = phases[kind]
        inside = [(c, d) for c, d in spans if a <= c < b]
        return inside[0][0], inside[-1][1]

    tol = 0.010 * rate
    rot, flex = within("locked_elbow"), within("elbow_flexion")
    a, b = guide.windows["elbow_flexion"]
    assert abs(a - flex[0]) <= tol and abs(b - flex[1]) <= tol, ((a, b), flex)
    hang, after_rot, after_flex = guide.stills
    assert hang[0] == 0 and guide.windows["static_hanging"] == hang
    assert abs(after_rot[0] - rot[1]) <= tol, (after_rot, rot)
    assert after_flex[0] == b
    c, d = guide.windows["locked_elbow"]
    assert rot[0] < c < d < rot[1]


def test_a_weak_step_is_asked_again_then_refused(tmp_path, daemon):
    """A config that asks for a longer rotation than the rig makes (12 s; it turns for 10):
    the rotation is too short, asked again; the next motion (the flexion) is no locked-elbow
    rotation; after two attempts the command fails with exit 2 naming the step, nothing is
    written or loaded, and the daemon stops recording."""
    cfg, pub, ctl = rig_config(tmp_path, rotation_s=12.0)
    out = tmp_path / "cal.json"
    flow = armcapd(["calibrate", "--live", "-c", str(cfg), "--yes", "--attempts", "2",
                    "--timeout", "180", "-o", str(out)], tmp_path)
    proc = daemon(cfg)
    stdout, stderr = flow.communicate(timeout=300)
    assert flow.returncode == 2, stdout + stderr
    repeats = [line for line in stdout.splitlines() if line.startswith("  repeat:")]
    assert len(repeats) == 1 and "too short" in repeats[0] and "at least 12 s" in repeats[0], stdout
    assert "step 2/5, shoulder rotation, elbow locked (again)" in stdout
    assert "step 2 (shoulder rotation, elbow locked) failed 2 times" in stderr
    assert "Traceback" not in stderr
    assert not out.exists()
    st = control.request(ctl, "status", timeout=60)
    assert st["calibration"]["source"] is None and st["recording"] is None
    assert not st["estimator"]["calibrated"]
    # uncalibrated: imu flows, every pose is nan and flagged NO_TARE
    with Subscriber(pub, topics=("pose", "imu")) as sub:
        sub.wait_meta(timeout=60)
        got = {}
        for topic, m in sub.messages(timeout=60):
            got.setdefault(topic, []).append(m)
            if len(got.get("pose", ())) >= 500 and "imu" in got:
                break
    assert got["imu"] and np.isfinite(np.array(got["imu"][0]["acc"])).all()
    assert all(np.isnan(m["elbow_deg"]) and m["flags"] & flags.NO_TARE for m in got["pose"])
    shutdown(ctl, proc)


def test_live_refuses_a_dump_and_windows(tmp_path):
    for args, what in ((["calibrate", "--live", "x.armcap", "-o", "c.json"], "not from x.armcap"),
                       (["calibrate", "--live", "--locked-elbow", "1:2", "-o", "c.json"], "--locked-elbow"),
                       (["calibrate", "-o", "c.json"], "--live"),
                       (["calibrate", "d.armcap", "--yes", "-o", "c.json"], "only with --live")):
        r = subprocess.run([PY, "-m", "armcapd", *args], cwd=tmp_path, capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and what in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_on_a_terminal_prompts_wait_for_enter_and_bars_show(tmp_path, daemon):
    """On a real pty and without --yes: each motion (and the first step) waits for Enter;
    progress bars are drawn in place; the calibration completes and is loaded. The rig does
    not wait for Enter and what came before it is dropped, so a flow lagging the stream loses
    the start of the next motion: the rig runs at real time here (at 4x, a busy machine's lag
    of ~1.5 s lost the flexion's start, 0.7 s of it left; and before the still test was warmed
    ahead of the stream, its first call, ~1 s, lost all but 1.7 s of the rotation)."""
    import pty
    import select
    import time

    cfg, pub, ctl = rig_config(tmp_path, speed=1.0)
    out = tmp_path / "cal.json"
    master, slave = pty.openpty()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    flow = subprocess.Popen([PY, "-m", "armcapd", "calibrate", "--live", "-c", str(cfg),
                             "--timeout", "180", "-o", str(out)], cwd=tmp_path, env=env,
                            stdin=slave, stdout=slave, stderr=subprocess.PIPE)
    os.close(slave)
    proc = daemon(cfg)
    text, enters = b"", 0
    deadline = time.monotonic() + 300
    try:
        while flow.poll() is None and time.monotonic() < deadline:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    chunk = os.read(master, 65536)
                except OSError:          # the flow closed the pty
                    break
                text += chunk
                while text.count(b"press Enter when ready") > enters:
                    os.write(master, b"\n")
                    enters += 1
        flow.wait(timeout=120)
    finally:
        os.close(master)
    assert flow.returncode == 0, text.decode(errors="replace") + flow.stderr.read().decode()
    shown = text.decode(errors="replace")
    assert enters >= 3                                   # hanging, rotation, flexion
    assert "\r  [" in shown and "#" in shown             # bars redrawn in place
    assert shown.count("  ok:") == 5
    assert out.exists() and control.request(ctl, "status", timeout=60)["calibration"]["source"] == str(out)
    shutdown(ctl, proc)
