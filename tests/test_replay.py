"""Replay by the sim driver: pacing against absolute deadlines, speed, start/end, loop, the blocks' times.

Ground truth: the dump each test writes (its seq, t and counts) and the deadlines
start + (t_k - t_first) / speed. Timing bounds are loose (a shared 2-core machine); the
figures are measured by scripts/bench_replay.py.
"""

import os
import time

import numpy as np
import pytest

from armcapd import config
from armcapd import dumps as dump
from armcapd.drivers.base import DriverError, EndOfStream, get_driver_class

CFG = config.load_default()
NCH = CFG.n_channels
SimDriver = get_driver_class("sim")


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """3 s at 1 kHz, t0 = 2.0 s, seq from 500."""
    p = tmp_path_factory.mktemp("replay") / "three.armcap"
    rng = np.random.default_rng(7)
    counts = rng.integers(0, 65536, (3000, NCH), dtype=np.uint16)
    dump.write(p, dump.make_header(CFG, "test", 2.0), 500, counts)
    return p, dump.read(p)


@pytest.fixture
def on_time():
    """This thread SCHED_FIFO 10 where permitted, as ``[daemon] realtime_priority`` runs the
    acquisition thread: a paced wake-up then gets a core at its deadline, however busy the
    machine; elsewhere ordinary scheduling. Restored after the test."""
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except OSError:
        pass
    yield
    os.sched_setscheduler(0, *old)


def drain(drv, timeout=1.0):
    """All blocks until EndOfStream, each with its arrival time (monotonic ns)."""
    out = []
    while True:
        try:
            b = drv.recv(timeout)
        except EndOfStream:
            return out
        if b is not None:
            out.append(b)


def _paced(p, d, speed):
    """Replay 2 s of ``p`` at ``speed``: (each block's lateness past its deadline, ms; the
    whole replay's duration, s)."""
    with SimDriver(CFG, source=str(p), speed=speed, end=2.0 + 2.0) as drv:
        t_start = time.monotonic_ns()
        blocks = drain(drv)
        elapsed = (time.monotonic_ns() - t_start) / 1e9
    assert sum(len(b) for b in blocks) == 2000
    late = []
    for b in blocks:
        k = b.seq0 - 500 + len(b) - 1                     # index of the block's last sample
        deadline = t_start + (d.t[k] - d.t[0]) / speed * 1e9
        late.append((b.t_mono_ns - deadline) / 1e6)      # ms
    return np.array(late), elapsed


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_blocks_arrive_on_their_deadlines(native, speed, on_time):
    """Never early, on time on average, no drift, the whole replay as long as the file says.
    A busy machine may stall even a SCHED_FIFO thread now and then (blocks then late by tens of
    ms): such a run is run again, up to five times in all; every bound holds in one run."""
    p, d = native
    for attempt in range(5):
        late, elapsed = _paced(p, d, speed)
        assert np.all(late > -1.0), late.min()           # never early (1 ms for the start stamp)
        tenth = len(late) // 10
        drift = np.median(late[-tenth:]) - np.median(late[:tenth])
        if np.mean(late) < 5.0 and drift < 5.0 and abs(elapsed - 2.0 / speed) <= 0.15:
            break
    assert np.mean(late) < 5.0
    assert drift < 5.0                   # no cumulative drift: the last tenth not later than the first
    assert elapsed == pytest.approx(2.0 / speed, abs=0.15)


def test_speed_max_is_fast_and_complete(native, on_time):
    p, d = native
    with SimDriver(CFG, source=str(p), speed="max") as drv:
        t = time.monotonic()
        blocks = drain(drv)
        assert time.monotonic() - t < 1.0
    np.testing.assert_array_equal(np.concatenate([b.counts for b in blocks]), d.counts)
    np.testing.assert_array_equal(np.concatenate([b.seq0 + np.arange(len(b)) for b in blocks]), d.seq)
    assert drv.stats.state == "closed"


def test_start_end_select_on_the_files_clock(native):
    p, d = native
    with SimDriver(CFG, source=str(p), speed="max", start=2.5, end=3.25, block=7) as drv:
        blocks = drain(drv)
        seq = np.concatenate([b.seq0 + np.arange(len(b)) for b in blocks])
        t = np.concatenate([b.times() for b in blocks])
    sel = (d.t >= 2.5) & (d.t < 3.25)
    np.testing.assert_array_equal(seq, d.seq[sel])
    np.testing.assert_array_equal(np.concatenate([b.counts for b in blocks]), d.counts[sel])
    np.testing.assert_array_equal(t, d.t[sel])            # the blocks carry the file's own t, bit for bit
    assert max(len(b) for b in blocks) == 7


def test_loop_continues_seq_and_repeats_counts(native):
    p, d = native
    with SimDriver(CFG, source=str(p), speed="max", start=2.0, end=2.1, loop=True) as drv:
        got = []
        while sum(len(b) for b in got) < 350:
            got.append(drv.recv(1.0))
    seq = np.concatenate([b.seq0 + np.arange(len(b)) for b in got])
    counts = np.concatenate([b.counts for b in got])
    np.testing.assert_array_equal(seq, 500 + np.arange(len(seq)))   # no reset, no gap
    np.testing.assert_array_equal(counts, d.counts[np.arange(len(seq)) % 100])
    assert drv.stats.gaps == 0
    t = np.concatenate([b.times() for b in got])              # the file's t, then its clock's
    np.testing.assert_array_equal(t[:100], d.t[:100])
    np.testing.assert_array_equal(t[100:], d.t[0] + (seq[100:] - d.seq[0]) / CFG.rate_hz)


