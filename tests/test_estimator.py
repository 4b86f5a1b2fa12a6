"""The Estimator (the object around the kernel) and the Calibration container: against the
simulator's ground truth, the control calls (tare, reset, reconnect, calibration), input checks,
CAL.json reading and writing."""

import copy
import json

import numpy as np
import pytest

from armcapd import config as C
from armcapd import flags
from armcapd import pose
from armcapd.errors import ArmcapError
from armcapd.estimate import kernels
from armcapd.estimate.calibration import Calibration, CalFileError, load
from armcapd.estimate.estimator import Estimator, EstimatorInputError
from armcapd.fusion import Corrections

import analytic_arm as A


def angle_deg(a, b):
    return A.angle_deg(a, b)


def session_calibration(s):
    c = s.info["calibration"]
    return Calibration(c["E12"], c["e1"], c["e2"], c["L1"], c["L2"])


def feed(est, t, gyro, acc, pflags=None, dseq=None, blocks=None):
    n = len(t)
    dseq = np.ones(n, np.int64) if dseq is None else dseq
    pflags = np.zeros((n, 2), np.uint16) if pflags is None else pflags
    edges = [0, n] if blocks is None else blocks
    return np.concatenate([est.update(t[a:b], dseq[a:b], gyro[a:b], acc[a:b], pflags[a:b])
                           for a, b in zip(edges[:-1], edges[1:])])


@pytest.fixture(scope="module")
def paper():
    from armcapd.sim import synthesize
    return synthesize("paper", 0)


def strapdown(config):
    """A copy of ``config`` with ``[estimator] attitude = "strapdown"``."""
    cfg = copy.deepcopy(config)
    cfg.raw["estimator"] = {**cfg.section("estimator"), "attitude": "strapdown"}
    return cfg


@pytest.mark.parametrize("scenario", ["paper", "fast"])
def test_truth_rates_and_forces_reproduce_the_truth(scenario, paper):
    """Fed the simulator's exact rates and specific forces, with its true calibration, in
    random blocks, ``attitude = "strapdown"`` and the shoulder hold off (the integration alone;
    the aided tilt filter leaks the body's acceleration by design, the hold a shoulder's first
    motion until it shows): orientation, elbow angle and positions follow the truth."""
    from armcapd.sim import synthesize
    s = paper if scenario == "paper" else synthesize(scenario, 0)
    tr = s.truth
    est = Estimator(strapdown(s.config), session_calibration(s))
    est.params[kernels.P_SHACC] = 0.0
    rng = np.random.default_rng(0)
    n = len(s.t)
    cuts = np.unique(np.concatenate([[0, n], rng.integers(0, n, 300)]))
    rows = feed(est, s.t, tr["gyro"], tr["acc"], blocks=list(cuts))
    ok = ~np.isnan(rows[:, pose.ELBOW])
    k0 = np.argmax(ok)
    assert ok[k0:].all() and s.t[k0] < 1.0
    summ = est.summary()
    assert summ["tare"] == "tared" and summ["tares"] == 1 and not summ["heading_fallback"]
    assert summ["samples"] == n and summ["retares"] >= 4
    e1 = angle_deg(rows[ok][:, pose.E1].reshape(-1, 3, 3), tr["E1"][ok]).max()
    e2 = angle_deg(rows[ok][:, pose.E2].reshape(-1, 3, 3), tr["E2"][ok]).max()
    el = np.abs(rows[ok, pose.ELBOW] - tr["elbow_deg"][ok]).max()
    pos = {k: np.abs(rows[ok][:, sl] - tr[k][ok]).max()
           for k, sl in (("sensor1", pose.SENSOR1), ("shoulder", pose.SHOULDER),
                         ("elbow", pose.ELBOW_POS), ("wrist", pose.WRIST))}
    print(f"{scenario}: max E1 {e1:.2e} deg, E2 {e2:.2e} deg, elbow {el:.2e} deg, positions "
          + ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in pos.items()))
    assert e1 < 1e-3 and e2 < 1e-3 and el < 1e-3
    assert np.abs(rows[ok][:, pose.UPPER] - tr["upper"][ok]).max() < 1e-5
    assert np.abs(rows[ok][:, pose.FORE] - tr["fore"][ok]).max() < 1e-5
    assert max(pos.values()) < 0.01


