"""Through a clip (armcapd.reconstruct) against the simulator's truth: the pitch scenario's
throws twist the upper arm past the high-range gyroscopes' rails (~5000 deg/s) on both sensors.

The calibration comes from the session cut before its first throw (what calibration learns
from clipped samples is another item's), so what is measured here is the reconstruction."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from armcapd import config as _config
from armcapd import flags
from armcapd import reconstruct
from armcapd.daemon import make_fusion
from armcapd.drivers.base import Block, Clock
from armcapd import offline
from armcapd.estimate import fit
from armcapd import pose
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.pipeline import Pipeline
from armcapd.sim import synthesize

DEG = np.pi / 180.0


@pytest.fixture(scope="module")
def pitch():
    s = synthesize("pitch", seed=0)
    first = s.info["windows"]["throws"][0][0]
    r = fit.calibrate(s.config, s.counts[:int((first - 0.5) * s.rate_hz)])
    cal = Calibration(r.E12, r.e1, r.e2, r.L1, r.L2, r.quality, r.matching.to_dict(),
                      r.corrections.to_dict())
    return s, cal


def _off(cfg):
    raw = copy.deepcopy(cfg.raw)
    raw.setdefault("fusion", {})["reconstruct"] = False
    return _config.from_dict(raw, cfg.path)


def _runs(mask):
    idx = np.flatnonzero(mask)
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []


def _rotation(gyro, dt):
    """The body rotation (3x3) integrating rates gyro (n, 3) rad/s in the body frame."""
    R = np.eye(3)
    for w in gyro:
        v = w * dt
        th = np.linalg.norm(v)
        K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        if th > 0:
            R = R @ (np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K)
    return R


def _angle(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1.0, 1.0))))


def test_the_rotation_through_each_clip_is_the_truths(pitch):
    """Per clip and sensor, the rotation integrated from the rates from before the clip to its
    catch-up sample is within 1 deg of the truth's, where the clipped rates' is more than 5 deg
    off; every other sample is fusion's, unchanged (the same stream fused without the
    reconstruction)."""
    s, cal = pitch
    held = make_fusion(_off(s.config), cal).step(s.counts)
    got = make_fusion(s.config, cal).step(s.counts)
    true = s.truth["gyro"]
    dt = 1.0 / s.rate_hz
    runs = 0
    for i in range(2):
        for r in _runs(held.flags[:, i] & flags.GYRO_HIGH_SAT):
            span = slice(r[0] - 5, r[-1] + reconstruct.POST + 1)
            Rt = _rotation(true[span, i], dt)
            short = _angle(_rotation(held.gyro[span, i], dt), Rt)
            err = _angle(_rotation(got.gyro[span, i], dt), Rt)
            assert short > 5.0 and err < 1.0, (i, r[0], err, short)
            runs += 1
    assert runs == 6                                   # three throws, both sensors
    same = ((got.flags & flags.RECONSTRUCTED) == 0).all(axis=1)
    np.testing.assert_array_equal(got.gyro[same], held.gyro[same])
    np.testing.assert_array_equal(got.acc, held.acc)   # no accelerometer clipped here


def test_the_flag_is_on_exactly_the_clipped_samples_and_each_catch_up(pitch):
    """RECONSTRUCTED on every sample whose gyroscope fusion flagged saturated and on the
    sample POST after each clip (its catch-up), nowhere else; HIGH_SAT cleared there; with
    ``[fusion] reconstruct = false`` fusion's flags are left as they were."""
    s, cal = pitch
    held = make_fusion(s.config, cal).convert(s.counts)
    got = make_fusion(s.config, cal).step(s.counts)
    for i in range(2):
        sat = (held.flags[:, i] & flags.GYRO_HIGH_SAT) != 0
        expect = sat.copy()
        for r in _runs(sat):
            expect[r[-1] + reconstruct.POST] = True
        np.testing.assert_array_equal((got.flags[:, i] & flags.RECONSTRUCTED) != 0, expect)
        assert not (got.flags[:, i] & flags.SATURATION_INVALID).any()
        assert sat.sum() > 40
    off = make_fusion(_off(s.config), cal).step(s.counts)
    np.testing.assert_array_equal(off.flags, held.flags)
    low = (held.flags & flags.GYRO_LOW_SAT) == 0   # the high parts' tracked drift moves the rest
    np.testing.assert_array_equal(off.gyro[low], held.gyro[low])


