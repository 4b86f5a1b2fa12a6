"""Offline processing against the synthetic rig's truth: orientation as live, positions with
look-ahead, rows from the tare's first sample, the POSE.csv contract end to end."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from armcapd import dumps as _dump
from armcapd import flags as F
from armcapd.errors import ArmcapError
from armcapd.estimate import fit, offline
from armcapd.estimate import pose as P
from armcapd.estimate.calibration import Calibration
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
    k = np.searchsorted(s.t, rows[:, P.T] - 1e-9)
    ok = np.isfinite(rows[:, P.ELBOW])
    k, r = k[ok], rows[ok]
    yaw = yaw_fit(np.vstack([r[:, P.UPPER], r[:, P.FORE]]),
                  np.vstack([s.truth["upper"][k], s.truth["fore"][k]]))
    Rz = rot_z(yaw)
    ref = s.truth["sensor1"][k] - s.truth["sensor1"][np.searchsorted(s.t, rows[0, P.T] - 1e-9)]
    pos = r[:, P.SENSOR1] @ Rz.T
    return {
        "yaw_deg": np.degrees(yaw),
        "upper": np.sqrt(np.mean(angle(r[:, P.UPPER] @ Rz.T, s.truth["upper"][k]) ** 2)),
        "fore": np.sqrt(np.mean(angle(r[:, P.FORE] @ Rz.T, s.truth["fore"][k]) ** 2)),
        "elbow": np.sqrt(np.mean((r[:, P.ELBOW] - s.truth["elbow_deg"][k]) ** 2)),
        "pos_cm": 100 * np.sqrt(np.mean(np.sum((pos - ref) ** 2, axis=1))),
        "R": [np.corrcoef(pos[:, i], ref[:, i])[0, 1] for i in range(3)],
        "ptp": np.ptp(ref, axis=0),
        "final": ref[-1], "Rz": Rz,
    }


@pytest.mark.parametrize("name", ["paper", "rough"])
def test_orientation_and_positions_match_the_truth_on_every_trial(name, request):
    """Each throw's trial (the still before it to the still after it): the required limits."""
    s, cal = request.getfixturevalue(name)
    for start, end in throws(s):
        res = offline.process(_Dump(s), s.config, cal, start, end)
        e = errors(s, res.rows)
        assert abs(e["yaw_deg"]) <= 3.0
        assert e["elbow"] <= 0.5 and e["upper"] <= 0.75 and e["fore"] <= 0.75, e
        assert e["pos_cm"] <= 6.0, e
        # with the final displacement known (in the estimator's world), the end lands on it
        final = e["Rz"].T @ e["final"]
        res2 = offline.process(_Dump(s), s.config, cal, start, end, final)
        e2 = errors(s, res2.rows)
        assert np.allclose(res2.rows[-1, P.SENSOR1], final, atol=1e-9)
        assert e2["pos_cm"] <= 1.5, e2
        moving = [r for r, m in zip(e2["R"], e2["ptp"]) if m >= 0.10]
        assert len(moving) >= 2 and min(moving) >= 0.995, e2
        # orientation is the causal estimator's, untouched by the look-ahead
        assert np.array_equal(res.rows[:, P.UPPER], res2.rows[:, P.UPPER], equal_nan=True)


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


def test_rows_start_at_the_tare(paper):
    s, cal = paper
    start, end = trial(s)
    res = offline.process(_Dump(s), s.config, cal, start, end)
    assert abs(res.rows[0, P.T] - start) <= 1.5 / s.rate_hz
    assert res.rows[-1, P.T] <= end + 1e-9
    # starting mid-throw: the tare is the first still that begins after it, not the momentary
    # pause of the rotation at the top of the wind-up (1.2 s in) while the shoulder moves on
    for into in (1.0, 1.6):
        t_mid = s.info["windows"]["throws"][0][0] + into
        res = offline.process(_Dump(s), s.config, cal, t_mid, end)
        next_still = min(a for a, b in s.info["windows"]["stills"] if a > t_mid)
        assert next_still - 0.2 <= res.rows[0, P.T] <= next_still + 0.3, into
        # the rows hold one tare, the one that completed, and poses from its end on
        fl = res.rows[:, P.FLAGS].astype(int)
        in_tare = np.flatnonzero(fl & F.IN_TARE)
        assert len(in_tare) and np.all(np.diff(in_tare) == 1), into
        assert not np.any(fl[in_tare[-1] + 1:] & (F.NO_TARE | F.IN_TARE)), into
    assert res.info["tare_start_s"] == res.rows[0, P.T]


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
        E = np.einsum("ij,kjl->kil", s.truth["E1"][i0], fit.integrate_rotation(w, dt))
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
    assert lines[0].split(",") == P.CSV_COLUMNS
    n = len(_dump.read(d / "dump.armcap").t)
    assert 0 < len(lines) - 1 <= n
    fi = P.CSV_COLUMNS.index("flags")
    for line in lines[1:]:
        cells = line.split(",")
        assert len(cells) == len(P.CSV_COLUMNS)
        assert re.fullmatch(r"\d+", cells[fi]), line
        assert all(CELL.match(c) for i, c in enumerate(cells) if i != fi), line
    last = np.array(lines[-1].split(","), dtype=float)
    assert np.allclose(last[[P.COL["sensor1_x"], P.COL["sensor1_y"], P.COL["sensor1_z"]]],
                       [0.1, 0.0, 0.0], atol=1e-6)
    r = run("process", d / "dump.armcap", "-c", d / "config.toml", "--calibration", d / "nope.json",
            "-o", d / "x.csv")
    assert r.returncode == 2 and "nope.json" in r.stderr and "Traceback" not in r.stderr
