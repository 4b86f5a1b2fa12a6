"""Fusion against ground truth: counts made here from known physical signals through the
config's nominal converter (the exact inverse, then quantisation), and the simulator's truth."""

import json
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armcapd import config as C
from armcapd import flags
from armcapd import sim
from armcapd.errors import ConfigError, DataError
from armcapd.estimate import matching
from armcapd.fusion import QUANTITIES, Corrections, Fusion, Matching
from armcapd.units import DEG, G

SI = {"acc": G, "gyro": DEG}
PARTS = ("acc_low", "acc_high", "gyro_low", "gyro_high")


def make_config(edit=None):
    data = tomllib.loads(C.default_path().read_text())
    if edit:
        edit(data)
    return C.from_dict(data)


CFG = make_config()


def lsb(cfg, part, s=0):
    """One count, in the part's unit (g or deg/s), per axis."""
    v0, v1 = cfg.adc["volts"]
    return (v1 - v0) / ((1 << cfg.adc["bits"]) - 1) / cfg.sensors[C.SENSORS[s]].parts[part].v_per_unit


def encode(cfg, values, n=None):
    """Counts (n, channels) from physical values {part: (n, 2, 3) in g or deg/s, each part in
    its own axes}: clipped at the part's range, then the nominal converter, rounded, clipped to
    the ADC's rails. Parts left out read zero."""
    n = n or len(next(iter(values.values())))
    v0, v1 = cfg.adc["volts"]
    cmax = (1 << cfg.adc["bits"]) - 1
    counts = np.zeros((n, cfg.n_channels), dtype=np.uint16)
    for si, s in enumerate(C.SENSORS):
        for p in PARTS:
            part = cfg.sensors[s].parts[p]
            x = values.get(p, np.zeros((n, 2, 3)))[:, si]
            volts = part.zero_v + np.clip(x, -part.range, part.range) * part.v_per_unit
            counts[:, part.channels] = np.clip(np.round((volts - v0) / (v1 - v0) * cmax), 0, cmax)
    return counts


def both(x):
    """The same (n, 3) signal on both sensors: (n, 2, 3)."""
    return np.repeat(x[:, None, :], 2, axis=1)


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


# --- conversion -------------------------------------------------------------------------

def test_parts_invert_the_nominal_converter_per_axis():
    def per_axis(d):
        d["sensors"]["forearm"]["gyro_low"]["zero_v"] = [1.30, 1.35, 1.40]
        d["sensors"]["forearm"]["gyro_low"]["v_per_unit"] = [0.0006, 0.00067, 0.0008]
        d["adc"]["volts"] = [-5.0, 5.0]
    cfg = make_config(per_axis)
    rng = np.random.default_rng(1)
    truth = {p: rng.uniform(-0.9, 0.9, (500, 2, 3)) * cfg.sensors["upper_arm"].parts[p].range
             for p in PARTS}
    parts = Fusion(cfg).parts(encode(cfg, truth))
    for p in PARTS:
        k = p.split("_")[0]
        for si, s in enumerate(C.SENSORS):
            err = np.abs(parts[p][:, si] / SI[k] - truth[p][:, si])
            assert np.all(err <= 0.5 * lsb(cfg, p, si) * 1.001), (p, s)


def test_a_24_bit_converter_keeps_its_resolution():
    cfg = make_config(lambda d: d["adc"].update(bits=24))
    gyro = np.random.default_rng(6).uniform(-200, 200, (100, 2, 3))
    v0, v1 = cfg.adc["volts"]
    counts = np.zeros((100, cfg.n_channels), dtype=np.int64)      # unused channels on a rail
    for si, s in enumerate(C.SENSORS):
        for p in ("gyro_low", "gyro_high"):
            q = cfg.sensors[s].parts[p]
            counts[:, q.channels] = np.round((q.zero_v + gyro[:, si] * q.v_per_unit - v0) / (v1 - v0) * (2 ** 24 - 1))
    out = Fusion(cfg).convert(counts)
    v_per_unit = cfg.sensors["upper_arm"].parts["gyro_low"].v_per_unit.min()
    assert np.abs(out.gyro / DEG - gyro).max() <= 0.5 * (v1 - v0) / (2 ** 24 - 1) / v_per_unit * 1.001


