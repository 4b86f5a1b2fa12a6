"""Calibration against the synthetic rig's truth: E12, e1, e2, L1, L2 and the corrections;
the protocol's windows; the refusal of a motion that excites one axis; the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from armcapd.estimate import fit
from armcapd.estimate import windows
from armcapd.fusion import Fusion
from armcapd.sim import synthesize, write_session
from armcapd.units import DEG


def angle(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def rot_angle(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module", params=["paper", "arbitrary"])
def session(request):
    s = synthesize(request.param, seed=0)
    return s, fit.calibrate(s.config, s.counts)


def test_recovers_the_calibration(session):
    s, res = session
    truth = s.info["calibration"]
    assert rot_angle(res.E12, np.asarray(truth["E12"])) <= 0.5
    assert angle(res.e1, truth["e1"]) <= 0.5
    assert angle(res.e2, truth["e2"]) <= 0.5
    assert angle(res.L1, truth["L1"]) <= 2.0
    assert angle(res.L2, truth["L2"]) <= 2.0
    for k in ("e1", "e2", "L1", "L2"):
        assert abs(np.linalg.norm(getattr(res, k)) - 1) < 1e-9
    assert np.allclose(res.E12.T @ res.E12, np.eye(3), atol=1e-9) and np.linalg.det(res.E12) > 0


def test_corrected_gyro_and_acc_match_the_truth(session):
    """With the fitted corrections the fused signals are closer to the true SI signals than
    without, in the slow calibration motions (where only the low-range parts are used)."""
    s, res = session
    a, b = (int(x * s.rate_hz) for x in s.info["windows"]["locked_elbow"])
    raw = Fusion(s.config, res.matching).convert(s.counts[a:b])
    cor = Fusion(s.config, res.matching, res.corrections).convert(s.counts[a:b])
    for key, kind in (("gyro", "gyro"), ("acc", "acc")):
        true = s.truth[key][a:b]
        e_raw = np.sqrt(np.mean((getattr(raw, kind) - true) ** 2))
        e_cor = np.sqrt(np.mean((getattr(cor, kind) - true) ** 2))
        assert e_cor < 0.5 * e_raw, (key, e_raw, e_cor)


def test_finds_the_protocol_windows(session):
    s, _ = session
    fu = Fusion(s.config).convert(s.counts)
    st = s.config.section("still")
    found = windows.find(fu.gyro, fu.acc, s.rate_hz, st["gyro_dps"], st["acc_g"], st["window_s"], st["min_s"])
    truth = s.info["windows"]
    for kind in ("static_hanging", "locked_elbow", "elbow_flexion"):
        w = windows.first(found, kind)
        assert w is not None, kind
        t0, t1 = w.seconds(s.rate_hz)
        a, b = truth[kind]
        # the found window lies within the truth's (give or take the still detector's window)
        assert t0 >= a - 0.3 and t1 <= b + 0.3, (kind, (t0, t1), (a, b))
        assert (min(t1, b) - max(t0, a)) >= 0.6 * (b - a), (kind, (t0, t1), (a, b))
    throws = [w for w in found if w.kind == "throw"]
    assert len(throws) == len(truth["throws"])


def test_one_axis_motion_is_refused():
    """The elbow flexion excites one axis only: as the locked-elbow window it is refused."""
    s = synthesize("paper", seed=0)
    a, b = (int(x * s.rate_hz) for x in s.info["windows"]["elbow_flexion"])
    with pytest.raises(fit.CalibrationError, match="fewer than two axes"):
        fit.calibrate(s.config, s.counts, {"locked_elbow": (a, b)})
    rng = np.random.default_rng(0)
    w = np.outer(np.sin(np.linspace(0, 6, 2000)), [0.3, 0.5, 0.81]) + rng.normal(0, 0.2 * DEG, (2000, 3))
    with pytest.raises(fit.CalibrationError, match="fewer than two axes"):
        fit.fit_e12(w, w)


def test_kabsch_recovers_a_rotation_exactly():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    w2 = rng.normal(size=(500, 3))
    E12, qual = fit.fit_e12(w2 @ R.T, w2)
    assert np.abs(E12 - R).max() < 1e-9 and qual["residual_dps"] < 1e-6


def test_cli_writes_the_contract(tmp_path):
    s = synthesize("paper", seed=0)
    write_session(s, tmp_path)
    cal = tmp_path / "cal.json"
    r = subprocess.run([sys.executable, "-m", "armcapd", "calibrate", str(tmp_path / "dump.armcap"),
                        "-c", str(tmp_path / "config.toml"), "-o", str(cal)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for kind in ("static-hanging", "locked-elbow", "elbow-flexion"):
        assert f"used {kind}" in r.stdout
    d = json.loads(cal.read_text())
    E12 = np.array(d["E12"])
    assert E12.shape == (3, 3) and all(len(row) == 3 for row in d["E12"])
    assert rot_angle(E12, np.asarray(s.info["calibration"]["E12"])) <= 0.5
    for k in ("e1", "e2", "L1", "L2"):
        assert len(d[k]) == 3 and abs(np.linalg.norm(d[k]) - 1) < 1e-9
    for k in ("E12", "elbow_axis", "L1", "L2", "mount_angle_deg"):
        assert k in d["quality"]
    assert "matching" in d and "corrections" in d


def test_cli_bad_window_exits_2(tmp_path):
    s = synthesize("paper", seed=0)
    write_session(s, tmp_path)
    r = subprocess.run([sys.executable, "-m", "armcapd", "calibrate", str(tmp_path / "dump.armcap"),
                        "-c", str(tmp_path / "config.toml"), "--locked-elbow", "5-8",
                        "-o", str(tmp_path / "cal.json")], capture_output=True, text=True)
    assert r.returncode == 2 and "--locked-elbow" in r.stderr and "Traceback" not in r.stderr


# --- windows given off by up to 0.3 s at either end ------------------------------------------

def _errors(s, res):
    truth = s.info["calibration"]
    return {"E12": rot_angle(res.E12, np.asarray(truth["E12"])),
            "e1": angle(res.e1, truth["e1"]), "e2": angle(res.e2, truth["e2"]),
            "L1": angle(res.L1, truth["L1"]), "L2": angle(res.L2, truth["L2"])}


def _within_limits(err):
    """The issue's limits: E12, e1, e2 within 0.5 deg, L1, L2 within 2 deg."""
    return all(err[k] <= 0.5 for k in ("E12", "e1", "e2")) and err["L1"] <= 2 and err["L2"] <= 2


