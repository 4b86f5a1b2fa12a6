"""Offline processing against the synthetic rig's truth: orientation as live, positions with
look-ahead, rows from the tare's first sample, the POSE.csv contract end to end."""

from __future__ import annotations

import copy
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from armcapd import dumps as _dump
from armcapd import flags
from armcapd import offline
from armcapd import pose
from armcapd.errors import ArmcapError
from armcapd.estimate import fit
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.rotation import integrate_frames
from armcapd.sim import synthesize


def angle(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def yaw_fit(est, ref):
    num = np.sum(est[:, 0] * ref[:, 1] - est[:, 1] * ref[:, 0])
    den = np.sum(est[:, 0] * ref[:, 0] + est[:, 1] * ref[:, 1])
    return np.arctan2(num, den)


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class _Dump:
    """What offline.process reads of a dump, straight from a synthetic session."""

    def __init__(self, s):
        self.t, self.counts, self.seq = s.t, s.counts, np.arange(len(s.t))


def trial(s):
    """The whole session of throws: the still before the first to the final still's end."""
    w = s.info["windows"]
    throw0 = w["throws"][0][0]
    return max(a for a, b in w["stills"] if b <= throw0 + 1e-9), w["final_still"][1]


def throws(s):
    """Each throw's trial, as the paper evaluates and a lab processes it: the still before it
    to the end of the still after it."""
    w = s.info["windows"]
    return [(max(x for x, y in w["stills"] if y <= a + 1e-9),
             min(y for x, y in w["stills"] if x >= b - 1e-9)) for a, b in w["throws"]]


def _calibrated(name):
    s = synthesize(name, seed=0)
    r = fit.calibrate(s.config, s.counts)
    cal = Calibration(r.E12, r.e1, r.e2, r.L1, r.L2, r.quality, r.matching.to_dict(),
                      r.corrections.to_dict())
    return s, cal


@pytest.fixture(scope="module")
def paper():
    return _calibrated("paper")


@pytest.fixture(scope="module")
def rough():
    return _calibrated("rough")


def errors(s, rows):
    """Orientation and position errors of rows against the truth (one yaw fitted)."""
    k = np.searchsorted(s.t, rows[:, pose.T] - 1e-9)
    ok = np.isfinite(rows[:, pose.ELBOW])
    k, r = k[ok], rows[ok]
    yaw = yaw_fit(np.vstack([r[:, pose.UPPER], r[:, pose.FORE]]),
                  np.vstack([s.truth["upper"][k], s.truth["fore"][k]]))
    Rz = rot_z(yaw)
    ref = s.truth["sensor1"][k] - s.truth["sensor1"][k[0]]     # from the tare (a still)
    pos = r[:, pose.SENSOR1] @ Rz.T
    return {
        "yaw_deg": np.degrees(yaw),
        "upper": np.sqrt(np.mean(angle(r[:, pose.UPPER] @ Rz.T, s.truth["upper"][k]) ** 2)),
        "fore": np.sqrt(np.mean(angle(r[:, pose.FORE] @ Rz.T, s.truth["fore"][k]) ** 2)),
        "elbow": np.sqrt(np.mean((r[:, pose.ELBOW] - s.truth["elbow_deg"][k]) ** 2)),
        "pos_cm": 100 * np.sqrt(np.mean(np.sum((pos - ref) ** 2, axis=1))),
        "R": [np.corrcoef(pos[:, i], ref[:, i])[0, 1] for i in range(3)],
        "ptp": np.ptp(ref, axis=0),
        "final": ref[-1], "Rz": Rz,
    }


def with_attitude(config, attitude):
    """A copy of ``config`` with ``[estimator] attitude`` set."""
    cfg = copy.deepcopy(config)
    cfg.raw["estimator"] = {**cfg.section("estimator"), "attitude": attitude}
    return cfg


@pytest.mark.parametrize("attitude", ["aided", "strapdown"])
@pytest.mark.parametrize("name", ["paper", "rough"])
def test_orientation_and_positions_match_the_truth_on_every_trial(name, attitude, request):
    """Each throw's trial (the still before it to the still after it): the required limits
    (scripts/bench_accuracy.py's), with either attitude."""
    s, cal = request.getfixturevalue(name)
    config = with_attitude(s.config, attitude)
    for start, end in throws(s):
        res = offline.process(_Dump(s), config, cal, start, end)
        e = errors(s, res.rows)
        assert abs(e["yaw_deg"]) <= 3.0
        assert e["elbow"] <= 0.5 and e["upper"] <= 0.75 and e["fore"] <= 0.75, e
        assert e["pos_cm"] <= 6.0, e
        # with the final displacement known (in the estimator's world), the end lands on it
        final = e["Rz"].T @ e["final"]
        res2 = offline.process(_Dump(s), config, cal, start, end, final)
        e2 = errors(s, res2.rows)
        assert np.allclose(res2.rows[-1, pose.SENSOR1], final, atol=1e-9)
        assert e2["pos_cm"] <= 1.5, e2
        moving = [r for r, m in zip(e2["R"], e2["ptp"]) if m >= 0.10]
        assert len(moving) >= 2 and min(moving) >= 0.995, e2
        # orientation is the causal estimator's, untouched by the look-ahead
        assert np.array_equal(res.rows[:, pose.UPPER], res2.rows[:, pose.UPPER], equal_nan=True)


def test_a_whole_session_of_throws(paper):
    """The three throws as one span (stills and re-tares between them)."""
    s, cal = paper
    start, end = trial(s)
    res = offline.process(_Dump(s), s.config, cal, start, end)
    e = errors(s, res.rows)
    assert e["pos_cm"] <= 6.0, e
    res2 = offline.process(_Dump(s), s.config, cal, start, end, e["Rz"].T @ e["final"])
    e2 = errors(s, res2.rows)
    assert e2["pos_cm"] <= 2.0 and min(e2["R"]) >= 0.99, e2
    assert len(res2.info["error_model"]) == len(s.info["windows"]["throws"])


def test_one_row_per_sample_from_the_start(paper):
    s, cal = paper
    start, end = trial(s)
    res = offline.process(_Dump(s), s.config, cal, start, end)
    i0, i1 = np.searchsorted(s.t, [start - 1e-9, end + 1e-9])
    np.testing.assert_array_equal(res.rows[:, pose.T], s.t[i0:i1])   # every sample, in order
    k0 = res.info["tare_row"]
    assert abs(res.rows[k0, pose.T] - start) <= 1.5 / s.rate_hz
    # starting mid-throw: the tare is the first still that begins after it, not the momentary
    # pause of the rotation at the top of the wind-up (1.2 s in) while the shoulder moves on
    for into in (1.0, 1.6):
        t_mid = s.info["windows"]["throws"][0][0] + into
        res = offline.process(_Dump(s), s.config, cal, t_mid, end)
        next_still = min(a for a, b in s.info["windows"]["stills"] if a > t_mid)
        k0 = res.info["tare_row"]
        assert abs(res.rows[0, pose.T] - t_mid) <= 1.5 / s.rate_hz, into
        assert next_still - 0.2 <= res.rows[k0, pose.T] <= next_still + 0.3, into
        # before the tare: nan and flagged; then one tare, the one that completed, and poses
        # from its end on
        fl = res.rows[:, pose.FLAGS].astype(int)
        assert np.all(fl[:k0] & (flags.NO_TARE | flags.IN_TARE)) and np.isnan(res.rows[:k0, pose.ELBOW:pose.FLAGS]).all()
        fl = fl[k0:]
        in_tare = np.flatnonzero(fl & flags.IN_TARE)
        assert len(in_tare) and np.all(np.diff(in_tare) == 1), into
        assert not np.any(fl[in_tare[-1] + 1:] & (flags.NO_TARE | flags.IN_TARE)), into
    assert res.info["tare_start_s"] == res.rows[res.info["tare_row"], pose.T]


def test_positions_are_exact_on_true_inputs(paper):
    """Fed the truth (frame matrices, specific force), the look-ahead changes nothing that is
    right: the displacement from the tare is the truth's, stills included."""
    s, cal = paper
    start, end = trial(s)
    i0, i1 = np.searchsorted(s.t, [start, end])
    t = s.t[i0:i1]
    still = np.zeros(len(t), bool)
    for a, b in s.info["windows"]["stills"]:
        still[(t >= a + 0.1) & (t <= b - 0.1)] = True
    p, info = offline.positions(t, s.truth["E1"][i0:i1], s.truth["acc"][i0:i1, 0],
                                s.truth["gyro"][i0:i1, 0], still, np.zeros(len(t), bool))
    ref = s.truth["sensor1"][i0:i1] - s.truth["sensor1"][i0]
    assert np.abs(p - ref).max() < 1e-3
    assert len(info["stretches"]) == len(s.info["windows"]["throws"])


def test_positions_remove_the_sensor_errors(paper):
    """Frames integrated from the true rates with a gyro scale and bias error, specific force
    with an accelerometer gain and bias error (calibration residuals): over each throw's trial
    the look-ahead takes nearly all of the drift out."""
    s, _ = paper
    dt = 1 / s.rate_hz
    for start, end in throws(s):
        i0, i1 = np.searchsorted(s.t, [start, end])
        t = s.t[i0:i1]
        w = s.truth["gyro"][i0:i1, 0] @ np.diag([1.003, 0.998, 1.002]) + np.radians([0.03, -0.02, 0.02])
        E = np.einsum("ij,kjl->kil", s.truth["E1"][i0], integrate_frames(np.eye(3), w, dt))
        f = s.truth["acc"][i0:i1, 0] @ np.diag([1.002, 0.999, 1.001]) + [0.02, -0.01, 0.015]
        still = np.zeros(len(t), bool)
        for a, b in s.info["windows"]["stills"]:
            still[(t >= a + 0.1) & (t <= b - 0.1)] = True
        ref = s.truth["sensor1"][i0:i1] - s.truth["sensor1"][i0]
        acc = np.einsum("kij,kj->ki", E, f) - [0, 0, 9.80665]
        v = np.zeros_like(acc)
        v[1:] = np.cumsum(acc[1:], axis=0) * dt
        v[still] = 0
        naive = np.cumsum(v, axis=0) * dt
        rms = lambda x: np.sqrt(np.mean(np.sum((x - ref) ** 2, axis=1)))
        p, _ = offline.positions(t, E, f, w, still, np.zeros(len(t), bool))
        assert rms(p) < 0.15 * rms(naive) and rms(p) <= 0.06, (rms(p), rms(naive))
        p, _ = offline.positions(t, E, f, w, still, np.zeros(len(t), bool), ref[-1])
        assert rms(p) <= 0.015, rms(p)


def test_bad_range_is_refused(paper):
    s, cal = paper
    with pytest.raises(ArmcapError, match="--start"):
        offline.process(_Dump(s), s.config, cal, s.t[-1] + 5, None)


CELL = re.compile(r"^(-?\d+\.\d{6,}|nan)$")


def test_cli_end_to_end(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "armcapd", *map(str, a)],
                                    capture_output=True, text=True)
    r = run("simulate", tmp_path / "s", "--scenario", "paper", "--seed", "0")
    assert r.returncode == 0, r.stderr
    d = tmp_path / "s"
    r = run("calibrate", d / "dump.armcap", "-c", d / "config.toml", "-o", d / "cal.json")
    assert r.returncode == 0, r.stderr
    s = synthesize("paper", seed=0)
    start, end = trial(s)
    r = run("process", d / "dump.armcap", "-c", d / "config.toml", "--calibration", d / "cal.json",
            "--start", start, "--end", end, "--final-position", 0.1, 0.0, 0.0, "-o", d / "pose.csv")
    assert r.returncode == 0, r.stderr
    lines = (d / "pose.csv").read_text().splitlines()
    assert lines[0].split(",") == pose.CSV_COLUMNS
    n = len(_dump.read(d / "dump.armcap").t)
    assert 0 < len(lines) - 1 <= n
    fi = pose.CSV_COLUMNS.index("flags")
    for line in lines[1:]:
        cells = line.split(",")
        assert len(cells) == len(pose.CSV_COLUMNS)
        assert re.fullmatch(r"\d+", cells[fi]), line
        assert all(CELL.match(c) for i, c in enumerate(cells) if i != fi), line
    last = np.array(lines[-1].split(","), dtype=float)
    assert np.allclose(last[[pose.COL["sensor1_x"], pose.COL["sensor1_y"], pose.COL["sensor1_z"]]],
                       [0.1, 0.0, 0.0], atol=1e-6)
    r = run("process", d / "dump.armcap", "-c", d / "config.toml", "--calibration", d / "nope.json",
            "-o", d / "x.csv")
    assert r.returncode == 2 and "nope.json" in r.stderr and "Traceback" not in r.stderr


