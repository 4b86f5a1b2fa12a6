"""The serial driver through a real pseudo-terminal against the emulator (a subprocess), and
through a pyserial socket:// URL against a real TCP server. Ground truth: the emulator's ramp
(counts are a known function of the sample number) and its own log of the faults it injected."""

import json
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from armcapd import config, wire
from armcapd.errors import ConfigError
from armcapd.drivers import base
from link_checks import check_exact, collect, driver_config, ramp, seqs

ROOT = Path(__file__).resolve().parents[1]
EMULATOR = ROOT / "scripts" / "emulator.py"
WRAP_START = wire.SEQ_MODULUS - 700          # the 32-bit counter wraps 0.7 s into each run



def make_config(**options):
    return driver_config("serial", **options)


class Emulator:
    """scripts/emulator.py as a subprocess: its pty path, its events, commands on stdin."""

    def __init__(self, link, *args):
        self.proc = subprocess.Popen(
            [sys.executable, str(EMULATOR), "--link", str(link), "--start-seq", str(WRAP_START), *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.path = self.proc.stdout.readline().strip()
        self.events: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.events.put(json.loads(line))

    def send(self, command):
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def wait_event(self, kind, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if ev["event"] == kind:
                return ev
        raise AssertionError(f"no {kind!r} event from the emulator")

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(10)


@pytest.fixture
def emu(tmp_path):
    e = Emulator(tmp_path / "ttyEMU")
    yield e
    e.close()





def test_clean_stream_is_exact_and_contiguous_across_the_wrap(emu):
    drv = base.open_driver(make_config(port=emu.path))
    try:
        t_before = time.monotonic_ns()
        blocks = collect(drv, 1.5, [])
        t_after = time.monotonic_ns()
    finally:
        drv.close()
    check_exact(blocks)
    s = seqs(blocks)
    assert np.all(np.diff(s) == 1), "a clean stream has no gaps"
    assert s[0] < wire.SEQ_MODULUS < s[-1], "the 32-bit counter wrapped and was extended"
    assert len(s) > 1000
    assert drv.stats.gaps == 0 and drv.stats.lost == 0 and drv.stats.checksum_errors == 0
    t = np.array([b.t_mono_ns for b in blocks])
    assert np.all(np.diff(t) >= 0) and t_before <= t[0] and t[-1] <= t_after


@pytest.mark.parametrize("fault", ["garbage", "drop", "flip"])
def test_byte_fault_costs_exactly_the_damaged_frame(emu, fault):
    drv = base.open_driver(make_config(port=emu.path))
    try:
        blocks = collect(drv, 0.3, [])
        emu.send(f"{fault} {3 if fault == 'flip' else ''}")
        ev = emu.wait_event("fault")
        collect(drv, 0.5, blocks)
    finally:
        drv.close()
    check_exact(blocks)
    s = seqs(blocks)
    assert ev["kind"] == fault
    assert ev["seq"] not in s, "the damaged frame must not be passed on"
    assert ev["seq"] + 1 in s, "recovered at the next intact frame"
    assert np.all(np.diff(s[s < ev["seq"]]) == 1) and np.all(np.diff(s[s > ev["seq"]]) == 1)
    assert drv.stats.gaps == 1 and drv.stats.lost == 1
    assert drv.stats.checksum_errors >= 1


def test_stall_loses_nothing_and_bursts(emu):
    drv = base.open_driver(make_config(port=emu.path))
    try:
        blocks = collect(drv, 0.3, [])
        emu.send("stall 0.4")
        collect(drv, 1.0, blocks)
    finally:
        drv.close()
    check_exact(blocks)
    assert np.all(np.diff(seqs(blocks)) == 1)
    assert drv.stats.gaps == 0 and drv.stats.checksum_errors == 0
    t = np.array([b.t_mono_ns for b in blocks])
    assert np.diff(t).max() >= 0.35e9, "the stall shows as a hole in the arrival times"
    assert max(len(b) for b in blocks) > 10, "the backlog arrives as a burst"


def test_hangup_disconnects_reconnects_with_backoff_and_keeps_numbering(emu):
    drv = base.open_driver(make_config(port=emu.path, backoff_s=0.05, backoff_max_s=0.2))
    states = []
    try:
        blocks = collect(drv, 0.3, [])
        n_before = len(blocks)
        emu.send("hangup 1.0")
        collect(drv, 2.5, blocks, states)       # no exception escapes recv
    finally:
        drv.close()
    check_exact(blocks)                          # numbering after the reconnect is the device's
    assert "disconnected" in states and states[-1] == "connected"
    assert drv.stats.reconnects == 1
    assert "No such file" in drv.stats.extra["last_error"], "reopen attempts failed while unplugged"
    after = blocks[n_before:]
    assert seqs(after)[-1] - seqs(blocks[:n_before])[-1] > 2000, "samples flow again after re-plug"
    assert drv.stats.extra["lost_while_disconnected"] >= 900   # ~1 s at 1000 Hz was unplugged
    s = seqs(blocks)                             # the status tells what the stream is missing
    assert drv.stats.gaps == 1 and drv.stats.lost == s[-1] - s[0] + 1 - len(s)
    assert drv.stats.lost == drv.stats.extra["lost_while_disconnected"]


def test_open_missing_port_is_a_clear_error(tmp_path):
    missing = tmp_path / "ttyNONE"
    with pytest.raises(base.DriverError, match="ttyNONE"):
        base.open_driver(make_config(port=str(missing)))


def test_bad_options_are_named_by_the_config_and_by_the_driver():
    cases = [({"port": "loop://", "speed": 9600}, "speed: unknown option"),
             ({}, "port: required"),
             ({"port": "loop://", "baudrate": "fast"}, r"baudrate: expected a positive integer, got a string \('fast'\)"),
             ({"port": "loop://", "baudrate": 0}, "baudrate: expected a positive integer, got 0"),
             ({"port": "loop://", "backoff_s": float("nan")}, "backoff_s: expected a positive number")]
    serial_cls = base.get_driver_class("serial")
    for options, match in cases:
        with pytest.raises(ConfigError, match="driver.options." + match):
            make_config(**options)
        with pytest.raises(base.DriverError, match="driver 'serial': option " + match):
            serial_cls(config.load_default(), **options)


def test_socket_url_and_peer_closing():
    """A pyserial URL (socket://) works the same, a burst read in chunks (not byte by byte:
    in_waiting is 0 or 1 there); the peer closing is a disconnect."""
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    n = 300

    def serve():
        conn, _ = server.accept()
        with conn:
            time.sleep(0.2)   # pyserial's socket:// open() ends by discarding what has arrived
            conn.sendall(b"".join(wire.encode_frame(s, ramp(s, 1)) for s in range(n)))
            time.sleep(0.3)

    threading.Thread(target=serve, daemon=True).start()
    drv = base.open_driver(make_config(port=f"socket://127.0.0.1:{port}", backoff_s=5.0))
    states = []
    try:
        blocks = collect(drv, 1.0, [], states)
    finally:
        drv.close()
        server.close()
    check_exact(blocks)
    assert seqs(blocks).tolist() == list(range(n))
    assert len(blocks) <= n // 10   # the burst read in chunks (frames read together: one block)
    assert states[-1] == "disconnected"


def test_list_devices_shape():
    for d in base.get_driver_class("serial").list_devices():
        assert set(d) == {"port"} and d["port"] and "description" in d.info


def test_a_listed_pty_opens_as_listed(emu):
    """list_devices() -> Driver(config, **device): the round trip opens the emulator's pty."""
    found = base.get_driver_class("serial").list_devices(also=[emu.path, "/nonexistent*"])
    mine = [d for d in found if d["port"] == emu.path]
    assert mine == [{"port": emu.path}] and mine[0].info == {"description": "terminal"}
    drv = base.get_driver_class("serial")(config.load_default(), **mine[0]).open()
    try:
        blocks = collect(drv, 0.5, [])
    finally:
        drv.close()
    check_exact(blocks)
    assert sum(len(b) for b in blocks) > 100


@pytest.mark.parametrize("source", ["scenario", "dump"])
def test_emulator_plays_the_synthetic_rig_or_a_dump(tmp_path, source):
    from armcapd import dumps
    from armcapd.sim import synthesize
    if source == "scenario":
        truth = synthesize("paper", 0).counts
        args = ["--scenario", "paper", "--seed", "0"]
    else:
        cfg = config.load_default()
        truth = np.random.default_rng(5).integers(0, 65536, (700, cfg.n_channels), dtype=np.uint16)
        path = tmp_path / "played.armcap"
        dumps.write(path, dumps.make_header(cfg, "test"), np.arange(len(truth)), truth)
        args = ["--dump", str(path)]
    emu = Emulator(tmp_path / "ttySRC", *args)
    try:
        drv = base.open_driver(make_config(port=emu.path))
        blocks = collect(drv, 1.0, [])
        drv.close()
    finally:
        emu.close()
    assert sum(len(b) for b in blocks) > 500
    for b in blocks:           # sample seq is row (seq - start) of the source, looped
        rows = (np.arange(b.seq0, b.seq0 + len(b)) - WRAP_START) % len(truth)
        np.testing.assert_array_equal(b.counts, truth[rows])
