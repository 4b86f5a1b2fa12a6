"""The stream layer on real ZeroMQ sockets (loopback, random ports, linger 0, timed receives):
the message schema, the meta last-value cache, bounded queues, drop counting, control."""

import random
import re
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from armcapd import flags
from armcapd import pose
from armcapd.errors import ArmcapError
from armcapd.stream import arrays, control, messages, packing
from armcapd.stream.client import Subscriber
from armcapd.stream.publish import QUEUED_MAX, REFUSED_PER_PEER, Publisher, StreamError

ANY = "tcp://127.0.0.1:*"
META = {"v": messages.SCHEMA_VERSION, "name": "armcapd", "type": "MoCap", "marker": "meta-1"}


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.destroy(linger=0)


@pytest.fixture
def pub(ctx):
    p = Publisher(ANY, hwm=1000, meta=META, context=ctx)
    yield p
    p.close()


def pump(pub, until, timeout=2.0, subs=()):
    """Serve the publisher and read the subscribers until ``until()`` or the timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pub.poll()
        for s in subs:
            s.recv(timeout=0.005)
        if until():
            return True
    return False


def rows(n, seed=0):
    r = np.random.default_rng(seed).normal(size=(n, pose.WIDTH))
    r[:, pose.FLAGS] = flags.STILL
    return r


def test_topics_none_a_prefix_of_another():
    names = [t.decode() for t in messages.TOPICS]
    assert sorted(names) == ["imu", "meta", "motion", "pose", "status"]
    assert not any(a != b and b.startswith(a) for a in names for b in names)


def test_pose_map_keys_and_round_trip():
    r = rows(3)
    r[1, pose.SENSOR1] = np.nan
    r[1, pose.FLAGS] = flags.NO_TARE
    t = np.array([10.0, 10.001, 10.002])
    packed = packing.pack_poses(41, t, 123456789, r)
    maps = [msgpack.unpackb(b) for b in packed]
    assert set(maps[0]) == {"v", "seq", "t", "t_mono_ns", "elbow_deg", "upper", "fore", "sensor1",
                            "shoulder", "elbow", "wrist", "E1", "E2", "q1", "q2", "flags"}
    assert [m["seq"] for m in maps] == [41, 42, 43]
    assert [m["t"] for m in maps] == t.tolist()
    assert all(m["t_mono_ns"] == 123456789 and m["v"] == messages.SCHEMA_VERSION for m in maps)
    assert maps[1]["flags"] == flags.NO_TARE and isinstance(maps[1]["flags"], int)
    assert len(maps[0]["E1"]) == 9 and len(maps[0]["wrist"]) == 3 and len(maps[0]["q2"]) == 4
    assert maps[0]["q1"] == r[0, pose.Q1].tolist()
    assert maps[0]["E2"] == r[0, pose.E2].tolist()     # row-major, as the row holds it
    back = np.array([arrays.pose_row(m) for m in maps])
    expect = r.copy()
    expect[:, pose.T] = t
    np.testing.assert_array_equal(back, expect)       # nan compares equal here


def test_pose_integers_exact_beyond_float_precision():
    """seq and t_mono_ns are packed as exact integers, also past 2**53 (a long uptime in ns)."""
    big_seq, big_ns = 2**53 + 1, 2**62 + 3
    (m,) = [msgpack.unpackb(b) for b in packing.pack_poses(big_seq, np.zeros(1), big_ns, rows(1))]
    assert m["seq"] == big_seq and m["t_mono_ns"] == big_ns


def test_csv_row_format():
    r = rows(1)[0]
    r[pose.T] = 1.25
    r[pose.WRIST] = np.nan
    r[pose.FLAGS] = flags.NO_TARE | flags.GAP
    r[pose.Q2] = np.nan
    line = pose.format_csv_row(r)
    cells = line.split(",")
    assert pose.CSV_HEADER.split(",") == pose.CSV_COLUMNS
    assert pose.CSV_COLUMNS[pose.FLAGS + 1:] == ["q1_w", "q1_x", "q1_y", "q1_z",
                                                 "q2_w", "q2_x", "q2_y", "q2_z"]
    assert len(cells) == len(pose.CSV_COLUMNS)
    fi = pose.FLAGS
    assert cells[fi] == str(flags.NO_TARE | flags.GAP)
    for name, cell in zip(pose.CSV_COLUMNS, cells):
        if name == "flags":
            continue
        assert re.fullmatch(r"-?\d+\.\d{6}|nan", cell), (name, cell)
        v = r[pose.COL[name]]
        assert (cell == "nan") == np.isnan(v)
        if cell != "nan":
            assert abs(float(cell) - v) <= 5e-7


def test_late_subscriber_gets_meta_at_once(ctx, pub):
    ep = pub.last_endpoint
    for k in range(2):   # a second late subscriber too (its subscription repeats the first's)
        with Subscriber(ep, topics=("pose",), context=ctx) as sub:
            t0 = time.monotonic()
            assert pump(pub, lambda: sub.meta is not None, timeout=1.0, subs=[sub]), f"subscriber {k}"
            assert time.monotonic() - t0 < 1.0
            assert sub.meta == META


def test_meta_replaced_reaches_current_subscribers(ctx, pub):
    with Subscriber(pub.last_endpoint, context=ctx) as sub:
        assert pump(pub, lambda: sub.meta is not None, subs=[sub])
        new = dict(META, marker="meta-2")
        pub.set_meta(new)
        assert pump(pub, lambda: sub.meta == new, subs=[sub])


def test_subscriber_count(ctx, pub):
    a = Subscriber(pub.last_endpoint, context=ctx)
    b = Subscriber(pub.last_endpoint, context=ctx)
    assert pump(pub, lambda: pub.subscribers == 2)
    a.close()
    assert pump(pub, lambda: pub.subscribers == 1)
    b.close()
    assert pump(pub, lambda: pub.subscribers == 0)


def test_wanted_follows_subscriptions_and_disconnects(ctx, pub):
    """``wanted`` is True exactly while some connected subscriber's prefix covers the topic: two
    holders of ``imu``, one leaving keeps it wanted; a raw SUB on everything covers every topic."""
    ep = pub.last_endpoint
    poses = Subscriber(ep, topics=("pose",), context=ctx)
    assert pump(pub, lambda: pub.meta_served >= 1, subs=[poses])
    assert pub.wanted(messages.POSE) and not pub.wanted(messages.IMU)
    a = Subscriber(ep, topics=("imu",), context=ctx)
    b = Subscriber(ep, topics=("imu", "status"), context=ctx)
    assert pump(pub, lambda: pub.meta_served >= 3, subs=[a, b])
    assert pub.wanted(messages.IMU) and pub.wanted(messages.STATUS)
    a.close()
    assert not pump(pub, lambda: not pub.wanted(messages.IMU), timeout=0.5)   # b still holds it
    b.close()
    assert pump(pub, lambda: not pub.wanted(messages.IMU) and not pub.wanted(messages.STATUS))
    assert pub.wanted(messages.POSE)
    everything = ctx.socket(zmq.SUB)
    everything.setsockopt(zmq.LINGER, 0)
    everything.setsockopt(zmq.SUBSCRIBE, b"")
    everything.connect(ep)
    assert pump(pub, lambda: pub.wanted(messages.IMU) and pub.wanted(messages.STATUS))
    everything.close()
    poses.close()
    assert pump(pub, lambda: not any(pub.wanted(t) for t in messages.TOPICS))


def test_flooders_are_dropped_one_after_another_and_nobody_else(ctx, pub):
    """Each peer past REFUSED_PER_PEER refused subscriptions is shut down, a later one on the
    fd an earlier one freed too; a subscriber on a connection of its own keeps its
    subscription and its messages."""
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, messages.POSE)
    sub.connect(pub.last_endpoint)
    try:
        assert pump(pub, lambda: pub.wanted(messages.POSE))
        for k in range(3):
            flood = ctx.socket(zmq.XSUB)
            flood.setsockopt(zmq.LINGER, 0)
            flood.setsockopt(zmq.SNDHWM, 0)
            flood.connect(pub.last_endpoint)
            try:
                for i in range(2 * REFUSED_PER_PEER):
                    flood.send(b"\x01nothing-" + str(i).encode())
                assert pump(pub, lambda: pub.dropped > k, timeout=30.0), (k, pub.dropped, pub.refused)
            finally:
                flood.close()
        assert pub.refused >= 3 * (REFUSED_PER_PEER + 1)
        assert pub.wanted(messages.POSE) and pub.held == 1
        pub.send(messages.POSE, b"after")
        assert sub.poll(10_000), "the subscriber lost its connection"
        assert sub.recv_multipart() == [messages.POSE, b"after"]
    finally:
        sub.close()


def test_a_peer_that_keeps_bytes_unread_is_dropped_while_the_loop_is_busy(ctx, pub):
    """The watcher thread drops a connection whose unread bytes stay past QUEUED_MAX while the
    loop is busy elsewhere (it never touches the socket: nothing but the watcher can act; a
    loop that publishes meanwhile would have libzmq take the whole flood into its record in
    one call); a subscriber beside it keeps its messages."""
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, messages.POSE)
    sub.connect(pub.last_endpoint)
    assert pump(pub, lambda: pub.wanted(messages.POSE))
    rnd = random.Random(5)
    burst = [b"\x01" + rnd.randbytes(16) for _ in range(20 * QUEUED_MAX // 17)]
    flood = ctx.socket(zmq.XSUB)
    flood.setsockopt(zmq.LINGER, 0)
    flood.setsockopt(zmq.SNDHWM, 0)
    flood.connect(pub.last_endpoint)
    try:
        for m in burst:
            flood.send(m)
        deadline = time.monotonic() + 30.0
        while pub.dropped == 0 and time.monotonic() < deadline:
            time.sleep(0.01)                       # the loop busy elsewhere
        assert pub.dropped >= 1
        assert pub.refused == 0                    # nothing of it was read by the loop
        pub.send(messages.POSE, b"after")
        got = []
        while sub.poll(10_000):
            got.append(sub.recv_multipart())
            if got[-1][1] == b"after":
                break
        assert got and got[-1] == [messages.POSE, b"after"]
    finally:
        flood.close()
        sub.close()


def test_ipc_endpoint(ctx, tmp_path):
    p = Publisher(f"ipc://{tmp_path}/pose.sock", meta=META, context=ctx)
    try:
        with Subscriber(p.endpoint, context=ctx) as sub:
            assert pump(p, lambda: sub.meta is not None, subs=[sub])
            p.send_many(messages.POSE, packing.pack_poses(0, np.zeros(5), 1, rows(5)))
            got = [m["seq"] for m in sub.poses(timeout=1.0)]
            assert got == [0, 1, 2, 3, 4]
    finally:
        p.close()


def test_bind_failure_names_endpoint(ctx, pub):
    with pytest.raises(StreamError, match=re.escape(pub.last_endpoint)):
        Publisher(pub.last_endpoint, context=ctx)


def test_stalled_subscriber_never_slows_publishing(ctx, tmp_path):
    """A subscriber that stops reading loses messages (and counts them from seq); the
    publisher never blocks and a reading subscriber loses nothing.

    The loss is certain, however busy the machine: 50000 maps (~23 MB) are far more than the
    publisher's queue (1000), the subscriber's (10) and a unix socket's kernel buffers (~0.4 MB;
    not TCP's, which grow to tens of MB on loopback) hold; it shows in seq once a message gets
    through after it (a probe, sent until one does)."""
    p = Publisher(f"ipc://{tmp_path}/pub", hwm=1000, meta=META, context=ctx)
    stalled = Subscriber(p.last_endpoint, rcvhwm=10, context=ctx)
    active = Subscriber(p.last_endpoint, context=ctx)
    try:
        assert pump(p, lambda: stalled.meta is not None and active.meta is not None,
                    subs=[stalled, active])
        stalled.meta = None
        batch, batches = 500, 100
        r = rows(batch)
        for k in range(batches):      # each batch is below the HWM; the active side drains it
            seq0 = k * batch
            p.send_many(messages.POSE, packing.pack_poses(seq0, np.zeros(batch), 0, r))
            while active.last_seq != seq0 + batch - 1:
                assert active.recv(timeout=10.0) is not None, "the active subscriber starved"
        n = batch * batches
        assert active.received == n and active.lost == 0
        got = []
        deadline = time.monotonic() + 60
        while not got or got[-1] < n:   # drain what the stalled one holds, then the probe
            assert time.monotonic() < deadline, "the probe never reached the stalled subscriber"
            p.send_many(messages.POSE, packing.pack_poses(n, np.zeros(1), 0, rows(1)))
            for m in stalled.poses(timeout=0.2):
                got.append(m["seq"])
                if m["seq"] >= n:
                    break
        assert got[-1] == n and 0 < len(got) - 1 < n
        assert got == sorted(got)
        assert stalled.lost == got[-1] - got[0] + 1 - len(got) > 0
    finally:
        stalled.close()
        active.close()
        p.close()


def test_client_counts_drops_and_restarts(ctx, pub):
    with Subscriber(pub.last_endpoint, context=ctx) as sub:
        assert pump(pub, lambda: sub.meta is not None, subs=[sub])
        for seq0, n in ((100, 50), (160, 40), (0, 10)):   # 10 lost, then a restarted daemon
            pub.send_many(messages.POSE, packing.pack_poses(seq0, np.zeros(n), 0, rows(n)))
        got = list(sub.poses(timeout=0.5, as_array=True))
        assert len(got) == 100 and got[0].shape == (pose.WIDTH,)
        assert sub.received == 100 and sub.lost == 10 and sub.restarts == 1


# --- control -------------------------------------------------------------------------------

class Served:
    """A ControlServer polled by a thread until stopped; records the commands it ran."""

    def __init__(self, ctx):
        self.calls = []
        self.server = control.ControlServer(ANY, self.handle, context=ctx)
        self.endpoint = self.server.last_endpoint
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True)
        self.thread.start()

    def handle(self, cmd, **args):
        self.calls.append((cmd, args))
        if cmd == "load_calibration" and args["path"] == "missing.json":
            raise ArmcapError("missing.json: cannot read")
        if cmd == "marker" and args["label"] == "bug":
            raise RuntimeError("boom")
        return {"echo": cmd}

    def loop(self):
        while not self.stop.is_set():
            if self.server.sock.poll(10):
                self.server.poll()

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.server.close()


@pytest.fixture
def served(ctx):
    s = Served(ctx)
    yield s
    s.close()


def raw_request(ctx, endpoint, frames):
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    try:
        s.send_multipart(frames)
        assert s.poll(30000), "no reply"
        return msgpack.unpackb(s.recv())
    finally:
        s.close()


def test_control_commands(ctx, served):
    ep = served.endpoint
    assert control.request(ep, "status", context=ctx) == {"ok": True, "echo": "status"}
    control.request(ep, "load_calibration", path="cal.json", context=ctx)
    control.request(ep, "record_start", file="x.armcap", context=ctx)
    control.request(ep, "marker", label="throw 1", context=ctx)
    assert served.calls[1:] == [("load_calibration", {"path": "cal.json"}),
                                ("record_start", {"file": "x.armcap"}),
                                ("marker", {"label": "throw 1"})]


def test_one_command_table_for_protocol_daemon_and_ctl(monkeypatch):
    """control.COMMANDS is what a request is checked against, what the daemon has a handler
    for and what ``armcapd ctl`` offers (a command added to it gets its subcommand, an optional
    argument its optional positional); an optional argument may be left out, not mistyped."""
    from armcapd.cli import build_parser
    from armcapd.daemon.commands import HANDLERS

    assert set(HANDLERS) == set(control.COMMANDS)
    assert [c.cli_name for c in control.COMMANDS.values()] == [
        "status", "tare", "reset-position", "load-calibration", "record-start", "record-stop",
        "marker", "trial-start", "trial-stop", "shutdown"]
    extra = control.Command("lap_start", "a lap begins", (control.Arg("label", required=False),))
    monkeypatch.setitem(control.COMMANDS, "lap_start", extra)
    assert control.check_request({"cmd": "lap_start"}) == ("lap_start", {})
    assert control.check_request({"cmd": "lap_start", "label": "a"}) == ("lap_start", {"label": "a"})
    with pytest.raises(control.ControlError, match="needs 'label' \\(str\\), got 3"):
        control.check_request({"cmd": "lap_start", "label": 3})
    parser = build_parser()
    assert parser.parse_args(["ctl", "lap-start"]).ctl_command is extra
    assert parser.parse_args(["ctl", "lap-start", "x"]).label == "x"
    args = parser.parse_args(["ctl", "record-start", "a.armcap"])
    assert args.ctl_command.name == "record_start" and args.file == "a.armcap"


@pytest.mark.parametrize("frames, match", [
    ([b"\xc1not msgpack"], "not a msgpack"),
    ([msgpack.packb([1, 2])], "expected a msgpack map"),
    ([msgpack.packb({"command": "status"})], "without a \"cmd\""),
    ([msgpack.packb({"cmd": "launch"})], "unknown command 'launch'"),
    ([msgpack.packb({"cmd": "load_calibration"})], "needs 'path'"),
    ([msgpack.packb({"cmd": "marker", "label": 3})], "needs 'label'"),
    ([msgpack.packb({"cmd": "tare", "now": True})], "unknown argument"),
    ([msgpack.packb({"cmd": "status"}), b"x"], "one frame"),
])
def test_malformed_request_gets_error_reply(ctx, served, frames, match):
    reply = raw_request(ctx, served.endpoint, frames)
    assert reply["ok"] is False and match in reply["error"]
    assert served.calls == []
    assert control.request(served.endpoint, "status", context=ctx)["ok"]   # still serving


def test_handler_errors_are_replies(ctx, served):
    with pytest.raises(control.ControlError, match="missing.json: cannot read"):
        control.request(served.endpoint, "load_calibration", path="missing.json", context=ctx)
    with pytest.raises(control.ControlError, match="internal error: RuntimeError: boom"):
        control.request(served.endpoint, "marker", label="bug", context=ctx)
    assert control.request(served.endpoint, "status", context=ctx)["ok"]


def test_request_times_out_without_daemon(ctx):
    s = ctx.socket(zmq.REP)          # bound, never answers
    s.setsockopt(zmq.LINGER, 0)
    port = s.bind_to_random_port("tcp://127.0.0.1")
    try:
        with pytest.raises(control.ControlError, match="no reply from the daemon"):
            control.request(f"tcp://127.0.0.1:{port}", "status", timeout=0.2, context=ctx)
    finally:
        s.close()


def test_sd_notifier_abstract_socket_and_absent():
    import os
    import socket

    from armcapd.sdnotify import Notifier

    name = f"armcapd-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "5000000",
                      "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_s == 5.0
        n.notify(ready=1, status="up")
        assert s.recv(100) == b"READY=1\nSTATUS=up"
        n.close()
    finally:
        s.close()
    off = Notifier({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"})
    assert not off.enabled and off.watchdog_s is None
    off.notify(ready=1)      # no socket: nothing to do, no error


def test_wait_meta_gives_up_while_poses_flow(ctx):
    p = Publisher(ANY, context=ctx)          # no meta to give
    try:
        with Subscriber(p.last_endpoint, context=ctx) as sub:
            assert pump(p, lambda: p.subscribers == 1 and p.wanted(messages.POSE))   # granted
            for k in range(20):
                p.send_many(messages.POSE, packing.pack_poses(100 * k, np.zeros(100), 0, rows(100)))
            assert sub.sock.poll(30000)      # poses are waiting (not read): they flow
            t0 = time.monotonic()
            assert sub.wait_meta(timeout=0.2) is None
            assert time.monotonic() - t0 < 2.0 and sub.received > 0
    finally:
        p.close()


def test_unknown_topic_is_a_clear_error(ctx):
    with pytest.raises(ArmcapError, match="unknown topic.*poses.*known: pose, imu, status, meta"):
        Subscriber("tcp://127.0.0.1:1", topics=("poses",), context=ctx)
