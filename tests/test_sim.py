"""The synthetic rig against its own kinematic truth: determinism, exact rates and specific
force, the calibration quantities, the protocol, the sensor and converter model, the CLI."""

import json
import time
from functools import lru_cache

import numpy as np
import pytest

from armcapd import config as _config
from armcapd import dumps as dump
from armcapd.cli import main
from armcapd.sim import SCENARIOS, TRUTH_KEYS, UnknownScenario, synthesize, write_session

#: the protocol-and-throws sessions (``long``'s 10 minutes are checked in test_free_motion.py)
SHORT = sorted(set(SCENARIOS) - {"long"})
from armcapd.sim.arm import ELBOW_AXIS, GRAVITY, expm_so3
from armcapd.sim.sensors import MAGNITUDES, volts_from_counts
from armcapd.units import G

SENSORS = ("upper_arm", "forearm")


@lru_cache(maxsize=None)
def session(scenario="paper", seed=0):
    return synthesize(scenario=scenario, seed=seed)


def mask(s, window, pad=0.0):
    return (s.t >= window[0] + pad) & (s.t <= window[1] - pad)


def rot_angle_deg(Ra, Rb):
    """Angle between rotations, accurate near zero (from the skew part of Ra^T Rb)."""
    D = np.swapaxes(Ra, -1, -2) @ Rb
    v = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    return np.degrees(np.arcsin(np.clip(np.linalg.norm(v, axis=-1) / 2, 0, 1)))


# --- shape, determinism ------------------------------------------------------------------

def test_scenarios_listed_and_unknown_refused():
    assert {"paper", "arbitrary", "fast", "rough"} <= set(SCENARIOS)
    assert all(isinstance(d, str) and d for d in SCENARIOS.values())
    with pytest.raises(UnknownScenario, match="known: paper"):
        synthesize("nope")
    with pytest.raises(ValueError):   # the sim driver catches ValueError
        synthesize("nope")


@pytest.mark.parametrize("scenario", SHORT)
def test_session_layout(scenario):
    s = session(scenario)
    n = len(s.t)
    cfg = s.config
    assert isinstance(cfg, _config.Config)
    _config.from_dict(s.config_raw)   # validates
    assert s.config_raw["driver"]["name"] == "sim"
    assert s.rate_hz == cfg.rate_hz == 1000
    assert 40.0 <= s.duration <= 60.0
    np.testing.assert_array_equal(s.t, np.arange(n) / s.rate_hz)
    assert s.counts.shape == (n, cfg.n_channels) and s.counts.dtype == np.uint16
    used = np.concatenate([p.channels for sn in cfg.sensors.values() for p in sn.parts.values()])
    unused = np.setdiff1d(np.arange(cfg.n_channels), used)
    assert len(unused) == 8 and np.all(s.counts[:, unused] == 1 << 15)
    for k in TRUTH_KEYS:
        assert len(s.truth[k]) == n
    assert s.truth["E1"].shape == (n, 3, 3) and s.truth["gyro"].shape == (n, 2, 3)
    assert s.truth["acc"].shape == (n, 2, 3) and s.truth["elbow_deg"].shape == (n,)
    json.dumps(s.info)   # JSON-able
    assert s.info["scenario"] == scenario and s.info["seed"] == 0
    for sn in SENSORS:
        for p in ("acc_low", "acc_high", "gyro_low", "gyro_high"):
            part = s.info["parts"][sn][p]
            assert {"bias", "scale", "misalignment", "noise"} <= set(part)
            assert np.asarray(part["misalignment"]).shape == (3, 3)


def test_deterministic_per_scenario_and_seed():
    a = session("paper", 0)
    b = synthesize("paper", 0)
    np.testing.assert_array_equal(a.counts, b.counts)
    for k in TRUTH_KEYS:
        np.testing.assert_array_equal(a.truth[k], b.truth[k])
    assert a.info == b.info
    c = session("paper", 1)
    assert not np.array_equal(a.counts[: len(c.counts)], c.counts[: len(a.counts)])
    assert a.info["parts"] != c.info["parts"]
    assert not np.array_equal(session("rough", 0).counts[:1000], a.counts[:1000])


