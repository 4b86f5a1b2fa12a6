"""The daemon's live path: packed poses from the preallocated buffer, the one-call block kernel
against the steps it stands for (and warmed for the converter's count dtype), the synthetic rig's
stream against the contract (every seq, t = seq / rate) and against the one estimator run over
the same samples in one piece, and ``[daemon] realtime_priority`` (SCHED_FIFO) on the threads it
names."""

import logging
import os
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from armcapd import config
from armcapd import live_kernel, sim
from armcapd import pose
from armcapd.daemon import make_fusion, open_daemon, true_calibration
from armcapd.drivers.base import Block, Clock
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.live_kernel import SATURATED, live_block
from armcapd.pipeline import Pipeline, Poses
from armcapd.stream import arrays, packing
from armcapd.stream.client import Subscriber


def true_calibration_of(rig):
    truth = rig.info["calibration"]
    return Calibration.from_dict({k: np.asarray(truth[k]).tolist() for k in ("E12", "e1", "e2", "L1", "L2")},
                                 "the rig's truth")


def test_pose_buffer_packs_the_rows_it_is_given():
    """Blocks of several sizes (one past the initial capacity): each body decodes to the row's
    values, its seq and t, the block's t_mono_ns; the bytes are pack_poses' own."""
    rng = np.random.default_rng(1)
    buf = packing.PoseBuffer(4)
    for seq0, n in ((7, 3), (10, 1), (11, 9), (20, 4)):
        rows = rng.normal(size=(n, pose.WIDTH))
        rows[:, pose.FLAGS] = rng.integers(0, 1 << 12, n)
        rows[0, pose.WRIST] = np.nan
        t = (seq0 + np.arange(n)) / 1000.0
        bodies = buf.fill(seq0, t, 123_456_789_012, rows)
        assert len(bodies) == n
        maps = [msgpack.unpackb(b) for b in bodies]
        assert [m["seq"] for m in maps] == list(range(seq0, seq0 + n))
        assert [m["t"] for m in maps] == t.tolist()
        assert {m["t_mono_ns"] for m in maps} == {123_456_789_012}
        expect = rows.copy()
        expect[:, pose.T] = t
        np.testing.assert_array_equal([arrays.pose_row(m) for m in maps], expect)
        assert [bytes(b) for b in bodies] == packing.pack_poses(seq0, t, 123_456_789_012, rows)


def test_live_block_is_fusion_estimator_and_packing_in_one_call():
    """The daemon's one-call kernel against the three steps it stands for, on the fast
    scenario (low-range parts past their range): blocks of 1..7 samples, 4 samples missing
    between two blocks, times from the linear clock and given ones in turn; the packed maps
    byte for byte, the saturated samples as numpy counts them from the fusion's flags, the
    last flags."""
    s = sim.synthesize("fast", 0)
    cfg = s.config
    cal = true_calibration_of(s)
    fusion = make_fusion(cfg, cal)
    counts = np.ascontiguousarray(s.counts[:28000], np.uint16)   # the first throw from 26.3 s
    seqs = np.r_[0:20000, 20004:28000]
    dseq = np.diff(seqs, prepend=-1)
    t0, rate = 2.5, cfg.rate_hz
    t_all = t0 + seqs / rate
    f = fusion.convert(counts[seqs])
    expect = Estimator(cfg, cal).update(t_all, dseq, f.gyro, f.acc, f.flags)
    sat_expect = (f.flags & SATURATED).any(axis=1)
    assert sat_expect.sum() > 50                # the scenario does drive parts past their range
    est = Estimator(cfg, cal)
    blocks = []
    for a, b in ((0, 20000), (20000, len(seqs))):  # driver blocks never span a gap
        i = a
        while i < b:
            n = min(1 + len(blocks) % 7, b - i)
            blocks.append((i, n))
            i += n
    works, saturated = {}, 0
    for j, (i, n) in enumerate(blocks):
        w = works.setdefault(n, Poses(n))
        linear = j % 2 == 0
        if not linear:
            w.t[:] = t_all[i:i + n]
        seq0 = int(seqs[i])
        got_sat, flags = live_block(counts[seq0:seq0 + n], fusion.kernel_args,
                                    (t0, 0, rate, 1.0 if linear else 0.0), seq0, int(dseq[i]),
                                    77, est.params, est.state, w.arrays, packing.POSE_PACKER)
        assert [bytes(b) for b in w.bodies] == packing.pack_poses(
            seq0, t_all[i:i + n], 77, expect[i:i + n]), f"block {j} at seq {seq0}"
        assert got_sat == int(sat_expect[i:i + n].sum())
        assert flags == int(expect[i + n - 1, pose.FLAGS])
        saturated += got_sat
    assert saturated == int(sat_expect.sum())
    assert not np.isnan(expect[-1, pose.ELBOW])   # tared within the span: real poses compared