def test_volts_formula_at_the_rails():
    counts = np.zeros((2, CFG.n_channels), dtype=np.uint16)
    counts[1] = 65535
    parts = Fusion(CFG).parts(counts)
    g = CFG.sensors["forearm"].parts["gyro_high"]
    assert np.allclose(parts["gyro_high"][0, 1], (0.0 - g.zero_v) / g.v_per_unit * DEG)
    assert np.allclose(parts["gyro_high"][1, 1], (5.0 - g.zero_v) / g.v_per_unit * DEG)


def test_low_range_motion_is_the_low_part_in_si():
    rng = np.random.default_rng(2)
    n = 2000
    acc = rng.uniform(-3.5, 3.5, (n, 2, 3))          # inside (margin - blend) * 5 g
    gyro = rng.uniform(-220, 220, (n, 2, 3))         # inside 0.75 * 300 deg/s
    out = Fusion(CFG).convert(encode(CFG, {"acc_low": acc, "acc_high": acc + 7.0,
                                           "gyro_low": gyro, "gyro_high": gyro + 40.0}))
    assert np.all(np.abs(out.acc / G - acc) <= 0.5 * lsb(CFG, "acc_low") * 1.001)
    assert np.all(np.abs(out.gyro / DEG - gyro) <= 0.5 * lsb(CFG, "gyro_low") * 1.001)
    assert not out.flags.any()


# --- blending, saturation, flags --------------------------------------------------------

def test_blend_band_weights_and_no_step_at_the_switch():
    fu = Fusion(CFG)
    r = 300.0
    truth = np.linspace(-2 * r, 2 * r, 120001)        # 0.01 deg/s per sample
    d = 5.0                                            # the high part reads 5 deg/s high
    z = np.zeros((len(truth), 3))
    lo, hi = z.copy(), z.copy()
    lo[:, 0] = truth
    hi[:, 0] = truth + d
    out = fu.convert(encode(CFG, {"gyro_low": both(lo), "gyro_high": both(hi)}))
    a_lo, a_hi = fu.lo_frac * r, fu.hi_frac * r
    w = np.clip((a_hi - np.abs(truth)) / (a_hi - a_lo), 0.0, 1.0)
    expect = truth + (1 - w) * d
    tol = 0.5 * max(lsb(CFG, "gyro_low")[0], lsb(CFG, "gyro_high")[0]) + d / (a_hi - a_lo) * 0.1
    for s in range(2):
        assert np.max(np.abs(out.gyro[:, s, 0] / DEG - expect)) < tol
        jump = np.max(np.abs(np.diff(out.gyro[:, s, 0] / DEG)))
        assert jump < 0.5, f"a step of {jump} deg/s at the switch (the parts differ by {d})"
    # the low bit exactly where the high part contributes
    used = np.abs(truth) > a_lo + 0.2
    inside = np.abs(truth) < a_lo - 0.2
    assert np.all(out.flags[used] & flags.GYRO_LOW_SAT)
    assert not np.any(out.flags[inside])
    assert not np.any(out.flags & (flags.ACC_LOW_SAT | flags.ACC_HIGH_SAT | flags.GYRO_HIGH_SAT))


