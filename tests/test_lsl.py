"""The LSL outlets with the real liblsl: a daemon subprocess (``armcapd run --lsl``) on the
synthetic rig, an inlet in this process. liblsl reads ``tests/lsl_api.cfg`` (LSLAPICFG, set
here for this process and the daemons it starts): discovery stays on this machine.

What the time stamps are checked against: the daemon's ``t_mono_ns`` on the ZeroMQ stream (the
block's arrival, which the synthetic rig paces at its last sample's time; the sim driver has no
latency) is the stamp of the block's last sample, the others 1 ms apart before it; the stamps
are 1 ms apart at 1000 Hz; ``pylsl.local_clock()`` is never behind a stamp it receives.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["LSLAPICFG"] = str(Path(__file__).with_name("lsl_api.cfg"))   # before liblsl's first use
pylsl = pytest.importorskip("pylsl", reason="the optional extra lsl (pylsl) is not installed")

from armcapd import config   # noqa: E402
from armcapd import dumps   # noqa: E402
from armcapd import pose   # noqa: E402
from armcapd.stream import control   # noqa: E402
from armcapd.stream.client import Subscriber   # noqa: E402

PY = sys.executable
CHANNELS = [c for c in pose.CSV_COLUMNS if c != "t"]


def rig_config(tmp_path, name="armcapd", **lsl):
    raw = config.load_default().raw
    raw = {**raw, "stream": {**raw["stream"], "pub": f"ipc://{tmp_path}/pub", "ctl": f"ipc://{tmp_path}/ctl"},
           "lsl": {**raw["lsl"], "name": name, **lsl}}
    path = tmp_path / "rig.toml"
    path.write_text(config.dumps(raw))
    return path


def start(args, tmp_path, env=None):
    return subprocess.Popen([PY, "-m", "armcapd", *args], cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def resolve(prop, value, timeout=60.0):
    """The stream whose ``prop`` is ``value``, waited for (a cold daemon compiles first)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = pylsl.resolve_byprop(prop, value, 1, 1.0)
        if found:
            return found[0]
    raise AssertionError(f"no LSL stream with {prop} = {value!r} within {timeout} s")


def channels_of(info):
    out = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        out.append({k: ch.child_value(k) for k in ("label", "marker", "type", "unit")})
        ch = ch.next_sibling()
    return out


def stop(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stderr.read()


def test_pose_and_marker_streams_with_a_real_inlet(tmp_path):
    """An inlet resolves both streams (the marker stream before any marker), reads 1000 samples
    a second labelled as POSE.csv, the values and time stamps those of the samples the daemon
    published over ZeroMQ, and the markers (marker, trial-start, trial-stop) in order; the
    markers also reach the recording and the status."""
    cfg = rig_config(tmp_path)
    rec = tmp_path / "session.armcap"
    ctl = f"ipc://{tmp_path}/ctl"
    sub = Subscriber(f"ipc://{tmp_path}/pub", topics=("pose",))
    proc = start(["run", "-c", str(cfg), "--lsl", "--record", str(rec)], tmp_path)
    try:
        info = resolve("name", "armcapd")
        minfo = resolve("name", "armcapd-markers")
        assert minfo.type() == "Markers" and minfo.nominal_srate() == pylsl.IRREGULAR_RATE
        assert minfo.channel_count() == 1 and minfo.channel_format() == pylsl.cf_string
        markers = pylsl.StreamInlet(minfo)
        markers.open_stream(10)
        inlet = pylsl.StreamInlet(info, max_buflen=30)
        full = inlet.info(10)
        assert (full.name(), full.type(), full.nominal_srate()) == ("armcapd", "MoCap", 1000.0)
        assert full.channel_count() == len(CHANNELS) and full.channel_format() == pylsl.cf_double64
        chans = channels_of(full)
        assert [c["label"] for c in chans] == CHANNELS
        by = {c["label"]: c for c in chans}
        assert by["elbow_x"]["type"] == "PositionX" and by["elbow_x"]["unit"] == "meters"
        assert by["wrist_z"]["type"] == "PositionZ" and by["wrist_z"]["marker"] == "wrist"
        assert by["upper_y"]["type"] == "DirectionY" and by["elbow_deg"]["unit"] == "degrees"
        assert full.source_id() == info.source_id() and full.source_id().startswith("armcapd-")
        inlet.open_stream(10)
        # three seconds of both streams
        zmq_poses = {}
        samples, stamps, received_at = [], [], []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            chunk, ts = inlet.pull_chunk(timeout=0.05)
            if ts:
                received_at.append((pylsl.local_clock(), ts[-1]))
                samples += chunk
                stamps += ts
            for _, p in sub.messages("pose", timeout=0.0):
                zmq_poses[p["elbow_deg"], p["wrist"][0]] = p
        window = stamps[-1] - stamps[0]
        control.request(ctl, "trial_start", label="throw")
        control.request(ctl, "marker", label="between")
        control.request(ctl, "trial_stop")
        cli = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "trial-start"],
                             capture_output=True, text=True, timeout=60)   # no label
        assert cli.returncode == 0 and "recorded: True" in cli.stdout, cli.stderr
        st = control.request(ctl, "status")
        with pytest.raises(control.ControlError, match="under way"):
            control.request(ctl, "trial_start", label="again")
        control.request(ctl, "trial_stop")
        cli = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "trial-stop"],
                             capture_output=True, text=True, timeout=60)
        assert cli.returncode == 2 and cli.stderr.strip() == "armcapd: error: trial_stop: no trial under way"
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 5 and time.monotonic() < deadline:
            s, t = markers.pull_sample(timeout=0.5)
            if s is not None:
                got.append((s[0], t, pylsl.local_clock()))
    finally:
        log = stop(proc)
        sub.close()
    # the samples: 1000 a second, stamped when they were taken
    stamps = np.array(stamps)
    x = np.array(samples)
    assert len(x) >= 2500, log
    assert abs(len(x) / window - 1000) < 20, (len(x), window)      # no sample lost on the way
    d = np.diff(stamps)
    assert np.median(d) == pytest.approx(1e-3, abs=1e-9)
    for now, last in received_at:
        assert now >= last                                          # never stamped in the future
    # the daemon's own poses of the same samples (matched by value): the same values, and the
    # stamp the moment the sample was taken: its block's arrival (t_mono_ns, CLOCK_MONOTONIC,
    # LSL's clock on Linux) less 1 ms per sample after it in the block
    assert abs(pylsl.local_clock() - time.monotonic()) < 1e-3
    block_end = {}
    for p in zmq_poses.values():
        block_end[p["t_mono_ns"]] = max(p["seq"], block_end.get(p["t_mono_ns"], -1))
    matched = 0
    for row, ts in zip(x, stamps):
        p = zmq_poses.get((row[0], row[CHANNELS.index("wrist_x")]))
        if p is None or np.isnan(row[0]):
            continue
        matched += 1
        assert row[CHANNELS.index("flags")] == p["flags"]
        np.testing.assert_array_equal(row[CHANNELS.index("elbow_x"):CHANNELS.index("elbow_z") + 1], p["elbow"])
        taken = p["t_mono_ns"] / 1e9 - (block_end[p["t_mono_ns"]] - p["seq"]) / 1000.0
        assert ts == pytest.approx(taken, abs=2e-5)
    assert matched >= 2000, matched
    # the markers, in order, stamped when they were given
    assert [g[0] for g in got] == ["trial-start:throw", "between", "trial-stop", "trial-start",
                                   "trial-stop"], log
    t = [g[1] for g in got]
    assert all(a < b for a, b in zip(t, t[1:])) and all(g[1] <= g[2] for g in got)
    assert st["trial"]["label"] == "" and st["last_marker"]["label"] == "trial-start"
    assert st["markers"] == 4
    labels = [label for _, label in dumps.read(rec).markers]
    assert labels == ["trial-start:throw", "between", "trial-stop", "trial-start", "trial-stop"]


