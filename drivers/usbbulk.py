"""The USB driver: a converter whose bulk-IN endpoint carries docs/wire-protocol.md frames.

Options: see :attr:`UsbDriver.OPTIONS` (``armcapd devices --options`` lists them). From Python,
the keyword ``backend`` (not an option: an object) passes a pyusb backend
(``usb.backend.IBackend``) instead of libusb's; without one and without libusb installed,
opening fails with a DriverError that says so.
"""

from __future__ import annotations

import usb.backend
import usb.backend.libusb0
import usb.backend.libusb1
import usb.backend.openusb
import usb.core
import usb.util

from armcapd.drivers.base import Device, DriverError
from armcapd.drivers.framed import FramedDriver, LinkLost
from armcapd.drivers.options import Option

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


def _serial_of(dev) -> str | None:
    try:
        return usb.util.get_string(dev, dev.iSerialNumber)
    except (usb.core.USBError, ValueError, NotImplementedError):
        return None


class UsbDriver(FramedDriver):
    name = "usb"
    OPTIONS = {
        "vid": Option(int, DEFAULT_VID, "", "USB vendor id (0x1209, or as lsusb shows it: \"1209\")",
                      minimum=0, maximum=0xFFFF, hex=True),
        "pid": Option(int, DEFAULT_PID, "", "USB product id", minimum=0, maximum=0xFFFF, hex=True),
        "serial_number": Option(str, None, "", "the device's serial-number string (unset: the "
                                "first device with vid and pid)"),
        "endpoint": Option(int, 0x81, "", "bulk-IN endpoint address", minimum=0x81, maximum=0x8F,
                           hex=True),
        "interface": Option(int, 0, "", "the interface claimed", minimum=0, maximum=255),
        "read_size": Option(int, 4096, "bytes", "bytes asked for per bulk read", minimum=64,
                            maximum=1 << 20),
        **FramedDriver.OPTIONS,
    }

    def __init__(self, config, backend=None, **options):
        super().__init__(config, **options)
        if backend is not None and not isinstance(backend, usb.backend.IBackend):
            raise DriverError("driver 'usb': backend must be a usb.backend.IBackend")
        self.backend = backend
        self.vid, self.pid = self.options["vid"], self.options["pid"]
        self._dev = None

    @property
    def _wanted(self) -> str:
        sn = self.options["serial_number"]
        return f"{self.vid:04x}:{self.pid:04x}" + (f" with serial number {sn!r}" if sn else "")

    def _connect(self):
        backend = self.backend or system_backend()
        sn = self.options["serial_number"]
        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=backend,
                                custom_match=None if sn is None else (lambda d: _serial_of(d) == sn))
        except usb.core.USBError as e:
            raise DriverError(f"driver 'usb': cannot enumerate USB devices: {e}") from None
        if dev is None:
            raise DriverError(f"driver 'usb': no USB device {self._wanted}")
        intf, ep = self.options["interface"], self.options["endpoint"]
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
            data = self._dev.read(self.options["endpoint"], self.options["read_size"],
                                  timeout=max(1, int(timeout * 1000)))
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as e:
            raise LinkLost(e) from None
        return data.tobytes()

    @classmethod
    def list_devices(cls, backend=None, ids=None) -> list[Device]:
        """USB devices with a known (or one of ``ids``) VID/PID pair: ``vid``, ``pid`` and,
        where the device has one, ``serial_number``; its bus and address as info."""
        wanted = set(KNOWN_IDS) | set(ids or ())
        backend = backend or system_backend()
        try:
            devs = usb.core.find(find_all=True, backend=backend,
                                 custom_match=lambda d: (d.idVendor, d.idProduct) in wanted)
            out = []
            for d in devs:
                sn = _serial_of(d)
                options = {"vid": f"0x{d.idVendor:04x}", "pid": f"0x{d.idProduct:04x}"}
                out.append(Device({**options, **({"serial_number": sn} if sn else {})},
                                  bus=d.bus, address=d.address))
            return out
        except usb.core.USBError as e:
            raise DriverError(f"driver 'usb': cannot enumerate USB devices: {e}") from None
