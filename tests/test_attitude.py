"""The drift-bounded attitude (armcapd.estimate.attitude) against ground truth: BROAD's optical
reference (../shared/data, skipped when absent), the simulated rig's truth, and analytic motions
(their body rates and specific force in closed form)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from armcapd.estimate import attitude
from armcapd.estimate.rotation import integrate_frames
from armcapd.units import G

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _script(name):
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        mod = sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    return sys.modules[name]


B = _script("bench_real_data")


def angle_deg(q, R):
    """Per-sample angle (deg) between quaternions q (n, 4) and rotations R (n, 3, 3)."""
    return np.degrees(B.rot_angle(np.einsum("kji,kjl->kil", R, B.quat_to_matrix(q))))


# --- analytic motion --------------------------------------------------------------------------

def euler_motion(rate, seconds=70.0, rest=(3.0, 40.0, 42.0), amp=(1.2, 0.5, 0.6),
                 freq=(0.21, 0.37, 0.29), lin=2.0, spin=0.5):
    """Sensor -> world R (n, 3, 3) = Rz(a) Ry(b) Rx(c), the body rates w (n, 3) rad/s and the
    specific force f (n, 3) m/s^2 (horizontal oscillations of ``lin`` m/s^2 at 0.7 and 1 Hz, a
    few cm, plus gravity), in
    closed form; the roll c also turns on at ``spin`` rad/s (a steady turn: the gain error's tilt
    then grows); still (angles and acceleration held) for t < rest[0] and rest[1] <= t < rest[2].
    ZYX rates: w = (c' - a' sin b, b' cos c + a' cos b sin c, -b' sin c + a' cos b cos c)."""
    t = np.arange(int(seconds * rate)) / rate
    s = np.clip(t - rest[0], 0.0, None)
    s = np.where(t >= rest[2], s - (rest[2] - rest[1]), np.where(t >= rest[1], rest[1] - rest[0], s))
    moving = (t >= rest[0]) & ((t < rest[1]) | (t >= rest[2]))
    ang, dang = [], []
    for am, fr in zip(amp, freq):
        w = 2 * np.pi * fr
        ang.append(am * (1 - np.cos(w * s)))
        dang.append(np.where(moving, am * w * np.sin(w * s), 0.0))
    ang[2] = ang[2] + spin * s
    dang[2] = dang[2] + np.where(moving, spin, 0.0)
    (a, b, c), (da, db, dc) = ang, dang
    w = np.column_stack([dc - da * np.sin(b), db * np.cos(c) + da * np.cos(b) * np.sin(c),
                         -db * np.sin(c) + da * np.cos(b) * np.cos(c)])

    def rot(axis, x):
        C, S, o, i = np.cos(x), np.sin(x), np.zeros_like(x), np.ones_like(x)
        m = {"x": [[i, o, o], [o, C, -S], [o, S, C]], "y": [[C, o, S], [o, i, o], [-S, o, C]],
             "z": [[C, -S, o], [S, C, o], [o, o, i]]}[axis]
        return np.moveaxis(np.array(m), -1, 0)

    R = rot("z", a) @ rot("y", b) @ rot("x", c)
    acc_w = np.zeros((len(t), 3))
    wl = 2 * np.pi * 0.7
    acc_w[:, 0] = np.where(moving, lin * np.cos(wl * s), 0.0)      # zero-mean velocities
    acc_w[:, 1] = np.where(moving, lin * np.cos(1.37 * wl * s), 0.0)
    acc_w[:, 2] = G
    f = np.einsum("kji,kj->ki", R, acc_w)
    return t, R, w, f


def sensor(w, gain=4e-3, bias_dps=(0.3, -0.2, 0.25)):
    """The rates as a gyro with a gain error and a bias reads them."""
    return w * (1.0 + gain) + np.radians(bias_dps)


def inclination_rms_deg(q, R):
    """Inclination-error RMS (deg): the angle between the estimated and the true vertical (what
    gravity can correct; heading it cannot)."""
    return B.broad_errors(B.quat_to_matrix(q), R)[1]


def test_aided_bounds_the_drift_that_strapdown_accumulates():
    """A gyro with a 0.4 % gain error and a steady turn: strapdown's tilt drifts over a minute
    of motion; aided's inclination error stays within 0.6 deg RMS, at most a third of
    strapdown's."""
    t, R, w, f = euler_motion(200.0)
    g = sensor(w)
    qa = attitude.orientations(200.0, g, f, attitude.make_params())
    qs = attitude.orientations(200.0, g, f, attitude.make_params(aided=False))
    ea, es = inclination_rms_deg(qa, R), inclination_rms_deg(qs, R)
    assert ea < 0.6
    assert ea < es / 3


