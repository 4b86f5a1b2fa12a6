"""The ``motion`` topic, live positions carried on from each correction, the fixed shoulder and
the default rig, end to end: ``armcapd simulate`` writes the sessions, the real daemon replays
them (a subprocess, or in this process for the fixed shoulder), subscribers in other processes
(this one, ``armcapd tail``) read them; ``armcapd process`` and the simulator's truth are the
references."""

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from armcapd import config
from armcapd import flags
from armcapd import pose
from armcapd.estimate.calibration import Calibration
from armcapd.stream import messages
from armcapd.stream.client import Subscriber

PY = sys.executable
STARTUP_S = 180.0   # a daemon subprocess's imports and warm-up on a busy machine
WAIT_S = 120.0
GEOMETRY = ("E12", "e1", "e2", "L1", "L2")


def simulate(out, scenario):
    subprocess.run([PY, "-m", "armcapd", "simulate", str(out), "--scenario", scenario],
                   check=True, capture_output=True, timeout=600)
    info = json.loads((out / "truth.json").read_text())
    truth = dict(np.load(out / "truth.npz"))
    cal = info["calibration"]
    Calibration.from_dict({**{k: cal[k] for k in GEOMETRY}, "matching": cal["matching"],
                           "corrections": cal["corrections"]}, "truth").save(out / "cal.json")
    return info, truth


def with_config(out, pub, ctl, shoulder="free"):
    raw = config.load(out / "config.toml").raw
    raw = {**raw, "stream": {**raw.get("stream", {}), "pub": pub, "ctl": ctl, "hwm": 1_000_000},
           "estimator": {**raw.get("estimator", {}), "shoulder": shoulder}}
    path = out / f"rig-{shoulder}.toml"
    path.write_text(config.dumps(raw))
    return path


def reference(out, cfg_path):
    """``armcapd process`` of the whole dump (no --final-position): its rows."""
    csv = out / "POSE.csv"
    subprocess.run([PY, "-m", "armcapd", "process", str(out / "dump.armcap"), "-c", str(cfg_path),
                    "--calibration", str(out / "cal.json"), "-o", str(csv), "--force"],
                   check=True, capture_output=True, timeout=900)
    return np.genfromtxt(csv, delimiter=",", skip_header=1)


def collect(sub, until, timeout):
    got = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until(got):
        m = sub.recv(timeout=1.0)
        if m is not None:
            got.append(m)
    return got


def wait_meta(d, sub):
    """Serve the in-process daemon ``d``'s publisher until ``sub`` has the meta (or WAIT_S)."""
    deadline = time.monotonic() + WAIT_S
    while sub.meta is None and time.monotonic() < deadline:
        d.pub.poll()
        sub.recv(timeout=0.01)


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    info, truth = simulate(out, "paper")
    return out, info, truth