@pytest.mark.parametrize("sat", [0.95, 0.9])
def test_saturated_low_part_hands_over_to_high_part_and_high_saturation_flags(sat):
    cfg = make_config(lambda d: d.setdefault("fusion", {}).update(saturation=sat))
    n = 4000
    t = np.linspace(0, 1, n)
    gyro = np.zeros((n, 2, 3))
    acc = np.zeros((n, 2, 3))
    gyro[:, 1, 2] = 5000 * np.sin(2 * np.pi * t)      # forearm z past both gyro ranges
    acc[:, 1, 1] = 150 * np.sin(2 * np.pi * t)        # forearm y past both acc ranges
    acc[:, 0, 2] = 1.0                                # upper arm at rest, 1 g
    out = Fusion(cfg).convert(encode(cfg, {"acc_low": acc, "acc_high": acc,
                                           "gyro_low": gyro, "gyro_high": gyro}))
    tg, ta = np.abs(gyro[:, 1, 2]), np.abs(acc[:, 1, 1])
    valid = tg < 4000                                  # the high part tracks up to its range
    err = np.abs(out.gyro[valid, 1, 2] / DEG - gyro[valid, 1, 2])
    assert err.max() <= 0.5 * lsb(cfg, "gyro_high", 1)[2] * 1.001
    valid_a = ta < 120
    assert np.abs(out.acc[valid_a, 1, 1] / G - acc[valid_a, 1, 1]).max() <= 0.5 * lsb(cfg, "acc_high", 1)[1] * 1.001
    f1 = out.flags[:, 1]
    sel = np.abs(tg - 225) > 0.5
    assert np.array_equal(((f1 & flags.GYRO_LOW_SAT) > 0)[sel], (tg > 225)[sel])
    sel = np.abs(tg - sat * 4000) > 1
    assert np.array_equal(((f1 & flags.GYRO_HIGH_SAT) > 0)[sel], (tg >= sat * 4000)[sel])
    sel = np.abs(ta - sat * 120) > 0.05
    assert np.array_equal(((f1 & flags.ACC_HIGH_SAT) > 0)[sel], (ta >= sat * 120)[sel])
    assert not out.flags[:, 0].any()                  # the upper arm is untouched


def test_low_channel_on_an_adc_rail_inside_its_range_uses_the_high_part():
    def narrow(d):                                     # acc_low's rail at -1.5/0.5 = -3 g
        d["sensors"]["upper_arm"]["acc_low"]["v_per_unit"] = 0.5
    cfg = make_config(narrow)
    acc = np.zeros((3, 2, 3))
    acc[:, 0, 0] = [-2.0, -3.2, -4.0]                 # inside 0.75 * 5 g, but past the rail
    out = Fusion(cfg).convert(encode(cfg, {"acc_low": acc, "acc_high": acc}))
    assert np.abs(out.acc[1:, 0, 0] / G - acc[1:, 0, 0]).max() < 0.5 * lsb(cfg, "acc_high")[0] * 1.001
    assert np.array_equal(out.flags[:, 0] & flags.ACC_LOW_SAT, [0, flags.ACC_LOW_SAT, flags.ACC_LOW_SAT])


# --- matching ---------------------------------------------------------------------------

def _matching_rig(kind, axes=3, seed=0):
    """Truth in the low part's axes, high = A @ truth + c + noise; a still, a slow motion
    inside the low range (all axes, or only x), then a fast one far past it."""
    rng = np.random.default_rng(seed)
    r_lo = CFG.sensors["upper_arm"].parts[f"{kind}_low"].range
    r_hi = CFG.sensors["upper_arm"].parts[f"{kind}_high"].range
    n_still, n_slow, n_fast = 1500, 20000, 5000
    t = np.arange(n_slow) / 1000.0
    slow = np.column_stack([np.sin(2 * np.pi * f * t + ph) for f, ph in ((0.7, 0), (1.1, 1), (1.7, 2))])
    slow *= 0.2 * r_lo
    if axes == 1:
        slow[:, 1:] = 0
    tf = np.arange(n_fast) / 1000.0
    fast = np.column_stack([np.sin(2 * np.pi * f * tf + ph) for f, ph in ((1.3, 0), (0.9, 2), (2.1, 4))])
    fast *= 0.5 * r_hi
    rest = np.zeros(3) if kind == "gyro" else np.array([0.0, 0.0, 1.0])
    truth = np.vstack([np.tile(rest, (n_still, 1)), slow + rest, fast])
    A = np.diag([1.01, 0.985, 1.02]) @ rotation([1, 2, 3], 1.5)
    A[0, 1] += 0.004                                   # and a little non-orthogonality
    c = np.array([3.0, -2.0, 1.0]) * (1.0 if kind == "gyro" else 0.02)
    sig_lo, sig_hi = (0.1, 0.5) if kind == "gyro" else (0.002, 0.03)
    low = truth + rng.normal(0, sig_lo, truth.shape)
    high = truth @ A.T + c + rng.normal(0, sig_hi, truth.shape)
    vals = {f"{kind}_low": both(low), f"{kind}_high": both(high)}
    other = "acc" if kind == "gyro" else "gyro"
    if other == "acc":
        vals["acc_low"] = vals["acc_high"] = both(np.tile([0, 0, 1.0], (len(truth), 1)))
    still = np.zeros(len(truth), bool)
    still[:n_still] = True
    return encode(CFG, vals), truth, A, c, still, slice(n_still + n_slow, None), sig_hi / np.sqrt(n_still)


