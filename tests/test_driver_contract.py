"""The driver contract, run against every built-in driver.

To add a driver: write one factory ``make(tmp_path, hole) -> Driver`` (not yet opened) and
append it to ``FACTORIES`` under a name. With ``hole == 0`` the driver's source must be clean
(contiguous seq); with ``hole > 0`` it must deliver one sequence hole of exactly ``hole``
samples after at least 50 samples (e.g. the serial emulator drops that many samples' frames, the
virtual USB backend skips that many); a source that cannot have holes is listed in ``NO_HOLES``. A factory should
run its source fast (speed max or a fast emulator) and end or keep producing for >= 2000 samples.

Contract: open/close and the context manager; ``recv(timeout)`` returns a Block or None within
the timeout (plus slack); counts are uint16 (n, config channels); seq is contiguous for a clean
source; t_mono_ns is non-decreasing and close to time.monotonic_ns(); a hole is reported in the
stats (gaps == 1, lost == its size); ``list_devices()`` returns Devices whose keys are declared
options with valid values; the state is a DriverState whose value is the status string.
"""

import json
import time

import msgpack
import numpy as np
import pytest

from armcapd import config, dumps
from armcapd.drivers.base import Block, Device, DriverState, EndOfStream, get_driver_class

CFG = config.load_default()
SLACK_S = 0.25


def _sim_synthetic(tmp_path, hole):
    return get_driver_class("sim")(CFG, source="synthetic", scenario="paper", seed=0, speed="max")


def _replay_file(tmp_path, hole, ext):
    rng = np.random.default_rng(11)
    counts = rng.integers(0, 65536, (2500, CFG.n_channels), dtype=np.uint16)
    seq = np.arange(2500, dtype=np.int64)
    if hole:
        seq[100:] += hole
    p = tmp_path / f"contract-hole{hole}{ext}"
    if not p.exists():
        dumps.write(p, dumps.make_header(CFG, "test"), seq, counts)
    return get_driver_class("sim")(CFG, source=str(p), speed="max")


FACTORIES = {
    "sim-synthetic": _sim_synthetic,
    "sim-replay-native": lambda tmp_path, hole: _replay_file(tmp_path, hole, ".armcap"),
    "sim-replay-csv": lambda tmp_path, hole: _replay_file(tmp_path, hole, ".csv"),
}


def _emulator():
    """scripts/emulator.py as a module (the pty emulator and the virtual USB backend)."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "scripts" / "emulator.py"
    spec = importlib.util.spec_from_file_location("armcapd_emulator", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fast_source(emu, hole):
    """10 kHz in frames of 10 samples (fast); a hole = samples the device never sends."""
    src = emu.FrameSource(n_channels=CFG.n_channels, rate_hz=10_000, samples_per_frame=10)
    if hole:
        src.inject("skip", hole, at_seq=1000)
    return src


def _serial_pty(tmp_path, hole):
    """The serial driver on a real pty, the emulator running in a thread from open to close."""
    emu = _emulator()
    pty = emu.PtyEmulator(_fast_source(emu, hole), tmp_path / f"tty{len(list(tmp_path.iterdir()))}")

    class SerialOnPty(get_driver_class("serial")):
        def _open(self):
            pty.start()
            super()._open()

        def _close(self):
            super()._close()
            pty.stop()

    return SerialOnPty(CFG, port=pty.path)


def _usb_virtual(tmp_path, hole):
    """The USB driver on scripts/emulator.py's virtual pyusb backend (a modelled device)."""
    emu = _emulator()
    bus = emu.VirtualUsbBackend(_fast_source(emu, hole))

    class UsbOnVirtualBus(get_driver_class("usb")):
        @classmethod
        def list_devices(cls):
            return super().list_devices(backend=bus)

    return UsbOnVirtualBus(CFG, backend=bus)


FACTORIES["serial-pty"] = _serial_pty
FACTORIES["usb-virtual"] = _usb_virtual


#: sources that cannot deliver a sequence hole (the synthetic rig is generated, never lost)
NO_HOLES = {"sim-synthetic"}


@pytest.fixture(params=sorted(FACTORIES))
def make(request, tmp_path):
    return lambda hole=0: FACTORIES[request.param](tmp_path, hole)


@pytest.fixture(params=sorted(set(FACTORIES) - NO_HOLES))
def make_with_hole(request, tmp_path):
    return lambda hole: FACTORIES[request.param](tmp_path, hole)


def _take(drv, n_samples, timeout=1.0):
    blocks = []
    while sum(len(b) for b in blocks) < n_samples:
        try:
            b = drv.recv(timeout)
        except EndOfStream:
            break
        if b is not None:
            blocks.append(b)
    return blocks


def test_open_close_and_context_manager(make):
    drv = make()
    assert drv.open() is drv and drv.stats.state == "connected"
    drv.close()
    assert drv.stats.state == "closed"
    drv.close()                                    # closing twice is harmless
    with make() as drv2:
        assert drv2.stats.state == "connected"
        assert isinstance(drv2.recv(1.0), Block)
    assert drv2.stats.state == "closed"


def test_blocks_are_well_formed_and_contiguous(make):
    with make() as drv:
        blocks = _take(drv, 2000)
        after = time.monotonic_ns()
    assert sum(len(b) for b in blocks) >= 2000
    nch = CFG.n_channels
    for b in blocks:
        assert b.counts.dtype == np.uint16 and b.counts.ndim == 2 and b.counts.shape[1] == nch
        assert len(b) >= 1
    seq0 = np.array([b.seq0 for b in blocks])
    lens = np.array([len(b) for b in blocks])
    np.testing.assert_array_equal(seq0[1:], seq0[:-1] + lens[:-1])
    mono = np.array([b.t_mono_ns for b in blocks])
    assert np.all(np.diff(mono) >= 0)
    assert after - 10e9 < mono[0] <= mono[-1] <= after
    assert drv.stats.gaps == 0 and drv.stats.lost == 0
    assert drv.stats.samples == lens.sum() and drv.stats.blocks == len(blocks)