def test_pipeline_step_compiled_and_checked_give_the_same_poses(caplog):
    """Pipeline.step over the fast scenario in blocks of 1..7 samples, 4 samples missing
    between two of them, each block's time from its clock or its own times in turn, and its
    counts alternately as the compiled step takes them and not (a strided view: the checked
    step): every block's packed poses byte for byte the one estimator's over the same samples
    in one piece, its saturated samples and last flags; each tare logged once; Pipeline.estimate
    (the offline path) gives the same rows."""
    s = sim.synthesize("fast", 0)
    cfg = s.config
    cal = true_calibration_of(s)
    counts = np.ascontiguousarray(s.counts[:28000], np.uint16)
    seqs = np.r_[0:20000, 20004:28000]
    clock = Clock(2.5, 0, cfg.rate_hz)
    t_all = clock.t_of(seqs)
    f = make_fusion(cfg, cal).convert(counts[seqs])
    expect = Estimator(cfg, cal).update(t_all, np.diff(seqs, prepend=-1), f.gyro, f.acc, f.flags)
    sat_expect = (f.flags & SATURATED).any(axis=1)
    wide = np.zeros((len(counts), 2 * counts.shape[1]), np.uint16)
    wide[:, ::2] = counts
    strided = wide[:, ::2]                       # the same counts, not C-contiguous
    live = Pipeline(make_fusion(cfg, cal), Estimator(cfg, cal))
    offline = Pipeline(make_fusion(cfg, cal), Estimator(cfg, cal))
    caplog.set_level(logging.INFO, logger="armcapd.estimate")
    before = len(caplog.records)
    rows, j = [], 0
    for a, b in ((0, 20000), (20000, len(seqs))):   # driver blocks never span a gap
        i = a
        while i < b:
            n = min(1 + j % 7, b - i)
            seq0 = int(seqs[i])
            src = counts if j % 4 < 2 else strided
            block = Block(seq0, 77, src[seq0:seq0 + n], clock, None if j % 2 else t_all[i:i + n])
            p = live.step(block)
            assert [bytes(x) for x in p.bodies] == packing.pack_poses(
                seq0, t_all[i:i + n], 77, expect[i:i + n]), f"block {j} at seq {seq0}"
            assert p.saturated == int(sat_expect[i:i + n].sum())
            assert p.flags == int(expect[i + n - 1, pose.FLAGS]) and p.seq0 == seq0
            rows.append(offline.estimate(Block(seq0, 0, counts[seq0:seq0 + n], t=t_all[i:i + n])).rows)
            i += n
            j += 1
    assert sat_expect.sum() > 50 and not np.isnan(expect[-1, pose.ELBOW])
    np.testing.assert_array_equal(np.concatenate(rows), expect)
    tares = int(live.estimator.summary()["tares"])
    assert tares >= 1
    logged = [r for r in caplog.records[before:] if r.name == "armcapd.estimate" and "tare" in r.message]
    assert len(logged) == 2 * tares                    # the live and the offline pipeline's