@pytest.mark.parametrize("kind", ["gyro", "acc"])
def test_matching_recovers_a_known_misalignment_and_offset(kind):
    counts, truth, A, c, still, fast, b_sigma = _matching_rig(kind)
    m = matching.fit(CFG, counts, still_mask=still)
    ki = 0 if kind == "acc" else 1
    M_true = np.linalg.inv(A)
    b_true = -M_true @ c * SI[kind]
    q = m.quality["upper_arm"][kind]
    assert q["gain_fitted"] and q["offset_from"] == "still" and q["samples"] > 10000
    assert q["gain_se"] < 1e-3
    r_hi = CFG.sensors["upper_arm"].parts[f"{kind}_high"].range
    for s in range(2):
        assert np.abs(m.M[s, ki] - M_true).max() < 5 * q["gain_se"]
        # the offset, seen at the still operating point, within the noise of the still's mean
        err_b = (m.b[s, ki] - b_true) + (m.M[s, ki] - M_true) @ (A @ truth[0] + c) * SI[kind]
        assert np.abs(err_b).max() < 5 * b_sigma * SI[kind]
    err_id = np.abs(getattr(Fusion(CFG).convert(counts), kind)[fast] / SI[kind] - both(truth[fast]))
    err_m = np.abs(getattr(Fusion(CFG, matching=m).convert(counts), kind)[fast] / SI[kind] - both(truth[fast]))
    # 1.5 deg and 2 % off is ~3 % of a signal at half the range unmatched; matched, noise remains
    assert err_id.max() > 0.015 * r_hi
    assert np.sqrt(np.mean(err_m ** 2)) < 5e-4 * r_hi
    assert err_m.max() < 2e-3 * r_hi


def test_matching_refuses_the_gain_without_excitation_and_still_matches_the_offset():
    counts, truth, A, c, still, fast, b_sigma = _matching_rig("gyro", axes=1)
    m = matching.fit(CFG, counts, still_mask=still)
    q = m.quality["forearm"]["gyro"]
    assert not q["gain_fitted"] and "excitation" in q["reason"]
    assert np.array_equal(m.M[1, 1], np.eye(3))
    assert np.abs(m.b[1, 1] - (-c * DEG)).max() < 0.1 * DEG       # low - high in the still


def test_matching_finds_the_stills_itself():
    counts, truth, A, c, still, fast, b_sigma = _matching_rig("gyro")
    m = matching.fit(CFG, counts)
    q = m.quality["upper_arm"]["gyro"]
    assert 1000 <= q["still_samples"] <= 1600 and q["offset_from"] == "still"
    assert np.abs(m.b[0, 1] + np.linalg.inv(A) @ c * DEG).max() < 5 * b_sigma * DEG


def test_match_false_in_the_config_ignores_the_matching():
    counts, *_ = _matching_rig("gyro")
    m = Matching(b=np.full((2, 2, 3), 1.0))
    cfg = make_config(lambda d: d.setdefault("fusion", {}).update(match=False))
    assert np.array_equal(Fusion(cfg, matching=m).convert(counts).gyro, Fusion(CFG).convert(counts).gyro)


# --- corrections, serialisation ---------------------------------------------------------

