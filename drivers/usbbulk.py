"""The USB driver: a converter whose bulk-IN endpoint carries docs/wire-protocol.md frames.

Options (``[driver.options]``): ``vid``, ``pid`` (integers, e.g. ``0x1209``, or hex strings
``"1209"``), ``serial_number`` (the device's serial-number string; unset: the first matching
device), ``endpoint`` (bulk-IN address, default ``0x81``), ``interface`` (default 0),
``read_size`` (bytes per bulk read, default 4096), plus ``backoff_s`` / ``backoff_max_s``.
From Python, ``backend`` passes a pyusb backend object (``usb.backend.IBackend``) instead of
libusb's; without one and without libusb installed, opening fails with a DriverError that says so.
"""

from __future__ import annotations

import usb.backend
import usb.backend.libusb0
import usb.backend.libusb1
import usb.backend.openusb
import usb.core
import usb.util

from armcapd.drivers.base import DriverError
from armcapd.drivers.framed import FramedDriver, LinkLost

#: VID/PID of armcapd's converter firmware (the pid.codes test PID until a board has its own)
DEFAULT_VID, DEFAULT_PID = 0x1209, 0x0001
KNOWN_IDS = {(DEFAULT_VID, DEFAULT_PID)}

NO_BACKEND = ("no USB backend: libusb is not installed or not found (install libusb-1.0, "
              "e.g. 'apt-get install libusb-1.0-0')")


def system_backend():
    """libusb-1.0, libusb-0.1 or OpenUSB, whichever loads; DriverError when none does."""
    for module in (usb.backend.libusb1, usb.backend.libusb0, usb.backend.openusb):
        backend = module.get_backend()
        if backend is not None:
            return backend
    raise DriverError(f"driver 'usb': {NO_BACKEND}")


def _usb_id(name, value) -> int:
    if isinstance(value, str):
        try:
            value = int(value, 16)
        except ValueError:
            raise DriverError(f"driver 'usb': option {name} must be a 16-bit id, "
                              f"e.g. 0x1209 or \"1209\", got {value!r}") from None
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 0xFFFF:
        raise DriverError(f"driver 'usb': option {name} must be a 16-bit id, got {value!r}")
    return value


def _serial_of(dev) -> str | None:
    try:
        return usb.util.get_string(dev, dev.iSerialNumber)
    except (usb.core.USBError, ValueError, NotImplementedError):
        return None


class UsbDriver(FramedDriver):
    name = "usb"
    OPTIONS = {"vid": DEFAULT_VID, "pid": DEFAULT_PID, "serial_number": None, "endpoint": 0x81,
               "interface": 0, "read_size": 4096, "backend": None}

    def __init__(self, config, **options):
        super().__init__(config, **options)
        o = self.opt
        self.vid, self.pid = _usb_id("vid", o["vid"]), _usb_id("pid", o["pid"])
        if o["serial_number"] is not None and not isinstance(o["serial_number"], str):
            raise DriverError(f"driver 'usb': option serial_number must be a string, "
                              f"got {o['serial_number']!r}")
        for key, lo, hi in (("endpoint", 0x81, 0x8F), ("interface", 0, 255), ("read_size", 64, 1 << 20)):
            v = o[key]
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise DriverError(f"driver 'usb': option {key} must be an integer in "
                                  f"{lo:#x}..{hi:#x}, got {v!r}")
        if o["backend"] is not None and not isinstance(o["backend"], usb.backend.IBackend):
            raise DriverError("driver 'usb': option backend must be a usb.backend.IBackend")
        self._dev = None

    @property
    def _wanted(self) -> str:
        sn = self.opt["serial_number"]
        return f"{self.vid:04x}:{self.pid:04x}" + (f" with serial number {sn!r}" if sn else "")

    def _connect(self):
        backend = self.opt["backend"] or system_backend()
        sn = self.opt["serial_number"]
        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=backend,
                                custom_match=None if sn is None else (lambda d: _serial_of(d) == sn))
        except usb.core.USBError as e:
            raise DriverError(f"driver 'usb': cannot enumerate USB devices: {e}") from None
        if dev is None:
            raise DriverError(f"driver 'usb': no USB device {self._wanted}")
        intf, ep = self.opt["interface"], self.opt["endpoint"]
        try:
            try:
                if dev.is_kernel_driver_active(intf):
                    dev.detach_kernel_driver(intf)
            except NotImplementedError:
                pass
            dev.set_configuration()
            usb.util.claim_interface(dev, intf)
            endpoints = [e.bEndpointAddress for e in dev.get_active_configuration()[(intf, 0)]]
        except (usb.core.USBError, KeyError) as e:
            usb.util.dispose_resources(dev)
            raise DriverError(f"driver 'usb': cannot claim interface {intf} of {self._wanted}: {e}") from None
        if ep not in endpoints:
            usb.util.dispose_resources(dev)
            raise DriverError(f"driver 'usb': {self._wanted} interface {intf} has no endpoint "
                              f"{ep:#04x} (it has {', '.join(f'{a:#04x}' for a in endpoints)})")
        self._dev = dev

    def _disconnect(self):
        dev, self._dev = self._dev, None
        if dev is not None:
            try:
                usb.util.dispose_resources(dev)
            except usb.core.USBError:
                pass

    def _read(self, timeout):
        try:
            data = self._dev.read(self.opt["endpoint"], self.opt["read_size"],
                                  timeout=max(1, int(timeout * 1000)))
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as e:
            raise LinkLost(e) from None
        return data.tobytes()

    @classmethod
    def list_devices(cls, backend=None, ids=None) -> list[dict]:
        """USB devices with a known (or one of ``ids``) VID/PID pair."""
        wanted = set(KNOWN_IDS) | set(ids or ())
        backend = backend or system_backend()
        try:
            devs = usb.core.find(find_all=True, backend=backend,
                                 custom_match=lambda d: (d.idVendor, d.idProduct) in wanted)
            return [{"vid": f"0x{d.idVendor:04x}", "pid": f"0x{d.idProduct:04x}",
                     "serial_number": _serial_of(d) or "", "bus": d.bus, "address": d.address}
                    for d in devs]
        except usb.core.USBError as e:
            raise DriverError(f"driver 'usb': cannot enumerate USB devices: {e}") from None
