"""scripts/bench_latency.py's measurement, for real over a ZeroMQ PUB/SUB pair on loopback: each
pose's latency, and each ``motion`` message's lateness after the first STILL pose of the still
that closed it; the machine's baseline (a sleeping thread's late wake-ups); and the motions'
batch (:class:`armcapd.daemon.motions._Batch`): a batch never spans a gap in seq and keeps
every row it is handed."""

import importlib.util
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from armcapd import flags, pose
from armcapd.daemon.motions import _Batch
from armcapd.stream import arrays, messages

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_latency.py"


@pytest.fixture(scope="module")
def bench():
    pytest.importorskip("psutil", reason="psutil (the bench extra) is not installed")
    spec = importlib.util.spec_from_file_location("bench_latency", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_machine_baseline_counts_a_stall_of_the_sleeping_thread(bench):
    """The sleeper in a thread while this one holds the GIL for 30 ms (pure Python: released
    only at the switch interval, 5 ms): at least one of its wake-ups is counted late by over
    the interval, and the latest is over it too."""
    result, started = {}, threading.Event()

    def sleeper():
        started.set()
        result.update(bench.oversleeps(0.6))

    t = threading.Thread(target=sleeper)
    t.start()
    assert started.wait(60)
    time.sleep(0.05)
    end = time.perf_counter() + 0.03
    while time.perf_counter() < end:
        pass
    t.join(timeout=60)
    assert result["n"] > 10                       # it slept, in 1 ms steps (plus the waits)
    assert result["late"] >= 1 and result["max_ms"] > 4.0


def motion_body(seq0, seq1):
    n = seq1 - seq0 + 1
    pos = {key: np.zeros((n, 3)) for key in messages.MOTION_VECTORS}
    return arrays.pack_motion(seq0, seq1, np.arange(n) / 1000.0, pos)


def test_motion_seq1_is_read_without_decoding_the_arrays(bench):
    body = motion_body(1000, 4999)
    assert msgpack.unpackb(body)["seq1"] == 4999     # the map itself, standard msgpack
    assert bench.motion_seq1(body) == 4999


def test_collect_reports_latency_and_each_motions_lateness(bench):
    """Poses 0..399, a still from seq 100 to 199 and from 300 on; a motion closed at seq 150
    sent 0.3 s after the first still's first STILL pose, one closed at 350 at once after the
    second's: their lateness is measured from the right still's start."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    sub = bench.subscriber(ctx, f"tcp://127.0.0.1:{port}")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:   # the subscription in place before the poses go out
        pub.send_multipart([b"meta", b"\x80"])
        if sub.poll(50):
            sub.recv_multipart()
            break
    assert time.monotonic() < deadline, "the subscriber never connected"
    sent = {}

    def publish():
        for seq in range(400):
            fl = flags.STILL if 100 <= seq < 200 or seq >= 300 else 0
            t = time.monotonic_ns()
            if fl and seq in (100, 300):
                sent[seq] = t
            pub.send_multipart([messages.POSE, msgpack.packb({"seq": seq, "t_mono_ns": t,
                                                              "flags": fl})])
            if seq == 199:
                time.sleep(0.3 - (time.monotonic_ns() - sent[100]) / 1e9)
                pub.send_multipart([messages.MOTION, motion_body(0, 150)])
                sent["m1"] = time.monotonic_ns()
            if seq == 399:
                pub.send_multipart([messages.MOTION, motion_body(151, 350)])
                sent["m2"] = time.monotonic_ns()
            time.sleep(0.001)

    th = threading.Thread(target=publish)
    late = []
    th.start()
    try:
        lat, seqs = bench.collect(sub, 3.0, None, late)
    finally:
        th.join()
        sub.close()
        pub.close()
        ctx.term()
    assert list(seqs) == list(range(400))
    assert np.all(lat > 0) and np.all(lat < 2e9)
    assert len(late) == 2
    # as sent, each still's first STILL pose to its motion (the receipts: each later by its
    # own latency, under 0.2 s on a busy machine); from the first still the second would be
    # over 0.4 s later still (the 0.3 s pause, the 100 poses between)
    lo1, lo2 = (sent["m1"] - sent[100]) / 1e9, (sent["m2"] - sent[300]) / 1e9
    assert lo1 >= 0.299 and abs(late[0] - lo1) < 0.2
    assert abs(late[1] - lo2) < 0.2


def block(seq0, n):
    rows = np.arange(seq0, seq0 + n, dtype=float)[:, None] * np.ones(pose.WIDTH)
    acc = np.stack([rows[:, :3] + 0.5, -rows[:, :3]], axis=1)
    gyro = np.stack([rows[:, :3] + 0.25, -rows[:, :3]], axis=1)
    return rows, acc, gyro


def test_a_batch_keeps_its_rows_in_order_and_never_spans_a_gap():
    b = _Batch(12)
    handed = []

    def feed(seq0, n):
        if not b.follows(seq0, n):
            handed.append((b.seq0, b.rows[:b.n].copy(), b.f1[:b.n].copy(), b.w1[:b.n].copy(), b.blocks))
            b.clear()
        b.add(seq0, *block(seq0, n))

    for seq0 in (0, 5):
        feed(seq0, 5)
    feed(10, 5)        # 15 rows would not fit: the first two blocks go
    feed(20, 5)        # a gap (15..19 missing): the third goes alone
    feed(25, 30)       # a block over the batch's size: the arrays grow to it
    feed(55, 1)
    assert [(h[0], len(h[1]), h[4]) for h in handed] == [(0, 10, 2), (10, 5, 1), (20, 5, 1),
                                                         (25, 30, 1)]
    for seq0, rows, f1, w1, _ in handed:
        seqs = seq0 + np.arange(len(rows))
        assert np.array_equal(rows[:, 0], seqs) and np.array_equal(rows[:, -1], seqs)
        assert np.array_equal(f1, seqs[:, None] + 0.5 + np.zeros(3))   # sensor 1's only
        assert np.array_equal(w1, seqs[:, None] + 0.25 + np.zeros(3))
    assert b.n == 1 and b.seq0 == 55 and b.rows[0, 0] == 55
