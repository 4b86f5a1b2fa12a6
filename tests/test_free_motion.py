"""The free-motion hinge calibration and the hinge-held elbow: against the simulated rig's truth
and the real hinge recordings' optics (../shared/data/hinge); the refusals (not a hinge, too
little excitation) through the function and through ``armcapd calibrate --free-motion``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from armcapd import config
from armcapd import dumps
from armcapd import flags
from armcapd import pose as P
from armcapd.estimate import fit as protocol
from armcapd.estimate import free_motion as fm
from armcapd.estimate import hinge as hg
from armcapd.estimate import sensor_gains as sg
from armcapd.estimate.calibration import Calibration
from armcapd.sim import synthesize, write_session

ROOT = Path(__file__).resolve().parents[1]
HINGE = Path(__file__).resolve().parents[2] / "shared" / "data" / "hinge"
sys.path.insert(0, str(ROOT / "scripts"))
import bench_hinge  # noqa: E402  (the optics' scoring: axis and angle of R1^T R2)


def common_sign_errors(e1, e2, truth):
    t1, t2 = np.asarray(truth["e1"]), np.asarray(truth["e2"])
    s = 1.0 if e1 @ t1 + e2 @ t2 >= 0 else -1.0
    return [np.degrees(np.arccos(np.clip(s * e @ t, -1, 1))) for e, t in ((e1, t1), (e2, t2))]


def angle(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1)))


def true_gains(s):
    """The simulated parts' true corrections: gain (2, 2, 3, 3) and bias (2, 2, 3) (sensor, acc/gyro)."""
    from armcapd.fusion import Corrections
    from armcapd.sim.sensors import true_tables

    t = Corrections.from_dict(true_tables(s.parts)[1])
    return t.gain, t.bias


