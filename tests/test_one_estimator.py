"""One estimator: a dump from ``armcapd simulate``, replayed through a real ``armcapd run
--replay --speed max`` and caught by a real ``armcapd tail --format csv``, gives the poses of
``armcapd process`` on the same dump and calibration: the same rows (same t), the same tare and
re-tares (flags), the elbow angle and the link vectors equal; only the positions (offline
look-ahead) differ."""

import os
import subprocess
import sys

import numpy as np

from armcapd import config
from armcapd import dumps as dump
from armcapd import flags
from armcapd import pose

PY = sys.executable
#: a subprocess's wait, s: long enough for a busy machine (it ends when the process does)
WAIT_S = 600


def armcapd(args, cwd, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([PY, "-m", "armcapd", *args], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def done(p, timeout):
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err
    return out


def read_csv(text):
    lines = text.splitlines()
    assert lines[0] == pose.CSV_HEADER
    return [line.split(",") for line in lines[1:]]


def test_replay_through_the_daemon_gives_the_poses_of_process(tmp_path):
    sim_dir = tmp_path / "sim"
    done(armcapd(["simulate", str(sim_dir), "--scenario", "paper", "--seed", "1"], tmp_path), WAIT_S)
    dump_path, cal_path = sim_dir / "dump.armcap", tmp_path / "cal.json"
    done(armcapd(["calibrate", str(dump_path), "-o", str(cal_path)], tmp_path), WAIT_S)
    pose_csv = tmp_path / "pose.csv"
    done(armcapd(["process", str(dump_path), "--calibration", str(cal_path), "-o", str(pose_csv)],
                 tmp_path), WAIT_S)

    raw = config.load(sim_dir / "config.toml").raw
    pub, ctl = f"ipc://{tmp_path}/pub", f"ipc://{tmp_path}/ctl"
    # queues that hold the whole replay: a tail slower than --speed max loses nothing
    raw = {**raw, "stream": {**raw["stream"], "pub": pub, "ctl": ctl, "hwm": 100000}}
    cfg = tmp_path / "replay.toml"
    cfg.write_text(config.dumps(raw))
    n = len(dump.read(dump_path).t)
    tail = armcapd(["tail", "--format", "csv", "--count", str(n), "--endpoint", pub], tmp_path)
    # the replay starts once tail has the meta (so every pose after it): no sleeps
    run = armcapd(["run", "-c", str(cfg), "--calibration", str(cal_path), "--replay", str(dump_path),
                   "--speed", "max", "--wait-subscribers", "1"], tmp_path)
    try:
        live = read_csv(done(tail, WAIT_S))
        assert run.wait(timeout=WAIT_S) == 0, run.stderr.read()
    finally:
        for p in (tail, run):
            if p.poll() is None:
                p.kill()
    offline = read_csv(pose_csv.read_text())

    col = {c: i for i, c in enumerate(pose.CSV_COLUMNS)}
    t_live = [r[0] for r in live]
    assert len(live) == n and t_live == [pose.format_csv_row(np.r_[t, np.zeros(pose.WIDTH - 1)]).split(",")[0]
                                          for t in dump.read(dump_path).t]
    k0 = t_live.index(offline[0][0])             # process's rows start at the tare
    live_rows = live[k0:]
    assert [r[0] for r in live_rows] == [r[0] for r in offline]          # the same rows, same t
    # (PROVISIONAL is the live stream's own: offline positions are corrected)
    fl_live = np.array([int(r[col["flags"]]) for r in live_rows]) & ~flags.PROVISIONAL
    fl_off = np.array([int(r[col["flags"]]) for r in offline]) & ~flags.PROVISIONAL
    np.testing.assert_array_equal(fl_live, fl_off)                       # tare, re-tares, stills
    assert ((fl_off & flags.RETARE) != 0).sum() >= 3                     # the stills between throws
    before = np.array([int(r[col["flags"]]) for r in live[:k0]], dtype=np.int64)
    assert ((before & (flags.NO_TARE | flags.IN_TARE)) != 0).all()      # live rows before the tare
    assert fl_off[0] & (flags.NO_TARE | flags.IN_TARE) and not fl_off[-1] & (flags.NO_TARE | flags.IN_TARE)

    def values(rows, names):
        return np.array([[float(r[col[c]]) for c in names] for r in rows])

    el_live, el_off = values(live_rows, ["elbow_deg"]), values(offline, ["elbow_deg"])
    np.testing.assert_array_equal(np.isnan(el_live), np.isnan(el_off))
    ok = ~np.isnan(el_off[:, 0])
    assert ok.sum() > 0.9 * len(offline)
    assert np.abs(el_live[ok] - el_off[ok]).max() <= 0.01
    vec = [f"{v}_{a}" for v in ("upper", "fore") for a in "xyz"]
    np.testing.assert_allclose(values(live_rows, vec)[ok], values(offline, vec)[ok], atol=2e-6)
    # positions: live is causal (drifts), offline looks ahead: they are allowed to differ