def test_quick():
    t0 = time.perf_counter()
    synthesize("fast", 7)
    assert time.perf_counter() - t0 < 5.0


# --- kinematic truth: exact rates and specific force ----------------------------------------

def _integrate(s, idx, t0, t1, sub=2):
    """Integrate the body rate of sensor idx from the truth's E at t0 (4th-order Magnus, Gauss
    points, ``sub`` steps per sample); the E at every sample from t0 to t1."""
    arm = s.arm
    h = 1.0 / s.rate_hz / sub
    m = int(round((t1 - t0) * s.rate_hz)) * sub
    ts = t0 + np.arange(m) * h
    c = np.sqrt(3.0) / 6.0
    wa = arm.evaluate(ts + h * (0.5 - c))["gyro"][:, idx]
    wb = arm.evaluate(ts + h * (0.5 + c))["gyro"][:, idx]
    inc = expm_so3(h / 2 * (wa + wb) + np.sqrt(3.0) / 12 * h * h * np.cross(wa, wb))
    E = arm.evaluate([t0])[f"E{idx + 1}"][0]
    out = [E]
    for k in range(m):
        E = E @ inc[k]
        if (k + 1) % sub == 0:
            out.append(E)
    return np.array(out)


@pytest.mark.parametrize("scenario", ["paper", "fast"])
def test_truth_rates_integrate_to_truth_frames(scenario):
    s = session(scenario)
    w = s.info["windows"]
    spans = [(0.0, w["throws"][0][0]), tuple(w["throws"][-1])] if scenario == "paper" else w["throws"]
    for t0, t1 in spans:
        k0, k1 = int(round(t0 * s.rate_hz)), int(round(t1 * s.rate_hz))
        for idx in (0, 1):
            E = _integrate(s, idx, t0, t1, sub=1 if scenario == "paper" else 2)
            err = rot_angle_deg(E, s.truth[f"E{idx + 1}"][k0:k1 + 1])
            assert err.max() < 1e-4, (scenario, idx, t0, err.max())
            # and they stay rotations
            assert np.abs(E[-1].T @ E[-1] - np.eye(3)).max() < 1e-10


def test_truth_at_samples_is_the_continuous_model():
    s = session("arbitrary")
    full = s.arm.evaluate(s.t[::97])
    for k in TRUTH_KEYS:
        np.testing.assert_array_equal(full[k], s.truth[k][::97])


@pytest.mark.parametrize("scenario", ["arbitrary", "fast"])
def test_specific_force_is_the_second_derivative_of_position(scenario):
    s = session(scenario)
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0.01, s.duration - 0.01, 20000))
    h = 5e-5
    P = [s.arm.evaluate(t + d) for d in (-h, 0.0, h)]
    for i, key in enumerate(("sensor1", "sensor2")):
        a = (P[0][key] - 2 * P[1][key] + P[2][key]) / h ** 2
        E = P[1][f"E{i + 1}"]
        f_world = np.einsum("nij,nj->ni", E, P[1]["acc"][:, i])
        assert np.abs(a - (f_world + GRAVITY)).max() < 0.01   # m/s^2 (~1 mg) of up to ~900
        # the rates are those of the frames too (central difference of E)
        W = np.swapaxes(E, 1, 2) @ (P[2][f"E{i + 1}"] - P[0][f"E{i + 1}"]) / (2 * h)
        w = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], 1)
        assert np.abs(w - P[1]["gyro"][:, i]).max() < 2e-3   # rad/s of up to ~55


def test_at_rest_the_accelerometers_read_one_g_up():
    s = session("paper")
    k = mask(s, s.info["windows"]["static_hanging"])
    for i in (0, 1):
        E = s.truth[f"E{i + 1}"][k]
        up = np.einsum("nij,nj->ni", E, s.truth["acc"][k, i])
        np.testing.assert_allclose(up, np.tile([0, 0, G], (k.sum(), 1)), atol=1e-12)
        assert np.abs(s.truth["gyro"][k, i]).max() == 0.0