def test_tare_request_reset_position_and_reconnect(paper):
    """The control calls on the strapdown attitude (the frames compared exactly across tares)."""
    s = paper
    tr = s.truth
    est = Estimator(strapdown(s.config), session_calibration(s))
    assert est.summary()["tare"] == "none"
    i_tare = int(0.3 * s.rate_hz)
    a = feed(est, s.t[:i_tare], tr["gyro"][:i_tare], tr["acc"][:i_tare])
    assert est.summary()["tare"] == "in_tare"
    assert (a[:, pose.FLAGS].astype(int) & (flags.NO_TARE | flags.IN_TARE)).all()
    assert np.isnan(a[:, pose.ELBOW]).all()
    # through the locked-elbow rotation to the still after it
    w = s.info["windows"]
    i1 = int((w["locked_elbow"][1] + 0.5) * s.rate_hz)
    b = feed(est, s.t[i_tare:i1], tr["gyro"][i_tare:i1], tr["acc"][i_tare:i1])
    assert est.summary()["tare"] == "tared"
    # reset: the origin moves to the current sensor position
    est.reset_position()
    i2 = i1 + 200
    c = feed(est, s.t[i1:i2], tr["gyro"][i1:i2], tr["acc"][i1:i2])
    assert np.abs(c[:, pose.SENSOR1]).max() < 1e-9
    assert np.abs(b[-1, pose.SENSOR1]).max() > 0.001 or np.abs(tr["sensor1"][i1]).max() < 0.001
    # a tare on request: nan until a new one is done, then the same frames as the truth
    est.request_tare()
    assert est.summary()["tare"] == "none"
    i3 = i2 + 600
    d = feed(est, s.t[i2:i3], tr["gyro"][i2:i3], tr["acc"][i2:i3])
    fd = d[:, pose.FLAGS].astype(int)
    assert (fd[:400] & flags.IN_TARE).all() and np.isnan(d[:400, pose.ELBOW]).all()
    assert est.summary()["tares"] == 2 and est.summary()["tare"] == "tared"
    assert np.isfinite(d[-1, :pose.FLAGS]).all()
    assert np.abs(d[-1, pose.SENSOR1]).max() < 1e-9
    # the still is the same physical pose: the frames agree with the first tare's
    assert angle_deg(d[-1, pose.E1].reshape(3, 3), c[-1, pose.E1].reshape(3, 3)) < 1e-4
    # reconnect: RECONNECTED and NO_TARE until a new tare is done
    est.notify_reconnect()
    i4 = int(w["stills"][2][1] * s.rate_hz)     # the end of the still after the flexion
    e = feed(est, s.t[i3:i4], tr["gyro"][i3:i4], tr["acc"][i3:i4])
    fe = e[:, pose.FLAGS].astype(int)
    done = np.flatnonzero(~np.isnan(e[:, pose.ELBOW]))
    # the arm is still at the reconnect: the new tare takes that still, tare_s from the reconnect
    assert done[0] == round(s.config.section("still")["tare_s"] * s.rate_hz) - 1
    assert (fe[:done[0]] & flags.RECONNECTED).all() and (fe[:99] & flags.NO_TARE).all()
    assert not (fe[done[0]:] & flags.RECONNECTED).any()
    assert est.summary()["tares"] == 3


def test_load_calibration_needs_a_new_tare_and_uses_the_new_axes(paper):
    s = paper
    tr = s.truth
    cal = session_calibration(s)
    flipped = Calibration(cal.E12, -cal.e1, -cal.e2, cal.L1, cal.L2)
    est = Estimator(s.config, flipped)
    m = int(1.0 * s.rate_hz)
    r1 = feed(est, s.t[:m], tr["gyro"][:m], tr["acc"][:m])
    # the flipped axis turns the world by 180 deg about z
    assert angle_deg(r1[-1, pose.E1].reshape(3, 3), tr["E1"][m - 1]) == pytest.approx(180, abs=1e-3)
    est.load_calibration(cal)
    assert est.calibration is cal and est.summary()["tare"] == "none"
    r2 = feed(est, s.t[m:2 * m], tr["gyro"][m:2 * m], tr["acc"][m:2 * m])
    assert np.isnan(r2[0, pose.ELBOW])
    assert angle_deg(r2[-1, pose.E1].reshape(3, 3), tr["E1"][2 * m - 1]) < 1e-4


def test_bad_input_is_refused_with_a_clear_error(paper):
    est = Estimator(paper.config, session_calibration(paper))
    t = np.arange(5) / 1000.0
    g = np.zeros((5, 2, 3))
    ones = np.ones(5, np.int64)
    pf = np.zeros((5, 2), np.uint16)
    with pytest.raises(EstimatorInputError, match=r"gyro has shape \(5, 3\)"):
        est.update(t, ones, np.zeros((5, 3)), g, pf)
    with pytest.raises(EstimatorInputError, match="dseq must be >= 1"):
        est.update(t, np.zeros(5, np.int64), g, g, pf)
    with pytest.raises(EstimatorInputError, match="part_flags"):
        est.update(t, ones, g, g, np.zeros((4, 2)))
    assert issubclass(EstimatorInputError, ArmcapError)
    assert est.update(t[:0], ones[:0], g[:0], g[:0], pf[:0]).shape == (0, pose.WIDTH)


