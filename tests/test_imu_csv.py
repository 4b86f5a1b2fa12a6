"""Input in physical units (``[input] format = "imu-csv"``) through the real CLI: config check,
calibrate, process, run --replay; every bad input an exit 2 with one line; checked against the
simulator's truth, an analytic still arm, and BROAD's optical reference."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from armcapd import config
from armcapd import flags
from armcapd import pose
from armcapd.errors import ArmcapError
from armcapd.estimate.calibration import Calibration
from armcapd.units import DEG, G

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
BROAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
RATE = 100.0          # the still arm's rate: any rate works


def cli(*args, timeout=900):
    return subprocess.run([PY, "-m", "armcapd", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def one_line_error(r, *words):
    """Exit 2, one line on stderr, no traceback, naming ``words``."""
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def doc_config() -> str:
    """The example config of docs/imu-csv.md (BROAD's columns, one IMU as both sensors)."""
    text = (ROOT / "docs" / "imu-csv.md").read_text()
    return re.search(r"```toml\n(.*?)```", text, re.S).group(1)


def sensor_map(acc, gyro, acc_unit="m/s^2", gyro_unit="rad/s"):
    return {"acc": acc, "gyro": gyro, "acc_unit": acc_unit, "gyro_unit": gyro_unit}


GEOMETRY = {s: {"link_length_m": 0.3, "sensor_distance_m": 0.15} for s in config.SENSORS}


def still_config(tmp_path, time_col="t", **more):
    """The still arm's config: the upper arm in SI, the forearm in g and deg/s."""
    raw = {"input": {"format": "imu-csv", "rate_hz": RATE, **({"time": time_col} if time_col else {}),
                     "upper_arm": sensor_map(["ax", "ay", "az"], ["gx", "gy", "gz"]),
                     "forearm": sensor_map(["bx", "by", "bz"], ["hx", "hy", "hz"], "g", "deg/s")},
           "sensors": GEOMETRY, **more}
    path = tmp_path / "still.toml"
    path.write_text(config.dumps(raw))
    return path


def still_rows(n=400):
    """Both sensors at rest, z up: the header and n rows of cells (strings), t = k / RATE; an
    unmapped 'note' column holds text and empty cells."""
    head = ["t", "note", "ax", "ay", "az", "gx", "gy", "gz", "bx", "by", "bz", "hx", "hy", "hz"]
    rows = []
    for k in range(n):
        rows.append([f"{k / RATE:.6f}", "" if k % 7 else "drop", "0", "0", f"{G}", "0", "0", "0",
                     "0", "0", "1", "0", "0", "0"])
    return head, rows


def write_csv(path, head, rows, comment="# a still arm\n"):
    path.write_text(comment + ",".join(head) + "\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def still_cal(tmp_path_factory):
    """The still arm's true calibration: both links straight down along the sensors' -z."""
    path = tmp_path_factory.mktemp("cal") / "cal.json"
    Calibration(E12=np.eye(3), e1=[0, 1, 0], e2=[0, 1, 0], L1=[0, 0, -1], L2=[0, 0, -1]).save(path)
    return path


def read_pose(path):
    lines = Path(path).read_text().splitlines()
    assert lines[0] == pose.CSV_HEADER
    return np.array([line.split(",") for line in lines[1:]], dtype=float)


# --- config -------------------------------------------------------------------------------

def test_config_check_takes_the_form_and_show_round_trips(tmp_path):
    path = tmp_path / "broad.toml"
    path.write_text(doc_config())
    r = cli("config", "check", path)
    assert r.returncode == 0 and "imu-csv" in r.stdout and "285.714 Hz" in r.stdout, r.stderr
    cfg = config.load(path)
    assert cfg.physical and cfg.rate_hz == 285.714286
    assert cfg.sensors["forearm"].link_length_m == 0.30 and cfg.sensors["forearm"].parts == {}
    assert "adc" not in cfg.raw
    shown = cli("config", "show", path)
    assert shown.returncode == 0 and config.loads(shown.stdout).raw == cfg.raw
    # a counts config is what it was: no [input] appears in it (nor in the dumps it writes)
    assert "input" not in config.load_default().raw and not config.load_default().physical


@pytest.mark.parametrize("edit, words", [
    (lambda t: t + "\n[adc]\nchannels = 32\n", ["adc", 'input.format = "imu-csv"']),
    (lambda t: t.replace('acc_unit = "m/s^2"                    # or "g"', 'acc_unit = "G"'),
     ["input.upper_arm.acc_unit", "'G'"]),
    (lambda t: t.replace('gyro_unit = "rad/s"\n\n[sensors', 'gyro_unit = "rpm"\n\n[sensors'),
     ["input.forearm.gyro_unit", "'rpm'"]),
    (lambda t: t + "\n[sensors.forearm.gyro_low]\nchannels = [0, 1, 2]\n",
     ["sensors.forearm.gyro_low", "geometry only"]),
    (lambda t: t.replace('acc = ["acc_x", "acc_y", "acc_z"]     #', 'acc = ["acc_x", "acc_y"]     #'),
     ["input.upper_arm.acc", "3 column names"]),
    (lambda t: t.replace('gyro = ["gyr_x", "gyr_y", "gyr_z"]\nacc_unit = "m/s^2"\n',
                         'gyro = ["gyr_x", "acc_y", "gyr_z"]\nacc_unit = "m/s^2"\n'),
     ["input.forearm.gyro (y)", "'acc_y'", "already input.forearm.acc (y)"]),
    (lambda t: t.replace('rate_hz = 285.714286', 'rate_hz = -1'), ["input.rate_hz", "positive"]),
    (lambda t: t.replace('format = "imu-csv"', 'format = "volts"'), ["input.format", "'volts'"]),
])
def test_config_problems_are_named_with_their_key(tmp_path, edit, words):
    text = edit(doc_config())
    assert text != doc_config()
    path = tmp_path / "bad.toml"
    path.write_text(text)
    r = cli("config", "check", path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in r.stderr, (w, r.stderr)


def test_input_keys_other_than_format_are_refused_for_counts(tmp_path):
    path = tmp_path / "counts.toml"
    path.write_text(config.default_path().read_text() + '\n[input]\nformat = "counts"\nrate_hz = 50\n')
    r = cli("config", "check", path)
    assert r.returncode == 2 and "input.rate_hz: only with input.format" in r.stderr, r.stderr
    path.write_text(config.default_path().read_text() + '\n[input]\nformat = "counts"\n')
    assert cli("config", "check", path).returncode == 0


# --- bad files -----------------------------------------------------------------------------

def _bad(kind):
    """(edited header, rows, expected words) for each kind of bad file."""
    head, rows = still_rows(300)
    words = []
    if kind == "missing column":
        head[head.index("hy")] = "hY"
        words = ["line 2", "input.forearm.gyro (y)", "'hy'", "not in the header"]
    elif kind == "text cell":
        rows[150][head.index("bz")] = "1.0x"      # line 2 + 151: one comment, the header
        words = ["line 153", "input.forearm.acc (z)", "'1.0x'", "not a number"]
    elif kind == "time backwards":
        rows[200][0] = f"{198 / RATE:.6f}"
        words = ["line 203", "input.time", "goes backwards", "(line 202)"]
    elif kind == "time repeated":
        rows[100][0] = rows[99][0]
        words = ["line 103", "input.time", "less than half a sample period"]
    elif kind == "empty time":
        rows[50][0] = ""
        words = ["line 53", "input.time", "empty"]
    elif kind == "short row":
        rows[20] = rows[20][:5]
        words = ["line 23", "5 cells", "the header has 14"]
    elif kind == "wrong rate":
        for k, r in enumerate(rows):
            r[0] = f"{k / (2 * RATE):.6f}"
        words = ["input.time", "200 Hz", "input.rate_hz is 100 Hz"]
    return head, rows, words


@pytest.mark.parametrize("kind", ["missing column", "text cell", "time backwards", "time repeated",
                                  "empty time", "short row", "wrong rate"])
def test_bad_files_exit_2_with_one_line(tmp_path, still_cal, kind):
    head, rows, words = _bad(kind)
    path = write_csv(tmp_path / "bad.csv", head, rows)
    cfg = still_config(tmp_path)
    out = tmp_path / "pose.csv"
    one_line_error(cli("process", path, "-c", cfg, "--calibration", still_cal, "-o", out),
                   str(path), *words)
    assert not out.exists()
    one_line_error(cli("calibrate", path, "-c", cfg, "-o", tmp_path / "c.json"), str(path), *words)


def test_record_convert_and_run_without_replay_refuse_it(tmp_path, still_cal):
    cfg = still_config(tmp_path)
    one_line_error(cli("record", tmp_path / "r.armcap", "-c", cfg), "record", "ADC counts")
    assert not (tmp_path / "r.armcap").exists()
    one_line_error(cli("run", "-c", cfg), "--replay FILE")
    head, rows = still_rows(50)
    path = write_csv(tmp_path / "s.csv", head, rows)
    one_line_error(cli("convert", path, tmp_path / "s.armcap"), "convert is for ADC count dumps")
    assert not (tmp_path / "s.armcap").exists()
    # without its config, a physical-units CSV is taken for a counts dump: the error says why
    one_line_error(cli("process", path, "--calibration", still_cal, "-o", tmp_path / "p.csv"),
                   str(path), 'format = "imu-csv"')


# --- the still arm: missing values, gaps, any rate ------------------------------------------

def still_with_holes(tmp_path):
    """400 rows at RATE; an empty mapped cell at row 250, a step of 4 periods (3 samples
    missing) before row 300, and a cut last line (no newline). Returns (path, t of the rows)."""
    head, rows = still_rows(400)
    t = np.arange(400) / RATE
    t[300:] += 3 / RATE
    for k, r in enumerate(rows):
        r[0] = f"{t[k]:.6f}"
    rows[250][head.index("gy")] = ""
    path = write_csv(tmp_path / "holes.csv", head, rows)
    with open(path, "a") as f:
        f.write("4.1,x,0,0")
    return path, t


def test_process_still_arm_missing_value_is_invalid_and_a_time_step_is_a_gap(tmp_path, still_cal):
    path, t = still_with_holes(tmp_path)
    cfg = still_config(tmp_path)
    out = tmp_path / "pose.csv"
    r = cli("process", path, "-c", cfg, "--calibration", still_cal, "-o", out)
    assert r.returncode == 0, r.stderr
    rows = read_pose(out)
    k0 = len(t) - len(rows)              # process writes from the tare's first sample on
    assert 0 <= k0 < 0.3 * RATE
    np.testing.assert_allclose(rows[:, 0], t[k0:], atol=1e-6)     # the file's own t
    fl = rows[:, pose.CSV_COLUMNS.index("flags")].astype(np.int64)
    k = np.arange(k0, len(t))
    assert np.all((fl[k == 250] & flags.INVALID) != 0)
    assert not np.any(fl[k != 250] & flags.INVALID)
    assert np.all((fl[k == 300] & flags.GAP) != 0) and not np.any(fl[k != 300] & flags.GAP)
    tared = (fl & (flags.NO_TARE | flags.IN_TARE)) == 0
    ok = tared & (k != 250)
    assert ok.sum() > 300
    c = pose.COL
    # the analytic truth: both links straight down, elbow 0 (the forearm's g and deg/s converted)
    near = lambda names, want, tol: np.abs(rows[ok][:, [c[n] for n in names]] - want).max() < tol
    assert near(["upper_x", "upper_y", "upper_z"], [0, 0, -1], 1e-6)
    assert near(["fore_x", "fore_y", "fore_z"], [0, 0, -1], 1e-6)
    assert near(["elbow_deg"], [0], 1e-4)
    assert near(["wrist_x", "wrist_y", "wrist_z"], [0, 0, -0.45], 1e-3)


def test_without_a_time_column_rows_are_consecutive(tmp_path, still_cal):
    head, rows = still_rows(300)
    for r in rows:
        r[0] = "garbage"                   # not mapped: never read
    path = write_csv(tmp_path / "nt.csv", head, rows)
    out = tmp_path / "pose.csv"
    r = cli("process", path, "-c", still_config(tmp_path, time_col=None), "--calibration",
            still_cal, "-o", out)
    assert r.returncode == 0, r.stderr
    rows = read_pose(out)
    np.testing.assert_allclose(rows[:, 0], np.arange(300 - len(rows), 300) / RATE, atol=1e-6)
    assert not np.any(rows[:, pose.CSV_COLUMNS.index("flags")].astype(np.int64) & (flags.GAP | flags.INVALID))


# --- run --replay ---------------------------------------------------------------------------

def test_run_replay_publishes_every_sample_si_through(tmp_path, still_cal):
    """The daemon replays the file with no fusion: a subscriber gets every row's pose, t the
    file's, GAP and INVALID where the file says, the truth after the tare, the imu topic in SI
    (the forearm's g converted); recording is refused."""
    from armcapd.daemon import open_daemon
    from armcapd.stream.client import Subscriber

    path, t = still_with_holes(tmp_path)
    cfg = still_config(tmp_path, stream={"pub": "tcp://127.0.0.1:*", "ctl": "tcp://127.0.0.1:*"})
    ctx = zmq.Context()
    with pytest.raises(ArmcapError, match="records ADC counts"):
        open_daemon(config_path=cfg, calibration_path=still_cal, replay=path, record=str(
            tmp_path / "r.armcap"), context=ctx)
    d = open_daemon(config_path=cfg, calibration_path=still_cal, replay=path, speed="max",
                    context=ctx)
    sub = Subscriber(d.pub.last_endpoint, topics=("pose", "imu"), context=ctx)
    try:
        deadline = time.monotonic() + 5
        while sub.meta is None and time.monotonic() < deadline:
            d.pub.poll()
            sub.recv(timeout=0.01)
        assert sub.meta is not None
        with pytest.raises(ArmcapError, match="records ADC counts"):
            d.handle("record_start", file=str(tmp_path / "r2.armcap"))
        assert d.run() == 0
        got = {"pose": [], "imu": []}
        for topic, m in sub.messages(timeout=0.5):
            got.setdefault(topic, []).append(m)
    finally:
        sub.close()
        ctx.destroy(linger=0)
    assert not (tmp_path / "r2.armcap").exists()
    poses = got["pose"]
    assert [m["t"] for m in poses] == pytest.approx(t.tolist(), abs=1e-9)
    seq = np.array([m["seq"] for m in poses])
    assert np.all(np.diff(seq) == np.where(np.arange(1, len(t)) == 300, 4, 1))
    fl = np.array([m["flags"] for m in poses])
    assert (fl[250] & flags.INVALID) and not np.any(np.delete(fl, 250) & flags.INVALID)
    assert (fl[300] & flags.GAP) and not np.any(np.delete(fl, 300) & flags.GAP)
    for m in poses[100::50]:
        if m["flags"] & flags.INVALID:
            continue
        np.testing.assert_allclose(m["upper"], [0, 0, -1], atol=1e-6)
        np.testing.assert_allclose(m["fore"], [0, 0, -1], atol=1e-6)
        assert abs(m["elbow_deg"]) < 1e-4
    imu = got["imu"]
    assert sum(m["n"] for m in imu) == len(t)
    acc = np.concatenate([np.array(m["acc"]) for m in imu])
    np.testing.assert_allclose(acc[:, :, 2], G, rtol=1e-12)
    gyro = np.concatenate([np.array(m["gyro"]) for m in imu])
    assert np.isnan(gyro[250, 0, 1]) and np.all(gyro[np.arange(len(t)) != 250] == 0)


def test_run_replay_cli_exits_zero_at_the_end(tmp_path, still_cal):
    path, t = still_with_holes(tmp_path)
    cfg = still_config(tmp_path, stream={"pub": f"ipc://{tmp_path}/pub", "ctl": f"ipc://{tmp_path}/ctl"})
    r = cli("run", "-c", cfg, "--calibration", still_cal, "--replay", path, "--speed", "max")
    assert r.returncode == 0, r.stderr
    assert "end of the replay" in r.stderr and f"stopped after {len(t)} samples" in r.stderr


# --- the simulator's truth as an imu-csv -----------------------------------------------------

def angle(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def yaw_fit(est, ref):
    num = np.sum(est[:, 0] * ref[:, 1] - est[:, 1] * ref[:, 0])
    den = np.sum(est[:, 0] * ref[:, 0] + est[:, 1] * ref[:, 1])
    return np.arctan2(num, den)


@pytest.fixture(scope="module")
def truth_csv(tmp_path_factory):
    """The paper scenario's true specific force and rates (sensor frames) as an imu-csv at
    1000 Hz, the upper arm in SI, the forearm in g and deg/s; its config."""
    from armcapd.sim import synthesize

    d = tmp_path_factory.mktemp("truth")
    s = synthesize("paper", seed=0)
    acc, gyro = s.truth["acc"], s.truth["gyro"]
    cols = [s.t, *acc[:, 0].T, *gyro[:, 0].T, *(acc[:, 1] / G).T, *(gyro[:, 1] / DEG).T]
    path = d / "truth.csv"
    with open(path, "w") as f:
        f.write("# armcapd's simulator, paper scenario, seed 0: true inputs\n"
                "time_s,ax,ay,az,wx,wy,wz,fx,fy,fz,vx,vy,vz\n")
        np.savetxt(f, np.column_stack(cols), delimiter=",", fmt="%.10g")
    raw = {"input": {"format": "imu-csv", "rate_hz": s.rate_hz, "time": "time_s",
                     "upper_arm": sensor_map(["ax", "ay", "az"], ["wx", "wy", "wz"]),
                     "forearm": sensor_map(["fx", "fy", "fz"], ["vx", "vy", "vz"], "g", "deg/s")},
           "sensors": {k: {"link_length_m": s.config.sensors[k].link_length_m,
                           "sensor_distance_m": s.config.sensors[k].sensor_distance_m}
                       for k in config.SENSORS}}
    cfg = d / "truth.toml"
    cfg.write_text(config.dumps(raw))
    return s, path, cfg


def test_simulator_truth_calibrates_and_processes_to_the_truth(tmp_path, truth_csv):
    s, path, cfg = truth_csv
    cal = tmp_path / "cal.json"
    r = cli("calibrate", path, "-c", cfg, "-o", cal)
    assert r.returncode == 0, r.stderr
    got = json.loads(cal.read_text())
    assert "matching" not in got and "corrections" not in got
    true = s.info["calibration"]
    E = np.asarray(got["E12"]).T @ np.asarray(true["E12"])
    assert np.degrees(np.arccos(np.clip((np.trace(E) - 1) / 2, -1, 1))) < 0.2
    for k in ("e1", "e2", "L1", "L2"):
        assert angle(np.asarray([got[k]]), np.asarray([true[k]]))[0] < 0.2, k
    w = s.info["windows"]
    start = max(a for a, b in w["stills"] if b <= w["throws"][0][0] + 1e-9)
    end = w["final_still"][1]
    out = tmp_path / "pose.csv"
    r = cli("process", path, "-c", cfg, "--calibration", cal, "--start", start, "--end", end,
            "-o", out)
    assert r.returncode == 0, r.stderr
    rows = read_pose(out)
    k = np.searchsorted(s.t, rows[:, 0] - 1e-9)
    np.testing.assert_allclose(rows[:, 0], s.t[k], atol=1e-9)
    ok = np.isfinite(rows[:, pose.ELBOW])
    assert ok.mean() > 0.95
    k, r_ = k[ok], rows[ok]
    yaw = yaw_fit(np.vstack([r_[:, pose.UPPER], r_[:, pose.FORE]]),
                  np.vstack([s.truth["upper"][k], s.truth["fore"][k]]))
    c, sn = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1.0]])
    for name, sl in (("upper", pose.UPPER), ("fore", pose.FORE)):
        err = angle(r_[:, sl] @ Rz.T, s.truth[name][k])
        assert np.sqrt(np.mean(err ** 2)) < 0.5, name
    assert np.sqrt(np.mean((r_[:, pose.ELBOW] - s.truth["elbow_deg"][k]) ** 2)) < 0.5


# --- BROAD: a real IMU at 285.714 Hz ---------------------------------------------------------

@pytest.mark.skipif(not BROAD.is_dir(), reason=f"{BROAD} (the shared real recordings) is absent")
def test_broad_through_process_against_the_optical_reference(tmp_path):
    """A BROAD trial read through the documented config (one IMU as both sensors, E12 = I),
    ``process`` end to end: one row per sample from the tare on at the file's t, and the IMU's
    x axis (the upper link, L1 = x) tilted as the optical reference says (its elevation is free
    of the heading), within the pure integration's drift."""
    trial = BROAD / "02_undisturbed_slow_rotation_B.csv"
    cfg = tmp_path / "broad.toml"
    cfg.write_text(doc_config())
    cal = tmp_path / "cal.json"
    Calibration(E12=np.eye(3), e1=[0, 1, 0], e2=[0, 1, 0], L1=[1, 0, 0], L2=[1, 0, 0]).save(cal)
    out = tmp_path / "pose.csv"
    r = cli("process", trial, "-c", cfg, "--calibration", cal, "-o", out)
    assert r.returncode == 0, r.stderr
    rows = read_pose(out)
    lines = [ln for ln in trial.read_text().splitlines() if not ln.startswith("#")]
    names = lines[0].split(",")
    body = [ln.split(",") for ln in lines[1:]]
    col = lambda n: np.array([float(b[names.index(n)]) if b[names.index(n)] else np.nan
                              for b in body])
    t = col("t")
    assert len(rows) <= len(t) and len(t) - len(rows) < 2 * 285.714
    k0 = len(t) - len(rows)
    np.testing.assert_allclose(rows[:, 0], t[k0:], atol=1e-9)
    qw, qx, qy, qz = (col(n)[k0:] for n in ("q_w", "q_x", "q_y", "q_z"))
    ref_z = 2 * (qx * qz - qw * qy)          # the reference's x axis, its vertical component
    ref_z = np.roll(ref_z, -1)               # the reference leads the IMU by about one sample
    est_z = rows[:, pose.COL["upper_z"]]
    moving = col("movement")[k0:] == 1
    ok = moving & np.isfinite(ref_z) & np.isfinite(est_z)
    assert ok.sum() > 0.9 * moving.sum() > 0
    elev = lambda z: np.degrees(np.arcsin(np.clip(z, -1, 1)))
    rms = np.sqrt(np.mean((elev(est_z[ok]) - elev(ref_z[ok])) ** 2))
    assert rms < 3.0, rms
    assert np.ptp(elev(ref_z[ok])) > 30      # the trial does tilt the axis: the check has teeth