def test_recv_honours_its_timeout(make):
    with make() as drv:
        for timeout in (0.0, 0.01, 0.1):
            t = time.monotonic()
            b = drv.recv(timeout)
            assert time.monotonic() - t <= timeout + SLACK_S
            assert b is None or isinstance(b, Block)


def test_a_hole_is_reported(make_with_hole):
    drv = make_with_hole(37)
    with drv:
        blocks = _take(drv, 2000)
    assert drv.stats.gaps == 1 and drv.stats.lost == 37
    seq0 = np.array([b.seq0 for b in blocks])
    lens = np.array([len(b) for b in blocks])
    jumps = seq0[1:] - (seq0[:-1] + lens[:-1])
    assert sorted(jumps[jumps != 0]) == [37]


def test_list_devices_returns_declared_options(make):
    cls = type(make())
    devices = cls.list_devices()
    assert isinstance(devices, list) and devices and all(isinstance(d, Device) for d in devices)
    for d in devices:
        assert set(d) <= set(cls.OPTIONS), d
        for key, value in d.items():
            cls.OPTIONS[key].check(value)          # raises if the listed value is not valid


def test_state_is_an_enum_with_the_status_strings(make):
    drv = make()
    assert drv.stats.state is DriverState.CLOSED and drv.stats.state == "closed"
    with drv:
        assert drv.stats.state is DriverState.CONNECTED
        assert msgpack.unpackb(msgpack.packb({"state": drv.stats.state})) == {"state": "connected"}
        assert json.dumps(drv.stats.state) == '"connected"' and f"{drv.stats.state}" == "connected"


def test_every_listed_scenario_opens_as_listed():
    """The sim driver's list_devices() -> SimDriver(config, **device) -> the scenario's samples."""
    from armcapd.sim import SCENARIOS, synthesize
    devices = get_driver_class("sim").list_devices()
    assert [d["scenario"] for d in devices] == list(SCENARIOS)
    for d in devices:
        with get_driver_class("sim")(CFG, speed="max", **d) as drv:
            block = drv.recv(5.0)
        truth = synthesize(d["scenario"], 0, config=CFG).counts
        np.testing.assert_array_equal(block.counts, truth[:len(block)])


def test_time_base_counts_samples_at_the_rate(make):
    with make() as drv:
        blocks = _take(drv, 300)
        t = np.concatenate([b.times() for b in blocks])
    assert t.dtype == np.float64
    np.testing.assert_allclose(np.diff(t), 1.0 / CFG.rate_hz, rtol=1e-9)
    assert blocks[0].clock.t_of(blocks[0].seq0) == t[0]


def _run_args(*argv):
    from armcapd.cli import build_parser
    from armcapd.cli.run import driver_choice
    return driver_choice(build_parser().parse_args(["run", *argv]))


def test_the_command_line_picks_the_driver_and_types_its_options():
    assert _run_args() == (None, {}, None)
    assert _run_args("--driver", "serial", "-o", "port=/dev/ttyACM0", "-o", "baudrate=115200",
                     "-o", "backoff_s=0.5") == ("serial", {"port": "/dev/ttyACM0", "baudrate": 115200,
                                                           "backoff_s": 0.5}, None)
    assert _run_args("--driver", "usb", "-o", "vid=1209", "-o", "endpoint=0x82") == (
        "usb", {"vid": 0x1209, "endpoint": 0x82}, None)
    # --replay FILE is the sim driver's source option; its flags are the sim driver's options
    assert _run_args("--replay", "a.armcap", "--speed", "max", "--loop", "-o", "block=7") == (
        "sim", {"block": 7, "speed": "max", "loop": True}, "a.armcap")
    assert _run_args("--driver", "sim", "-o", "source=a.armcap", "-o", "start=1.5") == (
        "sim", {"start": 1.5}, "a.armcap")
    assert _run_args("-o", "scenario=fast", "-o", "seed=3") == (None, {"scenario": "fast", "seed": 3}, None)


@pytest.mark.parametrize("argv,message", [
    (["--driver", "serial", "-o", "baudrate=fast"],
     "driver 'serial': -o baudrate=fast: option baudrate: expected a positive integer, got 'fast'"),
    (["--driver", "sim", "-o", "loop=maybe"], "option loop: expected true or false, got 'maybe'"),
    (["--driver", "sim", "-o", "speed"], "-o 'speed': expected KEY=VALUE"),
    (["--driver", "usb", "-o", "colour=red"], "unknown option 'colour'"),
    (["--driver", "nosuch"], "unknown driver 'nosuch'"),
    (["--driver", "usb", "--replay", "a.armcap"], "--replay is the sim driver's source option"),
    (["--replay", "a.armcap", "--speed", "2", "-o", "speed=3"], "--speed and -o speed=...: say it once"),
    (["--speed", "2"], "--speed: only with --replay FILE"),
])
def test_a_bad_driver_choice_is_one_clear_error(argv, message):
    from armcapd.errors import ArmcapError
    with pytest.raises(ArmcapError) as e:
        _run_args(*argv)
    assert message in str(e.value) and "\n" not in str(e.value)