def test_still_config_is_honoured(paper):
    """[still] retare = false: no re-tare in the whole session; the flags otherwise agree."""
    raw = json.loads(json.dumps(paper.config.raw))
    raw["still"]["retare"] = False
    off = Estimator(C.from_dict(raw), session_calibration(paper))
    on = Estimator(paper.config, session_calibration(paper))
    tr = paper.truth
    a = feed(on, paper.t, tr["gyro"], tr["acc"])
    b = feed(off, paper.t, tr["gyro"], tr["acc"])
    fa, fb = a[:, pose.FLAGS].astype(int), b[:, pose.FLAGS].astype(int)
    assert (fa & flags.RETARE).sum() >= 4 and not (fb & flags.RETARE).any()
    assert off.summary()["retares"] == 0
    # one re-tare in each still of the protocol after the first, 1 s after the arm came to rest
    # (a little before the phase's nominal start, as the motion fades out)
    starts = [a for a, _ in paper.info["windows"]["stills"][1:]]
    times = paper.t[np.flatnonzero(fa & flags.RETARE)]
    assert len(times) == len(starts)
    for tk, t0 in zip(times, starts):
        assert 0.6 < tk - t0 <= 1.0


# --- CAL.json --------------------------------------------------------------------------------

def test_calibration_round_trip(tmp_path, paper):
    cal = session_calibration(paper)
    cal.quality = {"E12_residual_deg": 0.1}
    cal.corrections = Corrections().to_dict()     # as calibrate writes them (identity tables)
    p = tmp_path / "CAL.json"
    cal.save(p)
    data = json.loads(p.read_text())
    assert list(data)[:6] == ["E12", "e1", "e2", "L1", "L2", "quality"]
    assert isinstance(data["E12"][0], list) and len(data["E12"]) == 3
    back = load(p)
    np.testing.assert_allclose(back.E12, cal.E12, atol=1e-15)
    for k in ("e1", "e2", "L1", "L2"):
        np.testing.assert_allclose(getattr(back, k), getattr(cal, k), atol=1e-15)
    assert back.quality == cal.quality and back.corrections == cal.corrections
    assert back.matching is None


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("e2"), "missing key(s) e2"),
    (lambda d: d.update(L1=[1.0, 1.0, 0.0]), "L1: expected a unit vector"),
    (lambda d: d.update(e1=[1.0, 0.0]), "e1: expected 3 numbers"),
    (lambda d: d.update(E12=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "E12: not a rotation"),
    (lambda d: d.update(E12=[[1, 0, 0], [0, 1, 0]]), "E12: expected 3 rows"),
    (lambda d: d.update(E12=[[1, 0, 0], [0, 1, "x"], [0, 0, 1]]), "E12[1]: expected 3 numbers"),
    (lambda d: d.update(quality=[1]), "quality: expected an object"),
])
def test_calibration_errors_name_the_file_and_the_key(tmp_path, edit, message):
    d = {"E12": np.eye(3).tolist(), "e1": [0, -1, 0], "e2": [0, -1, 0], "L1": [0, 0, -1],
         "L2": [0, 0, -1], "quality": {}}
    edit(d)
    p = tmp_path / "CAL.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalFileError) as e:
        Calibration.load(p)
    assert str(p) in str(e.value) and message in str(e.value), str(e.value)


def test_calibration_file_errors(tmp_path):
    with pytest.raises(CalFileError, match="cannot read"):
        load(tmp_path / "nope.json")
    p = tmp_path / "CAL.json"
    p.write_text("{ not json")
    with pytest.raises(CalFileError, match=r"CAL.json: not valid JSON: line 1"):
        load(p)
    p.write_text("[1, 2]")
    with pytest.raises(CalFileError, match="top level"):
        load(p)
    assert issubclass(CalFileError, ArmcapError)


def test_heading_fallback_is_reported_and_warned(caplog):
    """The elbow axis vertical at the tare (arm held out horizontally): summary and a warning."""
    rng = np.random.default_rng(12)
    axis = A.rot([1, 0, 0], np.radians(4)) @ np.array([0.0, 1, 0])
    arm = A.Arm(lambda t: (np.tile([np.pi / 2, 0, 0], (len(t), 1)), np.zeros((len(t), 3))),
                A.still_elbow, A.random_rotation(rng), A.random_rotation(rng), axis)
    cal = Calibration(arm.M1.T @ arm.M2, arm.e1, arm.e2, arm.L1, arm.L2)
    est = Estimator(C.load_default(), cal)
    t = np.arange(800) / 1000.0
    with caplog.at_level("WARNING", logger="armcapd.estimate"):
        rows = feed(est, t, *arm.signals(t))
    assert est.summary()["heading_fallback"] and est.summary()["tare"] == "tared"
    assert (rows[-1, pose.FLAGS].astype(int) & flags.HEADING_FALLBACK)
    assert any("within 10 deg of vertical" in r.getMessage() for r in caplog.records)