def _yaw_rms(est, ref, other_est, other_ref):
    """RMS angle (deg) of est onto ref after the rotation about z best aligning both pairs."""
    e, r = np.vstack([est, other_est]), np.vstack([ref, other_ref])
    yaw = np.arctan2(np.sum(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0]),
                     np.sum(e[:, 0] * r[:, 0] + e[:, 1] * r[:, 1]))
    c, sn = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    a = est @ Rz.T
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, ref), axis=1), np.sum(a * ref, axis=1)))
    return float(np.sqrt(np.mean(ang ** 2)))


def test_the_pose_through_the_clip(pitch, tmp_path):
    """``process`` over each throw's trial: with the reconstruction elbow <= 1 deg RMS and both
    segments <= 1.5 deg RMS against the truth, no row INVALID; without it the segments are
    more than 3 deg off."""
    from armcapd import dumps
    from armcapd.sim.session import write_session

    s, cal = pitch
    paths = write_session(s, tmp_path / "pitch")
    dump = dumps.read(paths["dump"], config=s.config)
    w = s.info["windows"]
    for a, b in w["throws"]:
        start = max(x for x, y in w["stills"] if y <= a + 1e-9)
        end = min(y for x, y in w["stills"] if x >= b - 1e-9)
        for cfg, good in ((s.config, True), (_off(s.config), False)):
            rows = offline.process(dump, cfg, cal, start, end).rows
            ok = np.isfinite(rows[:, pose.ELBOW])
            idx = np.round(rows[ok, pose.T] * s.rate_hz).astype(int)
            up = _yaw_rms(rows[ok][:, pose.UPPER], s.truth["upper"][idx], rows[ok][:, pose.FORE],
                          s.truth["fore"][idx])
            fo = _yaw_rms(rows[ok][:, pose.FORE], s.truth["fore"][idx], rows[ok][:, pose.UPPER],
                          s.truth["upper"][idx])
            elbow = float(np.sqrt(np.mean((rows[ok, pose.ELBOW] - s.truth["elbow_deg"][idx]) ** 2)))
            if good:
                assert elbow <= 1.0 and up <= 1.5 and fo <= 1.5, (a, elbow, up, fo)
                assert not (rows[:, pose.FLAGS].astype(np.int64) & flags.INVALID).any()
                assert (rows[:, pose.FLAGS].astype(np.int64) & flags.RECONSTRUCTED).any()
            else:
                assert up > 3.0 and fo > 3.0, (a, up, fo)


def test_live_and_offline_give_the_same_poses_through_the_clips(pitch):
    """Over a throw, Pipeline.step (the daemon's compiled step, blocks of 1..9 samples) and
    Pipeline.estimate (``process``'s checked step, in other blocks) give the same rows, and the
    fusion stage in blocks gives what it gives in one piece."""
    s, cal = pitch
    cfg = s.config
    a, b = s.info["windows"]["throws"][1]
    i0, i1 = int((a - 2.0) * s.rate_hz), int((b + 1.0) * s.rate_hz)
    counts = np.ascontiguousarray(s.counts[i0:i1], np.uint16)
    clock = Clock(0.0, 0, cfg.rate_hz)
    live = Pipeline(make_fusion(cfg, cal), Estimator(cfg, cal))
    offl = Pipeline(make_fusion(cfg, cal), Estimator(cfg, cal))
    whole = make_fusion(cfg, cal).step(counts)
    rows_live, rows_off, gyro = [], [], []
    i = j = 0
    while i < len(counts):
        n = min(1 + j % 9, len(counts) - i)
        rows_live.append(live.step(Block(i, 0, counts[i:i + n], clock)).rows.copy())
        gyro.append(live._poses[n].gyro.copy())
        i += n
        j += 1
    i = 0
    while i < len(counts):
        n = min(250, len(counts) - i)
        rows_off.append(offl.estimate(Block(i, 0, counts[i:i + n], clock)).rows)
        i += n
    np.testing.assert_array_equal(np.concatenate(rows_live), np.concatenate(rows_off))
    np.testing.assert_array_equal(np.concatenate(gyro), whole.gyro)
    assert (whole.flags & flags.RECONSTRUCTED).any()