def test_any_rate_gives_the_same_error():
    """The same motion synthesized at 50 and 1000 Hz: every setting is in seconds, so the errors
    agree within 0.1 deg (inclination RMS, both small)."""
    errs = []
    for rate in (50.0, 1000.0):
        t, R, w, f = euler_motion(rate)
        q = attitude.orientations(rate, sensor(w), f, attitude.make_params())
        errs.append(inclination_rms_deg(q, R))
    assert max(errs) < 0.6
    assert abs(errs[0] - errs[1]) < 0.1


def test_times_with_a_gap_match_the_rate():
    """Explicit times with 5 samples missing: the step covers the gap; the result stays within
    0.05 deg of the gapless run's."""
    t, R, w, f = euler_motion(200.0)
    keep = np.ones(len(t), bool)
    keep[3000:3005] = False
    q_full = attitude.orientations(200.0, sensor(w), f, attitude.make_params())
    q_gap = attitude.orientations(t[keep], sensor(w)[keep], f[keep], attitude.make_params())
    d = angle_deg(q_gap, B.quat_to_matrix(q_full[keep]))
    assert d.max() < 0.05


def test_nan_sample_is_skipped():
    """A non-finite sample: its row is nan, the next rows go on (within 0.1 deg of the run
    without it)."""
    t, R, w, f = euler_motion(200.0)
    g = sensor(w)
    g2 = g.copy()
    g2[2500, 1] = np.nan
    q = attitude.orientations(t, g2, f, attitude.make_params())
    q0 = attitude.orientations(t, g, f, attitude.make_params())
    assert np.isnan(q[2500]).all()
    assert np.isfinite(np.delete(q, 2500, axis=0)).all()
    assert angle_deg(np.delete(q, 2500, axis=0),
                     B.quat_to_matrix(np.delete(q0, 2500, axis=0))).max() < 0.1


def test_bias_tracked_at_rest():
    """The bias changes by 0.2 deg/s after the tare; the rest at 40-48 s finds it within
    0.02 deg/s (the tare's own estimate is off by the change)."""
    t, R, w, f = euler_motion(200.0, rest=(3.0, 40.0, 48.0))
    g = sensor(w)
    g[t > 1.0] += np.radians([0.2, 0.0, -0.1])
    _, tr = attitude.orientations(200.0, g, f, attitude.make_params(motion_bias=False), trace=True)
    true = np.radians([0.3 + 0.2, -0.2, 0.25 - 0.1]) * 1.0
    k = np.searchsorted(t, 47.9)
    assert tr["rest"][k]
    assert np.degrees(np.abs(tr["bias"][k] - true)).max() < 0.02
    assert np.degrees(np.abs(tr["bias"][100] - true)).max() > 0.09


def test_a_rests_end_leaves_the_motions_first_samples_out_of_the_bias():
    """Still (sensor level) until 12 s, then a turn about the vertical whose rate ramps up at
    3 deg/s^2: its first few tenths of a second stay within the rest thresholds, so the rest's
    end is seen late; the bias, exact from the tare, stays within 0.003 deg/s of the truth
    after the rest (those samples would pull it by ~0.03 deg/s)."""
    rate = 200.0
    t = np.arange(int(20.0 * rate)) / rate
    w = np.zeros((len(t), 3))
    w[:, 2] = np.radians(np.clip(3.0 * (t - 12.0), 0.0, 90.0))
    f = np.tile([0.0, 0.0, G], (len(t), 1))
    true = np.radians([0.3, -0.2, 0.25])
    _, tr = attitude.orientations(rate, w + true, f, attitude.make_params(motion_bias=False),
                                  trace=True)
    end = int(np.flatnonzero(tr["rest"])[-1])
    assert t[end] >= 12.2                      # the rest's end is seen late
    after = np.degrees(np.abs(tr["bias"][end + 1:] - true)).max()
    assert after < 0.003, after