def test_corrections_apply_gain_after_bias_per_sensor():
    rng = np.random.default_rng(3)
    gyro = rng.uniform(-200, 200, (300, 2, 3))
    acc = rng.uniform(-3, 3, (300, 2, 3))
    gain = np.tile(np.eye(3), (2, 2, 1, 1))
    gain[1, 1] = rotation([0, 0, 1], 10) * 1.05        # forearm gyro
    gain[0, 0] = rotation([1, 0, 0], -4)               # upper-arm acc onto the gyro's axes
    bias = np.zeros((2, 2, 3))
    bias[1, 1] = [0.01, -0.02, 0.03]
    bias[0, 0] = [0.1, 0.2, -0.3]
    out = Fusion(CFG, corrections=Corrections(gain, bias)).convert(
        encode(CFG, {"acc_low": acc, "acc_high": acc, "gyro_low": gyro, "gyro_high": gyro}))
    want_g = (gyro[:, 1] * DEG - bias[1, 1]) @ gain[1, 1].T
    want_a = (acc[:, 0] * G - bias[0, 0]) @ gain[0, 0].T
    assert np.abs(out.gyro[:, 1] - want_g).max() < 0.6 * lsb(CFG, "gyro_low").max() * DEG * 1.05
    assert np.abs(out.acc[:, 0] - want_a).max() < 0.6 * lsb(CFG, "acc_low").max() * G
    assert np.abs(out.gyro[:, 0] / DEG - gyro[:, 0]).max() <= 0.5 * lsb(CFG, "gyro_low").max() * 1.001


def test_matching_and_corrections_round_trip_through_json():
    counts, *_ = _matching_rig("gyro")
    m = matching.fit(CFG, counts)
    m2 = Matching.from_dict(json.loads(json.dumps(m.to_dict())))
    assert np.array_equal(m.M, m2.M) and np.array_equal(m.b, m2.b) and m2.quality == m.quality
    cor = Corrections(np.random.default_rng(4).normal(size=(2, 2, 3, 3)), np.ones((2, 2, 3)))
    cor2 = Corrections.from_dict(json.loads(json.dumps(cor.to_dict())))
    assert np.array_equal(cor.gain, cor2.gain) and np.array_equal(cor.bias, cor2.bias)
    ident = Matching.from_dict(Matching().to_dict())
    assert np.array_equal(ident.M, np.tile(np.eye(3), (2, 2, 1, 1))) and not ident.b.any()


def test_bad_dicts_name_their_key():
    d = Corrections().to_dict()
    d["forearm"]["gyro_gain"] = [[1, 0], [0, 1]]
    with pytest.raises(DataError, match=r"CAL.json: corrections.forearm.gyro_gain"):
        Corrections.from_dict(d, source="CAL.json")
    d = Matching().to_dict()
    del d["upper_arm"]["acc"]["b"]
    with pytest.raises(DataError, match=r"matching.upper_arm.acc.b: missing"):
        Matching.from_dict(d)


def test_bad_counts_and_fusion_settings_are_clear_errors():
    fu = Fusion(CFG)
    with pytest.raises(DataError, match="channels"):
        fu.convert(np.zeros((4, 20), dtype=np.uint16))
    with pytest.raises(DataError, match="integers"):
        fu.convert(np.zeros((4, 32)))
    with pytest.raises(DataError, match="integers"):
        fu.convert(np.full((4, 32), 70000))
    with pytest.raises(ConfigError, match="fusion.blend"):
        Fusion(make_config(lambda d: d.setdefault("fusion", {}).update(margin=0.3, blend=0.4)))


def test_small_blocks_into_preallocated_arrays_match_truth():
    rng = np.random.default_rng(5)
    gyro = rng.uniform(-3000, 3000, (200, 2, 3))
    counts = encode(CFG, {"gyro_low": gyro, "gyro_high": gyro})
    fu = Fusion(CFG)
    acc_o, gyro_o, fl_o = np.empty((10, 2, 3)), np.empty((10, 2, 3)), np.empty((10, 2), np.uint16)
    whole = fu.convert(counts)
    for i in range(0, 200, 10):
        fu.convert_into(counts[i:i + 10], acc_o, gyro_o, fl_o)
        assert np.array_equal(gyro_o, whole.gyro[i:i + 10]) and np.array_equal(fl_o, whole.flags[i:i + 10])
    tol = 0.5 * lsb(CFG, "gyro_high").max() * 1.001 + 0.5 * lsb(CFG, "gyro_low").max()
    assert np.abs(whole.gyro / DEG - gyro).max() < tol