def test_motion_is_smooth_across_phase_boundaries():
    for scenario in ("paper", "fast", "arbitrary"):
        s = session(scenario)
        edges = sorted({x for _, a, b in s.info["phases"] for x in (a, b)} - {0.0, s.info["phases"][-1][2]})
        edges = np.array(edges)
        for eps in (1e-7,):
            lo, hi = s.arm.evaluate(edges - eps), s.arm.evaluate(edges + eps)
            for k, tol in (("acc", 1e-3), ("gyro", 1e-5), ("acc_world1", 1e-3), ("acc_world2", 1e-3)):
                assert np.abs(hi[k] - lo[k]).max() < tol, (scenario, k)
        # sampled acceleration never jumps: |da| per sample bounded by a smooth motion's jerk
        da = np.abs(np.diff(s.truth["acc"], axis=0)).max()
        assert da < (60.0 if scenario == "fast" else 5.0)


# --- the world frame and the protocol ---------------------------------------------------------

@pytest.mark.parametrize("scenario", ["paper", "arbitrary"])
def test_world_frame_contract_at_the_tare(scenario):
    s = session(scenario)
    tr, cal = s.truth, s.info["calibration"]
    np.testing.assert_allclose(tr["sensor1"][0], 0.0, atol=1e-15)
    np.testing.assert_allclose(tr["upper"][0], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(tr["fore"][0], [0, 0, -1], atol=1e-15)
    e_world = tr["E1"][0] @ np.array(cal["e1"])
    np.testing.assert_allclose(tr["E2"][0] @ np.array(cal["e2"]), e_world, atol=1e-12)
    assert abs(e_world[2]) < 1e-12           # horizontal at the tare
    x = np.cross([0, 0, 1.0], e_world)
    np.testing.assert_allclose(x / np.linalg.norm(x), [1, 0, 0], atol=1e-12)
    # the hand moves +x when the elbow flexes from the tare pose
    w = s.info["windows"]["elbow_flexion"]
    k0 = int(round(w[0] * s.rate_hz))
    assert tr["elbow_deg"][k0 + 200] > 1.0
    d = tr["wrist"][k0 + 200] - tr["wrist"][k0]
    assert d[0] > 0.01 and abs(d[1]) < 1e-12
    # elbow angle = the angle between the link vectors
    ang = np.degrees(np.arccos(np.clip(np.sum(tr["upper"] * tr["fore"], 1), -1, 1)))
    np.testing.assert_allclose(ang, tr["elbow_deg"], atol=1e-5)
    assert tr["elbow_deg"].min() >= -1e-9
    # positions follow the links
    L1, L2 = (c.link_length_m for c in s.config.sensors.values())
    np.testing.assert_allclose(tr["elbow"] - tr["shoulder"], L1 * tr["upper"], atol=1e-12)
    np.testing.assert_allclose(tr["wrist"] - tr["elbow"], L2 * tr["fore"], atol=1e-12)
    np.testing.assert_allclose(tr["sensor2"] - tr["elbow"], 0.3 * tr["fore"], atol=1e-12)


@pytest.mark.parametrize("scenario", sorted(set(SHORT) - {"seated"}))   # reaches: test_motion.py
def test_protocol_windows(scenario):
    s = session(scenario)
    w, tr = s.info["windows"], s.truth
    assert w["static_hanging"][0] == 0.0 and w["static_hanging"][1] - w["static_hanging"][0] >= 3.0
    assert w["final_still"][1] - w["final_still"][0] >= 2.0
    assert w["final_still"][1] == pytest.approx(s.duration, abs=1.5 / s.rate_hz)
    assert 2 <= len(w["throws"]) <= 3
    order = [w["static_hanging"][0], w["locked_elbow"][0], w["elbow_flexion"][0], w["throws"][0][0],
             w["final_still"][0]]
    assert order == sorted(order)
    for a, b in w["stills"]:
        k = mask(s, (a, b))
        assert b - a >= 1.5
        assert np.abs(tr["gyro"][k]).max() < 1e-9
        for key in ("sensor1", "sensor2", "wrist"):
            assert np.ptp(tr[key][k], axis=0).max() < 1e-9
    # stills between the locked rotation, the flexion and the throws
    starts = [a for a, _ in w["stills"]]
    assert any(w["locked_elbow"][1] <= a <= w["elbow_flexion"][0] for a in starts)
    assert any(w["elbow_flexion"][1] <= a <= w["throws"][0][0] for a in starts)
    # locked elbow: the elbow held, the shoulder fixed, two axes or more well excited
    k = mask(s, w["locked_elbow"])
    locked = s.info["calibration"]["locked_elbow_deg"]
    assert np.abs(tr["elbow_deg"][k] - locked).max() < 1e-9
    assert np.ptp(tr["shoulder"][k], axis=0).max() < 1e-12
    for i in (0, 1):
        sv = np.linalg.svd(tr["gyro"][k, i], compute_uv=False)
        assert sv[1] > 0.3 * sv[0] and sv[2] > 0.1 * sv[0]
        assert np.degrees(np.abs(tr["gyro"][k, i])).max() < 220.0   # within the low-range parts
    # flexion: the upper arm still, several cycles, flexion first
    k = mask(s, w["elbow_flexion"])
    assert np.abs(tr["gyro"][k, 0]).max() < 1e-12
    el = tr["elbow_deg"][k]
    rate = np.diff(el)
    assert rate[np.flatnonzero(np.abs(rate) > 1e-6)[0]] > 0
    peaks = np.sum((el[1:-1] > el[:-2]) & (el[1:-1] >= el[2:]) & (el[1:-1] > 30))
    assert peaks >= 3
    assert np.degrees(np.abs(tr["gyro"][k, 1])).max() < 220.0
    # the throws: pull back (-x) then forward (+x); positions move >= 10 cm on several axes
    for a, b in w["throws"]:
        k = mask(s, (a, b))
        wx = tr["wrist"][k, 0]
        assert np.argmin(wx) < np.argmax(wx[np.argmin(wx):]) + np.argmin(wx)
        assert wx.min() < -0.5 and wx.max() > 0.5
        moved = np.ptp(tr["sensor1"][k], axis=0)
        assert np.sum(moved >= 0.10) >= 2, moved
    d = tr["sensor1"][-1] - tr["sensor1"][0]
    assert np.sum(np.abs(d) >= 0.10) >= 2   # the final position differs from the tare's


# --- calibration quantities against the kinematics ------------------------------------------

@pytest.mark.parametrize("scenario", ["paper", "arbitrary", "fast"])
def test_calibration_matches_the_kinematics(scenario):
    s = session(scenario)
    tr, w = s.truth, s.info["windows"]
    cal = {k: np.asarray(v) for k, v in s.info["calibration"].items()}
    for k in ("e1", "e2", "L1", "L2"):
        assert cal[k].shape == (3,) and abs(np.linalg.norm(cal[k]) - 1) < 1e-12
    for k in ("E12", "mount1", "mount2"):
        assert np.abs(cal[k].T @ cal[k] - np.eye(3)).max() < 1e-12 and np.linalg.det(cal[k]) > 0
    # L = -f/|f| in the hanging still
    k = mask(s, w["static_hanging"])
    for i, key in ((0, "L1"), (1, "L2")):
        f = tr["acc"][k, i]
        np.testing.assert_allclose(-f / np.linalg.norm(f, axis=1)[:, None], np.tile(cal[key], (k.sum(), 1)),
                                   atol=1e-12)
    # L in the world = the link vectors, always
    np.testing.assert_allclose(np.einsum("nij,j->ni", tr["E1"], cal["L1"]), tr["upper"], atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,j->ni", tr["E2"], cal["L2"]), tr["fore"], atol=1e-12)
    # E12 = E1^T E2 while the elbow is locked: maps sensor-2 rates into sensor 1's frame
    k = mask(s, w["locked_elbow"])
    E12 = np.swapaxes(tr["E1"][k], 1, 2) @ tr["E2"][k]
    assert np.abs(E12 - cal["E12"]).max() < 1e-12
    np.testing.assert_allclose(tr["gyro"][k, 0], tr["gyro"][k, 1] @ cal["E12"].T, atol=1e-12)
    # the elbow axis: along the forearm's rate relative to the upper arm while the elbow flexes
    k = mask(s, w["elbow_flexion"])
    E21 = np.swapaxes(tr["E2"][k], 1, 2) @ tr["E1"][k]
    rel2 = tr["gyro"][k, 1] - np.einsum("nij,nj->ni", E21, tr["gyro"][k, 0])
    flexing = np.gradient(tr["elbow_deg"], s.t)[k] > 5.0
    assert flexing.sum() > 500
    d = rel2[flexing] / np.linalg.norm(rel2[flexing], axis=1)[:, None]
    np.testing.assert_allclose(d, np.tile(cal["e2"], (flexing.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(cal["E12"] @ cal["e2"], cal["e1"], atol=1e-12)
    # e in the world stays the hinge's (both sensors agree everywhere)
    np.testing.assert_allclose(np.einsum("nij,j->ni", tr["E1"], cal["e1"]),
                               np.einsum("nij,j->ni", tr["E2"], cal["e2"]), atol=1e-12)
    # the mounts: E = R_segment @ mount, and the segment's link/axis in the mount
    np.testing.assert_allclose(cal["mount1"].T @ [0, 0, -1.0], cal["L1"], atol=1e-12)
    np.testing.assert_allclose(cal["mount2"].T @ ELBOW_AXIS, cal["e2"], atol=1e-12)


def test_paper_mounts_are_20_deg_about_the_normal():
    s = session("paper")
    c = s.info["calibration"]
    assert c["mount_angle_deg"] == pytest.approx([20.0, 20.0], abs=1e-9)
    a = np.radians(20.0)
    for L in ("L1", "L2"):
        np.testing.assert_allclose(c[L], [np.cos(a), -np.sin(a), 0.0], atol=1e-12)   # (0.94, -0.34, 0)
    for e in ("e1", "e2"):
        np.testing.assert_allclose(np.abs(c[e]), [np.sin(a), np.cos(a), 0.0], atol=1e-12)
    np.testing.assert_allclose(c["E12"], np.eye(3), atol=1e-12)
    assert c["locked_elbow_deg"] == 0.0


def test_arbitrary_mounts_are_3d_and_locked_at_30():
    s = session("arbitrary")
    c = s.info["calibration"]
    assert c["locked_elbow_deg"] == pytest.approx(30.0)
    assert min(c["mount_angle_deg"]) > 40.0
    for L in ("L1", "L2"):
        assert np.sum(np.abs(c[L]) > 0.05) >= 2
    assert rot_angle_deg(np.asarray(c["E12"]), np.eye(3)) > 10.0
    assert session("arbitrary", 1).info["calibration"]["mount1"] != c["mount1"]


# --- the sensor and converter model ---------------------------------------------------------

def _inputs(s, sensor, kind):
    i = SENSORS.index(sensor)
    return s.truth["acc"][:, i] / G if kind == "acc" else np.degrees(s.truth["gyro"][:, i])


def _volts(s, part_cfg):
    return volts_from_counts(s.counts[:, part_cfg.channels], s.config.adc)


@pytest.mark.parametrize("scenario", ["paper", "fast"])
def test_counts_back_through_the_true_model_recover_the_input(scenario):
    s = session(scenario)
    adc = s.config.adc
    lsb_v = (adc["volts"][1] - adc["volts"][0]) / ((1 << adc["bits"]) - 1)
    for sensor in SENSORS:
        for name, m in s.parts[sensor].items():
            pc = s.config.sensors[sensor].parts[name]
            x = _inputs(s, sensor, m.kind)
            along = x @ m.A.T                                   # the input along the part's axes
            got = m.along_axes(_volts(s, pc))
            ok = np.abs(along) < m.range - 6 * m.noise          # not saturated
            assert ok.mean() > 0.9
            resid = (got - along - m.drift_path / (1 + m.scale))[ok.all(axis=1)]
            q = lsb_v / m.v_per_unit                            # one count in the unit
            bound = 0.5 * q + 6 * m.noise / (1 + m.scale)
            assert np.all(np.abs(resid) <= bound), (sensor, name)
            # the residual is the part's noise (plus quantisation)
            expect = np.sqrt((m.noise / (1 + m.scale)) ** 2 + q ** 2 / 12)
            np.testing.assert_allclose(resid.std(axis=0), expect, rtol=0.08)
            # ... and the nominal reading is off by exactly the modelled bias and scale
            nominal = (_volts(s, pc)[:1000] - pc.zero_v) / pc.v_per_unit
            k = slice(0, 1000)   # still, at the start: the bias shows, drift still tiny
            pred = m.bias + (1 + m.scale) * along[k]
            assert np.all(np.abs(nominal.mean(axis=0) - pred.mean(axis=0)) < 5 * m.noise / np.sqrt(1000) + q)


def test_saturation_clips_at_the_range():
    s = session("fast")
    adc = s.config.adc
    lsb_v = (adc["volts"][1] - adc["volts"][0]) / ((1 << adc["bits"]) - 1)
    sat = {}
    for sensor in SENSORS:
        for name, m in s.parts[sensor].items():
            pc = s.config.sensors[sensor].parts[name]
            along = _inputs(s, sensor, m.kind) @ m.A.T
            got = m.along_axes(_volts(s, pc))
            q = lsb_v / m.v_per_unit
            assert np.all(np.abs(got) <= m.range + q)          # never beyond the rails
            over = np.abs(along) > m.range + 6 * m.noise
            sat[sensor, name] = over.sum()
            for j in range(3):   # pinned at the rail, +-range in the part's true units
                np.testing.assert_allclose(got[over[:, j], j], np.sign(along[over[:, j], j]) * m.range,
                                           atol=q[j])
    # the fast throw is far past the low parts, within the high ones
    for sensor in SENSORS:
        assert sat[sensor, "gyro_low"] > 100
        assert sat[sensor, "gyro_high"] == 0 and sat[sensor, "acc_high"] == 0
    assert sat["forearm", "acc_low"] > 100
    pk = s.info["peaks"]["forearm"]
    assert pk["gyro_dps"] >= 2500 and pk["acc_g"] >= 60
    f = np.linalg.norm(s.truth["acc"][:, 1], axis=1) / G
    w = np.degrees(np.linalg.norm(s.truth["gyro"][:, 1], axis=1))
    assert w.max() >= 2500 and f.max() >= 60
    assert np.degrees(np.abs(s.truth["gyro"])).max() < 3700 and (np.abs(s.truth["acc"]) / G).max() < 110


def test_fast_targets_hold_for_other_seeds():
    for seed in (1, 2, 3):
        pk = session("fast", seed).info["peaks"]["forearm"]
        assert 2500 <= pk["gyro_dps"] <= 3800 and 60 <= pk["acc_g"] <= 105
        assert pk["gyro_axis_dps"] < 3700 and pk["acc_axis_g"] < 110


def test_pitch_twists_the_upper_arm_past_the_converter_rails():
    """The pitch: humeral rotation to ~7000 deg/s with the elbow nearly extended, forearm
    60-100 g; the high-range gyroscope linear past its +-4000 deg/s until the converter's rails
    (~5000 deg/s on the shipped wiring) clip it, in every throw."""
    cmax = (1 << 16) - 1
    for seed in (0, 1, 2):
        s = session("pitch", seed)
        pk = s.info["peaks"]
        assert 6500 <= pk["upper_arm"]["gyro_dps"] <= 7700, pk
        assert 60 <= pk["forearm"]["acc_g"] <= 100 and pk["forearm"]["acc_axis_g"] < 110, pk
        w1 = s.truth["gyro"][:, 0]
        k = np.argmax(np.linalg.norm(w1, axis=1))
        link = s.truth["E1"][k].T @ s.truth["upper"][k]          # the link in the sensor frame
        assert abs(np.degrees(w1[k] @ link)) > 6500              # a twist about the link itself
        assert s.truth["elbow_deg"][k] < 10.0                    # ... with the elbow nearly straight
        for sensor in SENSORS:
            m = s.parts[sensor]["gyro_high"]
            pc = s.config.sensors[sensor].parts["gyro_high"]
            along = _inputs(s, sensor, "gyro") @ m.A.T
            c = s.counts[:, pc.channels]
            rail = (c == 0) | (c == cmax)
            for a, b in s.info["windows"]["throws"]:
                k = mask(s, (a, b))
                assert 8 <= rail[k].any(axis=1).sum() <= 40        # ms on a rail per throw
            assert not rail[s.t < s.info["windows"]["throws"][0][0]].any()
            # between the part's nominal range and the rails it still reads the input
            lin = (np.abs(along) > 4200) & (np.abs(along) < 4700)
            assert lin.sum() >= 6
            got = m.along_axes(_volts(s, pc))
            err = (got - along - m.drift_path / (1 + m.scale))[lin]
            assert np.abs(err).max() < 6 * m.noise[0] + 1.0
            # ... and on a rail it reads less than the input
            assert np.all(np.abs(got[rail]) < np.abs(along[rail]))


def test_paper_pace_is_a_few_hundred_deg_per_second():
    pk = session("paper").info["peaks"]
    assert 300 < pk["forearm"]["gyro_dps"] < 1000
    assert pk["upper_arm"]["protocol_gyro_axis_dps"] < 220


def test_part_errors_follow_the_table_and_rough_doubles_them():
    paper, rough = session("paper"), session("rough")
    for s, f in ((paper, 1.0), (rough, 2.0)):
        for sensor in SENSORS:
            for name, m in s.parts[sensor].items():
                mag = MAGNITUDES[name]
                assert np.all((np.abs(m.bias) >= f * mag.bias[0] - 1e-12) & (np.abs(m.bias) <= f * mag.bias[1] + 1e-12))
                assert np.all((np.abs(m.scale) >= f * mag.scale[0] - 1e-12) & (np.abs(m.scale) <= f * mag.scale[1] + 1e-12))
                np.testing.assert_allclose(m.noise, f * mag.noise)
                np.testing.assert_allclose(np.linalg.norm(m.A, axis=1), 1.0, atol=1e-12)
                if name == "gyro_low":
                    np.testing.assert_array_equal(m.A, np.eye(3))   # defines the sensor frame
                    continue
                ref = s.parts[sensor][mag.reference].A
                tilt = np.degrees(np.arccos(np.clip(np.sum(m.A * ref, 1), -1, 1)))  # off the reference
                # a rotation by a tilts every axis by <= a, and one of them by >= a sqrt(2/3)
                hi_deg = f * (mag.misalign_deg[1] + mag.nonorth_deg)
                lo_deg = f * (mag.misalign_deg[0] * np.sqrt(2 / 3) - mag.nonorth_deg)
                ref_no = f * MAGNITUDES[mag.reference].nonorth_deg
                assert np.all(tilt <= hi_deg + ref_no + 1e-9), (name, tilt)
                assert tilt.max() >= lo_deg - ref_no - 1e-9, (name, tilt)
        # the accelerometers ~1 deg off the gyroscope, the high parts 1-2 deg off their partners
        for sensor in SENSORS:
            ps = s.parts[sensor]
            for a, b, lo, hi in (("acc_low", "gyro_low", 0.8, 1.2), ("gyro_high", "gyro_low", 1.0, 2.0),
                                 ("acc_high", "acc_low", 1.0, 2.0)):
                ang = np.degrees(np.arccos(np.clip(np.sum(ps[a].A * ps[b].A, 1), -1, 1)))
                assert np.all(ang <= f * (hi + 0.6) + 1e-9) and ang.max() >= f * (lo * 0.8 - 0.6), (a, ang)
    # the info carries the same numbers, in the part's unit
    m = paper.parts["forearm"]["gyro_high"]
    pi = paper.info["parts"]["forearm"]["gyro_high"]
    assert pi["unit"] == "deg/s" and pi["bias"] == m.bias.tolist() and pi["misalignment"] == m.A.tolist()
    pc = paper.config.sensors["forearm"].parts["gyro_high"]
    np.testing.assert_allclose(pi["zero_v"], pc.zero_v + m.bias * pc.v_per_unit)
    np.testing.assert_allclose(pi["v_per_unit"], pc.v_per_unit * (1 + m.scale))


def test_high_range_parts_are_much_noisier():
    for name in ("acc", "gyro"):
        assert MAGNITUDES[f"{name}_high"].noise > 5 * MAGNITUDES[f"{name}_low"].noise


# --- files and the command ---------------------------------------------------------------------

def test_write_session_and_cli(tmp_path, capsys):
    out = tmp_path / "sess"   # simulate makes OUTDIR; its parent must exist (issue 14)
    assert main(["simulate", str(out), "--scenario", "rough", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    names = {"dump.armcap", "config.toml", "truth.npz", "truth.json"}
    assert names <= {p.name for p in out.iterdir()}
    for name in names:
        assert name in printed
    assert "locked_elbow" in printed and "samples" in printed
    s = session("rough", 3)
    d = dump.read(out / "dump.armcap")
    np.testing.assert_array_equal(d.counts, s.counts)
    assert d.rate_hz == s.rate_hz
    cfg = _config.load(out / "config.toml")
    assert cfg.raw == s.config_raw
    assert json.loads((out / "truth.json").read_text()) == json.loads(json.dumps(s.info))
    with np.load(out / "truth.npz") as z:
        for k in TRUTH_KEYS:
            np.testing.assert_array_equal(z[k], s.truth[k])
        np.testing.assert_array_equal(z["t"], s.t)
    # the API writes the same files
    paths = write_session(session("paper", 0), tmp_path / "api")
    assert {p.name for p in paths.values()} == names
    # a second run into the same folder: refused (exit 2, nothing touched) unless --force
    before = (out / "truth.json").read_text()
    assert main(["simulate", str(out), "--scenario", "paper"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert (out / "truth.json").read_text() == before
    assert main(["simulate", str(out), "--scenario", "paper", "--force"]) == 0
    assert json.loads((out / "truth.json").read_text())["scenario"] == "paper"


def test_cli_refuses_an_unknown_scenario(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(tmp_path / "x"), "--scenario", "nope"])
    assert e.value.code == 2
    assert "nope" in capsys.readouterr().err


def test_config_and_mounts_are_configurable():
    raw = _config.load_default().raw
    raw = json.loads(json.dumps(raw))
    raw["sensors"]["upper_arm"]["link_length_m"] = 0.5
    raw["sensors"]["forearm"]["sensor_distance_m"] = 0.2
    raw["sensors"]["forearm"]["gyro_high"]["channels"] = [29, 30, 31]
    cfg = _config.from_dict(raw)
    turned = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])   # any rotation
    s = synthesize("paper", 0, config=cfg, mounts=(np.eye(3), turned))
    tr = s.truth
    np.testing.assert_allclose(np.linalg.norm(tr["elbow"] - tr["shoulder"], axis=1), 0.5, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tr["sensor2"] - tr["elbow"], axis=1), 0.2, atol=1e-12)
    np.testing.assert_allclose(tr["E2"][0], turned, atol=1e-15)
    assert np.all(s.counts[:, 21:24] == 1 << 15) and not np.all(s.counts[:, 29:32] == 1 << 15)
    c = s.info["calibration"]
    np.testing.assert_allclose(c["L2"], turned.T @ [0, 0, -1.0], atol=1e-15)
    with pytest.raises(ValueError, match="rotation"):
        synthesize("paper", 0, mounts=(np.eye(3), 2 * np.eye(3)))


def test_repeats_carry_the_parts_drift_on():
    """The synthetic rig's repeats (``played_again``): the low-range gyroscope's output at rest
    at the start of the next repeat is where the session left it (the drift walks on; before,
    it jumped back by the whole session's drift, 0.16 deg/s on one axis for seed 0)."""
    from armcapd.sim import played_again
    from armcapd.sim.sensors import volts_from_counts
    s = synthesize("paper", 0)
    part = s.config.sensors["upper_arm"].parts["gyro_low"]

    def rate(counts):   # deg/s, nominal: mean over 2 s at rest
        v = volts_from_counts(counts[:, part.channels], s.config.adc).mean(axis=0)
        return (v - np.asarray(part.zero_v)) / np.asarray(part.v_per_unit)

    end, start = rate(s.counts[-2000:]), rate(s.counts[:2000])
    assert np.abs(end - start).max() > 0.1          # the session's drift, at rest both times
    again = next(played_again(s))
    assert np.abs(rate(again[:2000]) - end).max() < 0.05   # noise, and 2 s of drift
    np.testing.assert_array_equal(s.counts, synthesize("paper", 0).counts)   # s left alone
