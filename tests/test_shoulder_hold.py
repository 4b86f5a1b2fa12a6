"""The shoulder held where it stays put, and the high-range parts' drift tracked: against the
synthetic rig's truth (its shoulder still through the shoulder rotation and the elbow
flexions, lunging in the throws; its parts' offsets drifting on across the repeats)."""

from __future__ import annotations

import numpy as np
import pytest

from armcapd import flags, offline, pose
from armcapd.daemon.build import make_fusion
from armcapd.drivers.base import Block
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.pipeline import Pipeline
from armcapd.sim import synthesize
from armcapd.sim.session import played_again


class _Dump:
    """What offline.process reads of a dump, straight from a synthetic session."""

    def __init__(self, s):
        self.counts, self.t, self.seq = s.counts, s.t, np.arange(len(s.t))


def true_cal(s):
    truth = s.info["calibration"]
    return Calibration.from_dict({**{k: np.asarray(truth[k]).tolist()
                                     for k in ("E12", "e1", "e2", "L1", "L2")},
                                  "matching": truth["matching"],
                                  "corrections": truth["corrections"]}, "the rig's truth")


@pytest.fixture(scope="module")
def paper():
    return synthesize("paper", 0)


def shoulder_moved(s, a, b):
    """How far (m) the true shoulder strays over [a, b] s."""
    i, j = np.searchsorted(s.t, [a, b])
    sh = s.truth["shoulder"][i:j]
    return np.linalg.norm(sh - sh[0], axis=1).max()


def test_process_holds_the_shoulder_where_it_stays_put(paper):
    """Each motion is held exactly where the truth's shoulder stays within 1 mm (the rotation,
    the flexions) and integrated where it lunges (the throws); a held motion's positions are
    the truth's within 5 mm."""
    s = paper
    res = offline.process(_Dump(s), s.config, true_cal(s))
    stretches = res.info["stretches"]
    assert len(stretches) == 2 + len(s.info["windows"]["throws"])
    rows = res.rows
    ref = s.truth["sensor1"]
    held = 0
    for st in stretches:
        moved = shoulder_moved(s, st["start_s"], st["stop_s"])
        assert st["shoulder_held"] == (moved < 1e-3), (st, moved)
        if st["shoulder_held"]:
            held += 1
            i, j = np.searchsorted(s.t, [st["start_s"], st["stop_s"]])
            e = (rows[i:j, pose.SENSOR1] - rows[i, pose.SENSOR1]) - (ref[i:j] - ref[i])
            assert np.linalg.norm(e, axis=1).max() < 0.005
    assert held == 2


def test_the_live_position_holds_the_shoulder_through_the_rotation(paper):
    """Causally (the live estimator, no look-ahead): through the 10 s shoulder rotation the
    upper-arm sensor stays within 1 cm of the truth (integrated, it drifted 0.5 m), and the
    throws are integrated (their lunge is in the positions)."""
    s = paper
    cal = true_cal(s)
    pipe = Pipeline(make_fusion(s.config, cal), Estimator(s.config, cal))
    rows = pipe.estimate(Block(0, 0, s.counts, t=s.t)).rows
    a, b = s.info["windows"]["locked_elbow"]
    i, j = np.searchsorted(s.t, [a - 1.0, b + 1.0])
    assert ((rows[i:j, pose.FLAGS].astype(int) & flags.NO_TARE) == 0).all()
    e = (rows[i:j, pose.SENSOR1] - rows[i, pose.SENSOR1]) - (s.truth["sensor1"][i:j] - s.truth["sensor1"][i])
    assert np.linalg.norm(e, axis=1).max() < 0.01
    a, b = s.info["windows"]["throws"][0]
    i, j = np.searchsorted(s.t, [a, b])
    lunge = s.truth["shoulder"][i:j] - s.truth["shoulder"][i]
    live = rows[i:j, pose.SHOULDER] - rows[i, pose.SHOULDER]
    k = np.argmax(np.linalg.norm(lunge, axis=1))
    assert np.linalg.norm(lunge[k]) > 0.1
    assert np.linalg.norm(live[k] - lunge[k]) < 0.3 * np.linalg.norm(lunge[k])


def test_high_range_drift_is_tracked(paper):
    """Three repeats on (the parts' offsets walked on for 2 min), the fused rates where the
    high-range gyroscopes contribute are nearer the truth tracked than with the matching as
    calibrated: their mean error (the offset; the noise averages out) at most a third."""
    s = paper
    it = played_again(s)
    for _ in range(2):
        next(it)
    counts = next(it)
    cal = true_cal(s)
    fusion = make_fusion(s.config, cal)
    tracked = fusion.step(counts)
    fixed = make_fusion(s.config, cal).convert(counts)
    truth = s.truth["gyro"]
    for sensor in (0, 1):
        high = (fixed.flags[:, sensor] & flags.GYRO_LOW_SAT) != 0
        assert high.sum() > 500
        off = lambda f: np.linalg.norm(np.mean(f.gyro[high, sensor] - truth[high, sensor], axis=0))
        assert off(tracked) <= off(fixed) / 3, (sensor, off(tracked), off(fixed))