def _matrix(q):
    """Rotation matrices (n, 3, 3) of unit quaternions (n, 4) (w, x, y, z), Hamilton."""
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)],
                    axis=1)


def _q_error_deg(q, E_true):
    """RMS angle (deg) between the rotations of q (n, 4) and E_true (n, 3, 3), one heading
    (from the first sample) taken out; and that heading's tilt (deg)."""
    R = _matrix(q)
    H = R[0] @ E_true[0].T
    err = np.degrees(np.arccos(np.clip((np.einsum("kij,kij->k", R, H @ E_true) - 1) / 2, -1, 1)))
    return np.sqrt(np.mean(err ** 2)), np.degrees(np.arccos(min(H[2, 2], 1.0)))


def test_orientations_with_a_calibration_match_the_truth(paper):
    """q1, q2 of a calibrated trial: the true orientations up to one heading, unit, w >= 0,
    nan exactly where the pose is (before the tare)."""
    s, cal = paper
    start, end = trial(s)
    rows = offline.process(_Dump(s), s.config, cal, start, end).rows
    i0 = np.searchsorted(s.t, start - 1e-9)
    ok = np.isfinite(rows[:, pose.ELBOW])
    assert np.array_equal(ok, np.isfinite(rows[:, pose.Q1.start])) and ok.sum() > 0.9 * len(ok)
    k = np.flatnonzero(ok) + i0
    for q, E_true in ((rows[ok, pose.Q1], s.truth["E1"][k]), (rows[ok, pose.Q2], s.truth["E2"][k])):
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12) and (q[:, 0] >= 0).all()
        rms, tilt = _q_error_deg(q, E_true)
        assert rms <= 0.75 and tilt <= 0.5, (rms, tilt)


