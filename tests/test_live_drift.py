"""What the positions drift by between corrections, against the synthetic rig's truth: the live
velocity held in a still once it has lasted MIN_STILL_S whatever the velocity is, the
accelerometer bias a corrected motion found taken out of the live position's next motion, and
that bias carried from each motion's correction to the next one's (``process``)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from armcapd import config, flags, offline, pose
from armcapd.estimate import kernels, motions
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.sim import synthesize
from armcapd.sim.session import played_again
from armcapd.units import G

from test_motion import continued_truth


@pytest.fixture(scope="module")
def paper():
    return synthesize("paper", 0)


def geometry(s):
    """The rig's true arm (no fusion tables: the tests feed SI inputs)."""
    truth = s.info["calibration"]
    return Calibration.from_dict({k: np.asarray(truth[k]).tolist()
                                  for k in ("E12", "e1", "e2", "L1", "L2")}, "the rig's truth")


def feed(est, s, acc, i0, i1):
    n = i1 - i0
    return est.update(s.t[i0:i1], np.ones(n, np.int64), s.truth["gyro"][i0:i1], acc[i0:i1],
                      np.zeros((n, 2), np.uint16))


def test_a_still_holds_the_velocity_once_it_lasted_min_still_s(paper):
    """A throw's live velocity off by more than V_ZUPT when its still begins (an accelerometer
    bias of 50 mg through the throw): the live position stops once the still has lasted
    MIN_STILL_S (it used to go on drifting until the re-tare, n_min = 1 s)."""
    s = paper
    acc = s.truth["acc"].copy()
    a, b = np.searchsorted(s.t, s.info["windows"]["throws"][0])
    acc[a:b, 0] += [0.5, 0.0, 0.0]
    est = Estimator(config.load_default(), geometry(s))
    stop = np.searchsorted(s.t, s.info["windows"]["stills"][3][0] + 1.5)
    rows = feed(est, s, acc, 0, stop)
    fl = rows[:, pose.FLAGS].astype(np.int64)
    still = np.flatnonzero((fl[b:] & flags.STILL) != 0) + b
    nwin = int(round(config.load_default().section("still")["window_s"] * s.rate_hz))
    first = still[0] - (nwin - 1)                  # a still begins a window before it is seen
    p = rows[:, pose.SENSOR1]
    k = first + 2 * nwin                           # where a slow still's velocity is held
    v0 = np.linalg.norm(p[k + 10] - p[k]) / (s.t[k + 10] - s.t[k])
    assert v0 > 1.5 * kernels.V_ZUPT, v0          # too fast for that: the old rule went on
    held = first + int(round((motions.MIN_STILL_S + 0.02) * s.rate_hz))
    late = first + int(round(0.95 * s.rate_hz))
    assert np.linalg.norm(p[late] - p[held]) < 1e-6
    assert np.linalg.norm(p[held] - p[first]) > 0.02   # it moved before: the hold is what stopped it


def test_the_bias_a_correction_found_is_taken_out_of_the_next_motion(paper):
    """True inputs but for a 5.5 mg bias on the upper-arm accelerometer: the re-tare's tilt
    takes it in, and through the next throw the live position drifts (~9 cm); given the bias
    (what set_motion_end gets from a corrected motion) in the still before, a fraction of that
    is left."""
    s = paper
    bias = np.array([0.04, -0.03, 0.02])        # m/s^2, sensor 1's frame
    acc = s.truth["acc"].copy()
    acc[:, 0] += bias
    cfg, cal = config.load_default(), geometry(s)
    still, throw = s.info["windows"]["stills"][2], s.info["windows"]["throws"][0]
    i_set = np.searchsorted(s.t, still[0] + 1.5)    # after the still's re-tare
    i_end = np.searchsorted(s.t, throw[1] + 0.2)    # the throw over, its still not yet held
    truth = s.truth["sensor1"][i_set:i_end]
    drift = {}
    for name, given in (("unknown", None), ("given", bias)):
        est = Estimator(cfg, cal)
        feed(est, s, acc, 0, i_set)
        if given is not None:
            st = est.state
            kernels.set_motion_end(st, st[kernels.S_POS:kernels.S_POS + 3].copy(), np.zeros(3),
                                   True, given)
        p = feed(est, s, acc, i_set, i_end)[:, pose.SENSOR1]
        drift[name] = np.linalg.norm((p[-1] - p[0]) - (truth[-1] - truth[0]))
    assert drift["unknown"] > 0.05, drift                  # the bias matters here
    assert drift["given"] < 0.3 * drift["unknown"], drift


def test_process_carries_the_accelerometer_bias_from_motion_to_motion(paper, monkeypatch):
    """Two sessions of the rig (the second played again by the same parts) whose calibration
    missed 3 mg of the upper-arm accelerometer's bias: each motion's correction starts from
    the bias the one before found, so the positions stay nearer the truth than when every
    motion's error model starts from zero (measured 0.050 m against 0.084 m)."""
    s = paper
    counts = np.concatenate([s.counts, next(played_again(s))])
    n = len(counts)

    class Dump:
        seq, t = np.arange(n), np.arange(n) / s.rate_hz

    Dump.counts = counts
    truth = s.info["calibration"]
    corrections = copy.deepcopy(truth["corrections"])
    up = corrections["upper_arm"]
    up["acc_bias"] = (np.asarray(up["acc_bias"]) + np.array([2.0, -2.0, 1.0]) * 1e-3 * G).tolist()
    cal = Calibration.from_dict({**{k: np.asarray(truth[k]).tolist()
                                    for k in ("E12", "e1", "e2", "L1", "L2")},
                                 "matching": truth["matching"], "corrections": corrections},
                                "the rig's truth, its accelerometer bias off")
    ref = continued_truth(s, Dump.seq)

    def worst():
        rows = offline.process(Dump, config.load_default(), cal).rows
        fl = rows[:, pose.FLAGS].astype(np.int64)
        ok = (fl & (flags.NO_TARE | flags.IN_TARE)) == 0
        return np.linalg.norm(rows[ok][:, pose.SENSOR1] - ref[ok], axis=1).max()

    carried = worst()
    monkeypatch.setattr(motions, "CARRIED_MASK", np.zeros_like(motions.CARRIED_MASK))
    afresh = worst()
    assert carried <= 0.065, carried
    assert carried < 0.8 * afresh, (carried, afresh)