def test_the_warm_child_fills_the_cache(tmp_path):
    """warm(parts_in_child=True)'s child's code, run on an empty numba cache, leaves the pose
    packer, the fusion kernel and the reconstruction in it: a later process loads them instead
    of compiling them.
    (Run here at normal priority: the child itself runs at nice 19, which on a machine whose
    cores are both busy gets almost no CPU, by design; nothing waits for it.)"""
    assert live_kernel.WARM_PARTS_CHILD[-1].endswith(live_kernel.WARM_PARTS_CODE)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", live_kernel.WARM_PARTS_CODE], env=env, check=True,
                   timeout=1800)
    probe = ("from armcapd import live_kernel as L; L.warm_parts(); "
             "ks = (L.fill_poses, L.fuse, L.reconstruct); "
             "print(*(sum(k.stats.cache_hits.values()) for k in ks), "
             "sum(sum(k.stats.cache_misses.values()) for k in ks))")
    out = subprocess.run([sys.executable, "-c", probe], env=env, check=True, timeout=300,
                         capture_output=True, text=True).stdout.split()
    assert out == ["1", "1", "1", "0"]


def test_warm_covers_the_converters_count_dtype():
    """live_kernel.warm(config) for a 24-bit converter compiles live_block for its uint32
    counts: the first block then needs no compile, and its poses are the checked path's."""
    raw = config.load_default().raw
    cfg = config.from_dict({**raw, "adc": {**raw["adc"], "bits": 24}})
    assert live_kernel.warm(cfg) == np.uint32
    compiled = len(live_block.signatures)
    rig = sim.synthesize("paper", 0)
    cal = true_calibration_of(rig)
    fusion, est = make_fusion(cfg, cal), Estimator(cfg, cal)
    n = 5
    counts = (np.ascontiguousarray(rig.counts[:n], np.uint32) << 8)   # the same volts, 24 bits
    w = Poses(n)
    live_block(counts, fusion.kernel_args, (0.0, 0, cfg.rate_hz, 1.0), 0, 1, 9, est.params,
               est.state, w.arrays, packing.POSE_PACKER)
    assert len(live_block.signatures) == compiled
    f = fusion.convert(counts)
    t = np.arange(n) / cfg.rate_hz
    expect = Estimator(cfg, cal).update(t, np.ones(n, np.int64), f.gyro, f.acc, f.flags)
    assert [bytes(b) for b in w.bodies] == packing.pack_poses(0, t, 9, expect)


def _config(tmp_path, **daemon):
    raw = config.load_default().raw
    raw = {**raw, "stream": {**raw["stream"], "pub": f"ipc://{tmp_path}/pub",
                             "ctl": f"ipc://{tmp_path}/ctl"},
           "driver": {"name": "sim", "options": {"scenario": "paper", "block": 3}},
           "daemon": {**raw["daemon"], **daemon}}
    path = tmp_path / "rig.toml"
    path.write_text(config.dumps(raw))
    return path


def _run_for(d, seconds, during=None):
    """Run the daemon in this (the main) thread for ``seconds`` from its first block (however
    long a busy machine takes to get there); ``during()`` is called from another thread halfway
    through."""
    def stop():
        deadline = time.monotonic() + 60
        while d.driver.stats.blocks == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(seconds / 2)
        if during is not None:
            during()
        time.sleep(seconds / 2)
        d.stopping = True
    th = threading.Thread(target=stop)
    th.start()
    try:
        assert d.run() == 0
    finally:
        th.join()


def _joined(d, sub):
    deadline = time.monotonic() + 2
    while sub.meta is None and time.monotonic() < deadline:
        d.pub.poll()
        sub.recv(timeout=0.01)
    assert sub.meta is not None