def test_orientation_only_without_a_calibration_against_the_truth():
    """No calibration: one row per sample, the arm's columns nan, q1 and q2 from the tare on;
    each is the simulator's true orientation up to one heading, and sensor 1's x axis is
    horizontal along the world's +x at the tare."""
    s = synthesize("paper", seed=0)
    start, end = trial(s)
    res = offline.process(_Dump(s), s.config, None, start, end)
    i0, i1 = np.searchsorted(s.t, [start - 1e-9, end + 1e-9])
    rows = res.rows
    np.testing.assert_array_equal(rows[:, pose.T], s.t[i0:i1])
    k0 = np.flatnonzero(np.isfinite(rows[:, pose.Q1.start]))[0]
    assert np.isfinite(rows[k0:, pose.Q1]).all() and np.isfinite(rows[k0:, pose.Q2]).all()
    assert np.isnan(rows[:k0, pose.Q1]).all() and np.isnan(rows[:, pose.ELBOW:pose.FLAGS]).all()
    for q, E_true in ((rows[k0:, pose.Q1], s.truth["E1"][i0 + k0:i1]),
                      (rows[k0:, pose.Q2], s.truth["E2"][i0 + k0:i1])):
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12) and (q[:, 0] >= 0).all()
        R = _matrix(q)
        H = R[0] @ E_true[0].T                       # the heading between the two worlds
        # about z only, but for the tilt the uncalibrated sensors leave (their accelerometer's
        # axes off the gyro's by up to ~2 deg in the simulator; no corrections without CAL.json)
        assert H[2, 2] > np.cos(np.radians(3.0)), H
        err = np.degrees(np.arccos(np.clip((np.einsum("kij,kij->k", R, H @ E_true) - 1) / 2, -1, 1)))
        assert np.sqrt(np.mean(err ** 2)) < 3.0, np.sqrt(np.mean(err ** 2))   # uncalibrated
    x1 = _matrix(rows[k0:k0 + 1, pose.Q1])[0][:, 0]      # sensor 1's x axis in the world at the tare
    assert abs(x1[1]) < 1e-9 and x1[0] > 0
    with open(os.devnull, "w") as f:                  # every POSE.csv cell a number or nan
        pose.write_csv(f, rows)
    for r in rows[[0, k0, -1]]:
        assert all(CELL.match(c) or c.isdigit() for c in pose.format_csv_row(r).split(","))