def test_integrated_holds_the_tilt_for_30_s_after_a_still():
    """``integrated`` (positions double-integrated): no tilt correction from the tare's still
    to 30 s after its end; without it the corrections act after 4 s."""
    t, R, w, f = euler_motion(200.0)
    for integrated, hold in ((True, 30.0), (False, 4.0)):
        p = attitude.make_params(integrated=integrated)
        _, tr = attitude.orientations(200.0, sensor(w), f, p, trace=True)
        assert not tr["correction"][t < 3.0 + hold - 0.1].any()
        assert np.abs(tr["correction"][(t > 3.0 + hold + 0.1) & (t < 40.0)]).sum() > 0


def test_strapdown_is_pure_integration_from_the_tare():
    """attitude = strapdown: no correction ever; the frames are kernels.integrate_frames' from
    the tare's frame with the tare's bias."""
    t, R, w, f = euler_motion(200.0)
    g = sensor(w)
    q, tr = attitude.orientations(200.0, g, f, attitude.make_params(aided=False), trace=True)
    assert not tr["correction"].any()
    first = t <= 0.5
    E = integrate_frames(attitude.tare_frame(f[first].mean(axis=0)),
                         np.ascontiguousarray(g - g[first].mean(axis=0)), 1.0 / 200.0)
    assert angle_deg(q, E).max() < 1e-4  # arccos resolves ~1e-6 deg


def burst_motion(rate=1000.0):
    """Still 3 s, a slow turn for 8 s, a 0.3 s burst at 1500 deg/s with 20 g along the sensor's
    x (a throw's centripetal force), slow again for 3 s. Returns t, R, w, f and the burst mask."""
    t = np.arange(int(14.3 * rate)) / rate
    w = np.zeros((len(t), 3))
    slow = (t >= 3.0) & ~((t >= 11.0) & (t < 11.3))
    w[slow] = np.column_stack([0.3 * np.sin(0.5 * t), 0.2 * np.cos(0.4 * t), 0.1 + 0 * t])[slow]
    burst = (t >= 11.0) & (t < 11.3)
    w[burst] = np.radians(1500.0) * np.array([0.0, 0.8, 0.6])
    R = integrate_frames(np.eye(3), w, 1.0 / rate)
    f = np.einsum("kji,j->ki", R, np.array([0.0, 0.0, G]))
    f[burst, 0] += 20 * G
    return t, R, w, f, burst


def test_no_correction_during_fast_motion():
    """Corrections act in the slow turn (after fresh_s) but are exactly zero from the burst's
    first sample to fast_hold_s after its last, where the orientation is the pure integral of
    the rates from the burst's start (to 1e-4 deg)."""
    rate = 1000.0
    t, R, w, f, burst = burst_motion(rate)
    p = attitude.make_params()
    q, tr = attitude.orientations(rate, sensor(w, gain=0.0, bias_dps=(0, 0, 0)), f, p, trace=True)
    k0, k1 = np.flatnonzero(burst)[[0, -1]]
    k2 = k1 + int(p[attitude.P_FAST_HOLD] * rate)
    assert np.abs(tr["correction"][(t > 8.0) & (t < 11.0)]).sum() > 0
    assert not tr["correction"][k0:k2].any()
    assert tr["held"][k0:k2].all()
    E = B.quat_to_matrix(q)
    rel = np.einsum("ji,kjl->kil", E[k0 - 1], E[k0 - 1:k2])
    rel_true = np.einsum("ji,kjl->kil", R[k0 - 1], R[k0 - 1:k2])
    assert np.degrees(B.rot_angle(np.einsum("kji,kjl->kil", rel_true, rel))).max() < 1e-4


# --- the simulated rig -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim_checks():
    chk = _script("check_attitude_sim")
    return {sc: chk.check(sc, 0) for sc in ("paper", "fast")}


