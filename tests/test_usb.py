"""The USB driver through a virtual pyusb backend (scripts/emulator.py's VirtualUsbBackend, a real
usb.backend.IBackend modelling the device), with VID/PID/serial number from the config; and the
clear error on a machine without libusb. Ground truth: the emulator's ramp and its fault log."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import usb.backend.libusb0
import usb.backend.libusb1
import usb.backend.openusb

from armcapd import config
from armcapd.drivers import base
from armcapd.errors import ConfigError
from link_checks import check_exact, collect, driver_config, seqs

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("emulator", ROOT / "scripts" / "emulator.py")
emulator = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(emulator)

VID, PID, SN = 0x1209, 0x0001, "ARM0042"
HAVE_LIBUSB = any(m.get_backend() is not None
                  for m in (usb.backend.libusb1, usb.backend.libusb0, usb.backend.openusb))



def make_config(**options):
    return driver_config("usb", **options)


def device(samples_per_frame=1, **kw):
    src = emulator.FrameSource(n_channels=32, start_seq=100, samples_per_frame=samples_per_frame)
    return emulator.VirtualUsbBackend(src, vid=VID, pid=PID, serial_number=SN, **kw)


def open_usb(backend, **options):
    opts = {"vid": VID, "pid": PID, "serial_number": SN, "endpoint": 0x81, **options}
    return base.open_driver(make_config(**opts), backend=backend)





@pytest.mark.parametrize("k", [1, 8])
def test_stream_is_exact_and_contiguous(k):
    be = device(samples_per_frame=k)
    drv = open_usb(be)
    try:
        blocks = collect(drv, 1.0, [])
    finally:
        drv.close()
    check_exact(blocks)
    s = seqs(blocks)
    assert np.all(np.diff(s) == 1) and s[0] == 100 and len(s) > 800
    assert drv.stats.gaps == 0 and drv.stats.checksum_errors == 0 and drv.stats.state == "closed"


def test_device_is_chosen_by_vid_pid_and_serial_number():
    be = device()
    with pytest.raises(base.DriverError, match="serial number 'OTHER'"):
        open_usb(be, serial_number="OTHER")
    with pytest.raises(base.DriverError, match="no USB device 1209:0002"):
        open_usb(be, pid=0x0002)
    with pytest.raises(base.DriverError, match="no endpoint 0x82"):
        open_usb(be, endpoint=0x82)
    open_usb(be, vid="1209", pid="0x0001").close()      # hex strings as lsusb shows them


def test_bad_options_are_named_by_the_config_and_by_the_driver():
    cases = [({"product": 1}, "product: unknown option"),
             ({"vid": "zz"}, r"vid: expected an integer \(or a hexadecimal string\) in 0x0..0xffff, got a string"),
             ({"pid": 0x10000}, "pid: expected .* in 0x0..0xffff, got 65536"),
             ({"endpoint": 0x01}, "endpoint: expected .* in 0x81..0x8f, got 1"),
             ({"serial_number": 42}, "serial_number: expected a string, got an integer")]
    for options, match in cases:
        with pytest.raises(ConfigError, match="driver.options." + match):
            make_config(**options)
        with pytest.raises(base.DriverError, match="driver 'usb': option " + match):
            base.get_driver_class("usb")(config.load_default(), backend=device(), **options)


@pytest.mark.parametrize("fault", ["garbage", "drop", "flip"])
def test_byte_fault_costs_exactly_the_damaged_frame(fault):
    be = device()
    drv = open_usb(be)
    try:
        blocks = collect(drv, 0.2, [])
        be.inject(fault)
        collect(drv, 0.3, blocks)
    finally:
        drv.close()
    ev = [e for e in be.source.events if e["event"] == "fault"]
    assert len(ev) == 1 and ev[0]["kind"] == fault
    check_exact(blocks)
    s = seqs(blocks)
    assert ev[0]["seq"] not in s and ev[0]["seq"] + 1 in s
    assert drv.stats.gaps == 1 and drv.stats.lost == 1 and drv.stats.checksum_errors >= 1


def test_device_fifo_overflow_is_a_reported_gap():
    be = device()
    drv = open_usb(be)
    try:
        blocks = collect(drv, 0.2, [])
        be.inject("skip", 37)
        collect(drv, 0.3, blocks)
    finally:
        drv.close()
    check_exact(blocks)
    assert drv.stats.gaps == 1 and drv.stats.lost == 37 and drv.stats.checksum_errors == 0


def test_stall_loses_nothing():
    be = device()
    drv = open_usb(be)
    try:
        blocks = collect(drv, 0.2, [])
        be.inject("stall", 0.3)
        collect(drv, 0.6, blocks)
    finally:
        drv.close()
    check_exact(blocks)
    assert np.all(np.diff(seqs(blocks)) == 1) and drv.stats.gaps == 0
    assert np.diff([b.t_mono_ns for b in blocks]).max() >= 0.25e9


def test_unplug_and_replug():
    be = device()
    drv = open_usb(be, backoff_s=0.02, backoff_max_s=0.1)
    states = []
    try:
        blocks = collect(drv, 0.2, [])
        n_before = len(blocks)
        be.unplug()
        collect(drv, 0.4, blocks, states)
        assert states[-1] == "disconnected" and drv.stats.reconnects == 0
        assert "no USB device" in drv.stats.extra["last_error"]
        be.replug()
        collect(drv, 0.4, blocks, states)
        be.inject("hangup", 0.3)                   # a second unplug, timed by the model
        collect(drv, 0.8, blocks, states)
    finally:
        drv.close()
    check_exact(blocks)                            # the device's numbering is kept across
    assert states[-1] == "connected" and drv.stats.reconnects == 2
    assert len(blocks) > n_before
    assert drv.stats.extra["lost_while_disconnected"] >= be.unsent * 0.9
    s = seqs(blocks)                               # the status tells what the stream is missing
    assert drv.stats.gaps == 2 and drv.stats.lost == s[-1] - s[0] + 1 - len(s)
    assert drv.stats.lost == drv.stats.extra["lost_while_disconnected"]


@pytest.mark.skipif(HAVE_LIBUSB, reason="libusb is installed here")
def test_no_libusb_is_a_clear_error():
    with pytest.raises(base.DriverError, match="libusb"):
        base.open_driver(make_config(vid=VID, pid=PID))
    r = subprocess.run([sys.executable, "-m", "armcapd", "devices"], capture_output=True, text=True)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    assert "usb: unavailable" in r.stdout and "libusb" in r.stdout


def test_list_devices_on_the_virtual_bus_opens_what_it_lists():
    be = device()
    usb_cls = base.get_driver_class("usb")
    found = usb_cls.list_devices(backend=be)
    assert found == [{"vid": "0x1209", "pid": "0x0001", "serial_number": SN}]
    assert found[0].info == {"bus": 1, "address": 2}
    drv = usb_cls(config.load_default(), backend=be, **found[0]).open()      # the round trip
    try:
        blocks = collect(drv, 0.3, [])
    finally:
        drv.close()
    check_exact(blocks)
    assert sum(len(b) for b in blocks) > 50
    be.unplug()
    assert usb_cls.list_devices(backend=be) == []
