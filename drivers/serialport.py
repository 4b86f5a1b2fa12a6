"""The serial driver: a converter board on a serial(-over-USB) port, speaking docs/wire-protocol.md.

Options: see :attr:`SerialDriver.OPTIONS` (``armcapd devices --options`` lists them).
"""

from __future__ import annotations

import glob
import os
import select

import serial
import serial.tools.list_ports
from serial.urlhandler.protocol_socket import Serial as SocketSerial

from armcapd.drivers.base import Device, DriverError
from armcapd.drivers.framed import FramedDriver, LinkLost
from armcapd.drivers.options import Option

#: the port's own read timeout, s: the longest one read blocks, whatever recv's timeout
READ_SLICE_S = 0.01
#: bytes taken per read from a socket:// port (about 50 frames of 32 channels)
SOCKET_CHUNK = 4096


class SerialDriver(FramedDriver):
    name = "serial"
    OPTIONS = {
        "port": Option(str, None, "", "a device path (/dev/ttyACM0) or a pyserial URL (loop://, "
                       "socket://host:port, rfc2217://...)", required=True),
        "baudrate": Option(int, 921600, "baud", "line speed (a USB CDC port ignores it)", minimum=1),
        **FramedDriver.OPTIONS,
    }

    def __init__(self, config, **options):
        super().__init__(config, **options)
        self._port: serial.SerialBase | None = None
        self._socket = False   # a socket:// port, read without blocking (see _read)

    def _connect(self):
        try:
            self._port = serial.serial_for_url(self.options["port"], baudrate=self.options["baudrate"],
                                               timeout=READ_SLICE_S)
        except (serial.SerialException, ValueError) as e:
            raise DriverError(f"driver 'serial': cannot open {self.options['port']}: {e}") from None
        # socket://'s in_waiting is 1 or 0 (readable or not), not a byte count: read it in chunks
        self._socket = isinstance(self._port, SocketSerial)
        if self._socket:
            self._port.timeout = 0

    def _disconnect(self):
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _read(self, timeout):
        port = self._port
        try:
            if self._socket:
                data = port.read(SOCKET_CHUNK)   # what is there, at once
                if data or timeout <= 0:
                    return data
                select.select([port], [], [], min(timeout, READ_SLICE_S))
                return port.read(SOCKET_CHUNK)
            waiting = port.in_waiting
            if waiting:
                return port.read(waiting)
            if timeout <= 0:
                return b""
            first = port.read(1)
            return first + port.read(port.in_waiting) if first else b""
        except (serial.SerialException, OSError) as e:
            raise LinkLost(e) from None

    @classmethod
    def list_devices(cls, also=()) -> list[Device]:
        """The serial ports of this machine (``port``), with their description and the USB
        VID/PID/serial number where known; ``also``: more paths (glob patterns, e.g. a pty's
        ``/dev/pts/*``), listed where they are terminals."""
        out = []
        for p in serial.tools.list_ports.comports():
            info = {"description": p.description}
            if p.vid is not None:
                info.update(vid=f"0x{p.vid:04x}", pid=f"0x{p.pid:04x}",
                            serial_number=p.serial_number or "", manufacturer=p.manufacturer or "")
            out.append(Device({"port": p.device}, **info))
        seen = {d["port"] for d in out}
        for path in sorted({p for pattern in also for p in glob.glob(pattern)} - seen):
            if _is_terminal(path):
                out.append(Device({"port": path}, description="terminal"))
        return out


def _is_terminal(path) -> bool:
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        return os.isatty(fd)
    finally:
        os.close(fd)