@pytest.mark.parametrize("scenario", ["paper", "fast"])
def test_sim_aided_against_truth(sim_checks, scenario):
    """Each sensor's orientation over the whole session (calibrated fusion, tare at the start,
    no re-tares) within 0.5 deg RMS of the simulator's truth and below strapdown's."""
    out, _ = sim_checks[scenario]
    for sensor, d in out.items():
        assert d["aided"]["rms"] < 0.5, (sensor, d)
        assert d["aided"]["rms"] < d["strapdown"]["rms"], (sensor, d)
        assert d["aided"]["max_throws"] < 1.0, (sensor, d)


@pytest.mark.parametrize("scenario", ["paper", "fast"])
def test_sim_throws_stay_integration(sim_checks, scenario):
    """Every throw (its whole window, from the still before) is integration: the tilt
    corrections inside it sum to under 0.02 deg (the rest's last samples before the motion is
    seen) and none falls on a held sample; each throw adds at most 0.2 deg of error."""
    _, rows = sim_checks[scenario]
    aided = [r for r in rows if r["method"] == "aided"]
    assert len(aided) == 6
    for r in aided:
        assert abs(r["corr_deg"]) < 0.02, r
        assert r["corr_held_deg"] == 0.0, r
        assert abs(r["gain_deg"]) < 0.2, r


# --- BROAD ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def broad():
    if not (DATA / "broad").is_dir():
        pytest.skip("../shared/data/broad is absent")
    vqf = pytest.importorskip("vqf", reason="vqf (the test extra) is not installed")
    rows = {}
    for path in sorted((DATA / "broad").glob("*.csv")):
        b = B.broad_trial(path, 0)
        qs = {"aided": attitude.orientations(1.0 / b.dt, b.gyro, b.acc, attitude.make_params()),
              "strapdown": attitude.orientations(1.0 / b.dt, b.gyro, b.acc, attitude.make_params(aided=False)),
              "vqf": vqf.VQF(b.dt).updateBatch(b.gyro, b.acc)["quat6D"]}
        rows[b.name] = {k: B.summary_error(b, q)[0] for k, q in qs.items()}
    return rows


def test_broad_aided_no_worse_than_vqf(broad):
    """BROAD's total orientation error (movement phase, one heading offset, the reference's
    offset searched over +-3 samples): aided no worse than VQF 6D on the mean and the median;
    every trial within 0.1 deg of VQF's and below strapdown's."""
    for stat in (np.mean, np.median):
        assert stat([r["aided"] for r in broad.values()]) <= stat([r["vqf"] for r in broad.values()])
    for name, r in broad.items():
        assert r["aided"] < r["vqf"] + 0.1, (name, r)
        assert r["aided"] < r["strapdown"], (name, r)


def test_broad_through_process_aided(broad, tmp_path):
    """``armcapd process`` on every BROAD trial with ``[estimator] attitude = "aided"``
    (docs/imu-csv.md's physical-units config, no calibration, q1: the estimator kernel, tared
    at its first still): the same drift bound against the optical reference, no worse than VQF
    6D on the mean and the median, every trial within 0.1 deg of VQF's."""
    import re
    import subprocess
    toml = re.search(r"```toml\n(.*?)```", (ROOT / "docs" / "imu-csv.md").read_text(), re.S)
    assert "[estimator]" not in toml.group(1)
    cfg = tmp_path / "broad.toml"
    cfg.write_text(toml.group(1) + '\n[estimator]\nattitude = "aided"\n')
    err = {}
    for path in sorted((DATA / "broad").glob("*.csv")):
        b = B.broad_trial(path, 0)
        out = tmp_path / "pose.csv"
        r = subprocess.run([sys.executable, "-m", "armcapd", "process", str(path), "-c", str(cfg),
                            "-o", str(out), "--force"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        names = out.read_text().splitlines()[0].split(",")
        rows = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
        q = np.full((len(b.gyro), 4), np.nan)      # aligned on the last row, as the bench does
        q[len(q) - len(rows):] = rows[:, [names.index(c) for c in ("q1_w", "q1_x", "q1_y", "q1_z")]]
        err[b.name] = B.summary_error(b, q)[0]
    for stat in (np.mean, np.median):
        assert stat(list(err.values())) <= stat([r["vqf"] for r in broad.values()]), err
    for name, e in err.items():
        assert e < broad[name]["vqf"] + 0.1, (name, e, broad[name])
        assert e < broad[name]["strapdown"], (name, e, broad[name])