def rotation_deg(R):
    u, _, vt = np.linalg.svd(R)
    return np.degrees(np.arccos(np.clip((np.trace(u @ vt) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def long_session():
    return synthesize("long", seed=0)


# --- the simulated rig ---------------------------------------------------------------------------

@pytest.mark.parametrize("scenario", ["paper", "arbitrary", "fast", "rough"])
def test_axis_from_the_whole_session_within_1_deg(scenario):
    s = synthesize(scenario, seed=0)   # rough, seed 1: 1.02 deg (the gyro scales' prior)
    f, _, c = fm.calibrate_counts(s.config, s.counts, what=scenario)
    truth = s.info["calibration"]
    # too short a session for the sensors' gains: unfitted, said, the corrections identity
    # but for the stills' |f| = g scale; the gyro biases the stills' (the truth's within
    # 0.3 deg/s: the still test needs them, else the estimator never tares on rough)
    tg, tb = true_gains(s)
    for si, name in enumerate(("upper_arm", "forearm")):
        q = f.quality["sensor_errors"][name]
        assert not q["gain_fitted"] and "too little rotation" in q["reason"]
        A = c.gain[si, 0]
        assert np.allclose(A, A[0, 0] * np.eye(3)) and abs(A[0, 0] - 1) < 0.1   # rough: 4 % + 40 mg
        assert np.allclose(c.gain[si, 1], np.eye(3)) and not q["gyro_gain_fitted"]
        assert np.degrees(np.abs(c.bias[si, 1] - tb[si, 1]).max()) <= 0.3
    errs = common_sign_errors(f.e1, f.e2, truth)
    assert max(errs) <= 1.0, errs
    assert abs(np.linalg.norm(f.e1) - 1) < 1e-9 and abs(np.linalg.norm(f.e2) - 1) < 1e-9
    assert 0 < max(f.quality["axis_uncertainty_deg"]) <= fm.MAX_AXIS_UNCERTAINTY_DEG
    if f.L1 is not None:   # the sensors sit on their links' lines: the joint centre gives L
        sign = 1.0 if f.e1 @ truth["e1"] >= 0 else -1.0
        assert sign > 0, "flexion positive: the elbow spends its time flexed"
        assert angle(f.L1, truth["L1"]) <= 5.0 and angle(f.L2, truth["L2"]) <= 5.0
        assert f.E12 is not None and np.allclose(f.E12 @ f.e2, f.e1, atol=1e-9)


def test_gains_from_free_motion_alone_against_the_truth(long_session):
    """Six and a half minutes of the long session's continuous motion (no still in them; two
    minutes leave the axis 3.2 deg uncertain: refused): each sensor's
    accelerometer axes onto the gyro's within 0.15 deg of the truth (the parts are ~1 deg
    off), its gain and the gyro's gain within 0.3 % (the parts are 1-2 % off)."""
    s = long_session
    rate = s.config.rate_hz
    (fa, _), = s.info["windows"]["free"]
    a, b = int((fa + 5) * rate), int((fa + 395) * rate)
    f, _, c = fm.calibrate_counts(s.config, s.counts, a, b, what="free motion alone")
    tg, _ = true_gains(s)
    for si, name in enumerate(("upper_arm", "forearm")):
        q = f.quality["sensor_errors"][name]
        assert q["gain_fitted"] and q["gyro_gain_fitted"], q
        assert rotation_deg(c.gain[si, 0] @ np.linalg.inv(tg[si, 0])) <= 0.15
        assert rotation_deg(tg[si, 0]) >= 0.5                     # the truth is off identity
        assert np.abs(c.gain[si, 0] - tg[si, 0]).max() <= 3e-3
        assert np.abs(c.gain[si, 1] - tg[si, 1]).max() <= 3e-3
        assert np.abs(np.eye(3) - tg[si, 1]).max() >= 0.01
        assert q["acc_rotation_se_deg"] <= np.degrees(sg.MAX_ROTATION_SE)
    assert max(common_sign_errors(f.e1, f.e2, s.info["calibration"])) <= 1.0


def test_long_session_elbow_does_not_drift(long_session):
    """10 min of continuous motion: the estimator's elbow (what process runs) against the truth
    over the first and the last minute, free-motion and protocol calibrations; and the hold
    (``[estimator] hinge = "hold"``) beats each sensor on its own (``"off"``)."""
    s = long_session
    assert s.duration >= 600
    rate = s.config.rate_hz
    (fa, fb), = s.info["windows"]["free"]
    assert fb - fa >= 600
    # continuous: no still in the motion (both segments turn faster than 5 deg/s on >= 99 % of it),
    # a real elbow's range (never hyperextended)
    k = slice(int((fa + 2) * rate), int((fb - 2) * rate))
    turning = np.linalg.norm(s.truth["gyro"][k], axis=2).min(axis=1) > np.radians(5)
    assert turning.mean() >= 0.99
    assert s.truth["elbow_deg"][k].min() >= 0 and s.truth["elbow_deg"][k].max() <= 125
    first = slice(int(fa * rate), int((fa + 60) * rate))
    last = slice(int((fb - 60) * rate), int(fb * rate))
    f, m, c = fm.calibrate_counts(s.config, s.counts, what="long")
    assert max(common_sign_errors(f.e1, f.e2, s.info["calibration"])) <= 1.0
    pr = protocol.calibrate(s.config, s.counts[:int(fa * rate)])   # the protocol, before the motion
    cals = {"free-motion": (f.e1, f.e2, f.E12, f.L1, f.L2, m, c, f.quality),
            "protocol": (pr.e1, pr.e2, pr.E12, pr.L1, pr.L2, pr.matching, pr.corrections, None)}
    # the straight arm (E12) from the joint centre against the truth's, about the hinge
    R = np.asarray(s.info["calibration"]["E12"]).T @ f.E12
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    assert abs(np.degrees(np.arctan2(np.linalg.norm(v), (np.trace(R) - 1) / 2))) <= 1.0
    # the free-motion axes and E12 with the protocol's fusion tables
    cals["free-motion, protocol's tables"] = (f.e1, f.e2, f.E12, f.L1, f.L2, pr.matching,
                                              pr.corrections, f.quality)
    for label, c in cals.items():
        err = bench_hinge.sim_elbow(s, *c[:7], quality=c[7]) - s.truth["elbow_deg"]
        assert np.all(np.isfinite(err[first.start:]))
        r1, r2 = (np.sqrt(np.mean(err[x] ** 2)) for x in (first, last))
        assert r2 <= 1.5 * r1, (label, r1, r2)            # no drift over 10 min
        assert r1 <= 1.0 and r2 <= 1.0, (label, r1, r2)   # free motion: with its own gains
        off = bench_hinge.sim_elbow(s, *c[:7], hold=False, quality=c[7]) - s.truth["elbow_deg"]
        assert np.sqrt(np.mean(off[last] ** 2)) > 5 * r2   # the hold is what keeps it


# --- refusals ------------------------------------------------------------------------------------

def test_independent_segments_are_not_a_hinge():
    rng = np.random.default_rng(0)
    n, rate = 3000, 50.0
    t = np.arange(n) / rate

    def rates(seed):
        r = np.random.default_rng(seed)
        return np.stack([sum(r.uniform(0.5, 2) * np.sin(2 * np.pi * r.uniform(0.1, 1) * t + r.uniform(0, 6))
                             for _ in range(3)) for _ in range(3)], 1)

    acc = np.tile([0, 0, 9.81], (n, 1)) + 0.1 * rng.standard_normal((n, 3))
    with pytest.raises(fm.NotAHinge, match="not a hinge") as e:
        fm.calibrate(rates(1), acc, rates(2), acc, rate, "two free bodies")
    assert "deg" in str(e.value) and "\n" not in str(e.value)


def test_one_axis_motion_is_too_little_excitation_not_a_hinge():
    n, rate = 3000, 100.0
    t = np.arange(n) / rate
    w = np.outer(np.sin(2 * np.pi * 0.5 * t) * 2.0, [0, 0, 1.0])   # both about z only
    acc = np.tile([0, 0, 9.81], (n, 1))
    with pytest.raises(fm.TooLittleExcitation) as e:
        fm.calibrate(w, acc, w.copy(), acc, rate)
    assert "not a hinge" not in str(e.value)
    assert "upper arm" in str(e.value) and "forearm" in str(e.value)


# --- the CLI ---------------------------------------------------------------------------------------

def cli(*args):
    return subprocess.run([sys.executable, "-m", "armcapd", *args], capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    s = synthesize("paper", seed=2)
    write_session(s, out)
    return s, out


def test_cli_free_motion_writes_a_loadable_calibration(paper):
    s, out = paper
    cal = out / "CAL.json"
    r = cli("calibrate", str(out / "dump.armcap"), "-c", str(out / "config.toml"), "--free-motion",
            "-o", str(cal))
    assert r.returncode == 0, r.stderr
    d = json.loads(cal.read_text())
    assert max(common_sign_errors(np.array(d["e1"]), np.array(d["e2"]), s.info["calibration"])) <= 1.0
    assert d["quality"]["method"] == "free_motion" and len(d["quality"]["axis_uncertainty_deg"]) == 2
    assert "excitation_dps" in d["quality"]
    # the fusion tables as the protocol's CAL.json holds them: matching, and corrections with
    # the stills' gyro biases (the truth's within 0.3 deg/s); the gains too little determined
    # by 40 s of protocol and throws: not fitted, said
    assert set(d) >= {"matching", "corrections"}
    _, tb = true_gains(s)
    for si, name in enumerate(("upper_arm", "forearm")):
        assert set(d["corrections"][name]) == {"acc_gain", "acc_bias", "gyro_gain", "gyro_bias"}
        assert np.degrees(np.abs(np.array(d["corrections"][name]["gyro_bias"]) - tb[si, 1]).max()) <= 0.3
        assert d["quality"]["sensor_errors"][name]["gain_fitted"] is False
    assert "gains not fitted" in r.stdout
    if d["L1"] is not None:
        Calibration.load(cal)   # a complete CAL.json, usable by process


def test_cli_refuses_the_flexion_alone(paper):
    """The elbow-flexion window alone: the upper arm is still, so its side of the axis is not
    determined: exit 2, one line naming the upper arm, no CAL.json."""
    s, out = paper
    a, b = s.info["windows"]["elbow_flexion"]
    cal = out / "flex.json"
    r = cli("calibrate", str(out / "dump.armcap"), "--free-motion", "--start", str(a + 0.3),
            "--end", str(b - 0.3), "-o", str(cal))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "excitation" in lines[0] and "upper arm" in lines[0], r.stderr
    assert "not a hinge" not in lines[0] and "Traceback" not in r.stderr
    assert not cal.exists()


def test_cli_refuses_a_joint_that_is_not_a_hinge(paper, tmp_path):
    """The forearm's channels from another session (another motion): the two sensors move as two
    free bodies, as across a 3-DOF joint."""
    s, out = paper
    other = synthesize("paper", seed=3)
    counts = s.counts.copy()
    n = min(len(counts), len(other.counts))
    fore = [c for p in s.config.sensors["forearm"].parts.values() for c in p.channels]
    counts = counts[:n]
    counts[:, fore] = other.counts[:n, fore]
    path = tmp_path / "mixed.armcap"
    d = dumps.read(out / "dump.armcap")
    dumps.write(path, d.header, 0, counts)
    cal = tmp_path / "CAL.json"
    r = cli("calibrate", str(path), "-c", str(out / "config.toml"), "--free-motion", "-o", str(cal))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a hinge" in lines[0] and "deg" in lines[0], r.stderr
    assert not cal.exists()


def test_cli_free_motion_options_checked(paper):
    s, out = paper
    r = cli("calibrate", str(out / "dump.armcap"), "--start", "1", "-o", str(out / "x.json"))
    assert r.returncode == 2 and "--free-motion" in r.stderr
    r = cli("calibrate", str(out / "dump.armcap"), "--free-motion", "--locked-elbow", "1:2",
            "-o", str(out / "x.json"))
    assert r.returncode == 2 and "--locked-elbow" in r.stderr
    r = cli("calibrate", str(out / "dump.armcap"), "--free-motion", "--start", "9999",
            "-o", str(out / "x.json"))
    assert r.returncode == 2 and "--start" in r.stderr
    assert not (out / "x.json").exists()


def rot(axis, a):
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


# --- the stage -------------------------------------------------------------------------------------

def test_stage_snaps_the_forearm_onto_the_hinge():
    """A forearm frame off the hinge by 10 deg about an axis across it: after the stage's
    corrections the relative orientation is E12 Rot(e2, theta) to within 0.1 deg."""
    e1 = np.array([0.0, 1.0, 0.0])
    e2 = np.array([0.0, 0.6, 0.8])
    E12 = hg._smallest_rotation(e2, e1)
    p = hg.make_params(e1, e2, E12, k_rel=50.0)
    s = np.zeros(hg.HS_SIZE)
    E1 = np.eye(3).ravel().copy()
    th = 0.7
    off = rot([1.0, 0, 0], np.radians(10))    # about x, across e2
    E2 = (E12 @ rot(e2, th) @ off).ravel().copy()
    zero3, zero6 = np.zeros(3), np.zeros(6)
    for _ in range(200):   # no motion and no specific force: the angle measurement weighs 0
        hg.hinge_step(E1, E2, zero3, zero3, zero6, zero6, 0.01, p, s, 1.0)
    R12 = E1.reshape(3, 3).T @ E2.reshape(3, 3)
    assert np.allclose(R12 @ e2, e1, atol=2e-3)
    assert abs(s[hg.HS_THETA] - th) < np.radians(0.1)


@pytest.mark.parametrize("k_beta", [hg.K_BETA, 0.0])
def test_stage_learns_the_gyros_relative_bias_about_the_hinge(k_beta):
    """A still hinge at 0.7 rad, horizontal (gravity off the axis: the measurement weighs 1),
    the forearm gyro's rate 0.1 deg/s off about the hinge: after 60 s (100 Hz) beta has that
    bias and theta is within 0.01 deg of the truth; without beta (k_beta 0) theta stays
    d / k_theta = 0.2 deg off."""
    e = np.array([0.0, 1.0, 0.0])
    p = hg.make_params(e, e, np.eye(3), k_beta=k_beta)
    s = np.zeros(hg.HS_SIZE)
    th, h, d = 0.7, 0.01, np.radians(0.1)
    E1 = np.eye(3).ravel().copy()
    E2 = rot(e, th).ravel().copy()
    f1 = np.array([0.0, 0.0, 9.81])
    f = np.concatenate([f1, rot(e, th).T @ f1])
    zero3, zero6 = np.zeros(3), np.zeros(6)
    for _ in range(6000):
        hg.hinge_step(E1, E2, zero3, d * h * e, zero6, f, h, p, s, 1.0)
    off = np.degrees(s[hg.HS_THETA] - th)
    if k_beta > 0:
        assert abs(s[hg.HS_BETA] - d) < 0.01 * d and abs(off) < 0.01, (s[hg.HS_BETA], off)
    else:
        assert s[hg.HS_BETA] == 0.0 and abs(off - np.degrees(d) / hg.K_THETA) < 0.01, off


@pytest.mark.parametrize("deg", [-85.0, -10.0, 0.0, 150.0, 179.0, 181.0, 265.0])
def test_held_elbow_does_not_wrap_over_a_real_elbows_range(deg):
    """elbow_deg = theta - zero, in [-90, 270): a real elbow (about -10..160 deg) never wraps,
    whatever turns theta carries."""
    p = hg.make_params([0, 1.0, 0], [0, 1.0, 0], np.eye(3), zero=0.4)
    s = np.zeros(hg.HS_SIZE)
    for turns in (-1, 0, 2):
        s[hg.HS_THETA] = 0.4 + np.radians(deg) + 2 * np.pi * turns
        assert abs(hg.elbow_deg(p, s) - deg) < 1e-9


# --- the real hinge recordings ---------------------------------------------------------------------

needs_data = pytest.mark.skipif(not HINGE.is_dir(), reason=f"{HINGE} absent (the shared real data)")


@needs_data
@pytest.mark.parametrize("name", ["data_1D_01", "data_1D_02", "data_1D_03"])
def test_real_hinge_axis_and_angle_against_the_optics(name):
    r = bench_hinge.trial(HINGE / f"{name}.csv", long_k=5)
    assert "refused" not in r, r.get("refused")
    assert r["e1"] <= 2.0 and r["e2"] <= 2.0, (r["e1"], r["e2"])
    assert r["rms"] <= 3.0 and r["rows"] >= 95.0, (r["rms"], r["rows"])
    assert r["ref_out"] <= 0.02 * r["n"]      # the optics' glitches left out are few
    # five minutes (forward, backward, ...) with drifting gyro biases: no worse at the end
    assert r["long_last"] <= 3.0 and r["long_last"] <= 1.5 * r["long_first"] + 0.5


@needs_data
def test_real_2dof_joint_refused_as_not_a_hinge():
    r = bench_hinge.trial(HINGE / "data_2D_01.csv", long_k=1)
    assert r.get("status") == 2, r
    assert len(r["refused"].splitlines()) == 1
    assert "not a hinge" in r["refused"] and "deg" in r["refused"]


@needs_data
def test_cli_free_motion_on_a_physical_units_csv_whatever_its_name(tmp_path):
    """A hinge recording through an imu-csv config, under a name without .csv: the axes within
    2 deg of the optics' in both frames, a CAL.json the loader takes; the 2-DOF file refused."""
    cfg = bench_hinge.imu_csv_config(tmp_path / "hinge.toml")
    src = tmp_path / "session.dat"
    src.write_bytes((HINGE / "data_1D_02.csv").read_bytes())
    cal = tmp_path / "CAL.json"
    r = cli("calibrate", str(src), "-c", str(cfg), "--free-motion", "-o", str(cal))
    assert r.returncode == 0, r.stderr
    d = json.loads(cal.read_text())
    assert "matching" not in d and "corrections" not in d and d["quality"]["method"] == "free_motion"
    _, _, R12 = bench_hinge.columns(bench_hinge.load(HINGE / "data_1D_02.csv"))
    j1, j2, _ = bench_hinge.optical_axis(R12)
    e1, e2 = np.array(d["e1"]), np.array(d["e2"])
    assert bench_hinge.axis_err(e1, j1) <= 2.0 and bench_hinge.axis_err(e2, j2) <= 2.0
    assert np.sign(e1 @ j1) == np.sign(e2 @ j2)      # the signs consistent with each other
    Calibration.load(cal)
    two = tmp_path / "joint2"
    two.write_bytes((HINGE / "data_2D_01.csv").read_bytes())
    bad = tmp_path / "bad.json"
    r = cli("calibrate", str(two), "-c", str(cfg), "--free-motion", "-o", str(bad))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "not a hinge" in lines[0] and "deg" in lines[0] and "Traceback" not in r.stderr
    assert not bad.exists()


def test_cli_free_motion_csv_with_one_axis_is_too_little_excitation(tmp_path):
    """An imu-csv of both segments turning about one axis only: exit 2, one line naming the
    missing excitation of both segments, never "not a hinge"; nothing written."""
    rate, n = 100.0, 3000
    t = np.arange(n) / rate
    w = np.outer(np.sin(2 * np.pi * 0.5 * t) * 2.0, [0, 0, 1.0])
    acc = np.tile([0, 0, 9.81], (n, 1))
    path = tmp_path / "one_axis.txt"
    with open(path, "w") as f:
        f.write("t,a1x,a1y,a1z,g1x,g1y,g1z,a2x,a2y,a2z,g2x,g2y,g2z\n")
        np.savetxt(f, np.column_stack([t, acc, w, acc, w]), delimiter=",", fmt="%.9g")

    def sensor(i):
        return {"acc": [f"a{i}{a}" for a in "xyz"], "gyro": [f"g{i}{a}" for a in "xyz"],
                "acc_unit": "m/s^2", "gyro_unit": "rad/s"}
    cfg = tmp_path / "c.toml"
    cfg.write_text(config.dumps({"input": {"format": "imu-csv", "rate_hz": rate, "time": "t",
                                      "upper_arm": sensor(1), "forearm": sensor(2)},
                            "sensors": {k: {"link_length_m": 0.3, "sensor_distance_m": 0.15}
                                        for k in config.SENSORS}}))
    cal = tmp_path / "CAL.json"
    r = cli("calibrate", str(path), "-c", str(cfg), "--free-motion", "-o", str(cal))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "excitation" in lines[0] and "upper arm" in lines[0] and "forearm" in lines[0]
    assert "not a hinge" not in lines[0] and not cal.exists()


# --- a CAL.json with E12, L1, L2 null --------------------------------------------------------------

def _hinge_angle(R, e):
    """The angle (deg) of the rotation R (3, 3) about its axis e (unit), signed by e."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return np.degrees(np.arctan2(v @ e, (np.trace(R) - 1) / 2))


@pytest.fixture(scope="module")
def arbitrary(tmp_path_factory):
    out = tmp_path_factory.mktemp("arbitrary")
    s = synthesize("arbitrary", seed=1)
    write_session(s, out)
    return s, out, protocol.calibrate(s.config, s.counts)   # its fusion tables and axes


@pytest.mark.parametrize("with_e12", [False, True])
def test_process_takes_null_links_elbow_about_the_documented_zero(arbitrary, with_e12):
    """The protocol's calibration with L1, L2 (and E12) made null: process runs; elbow_deg on
    every row after the tare is the true elbow less the documented zero (E12's angle, the
    locked 30 deg, else the smallest rotation taking e2 onto e1, found here from the true
    mounts); the link and joint columns nan, the upper-arm sensor's position a number."""
    s, out, pr = arbitrary
    tr = s.info["calibration"]
    e1, e2 = pr.e1, pr.e2
    d = {"E12": pr.E12.tolist() if with_e12 else None, "e1": e1.tolist(), "e2": e2.tolist(),
         "L1": None, "L2": None, "quality": {}, "matching": pr.matching.to_dict(),
         "corrections": pr.corrections.to_dict()}
    cal = out / f"null-{with_e12}.json"
    cal.write_text(json.dumps(d))
    assert Calibration.load(cal).L1 is None
    straight = np.asarray(tr["mount1"]).T @ np.asarray(tr["mount2"])   # R12 at elbow 0
    if with_e12:
        zero = 30.0      # the scenario's locked elbow
    else:
        from armcapd.estimate.calibration import _smallest_rotation
        zero = _hinge_angle(straight.T @ _smallest_rotation(e2, e1), np.asarray(tr["e2"]))
    pose = out / f"pose-{with_e12}.csv"
    r = cli("process", str(out / "dump.armcap"), "--calibration", str(cal), "-o", str(pose))
    assert r.returncode == 0, r.stderr
    rows = np.loadtxt(pose, delimiter=",", skiprows=1)
    tared = (rows[:, P.FLAGS].astype(int) & (flags.NO_TARE | flags.IN_TARE)) == 0
    assert tared.mean() > 0.9
    k = np.searchsorted(s.t, rows[tared, P.T] - 1e-9)
    el = rows[tared, P.ELBOW]
    assert np.isfinite(el).all()
    err = (el - (s.truth["elbow_deg"][k] - zero) + 180.0) % 360.0 - 180.0   # within +-180
    assert np.sqrt(np.mean(err ** 2)) <= 1.0, np.sqrt(np.mean(err ** 2))
    assert np.isnan(rows[tared][:, P.UPPER]).all() and np.isnan(rows[tared][:, P.WRIST]).all()
    assert np.isfinite(rows[tared][:, P.SENSOR1]).all()