# (start, stop) offsets, s: later, earlier, overlapping the stills on both sides, inside the
# motion; each scenario gets two, each offset two scenarios (the file stays fast)
OFFSETS = {"paper": [(0.3, 0.3), (-0.3, 0.3)], "arbitrary": [(-0.3, -0.3), (0.3, -0.3)],
           "fast": [(0.3, 0.3), (0.3, -0.3)], "rough": [(-0.3, -0.3), (-0.3, 0.3)]}


@pytest.mark.parametrize("scenario, da, db", [(k, *o) for k, v in OFFSETS.items() for o in v])
def test_windows_given_off_by_0_3_s(scenario, da, db):
    """Every window given off the truth's by 0.3 s at either end (the hanging one can only end
    off, or start late): the estimates stay within the accuracy limits, every pivot fit
    converged."""
    s = synthesize(scenario, seed=0)
    r, win = s.rate_hz, s.info["windows"]
    given = {k: (int(round((win[k][0] + da) * r)), int(round((win[k][1] + db) * r)))
             for k in ("locked_elbow", "elbow_flexion")}
    hang_end = win["static_hanging"][1] + db
    given["static_hanging"] = (int(round(max(da, 0.0) * r)), int(round(hang_end * r)))
    res = fit.calibrate(s.config, s.counts, given)
    err = _errors(s, res)
    assert _within_limits(err), (s.info["scenario"], da, db, err)
    assert all(q["converged"] for q in res.quality["sensor_errors"].values())


def test_locked_window_shifted_50_ms_on_a_cut_dump():
    """The case that once sank the forearm's pivot fit into a gyro scale near 0 (E12 13.7 deg
    off): the paper's rig, the dump cut in the still after the flexion, the locked-elbow window
    (samples) moved 50 ms later."""
    s = synthesize("paper", seed=0)
    res = fit.calibrate(s.config, s.counts[:25460],
                        {"locked_elbow": (4647, 13453), "elbow_flexion": (16155, 23948)})
    assert _within_limits(_errors(s, res)), _errors(s, res)