def test_loop_pacing_continues_across_the_wrap(native, on_time):
    p, _ = native
    with SimDriver(CFG, source=str(p), speed=1.0, start=2.0, end=2.2, loop=True) as drv:
        t0 = time.monotonic()
        n = 0
        while n < 500:
            b = drv.recv(1.0)
            n += len(b) if b is not None else 0
        assert time.monotonic() - t0 == pytest.approx(0.5, abs=0.1)


def test_csv_replay_with_jittered_t_gives_the_files_t(tmp_path):
    rng = np.random.default_rng(2)
    n = 400
    t = 10.0 + np.arange(n) / 1000 + rng.uniform(-2e-4, 2e-4, n)
    counts = rng.integers(0, 65536, (n, NCH), dtype=np.uint16)
    p = tmp_path / "j.csv"
    dump.write(p, dump.make_header(CFG, "test", t[0]), 0, counts, t)
    with SimDriver(CFG, source=str(p), speed="max") as drv:
        blocks = drain(drv)
        np.testing.assert_array_equal(np.concatenate([b.times() for b in blocks]), t)
    np.testing.assert_array_equal(np.concatenate([b.counts for b in blocks]), counts)


def test_recv_timeout_returns_none_in_time(native, on_time):
    p, _ = native
    with SimDriver(CFG, source=str(p), speed=0.01) as drv:
        drv.recv(1.0)                                   # first block is due at once (10 ms late at 0.01)
        t = time.monotonic()
        assert drv.recv(0.05) is None
        assert time.monotonic() - t < 0.5


@pytest.mark.parametrize("opts,match", [
    ({"sped": 2}, "sped: unknown option"),
    ({"speed": "fast"}, "speed: expected a positive number or .max., got a string"),
    ({"speed": 0}, "speed: expected a positive number or .max., got 0"),
    ({"block": 0}, "block: expected a positive integer"),
    ({"start": 3, "end": 2}, "end .* must be after start"),
    ({"loop": "yes"}, "loop: expected true or false"),
    ({"seed": "1"}, "seed: expected an integer"),
])
def test_bad_options_are_named(opts, match):
    with pytest.raises(DriverError, match=match):
        SimDriver(CFG, source="x.armcap", **opts)


def test_empty_selection_and_mismatched_config_are_errors(native, tmp_path):
    p, _ = native
    with pytest.raises(DriverError, match="no samples between"):
        SimDriver(CFG, source=str(p), start=100.0).open()
    raw = dict(CFG.raw, adc=dict(CFG.raw["adc"], rate_hz=500))
    other = config.from_dict(raw, "other.toml")
    with pytest.raises(DriverError, match="1000 Hz.*500 Hz"):
        SimDriver(other, source=str(p)).open()


def test_replay_without_a_config_uses_the_dumps(native):
    p, d = native
    with SimDriver(None, source=str(p), speed="max", end=2.05) as drv:
        assert drv.config.raw == CFG.raw and drv.rate_hz == 1000.0
        assert sum(len(b) for b in drain(drv)) == 50


# --- the synthetic source (same driver, same pacing) -------------------------------------

def test_synthetic_repeats_its_session_with_seq_continuing():
    from armcapd import sim
    s = sim.synthesize(scenario="paper", seed=3, config=CFG)
    n = len(s.counts)
    with SimDriver(CFG, scenario="paper", seed=3, speed="max", block=1000) as drv:
        got, total = [], 0
        while total < n + 2500:
            b = drv.recv(1.0)
            got.append(b)
            total += len(b)
        assert drv.stats.gaps == 0
    seq = np.concatenate([b.seq0 + np.arange(len(b)) for b in got])
    np.testing.assert_array_equal(seq, np.arange(len(seq)))
    assert all(b.t is None for b in got)                       # the rig's clock: t = seq / rate
    np.testing.assert_array_equal(np.concatenate([b.times() for b in got]), seq / s.rate_hz)
    counts = np.concatenate([b.counts for b in got])
    np.testing.assert_array_equal(counts[:n], s.counts)
    # the repeat: the same session measured again by the same parts (their drift walking on,
    # new noise), not the first pass's counts over again
    again = next(sim.played_again(s))
    np.testing.assert_array_equal(counts[n:], again[:len(seq) - n])
    assert not np.array_equal(counts[n:], s.counts[:len(seq) - n])


def test_synthetic_is_paced_in_real_time(on_time):
    with SimDriver(CFG, scenario="paper", seed=0) as drv:
        drv.recv(1.0)
        t = time.monotonic()
        n = 0
        while n < 500:
            b = drv.recv(1.0)
            n += len(b) if b is not None else 0
        assert time.monotonic() - t == pytest.approx(0.5, abs=0.1)


def test_unknown_scenario_is_a_driver_error():
    """Refused when the driver is made, naming the option and the scenarios there are."""
    with pytest.raises(DriverError, match=r"scenario: expected one of paper, .*long.*got a string \('nope'\)"):
        SimDriver(CFG, scenario="nope").open()