# --- against the simulator's truth ------------------------------------------------------

@pytest.fixture(scope="module")
def sessions():
    return {}


def session(sessions, scenario, config=None, key=None):
    key = key or scenario
    if key not in sessions:
        s = sim.synthesize(scenario, seed=0, config=config)
        sessions[key] = (s, matching.fit(s.config, s.counts))
    return sessions[key]


def reading(s, part, i):
    """What ``part`` of sensor i reads without noise (its unit, its own axes): bias, drift,
    scale and axes from the simulator's part model applied to the true input."""
    m = s.parts[C.SENSORS[i]][part]
    k = part.split("_")[0]
    x = s.truth[k][:, i] / SI[k]
    return m.bias + m.drift_path + (1 + m.scale) * (x @ m.A.T)


def quantum(s, part):
    v0, v1 = s.config.adc["volts"]
    return (v1 - v0) / ((1 << s.config.adc["bits"]) - 1) / s.config.sensors["upper_arm"].parts[part].v_per_unit


@pytest.mark.parametrize("scenario", ["paper", "fast"])
@pytest.mark.parametrize("kind", ["gyro", "acc"])
def test_sim_fused_is_the_low_part_reading_within_its_noise_before_and_after_matching(sessions, scenario, kind):
    s, m = session(sessions, scenario)
    bit = flags.GYRO_LOW_SAT if kind == "gyro" else flags.ACC_LOW_SAT
    for fu in (Fusion(s.config), Fusion(s.config, matching=m)):
        out = fu.convert(s.counts)
        for i in range(2):
            low = ~(out.flags[:, i] & bit).astype(bool)
            err = getattr(out, kind)[low, i] / SI[kind] - reading(s, f"{kind}_low", i)[low]
            sigma = np.hypot(s.info["parts"][C.SENSORS[i]][f"{kind}_low"]["noise"], quantum(s, f"{kind}_low") / np.sqrt(12))
            rms = np.sqrt(np.mean(err ** 2, axis=0))
            assert np.all(rms < 1.1 * sigma) and np.all(rms > 0.9 * sigma), (i, rms, sigma)
            assert np.abs(err).max() < 6 * sigma.max()


@pytest.mark.parametrize("kind", ["gyro", "acc"])
def test_sim_fast_matching_brings_the_high_parts_onto_the_low_parts(sessions, kind):
    s, m = session(sessions, "fast")
    bit = flags.GYRO_LOW_SAT if kind == "gyro" else flags.ACC_LOW_SAT
    before, after = Fusion(s.config).convert(s.counts), Fusion(s.config, matching=m).convert(s.counts)
    for i, sname in enumerate(C.SENSORS):
        q = m.quality[sname][kind]
        assert q["gain_fitted"] and q["offset_from"] == "still", q
        # M against the true one, low = D_lo A_lo (D_hi A_hi)^-1 (high - bias_hi) + bias_lo
        lo, hi = s.parts[sname][f"{kind}_low"], s.parts[sname][f"{kind}_high"]
        M_true = np.diag(1 + lo.scale) @ lo.A @ np.linalg.inv(np.diag(1 + hi.scale) @ hi.A)
        assert np.abs(m.M[i, QUANTITIES.index(kind)] - M_true).max() < 4 * q["gain_se"]
        used = (after.flags[:, i] & bit).astype(bool)
        assert used.sum() > 100                                   # the high part carries the throws
        want = reading(s, f"{kind}_low", i)[used]
        e_before = getattr(before, kind)[used, i] / SI[kind] - want
        e_after = getattr(after, kind)[used, i] / SI[kind] - want
        rms_b, rms_a = np.sqrt(np.mean(e_before ** 2)), np.sqrt(np.mean(e_after ** 2))
        # after: the high part's noise, and the gain's fit error on the signal there
        sig_hi = s.info["parts"][sname][f"{kind}_high"]["noise"][0]
        x = np.sqrt(np.mean(np.sum(want ** 2, axis=1)))
        bound = 1.5 * sig_hi + 3 * q["gain_se"] * x
        assert rms_a < bound, (sname, rms_a, bound)
        assert rms_a < rms_b / 2.5, (sname, rms_b, rms_a)
        # and the same against the truth: what is left is the low part's modelled error
        # (bias, drift, scale error, and axes off by their angle, on the largest axis) + noise
        truth = s.truth[kind][used, i] / SI[kind]
        lp = s.info["parts"][sname][f"{kind}_low"]
        model = (np.abs(lp["bias"]) + np.abs(s.parts[sname][f"{kind}_low"].drift_path).max(axis=0)
                 + (np.abs(lp["scale"]) + 2 * np.radians(np.max(lp["misalignment_deg"])))
                 * 1.05 * np.abs(truth).max(axis=1, keepdims=True))
        assert np.all(np.abs(getattr(after, kind)[used, i] / SI[kind] - truth) < model + 5 * sig_hi)