def test_locked_window_reaching_into_the_elbow_move_is_cut():
    """arbitrary: the elbow flexes to its locked angle just before the shoulder rotation; a
    locked-elbow window started 1.2 s early (into that move) is cut to where both sensors
    turn together: the fit's residual stays at the noise level and E12 within its limit."""
    s = synthesize("arbitrary", seed=0)
    r, (a, b) = s.rate_hz, s.info["windows"]["locked_elbow"]
    res = fit.calibrate(s.config, s.counts, {"locked_elbow": (int((a - 1.2) * r), int(b * r))})
    assert res.windows["locked_elbow"][0] > int((a - 1.2) * r)
    assert res.quality["E12"]["residual_dps"] < 3.0
    assert _within_limits(_errors(s, res)), _errors(s, res)


# --- saturated and clipped samples are left out of every fit --------------------------------

@pytest.fixture(scope="module")
def pitch():
    """The pitch session (seed 0), calibrated from the whole of it and from it cut before the
    first throw."""
    s = synthesize("pitch", seed=0)
    cut = int(round(s.info["windows"]["throws"][0][0] * s.rate_hz))
    return s, fit.calibrate(s.config, s.counts), fit.calibrate(s.config, s.counts[:cut])


def test_a_session_with_clipping_throws_calibrates_as_well_as_one_without(pitch):
    """Every throw of the pitch clips the high-range gyroscopes at the converter's rails: the
    whole session calibrates within the limits, as well as the session cut before its throws,
    and says what it left out: each clipped sample (the truth's rate past the rails), and the
    still-to-still rotation over each throw."""
    s, whole, cut = pitch
    e_whole, e_cut = _errors(s, whole), _errors(s, cut)
    assert _within_limits(e_whole), e_whole
    for k in ("E12", "e1", "e2"):
        assert e_whole[k] <= e_cut[k] + 0.1, (k, e_whole, e_cut)
    for k in ("L1", "L2"):
        assert e_whole[k] <= e_cut[k] + 0.2, (k, e_whole, e_cut)
    lo = whole.quality["left_out"]
    # the truth: samples where a high-range gyroscope's input along one of its axes is past
    # what the fusion trusts (fusion.saturation of its range) or its converter's rails
    over = np.zeros(len(s.t), bool)
    for i, sensor in enumerate(("upper_arm", "forearm")):
        m = s.parts[sensor]["gyro_high"]
        along = np.degrees(s.truth["gyro"][:, i]) @ m.A.T
        over |= np.any(np.abs(along) > 0.95 * m.range, axis=1)
    assert over.sum() > 0
    assert abs(lo["saturated_samples"] - over.sum()) <= 0.1 * over.sum() + 6, (lo, over.sum())
    assert lo["untrusted_samples"] > lo["saturated_samples"]
    assert lo["still_to_still"] == {"upper_arm": 3, "forearm": 3}
    assert lo["stills"] == 0 and not any(lo["windows"].values())
    assert not any(lo["pivot_segments"].values())
    assert cut.quality["left_out"]["saturated_samples"] == 0
    assert cut.quality["left_out"]["still_to_still"] == {"upper_arm": 0, "forearm": 0}
    json.dumps(whole.quality)   # goes into CAL.json as it is


def test_a_clip_inside_the_calibration_windows_is_left_out():
    """The paper's session with both gyroscopes of the upper arm pinned to a rail for 30 ms in
    the middle of the locked-elbow rotation and of the flexion (a knock): those windows are
    cut to their longest clean run, the matching leaves the samples out, and the calibration
    stays within the limits: the fits of the geometry leave out the clip's samples, the pivot
    fits integrate over each window's longest clean run."""
    s = synthesize("paper", seed=0)
    counts = s.counts.copy()
    chans = np.concatenate([s.config.sensors["upper_arm"].parts[p].channels
                            for p in ("gyro_low", "gyro_high")])
    for kind in ("locked_elbow", "elbow_flexion"):
        a, b = s.info["windows"][kind]
        k = int(round((0.6 * a + 0.4 * b) * s.rate_hz))
        counts[k:k + 30, chans] = 65535
    res = fit.calibrate(s.config, counts)
    lo = res.quality["left_out"]
    assert lo["saturated_samples"] == 60
    pad = int(round(fit.UNTRUSTED_PAD_S * s.rate_hz))
    assert lo["untrusted_samples"] == 2 * (30 + 2 * pad)
    for kind in ("locked_elbow", "elbow_flexion"):
        assert lo["windows"][kind] == 30 + 2 * pad
        assert lo["pivot_segments"][kind] > 0.3 * (res.windows[kind][1] - res.windows[kind][0])
    assert lo["windows"]["static_hanging"] == 0
    assert sum(lo["matching"]["upper_arm"].values()) > 0
    assert _within_limits(_errors(s, res)), _errors(s, res)