def test_motions_are_process_and_live_positions_follow_them(tmp_path, paper):
    """A replay of the paper session (in real time) through ``armcapd run``: one ``motion``
    message per motion (the shoulder rotation, the elbow flexions, the three throws: > 100
    samples each), its positions ``process``'s within 1 mm; in each still, once its motion's
    correction has been applied (PROVISIONAL off), the live sensor1 within 1 cm of
    ``process``'s; every motion against the truth; ``armcapd tail --topic motion`` prints them
    as POSE.csv rows."""
    out, info, truth = paper
    pub, ctl = f"ipc://{tmp_path}/pub", f"ipc://{tmp_path}/ctl"
    cfg_path = with_config(out, pub, ctl)
    ctx = zmq.Context()
    sub = Subscriber(pub, topics=("pose", "motion"), context=ctx)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    tail = subprocess.Popen([PY, "-m", "armcapd", "tail", "--topic", "motion", "--format", "csv",
                             "--count", "3", "--endpoint", pub], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    proc = subprocess.Popen([PY, "-m", "armcapd", "run", "-c", str(cfg_path), "--calibration",
                             str(out / "cal.json"), "--replay", str(out / "dump.armcap"),
                             "--wait-subscribers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    n = len(truth["t"])
    try:
        got = collect(sub, lambda g: g and g[-1][0] == "pose" and g[-1][1]["seq"] == n - 1,
                      STARTUP_S + 2 * n / 1000.0)
        got += collect(sub, lambda g: False, 3.0)   # the last motion may follow the last pose
        assert proc.wait(timeout=WAIT_S) == 0, proc.stderr.read()
        tail_out, tail_err = tail.communicate(timeout=WAIT_S)
    finally:
        for p in (proc, tail):
            if p.poll() is None:
                p.kill()
        sub.close()
        ctx.destroy(linger=0)
    rows = reference(out, cfg_path)
    motions = [m for topic, m in got if topic == "motion"]
    poses = [m for topic, m in got if topic == "pose"]
    assert [m["seq"] for m in poses] == list(range(n)) and sub.lost == 0

    # the messages: the contract's keys, numbers, motion after motion, each process's rows
    assert len(motions) == 5, [(m["seq0"], m["seq1"]) for m in motions]
    fl = rows[:, pose.FLAGS].astype(int)
    tared = int(np.argmax((fl & (flags.NO_TARE | flags.IN_TARE)) == 0))
    assert motions[0]["seq0"] > tared
    for a, b in zip(motions, motions[1:]):
        assert b["seq0"] == a["seq1"] + 1
    for m in motions:
        assert set(m) == set(messages.MOTION_KEYS)
        k = np.arange(m["seq0"], m["seq1"] + 1)
        assert len(k) > 100 and len(m["t"]) == len(k)
        np.testing.assert_array_equal(m["t"], [p["t"] for p in poses[m["seq0"]:m["seq1"] + 1]])
        for key, sl in (("sensor1", pose.SENSOR1), ("shoulder", pose.SHOULDER), ("elbow", pose.ELBOW_POS),
                        ("wrist", pose.WRIST)):
            x = np.array(m[key], dtype=float)
            assert x.shape == (len(k), 3) and np.isfinite(x).all()
            assert np.abs(x - rows[k, sl]).max() <= 1e-3, key
        # against the truth (seed 0: 0.0-2.3 cm; the causal integral drifts 15-40 cm a throw):
        # the motion's displacement of the sensor, and its path
        s1 = np.array(m["sensor1"])
        tr = truth["sensor1"][k]
        assert np.linalg.norm((s1[-1] - s1[0]) - (tr[-1] - tr[0])) <= 0.08
        assert np.sqrt(np.mean(np.sum((s1 - s1[0] - (tr - tr[0])) ** 2, axis=1))) <= 0.05
    # the motions cover the protocol's phases and the throws
    starts = [info["windows"]["locked_elbow"][0], info["windows"]["elbow_flexion"][0],
              *[a for a, _ in info["windows"]["throws"]]]
    for m, t0 in zip(motions, starts):
        assert m["t"][0] < t0 < m["t"][-1]

    # live: provisional while moving, within 1 cm of process's in the still after each motion
    live = np.array([p["sensor1"] for p in poses])
    pf = np.array([p["flags"] for p in poses])
    still, prov = (pf & flags.STILL) != 0, (pf & flags.PROVISIONAL) != 0
    moving = ((pf & (flags.STILL | flags.NO_TARE | flags.IN_TARE)) == 0)
    assert prov[moving & (np.arange(n) > motions[0]["seq0"] + 50)].all()
    assert not prov[:motions[0]["seq0"] - 1000].any()
    settled = np.flatnonzero(still & ~prov & (np.arange(n) > motions[0]["seq1"]))
    err = np.linalg.norm(live[settled] - rows[settled, pose.SENSOR1], axis=1)
    assert err.max() <= 0.01, err.max()
    # a correction comes ~1 s into its still (the re-tare) plus its computing, which a loaded
    # machine can stretch past a 2 s still's end: most stills have it in time, the last (4 s) all
    in_time = [m for m in motions if (~prov[m["seq1"]:m["seq1"] + 2000] & still[m["seq1"]:m["seq1"] + 2000]).sum() >= 100]
    assert len(in_time) >= 3 and motions[-1] in in_time, [m["seq1"] for m in in_time]

    # tail: the first three motions' rows, POSE.csv's columns, nan where motion has none
    lines = tail_out.splitlines()
    assert tail.returncode == 0, tail_err
    assert lines[0] == pose.CSV_HEADER
    assert len(lines) - 1 == sum(m["seq1"] - m["seq0"] + 1 for m in motions[:3])
    cells = np.genfromtxt(lines[1:], delimiter=",")
    m0 = motions[0]
    np.testing.assert_allclose(cells[:len(m0["t"]), pose.SENSOR1], m0["sensor1"], atol=1e-6)
    assert np.isnan(cells[:, pose.FLAGS]).all() and np.isnan(cells[:, pose.ELBOW]).all()


def test_fixed_shoulder_seated_live_and_offline(tmp_path):
    """``[estimator] shoulder = "fixed"`` on the seated scenario: the shoulder at the origin,
    every position from the orientations; live (the daemon's stream) and offline (``process``)
    within 1 cm RMS of the truth (taken from the shoulder); no motion, nothing provisional."""
    from armcapd.daemon import open_daemon

    out = tmp_path / "seated"
    info, truth = simulate(out, "seated")
    assert info["windows"]["reaches"] and not info["windows"]["throws"]
    assert np.ptp(truth["shoulder"], axis=0).max() < 1e-9       # seated: it never moves
    cfg_path = with_config(out, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*", shoulder="fixed")
    ctx = zmq.Context()
    d = open_daemon(config_path=cfg_path, calibration_path=out / "cal.json",
                    replay=out / "dump.armcap", speed="max", context=ctx)
    sub = Subscriber(d.pub.last_endpoint, topics=("pose", "motion"), context=ctx,
                     rcvhwm=1_000_000)
    got = []
    try:
        wait_meta(d, sub)
        reader = threading.Thread(target=lambda: got.extend(collect(
            sub, lambda g: g and g[-1][0] == "pose" and g[-1][1]["seq"] == len(truth["t"]) - 1,
            WAIT_S * 5)))
        reader.start()
        assert d.run() == 0
        reader.join()
    finally:
        sub.close()
        ctx.destroy(linger=0)
    poses = [m for topic, m in got if topic == "pose"]
    assert len(poses) == len(truth["t"]) and not [m for topic, m in got if topic == "motion"]
    rows = reference(out, cfg_path)
    fl = rows[:, pose.FLAGS].astype(int)
    k = np.flatnonzero((fl & (flags.NO_TARE | flags.IN_TARE)) == 0)
    assert not (fl & flags.PROVISIONAL).any()
    sh = truth["shoulder"][0]
    for key, sl in (("sensor1", pose.SENSOR1), ("elbow", pose.ELBOW_POS), ("wrist", pose.WRIST)):
        ref = truth[key][k] - sh
        live = np.array([poses[i][key] for i in k])
        for what, x in (("live", live), ("offline", rows[k, sl])):
            rms = np.sqrt(np.mean(np.sum((x - ref) ** 2, axis=1)))
            assert rms <= 0.01, (key, what, rms)
        np.testing.assert_allclose(rows[k, pose.SHOULDER], 0.0, atol=1e-12)
        assert np.ptp(ref, axis=0).max() > 0.3          # the arm does move


def default_rig(tmp_path, n, timeout, **driver_options):
    """``armcapd run``'s default config (loopback ports of its own) in this process until a
    subscriber has poses up to seq n - 1: (meta, the pose maps)."""
    from armcapd.daemon import open_daemon

    cfg = config.load_default()
    raw = {**cfg.raw, "stream": {**cfg.raw["stream"], "pub": "tcp://127.0.0.1:*",
                                 "ctl": "tcp://127.0.0.1:*", "hwm": 1_000_000}}
    path = tmp_path / "default.toml"
    path.write_text(config.dumps(raw))
    ctx = zmq.Context()
    d = open_daemon(config_path=path, context=ctx, driver_options=driver_options or None)
    sub = Subscriber(d.pub.last_endpoint, topics=("pose",), context=ctx, rcvhwm=1_000_000)
    got = []
    try:
        wait_meta(d, sub)

        def read():
            got.extend(collect(sub, lambda g: g and g[-1][1]["seq"] >= n - 1, timeout))
            d.stopping = True
        reader = threading.Thread(target=read)
        reader.start()
        assert d.run() == 0
        reader.join()
    finally:
        sub.close()
        ctx.destroy(linger=0)
    return sub.meta, [m for _, m in got]


def test_default_rig_stays_with_its_truth(tmp_path):
    """``armcapd run``'s default: the synthetic rig with its whole true calibration (the parts'
    corrections included, in meta); a pose for every sample from the start; over the session
    (real time) sensor1 within 0.3 m of the rig's true position once each motion is
    corrected (not PROVISIONAL: during a motion the causal integral drifts, up to ~2 m over the
    10 s shoulder rotation). (The 10 minutes: scripts/bench_default_rig.py.)"""
    from armcapd import sim
    s = sim.synthesize("paper", 0)
    n = len(s.t)
    meta, poses = default_rig(tmp_path, n, WAIT_S * 3)
    assert set(meta["calibration"]) >= {"matching", "corrections"}
    assert [m["seq"] for m in poses[:n]] == list(range(n))
    fl = np.array([m["flags"] for m in poses[:n]])
    k = np.flatnonzero((fl & (flags.NO_TARE | flags.IN_TARE)) == 0)
    assert k[0] < 1000 and np.all(np.diff(k) == 1)
    k = k[(fl[k] & flags.PROVISIONAL) == 0]
    assert len(k) > 5_000
    live = np.array([poses[i]["sensor1"] for i in k])
    err = np.linalg.norm(live - s.truth["sensor1"][k], axis=1)
    assert err.max() <= 0.3, err.max()


def continued_truth(s, seq):
    """The synthetic rig's sensor1 (len(seq), 3) with its session repeated: each repeat starts
    where the one before ended, turned about the vertical as it ended (the sensors, at rest,
    cannot tell the two apart)."""
    tr = s.truth["sensor1"]
    n = len(tr)
    R = s.truth["E1"][-1] @ s.truth["E1"][0].T
    yaw = np.arctan2(R[1, 0], R[0, 0])
    rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0],
                             [0.0, 0.0, 1.0]])
    starts = [np.zeros(3)]
    for L in range(1, int(seq.max() // n) + 1):
        starts.append(starts[-1] + rz((L - 1) * yaw) @ tr[-1])
    return np.array([starts[k // n] + rz((k // n) * yaw) @ tr[k % n] for k in seq])


def test_default_rig_repeats_stay_with_their_truth(tmp_path):
    """The default rig over its first two sessions (90 s of the rig, at twice real time): the
    parts' drift walks on across the repeat (the simulator does not start it over), and the
    estimator takes the gyro biases afresh at each re-tare, so each motion's correction holds:
    the rows not PROVISIONAL within 0.2 m of the truth continued across the repeat (seed 0:
    0.13 m; before: the first motion of the repeat corrected 0.29 m off, 0.59 m by 90 s)."""
    from armcapd import sim
    s = sim.synthesize("paper", 0)
    total = 90_000
    _, poses = default_rig(tmp_path, total, WAIT_S * 4, speed=2.0)
    poses = poses[:total]
    seq = np.array([m["seq"] for m in poses])
    assert len(poses) == total and (seq == np.arange(total)).all()
    fl = np.array([m["flags"] for m in poses])
    tared = (fl & (flags.NO_TARE | flags.IN_TARE)) == 0
    assert np.flatnonzero(tared)[0] < 1000 and tared[np.flatnonzero(tared)[0]:].all()
    settled = np.flatnonzero(tared & ((fl & flags.PROVISIONAL) == 0))
    assert (settled > len(s.t)).sum() > 5_000          # the second session's too
    live = np.array([poses[i]["sensor1"] for i in settled])
    err = np.linalg.norm(live - continued_truth(s, settled), axis=1)
    assert err.max() <= 0.2, err.max()