def test_synthetic_stream_is_the_estimator_over_the_same_samples(tmp_path):
    """The live synthetic rig in blocks of 3: every seq from 0 on, t exactly seq / rate (the
    stream's clock), and every pose bit for bit what one Estimator.update over the rig's first
    samples, fused in one piece, gives."""
    ctx = zmq.Context()
    d = open_daemon(config_path=_config(tmp_path), context=ctx)
    d.driver._rate = int(d.driver.rate_hz)      # as a config's `rate_hz = 1000` would give it
    compiled = set(live_block.signatures)
    sub = Subscriber(d.pub.last_endpoint, topics=("pose",), context=ctx)
    try:
        _joined(d, sub)
        _run_for(d, 1.2)
        assert set(live_block.signatures) == compiled   # warm before the first block: no compile
        poses = [m for _, m in sub.messages("pose", timeout=0.5)]
        cfg, drv = d.config, d.driver
    finally:
        sub.close()
        ctx.destroy(linger=0)
    n = len(poses)
    assert n > 500 and sub.lost == 0
    seq = np.array([m["seq"] for m in poses])
    np.testing.assert_array_equal(seq, np.arange(n))
    assert [m["t"] for m in poses] == (seq / cfg.rate_hz).tolist()
    counts = sim.synthesize(drv.scenario, drv.seed, config=cfg).counts[:n]
    cal = true_calibration(drv)
    f = make_fusion(cfg, cal).convert(np.ascontiguousarray(counts, np.uint16))
    expect = Estimator(cfg, cal).update(seq / cfg.rate_hz, np.ones(n, np.int64), f.gyro, f.acc,
                                        f.flags)
    got = np.array([arrays.pose_row(m) for m in poses])
    assert not np.isnan(expect[-1, pose.ELBOW])                  # the tare came within the run
    np.testing.assert_array_equal(got, expect)


def _fifo(tid) -> bool:
    return os.sched_getscheduler(tid) == os.SCHED_FIFO


def _zmq_io_threads() -> set[int]:
    out = set()
    for tid in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{tid}/comm") as f:
            if f.read().startswith("ZMQbg/IO"):
                out.add(int(tid))
    return out


def _permitted(priority) -> bool:
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    os.sched_setscheduler(0, *old)
    return True


def test_realtime_priority_on_the_acquisition_and_zeromq_threads(tmp_path, caplog):
    """With ``realtime_priority = 5``: where permitted, the thread running the loop and the
    daemon's ZeroMQ I/O thread are SCHED_FIFO 5 while it runs (status says 5), ordinary again
    after; where not, a warning and ordinary scheduling (status says 0)."""
    permitted = _permitted(5)
    before = _zmq_io_threads()
    ctx = zmq.Context()
    caplog.set_level(logging.INFO, logger="armcapd.daemon")
    d = open_daemon(config_path=_config(tmp_path, realtime_priority=5), context=ctx)
    seen = {}
    main = threading.main_thread().native_id

    def look():
        io = _zmq_io_threads() - before
        seen["loop"] = _fifo(main), os.sched_getparam(main).sched_priority
        seen["io"] = [(_fifo(t), os.sched_getparam(t).sched_priority) for t in io]
        seen["status"] = d.status()["realtime_priority"]
    try:
        _run_for(d, 0.4, look)
    finally:
        ctx.destroy(linger=0)
    assert not _fifo(main)                                        # restored after the run
    if permitted:
        assert seen["loop"] == (True, 5)
        assert seen["io"] and all(x == (True, 5) for x in seen["io"])
        assert seen["status"] == 5
    else:
        assert seen["loop"][0] is False and seen["status"] == 0
        assert any("not permitted" in r.message for r in caplog.records)


def test_realtime_priority_out_of_range_is_a_config_error(tmp_path):
    raw = config.load_default().raw
    with pytest.raises(config.ConfigError, match="daemon.realtime_priority"):
        config.from_dict({**raw, "daemon": {"realtime_priority": 100}}, "rig.toml")