def test_source_id_is_the_rigs(tmp_path):
    """Two runs of the same rig have the same source_id (an inlet recovers across a restart);
    another channel map, another id; ``[lsl] source_id`` is taken as given; a name set in the
    config names both streams."""
    from armcapd.drivers.sim import SimDriver
    from armcapd.lab.lsl import LslSink

    def sink(cfg):
        d = SimDriver(cfg).open()
        try:
            return LslSink(cfg, d)
        finally:
            d.close()

    cfg = config.load(rig_config(tmp_path))
    ids = []
    for _ in range(2):
        s = sink(cfg)
        ids.append(s.source_id)
        s.close()
    other = config.load_default().raw
    other["sensors"]["forearm"]["acc_low"]["channels"] = [31, 30, 29]
    other = config.from_dict(other)
    named = config.load(rig_config(tmp_path, name="rig-b", source_id="lab-3-arm"))
    s = sink(named)
    try:
        assert resolve("source_id", "lab-3-arm", 10).name() == "rig-b"
        assert resolve("name", "rig-b-markers", 10).source_id() == "lab-3-arm-markers"
    finally:
        s.close()
    assert ids[0] == ids[1]
    assert sink(other).source_id != ids[0]


def test_lsl_without_pylsl_says_how_to_install(tmp_path):
    """``--lsl`` (or ``[lsl] enabled = true``) where pylsl cannot be imported: one line naming
    the extra, exit 2, before any kernel is compiled."""
    hide = tmp_path / "hide"
    (hide / "pylsl").mkdir(parents=True)
    (hide / "pylsl" / "__init__.py").write_text("raise ImportError(\"No module named 'pylsl'\")\n")
    env = {"PYTHONPATH": str(hide)}
    for args in (["run", "-c", str(rig_config(tmp_path)), "--lsl"],
                 ["run", "-c", str(rig_config(tmp_path, enabled=True))]):
        p = start(args, tmp_path, env)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "armcapd[lsl]" in lines[0] and "pylsl" in lines[0], err
    assert "lsl.enabled" in lines[0]


def test_lsl_config_is_checked(tmp_path):
    path = tmp_path / "bad.toml"
    raw = config.load_default().raw
    raw["lsl"] = {"enabled": "yes", "colour": 1}
    path.write_text(config.dumps(raw))
    p = subprocess.run([PY, "-m", "armcapd", "config", "check", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2
    assert "lsl.enabled: expected true or false" in p.stderr and "lsl.colour: unknown key" in p.stderr
