"""The serial driver: a converter board on a serial(-over-USB) port, speaking docs/wire-protocol.md.

Options (``[driver.options]``): ``port`` (a device path such as ``/dev/ttyACM0``, or any pyserial
URL: ``loop://``, ``socket://host:port``, ``rfc2217://...``), ``baudrate`` (default 921600; a
USB CDC port ignores it), plus ``backoff_s`` / ``backoff_max_s`` of the reconnect.
"""

from __future__ import annotations

import select

import serial
import serial.tools.list_ports
from serial.urlhandler.protocol_socket import Serial as SocketSerial

from armcapd.drivers.base import DriverError
from armcapd.drivers.framed import FramedDriver, LinkLost

#: the port's own read timeout, s: the longest one read blocks, whatever recv's timeout
READ_SLICE_S = 0.01
#: bytes taken per read from a socket:// port (about 50 frames of 32 channels)
SOCKET_CHUNK = 4096


class SerialDriver(FramedDriver):
    name = "serial"
    OPTIONS = {"port": None, "baudrate": 921600}

    def __init__(self, config, **options):
        super().__init__(config, **options)
        port, baud = self.opt["port"], self.opt["baudrate"]
        if not isinstance(port, str) or not port:
            raise DriverError("driver 'serial': option port is required: a device path "
                              "(e.g. /dev/ttyACM0) or a pyserial URL (e.g. socket://host:port)")
        if not isinstance(baud, int) or isinstance(baud, bool) or baud <= 0:
            raise DriverError(f"driver 'serial': option baudrate must be a positive integer, got {baud!r}")
        self._port: serial.SerialBase | None = None
        self._socket = False   # a socket:// port, read without blocking (see _read)

    def _connect(self):
        try:
            self._port = serial.serial_for_url(self.opt["port"], baudrate=self.opt["baudrate"],
                                               timeout=READ_SLICE_S)
        except (serial.SerialException, ValueError) as e:
            raise DriverError(f"driver 'serial': cannot open {self.opt['port']}: {e}") from None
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
    def list_devices(cls) -> list[dict]:
        """The serial ports of this machine, with the USB VID/PID/serial number where known."""
        out = []
        for p in serial.tools.list_ports.comports():
            d = {"port": p.device, "description": p.description}
            if p.vid is not None:
                d.update(vid=f"0x{p.vid:04x}", pid=f"0x{p.pid:04x}",
                         serial_number=p.serial_number or "", manufacturer=p.manufacturer or "")
            out.append(d)
        return out