def test_sim_flags_where_the_truth_leaves_the_low_and_high_ranges(sessions):
    def narrow(d):                                   # high parts that the fast throws saturate
        for sname in C.SENSORS:
            d["sensors"][sname]["gyro_high"]["range"] = 1200.0
            d["sensors"][sname]["acc_high"]["range"] = 40.0
    s, m = session(sessions, "fast", config=make_config(narrow), key="fast-narrow")
    out = Fusion(s.config, matching=m).convert(s.counts)
    fu = Fusion(s.config)
    for kind, b_lo, b_hi in (("gyro", flags.GYRO_LOW_SAT, flags.GYRO_HIGH_SAT), ("acc", flags.ACC_LOW_SAT, flags.ACC_HIGH_SAT)):
        for i, sname in enumerate(C.SENSORS):
            fl = out.flags[:, i]
            r_lo = s.config.sensors[sname].parts[f"{kind}_low"].range
            r_hi = s.config.sensors[sname].parts[f"{kind}_high"].range
            sig_lo = s.info["parts"][sname][f"{kind}_low"]["noise"][0]
            lo = np.abs(reading(s, f"{kind}_low", i)).max(axis=1)
            hi = np.abs(reading(s, f"{kind}_high", i)).max(axis=1)
            past = lo > r_lo
            assert past.sum() > 50
            assert np.all(fl[past] & b_lo)
            assert np.all(fl[np.abs(s.truth[kind][:, i] / SI[kind]).max(axis=1) > 1.05 * r_lo] & b_lo)
            assert not np.any(fl[lo < fu.lo_frac * r_lo - 5 * sig_lo] & b_lo)
            sat = hi > r_hi
            clear = hi < fu.sat_frac * r_hi * 0.97
            if kind == "gyro" or i == 1:
                assert sat.sum() > 10, (kind, sname)
            assert np.all(fl[sat] & b_hi)
            assert not np.any(fl[clear] & b_hi)


@settings(max_examples=15, deadline=None)
@given(margin=st.floats(0.5, 1.0), blend=st.floats(0.02, 0.45), d=st.floats(-30.0, 30.0))
def test_blend_is_continuous_for_any_margin_and_band(margin, blend, d):
    if blend >= margin - 0.01:
        blend = margin / 2
    cfg = make_config(lambda c: c.setdefault("fusion", {}).update(margin=margin, blend=blend))
    truth = np.linspace(0, 1.2 * 300, 36001)          # 0.01 deg/s per sample
    lo, hi = np.zeros((len(truth), 3)), np.zeros((len(truth), 3))
    lo[:, 1], hi[:, 1] = truth, truth + d
    out = Fusion(cfg).convert(encode(cfg, {"gyro_low": both(lo), "gyro_high": both(hi)}))
    y = out.gyro[:, 0, 1] / DEG
    # per step: a count of each part, and the weight's step (the low part's count over the band)
    # times the parts' difference d
    q_lo, q_hi = lsb(cfg, "gyro_low")[1], lsb(cfg, "gyro_high")[1]
    bound = q_lo + q_hi + 0.01 + abs(d) * (q_lo + 0.01) / (blend * 300)
    assert np.max(np.abs(np.diff(y))) < 1.05 * bound
    assert abs(y[0] - truth[0]) < 0.2 and abs(y[-1] - truth[-1] - d) < 0.2
