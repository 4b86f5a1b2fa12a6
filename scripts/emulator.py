#!/usr/bin/env python3
"""A converter board that speaks docs/wire-protocol.md, for tests and benchmarks without hardware.

Two transports share one frame source (paced at the rate on CLOCK_MONOTONIC, faults applied):

- :class:`PtyEmulator`: writes the frames to a pseudo-terminal; the serial driver opens the
  pty's stable symlink (``link``), which survives a hang-up and re-plug.
- :class:`VirtualUsbBackend`: a pyusb ``IBackend`` modelling a USB converter (descriptors, a
  bulk-IN endpoint carrying the frames, unplug and re-plug), for ``usb.core.find(backend=...)``.

Faults (``inject(kind, arg)``): ``garbage`` (``arg`` random bytes inside the next frame),
``drop`` (``arg`` bytes of the next frame lost), ``flip`` (``arg`` bits of the next frame
flipped), ``skip`` (``arg`` samples never sent: a device FIFO overflow, a gap in seq), ``stall`` (nothing sent for ``arg`` s; the frames queue and follow in a burst),
``hangup`` (the device goes away for ``arg`` s; what it samples meanwhile is lost).

Counts: by default a ramp that the receiver can check exactly (:func:`ramp`); or the synthetic
rig (``--scenario``) or a recorded dump (``--dump``), looped and numbered contiguously (a dump's
own gaps are not replayed; the ``skip`` fault makes gaps).

As a script: prints the pty path on the first line, then one JSON line per event (the first:
``started``, with the CLOCK_MONOTONIC time the first frame's period began); reads
commands from stdin, one a line: ``garbage N``, ``drop N``, ``flip N``, ``skip N``, ``stall S``,
``hangup S``, ``pause`` (stop sampling, send the backlog, print the totals), ``start`` (with
``--wait-start``: the device starts sampling now, so a host that opened the port first gets the
source from its first sample); EOF quits.
"""

from __future__ import annotations

import argparse
import array
import errno
import json
import os
import sys
import tempfile
import threading
import time
import tty
from collections import deque
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import usb.backend
import usb.core

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from armcapd import wire  # noqa: E402

BYTE_FAULTS = ("garbage", "drop", "flip", "skip")
LINK_FAULTS = ("stall", "hangup")
FAULTS = BYTE_FAULTS + LINK_FAULTS
DEFAULT_ARG = {"garbage": 64, "drop": 1, "flip": 1, "skip": 1, "stall": 0.2, "hangup": 0.5}


def ramp(seq0: int, n: int, n_channels: int) -> np.ndarray:
    """Counts of samples seq0 .. seq0+n-1: channel c reads ``(seq * (c + 1) + 977 * c) mod 2^16``."""
    seq = np.arange(seq0, seq0 + n, dtype=np.uint64)[:, None]
    c = np.arange(n_channels, dtype=np.uint64)[None, :]
    return ((seq * (c + 1) + 977 * c) & 0xFFFF).astype(np.uint16)


def looped(counts: np.ndarray, start_seq: int):
    """A counts function playing ``counts`` (n, ch) from its first row at ``start_seq``, looped."""
    counts = np.ascontiguousarray(counts, dtype=np.uint16)

    def fn(seq0, n, _n_channels):
        return counts[(np.arange(seq0, seq0 + n) - start_seq) % len(counts)]
    return fn


class FrameSource:
    """Frames due by a given CLOCK_MONOTONIC time, encoded, with byte faults applied.

    counts_fn(seq0, n, n_channels) -> (n, n_channels) uint16; the first frame is due one frame
    period after :meth:`start`.
    """

    def __init__(self, counts_fn=ramp, n_channels=32, rate_hz=1000.0, start_seq=0,
                 samples_per_frame=1, seed=0, on_event=None):
        self.counts_fn, self.n_channels, self.rate_hz = counts_fn, n_channels, rate_hz
        self.k = samples_per_frame
        self.next_seq = self.start_seq = start_seq
        self.rng = np.random.default_rng(seed)
        self.events: list[dict] = []
        self.on_event = on_event
        self._faults: deque = deque()
        self._lock = threading.Lock()
        self.t0_ns: int | None = None
        self.generated = 0

    def start(self, t_ns=None):
        self.t0_ns = time.monotonic_ns() if t_ns is None else t_ns

    def deadline_ns(self, seq) -> int:
        """When the frame starting at ``seq`` is due (its last sample taken)."""
        return self.t0_ns + round((seq - self.start_seq + self.k) * 1e9 / self.rate_hz)

    def inject(self, kind, arg=None, at_seq=None):
        """Damage the next frame (or the first at or after ``at_seq``)."""
        if kind not in BYTE_FAULTS:
            raise ValueError(f"not a byte fault: {kind!r} (one of {', '.join(BYTE_FAULTS)})")
        with self._lock:
            self._faults.append((kind, DEFAULT_ARG[kind] if arg is None else arg, at_seq or 0))

    def event(self, **ev):
        ev.setdefault("t_mono_ns", time.monotonic_ns())
        self.events.append(ev)
        if self.on_event:
            self.on_event(ev)

    def due(self, t_ns) -> list[tuple[int, bytes]]:
        """(seq, line bytes) of every frame due by ``t_ns`` not yet taken."""
        out = []
        while self.deadline_ns(self.next_seq) <= t_ns:
            seq = self.next_seq
            with self._lock:
                fault = self._faults.popleft() if self._faults and self._faults[0][2] <= seq else None
            if fault and fault[0] == "skip":
                self.event(event="fault", kind="skip", arg=fault[1], seq=seq)
                self.next_seq += int(fault[1])
                continue
            data = wire.encode_frame(seq, self.counts_fn(seq, self.k, self.n_channels))
            if fault:
                data = self._damage(data, fault[0], fault[1])
                self.event(event="fault", kind=fault[0], arg=fault[1], seq=seq)
            out.append((seq, data))
            self.next_seq += self.k
            self.generated += 1
        return out

    def _damage(self, data: bytes, kind, arg) -> bytes:
        b = bytearray(data)
        if kind == "garbage":
            at = int(self.rng.integers(2, len(b) - 1))     # inside the COBS bytes
            b[at:at] = self.rng.integers(0, 256, int(arg), dtype=np.uint8).tobytes()
        elif kind == "drop":
            at = int(self.rng.integers(1, len(b) - int(arg)))
            del b[at:at + int(arg)]
        else:
            for bit in self.rng.choice(8 * len(b), int(arg), replace=False):
                b[bit // 8] ^= 1 << (bit % 8)
        return bytes(b)


class PtyEmulator:
    """The source's frames on a pseudo-terminal, paced by a thread; ``link`` is a symlink to the
    pty's slave that is re-pointed at each re-plug (a device node that comes back)."""

    def __init__(self, source: FrameSource, link=None, backlog_s=2.0):
        self.source = source
        self.link = Path(link) if link else Path(tempfile.mkdtemp(prefix="armcapd-emu-")) / "tty"
        self.backlog_limit = int(backlog_s * source.rate_hz / source.k)
        self._out = bytearray()
        self._ends: deque = deque()     # (cumulative end offset, seq) of the frames in _out
        self._written = 0
        self._queued = 0
        self.sent = 0                   # frames written whole to the pty
        self.last_sent_seq: int | None = None
        self.unsent = 0                 # frames sampled while hung up
        self.overflowed = 0             # frames dropped because the backlog was full
        self._commands: deque = deque()
        self._stall_until = 0
        self._replug_at: int | None = None
        self._sampling = True
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.master = self.slave = None

    @property
    def path(self) -> str:
        return str(self.link)

    def _plug(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = self.link.with_name(self.link.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self.slave))
        os.replace(tmp, self.link)

    def _unplug(self):
        self.link.unlink(missing_ok=True)
        for fd in (self.slave, self.master):
            os.close(fd)
        self.master = self.slave = None

    def start(self, sampling=True):
        """Plug the pty in; start sampling now, or (``sampling=False``) at :meth:`begin`."""
        self._plug()
        self._sampling = sampling
        if sampling:
            self.source.start()
        self._thread = threading.Thread(target=self._run, name="pty-emulator", daemon=True)
        self._thread.start()
        return self

    def begin(self):
        """Start sampling (after ``start(sampling=False)``): the first frame is due one frame
        period from now."""
        if self.source.t0_ns is not None:
            raise ValueError("the emulator is already sampling")
        self.source.start()
        self._sampling = True

    def stop(self):
        self._stop.set()
        if self._thread:
            self._thread.join()
        if self.master is not None:
            self._unplug()
        self.link.parent.joinpath(self.link.name + ".new").unlink(missing_ok=True)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def inject(self, kind, arg=None, at_seq=None):
        """Apply a fault (module doc) at the next frame (a byte fault: or at ``at_seq``)."""
        if kind in BYTE_FAULTS:
            self.source.inject(kind, arg, at_seq)
        elif kind in LINK_FAULTS:
            self._commands.append((kind, DEFAULT_ARG[kind] if arg is None else arg))
        else:
            raise ValueError(f"unknown fault {kind!r} (one of {', '.join(FAULTS)})")

    def pause(self, timeout=5.0) -> dict:
        """Stop sampling, send what is queued, and return the totals."""
        self._commands.append(("pause", None))
        end = time.monotonic() + timeout
        while (self._sampling or self._out) and time.monotonic() < end:
            time.sleep(0.01)
        return self.totals()

    def totals(self) -> dict:
        return {"generated": self.source.generated, "sent": self.sent, "unsent": self.unsent,
                "overflowed": self.overflowed, "first_seq": self.source.start_seq,
                "last_sent_seq": self.last_sent_seq}

    def _run(self):
        src = self.source
        while not self._stop.is_set():
            now = time.monotonic_ns()
            while self._commands:
                kind, arg = self._commands.popleft()
                if kind == "pause":
                    self._sampling = False
                    continue
                src.event(event="fault", kind=kind, arg=arg, seq=src.next_seq, t_mono_ns=now)
                if kind == "stall":
                    self._stall_until = now + int(arg * 1e9)
                elif self.master is not None:
                    self._unplug()
                    self._out.clear()
                    self._ends.clear()
                    self._written = self._queued = 0
                    self._replug_at = now + int(arg * 1e9)
            if self._replug_at is not None and now >= self._replug_at:
                self._plug()
                self._replug_at = None
                src.event(event="replug", seq=src.next_seq, t_mono_ns=now)
            if self._sampling:
                for seq, data in src.due(now):
                    if self.master is None:
                        self.unsent += 1
                    elif len(self._ends) >= self.backlog_limit:
                        self.overflowed += 1
                    else:
                        self._out += data
                        self._queued += len(data)
                        self._ends.append((self._queued, seq))
            if self.master is not None and self._out and now >= self._stall_until:
                self._flush()
            nxt = src.deadline_ns(src.next_seq) if self._sampling else now + 1_000_000
            time.sleep(max(0.0, min(nxt - time.monotonic_ns(), 5_000_000) * 1e-9))

    def _flush(self):
        try:
            n = os.write(self.master, self._out)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno != errno.EIO:
                raise
            return
        del self._out[:n]
        self._written += n
        while self._ends and self._ends[0][0] <= self._written:
            _, self.last_sent_seq = self._ends.popleft()
            self.sent += 1


# --- the USB device model ---------------------------------------------------------------------

class VirtualUsbBackend(usb.backend.IBackend):
    """A pyusb backend with one modelled USB converter: vendor-specific interface 0 with a
    bulk-IN endpoint ``endpoint`` carrying the source's frames; string descriptors for the
    manufacturer, product and serial number. :meth:`unplug` / :meth:`replug` (or the faults
    ``hangup`` and ``stall``) model the cable."""

    def __init__(self, source: FrameSource, vid=0x1209, pid=0x0001, serial_number="EMU0001",
                 endpoint=0x81, max_packet=64):
        super().__init__()
        self.source = source
        self.vid, self.pid, self.serial_number = vid, pid, serial_number
        self.endpoint, self.max_packet = endpoint, max_packet
        self.strings = {1: "armcapd", 2: "armcapd emulated converter", 3: serial_number}
        self.plugged = True
        self.generation = 0             # bumps at each re-plug: old handles are dead
        self._out = bytearray()
        self._stall_until = 0
        self._replug_at: int | None = None
        self.unsent = 0
        self._lock = threading.Lock()
        source.start()

    def inject(self, kind, arg=None, at_seq=None):
        """Apply a fault (module doc) now (a byte fault: at the next frame, or at ``at_seq``)."""
        arg = DEFAULT_ARG.get(kind) if arg is None else arg
        if kind in BYTE_FAULTS:
            self.source.inject(kind, arg, at_seq)
        elif kind == "stall":
            self.source.event(event="fault", kind=kind, arg=arg, seq=self.source.next_seq)
            self._stall_until = time.monotonic_ns() + int(arg * 1e9)
        elif kind == "hangup":
            self.source.event(event="fault", kind=kind, arg=arg, seq=self.source.next_seq)
            self.unplug()
            self._replug_at = time.monotonic_ns() + int(arg * 1e9)
        else:
            raise ValueError(f"unknown fault {kind!r} (one of {', '.join(FAULTS)})")

    def unplug(self):
        with self._lock:
            self.plugged = False
            self._out.clear()

    def replug(self):
        with self._lock:
            self.plugged = True
            self.generation += 1
            self._replug_at = None

    def _pump(self):
        """Take the frames now due: queued while plugged, lost while not."""
        now = time.monotonic_ns()
        if self._replug_at is not None and now >= self._replug_at:
            self.replug()
            self.source.event(event="replug", seq=self.source.next_seq)
        for _seq, data in self.source.due(now):
            if self.plugged:
                self._out += data
            else:
                self.unsent += 1

    # -- enumeration and descriptors ---------------------------------------------------------
    def enumerate_devices(self):
        self._pump()
        return [("virtual", self.generation)] if self.plugged else []

    def get_device_descriptor(self, dev):
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=self.vid, idProduct=self.pid,
            bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3,
            bNumConfigurations=1, address=dev[1] + 2, bus=1, port_number=1, port_numbers=(1,),
            speed=3)

    def get_configuration_descriptor(self, dev, config):
        return SimpleNamespace(bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1,
                               bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80,
                               bMaxPower=50, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return SimpleNamespace(bLength=9, bDescriptorType=4, bInterfaceNumber=0,
                               bAlternateSetting=0, bNumEndpoints=1, bInterfaceClass=0xFF,
                               bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0,
                               extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return SimpleNamespace(bLength=7, bDescriptorType=5, bEndpointAddress=self.endpoint,
                               bmAttributes=0x02, wMaxPacketSize=self.max_packet, bInterval=0,
                               bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    # -- a handle ------------------------------------------------------------------------------
    def _check(self, handle):
        if not self.plugged or handle[1] != self.generation:
            raise usb.core.USBError("No such device (it may have been disconnected)",
                                    -4, errno.ENODEV)

    def open_device(self, dev):
        if not self.plugged or dev[1] != self.generation:
            raise usb.core.USBError("No such device (it may have been disconnected)",
                                    -4, errno.ENODEV)
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        self._check(dev_handle)

    def get_configuration(self, dev_handle):
        self._check(dev_handle)
        return 1

    def claim_interface(self, dev_handle, intf):
        self._check(dev_handle)

    def release_interface(self, dev_handle, intf):
        pass

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        self._check(dev_handle)
        if bmRequestType != 0x80 or bRequest != 0x06 or wValue >> 8 != 3:
            raise usb.core.USBError("Pipe error (request not supported)", -9, errno.EPIPE)
        index = wValue & 0xFF
        if index == 0:
            desc = bytes([4, 3]) + (0x0409).to_bytes(2, "little")
        elif index in self.strings:
            text = self.strings[index].encode("utf-16-le")
            desc = bytes([2 + len(text), 3]) + text
        else:
            raise usb.core.USBError("Pipe error (no such string)", -9, errno.EPIPE)
        n = min(len(desc), len(data))
        data[:n] = array.array("B", desc[:n])
        return n

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        """Bytes queued on the endpoint, waiting up to ``timeout`` ms for the first."""
        end = time.monotonic_ns() + int(timeout * 1e6)
        while True:
            self._pump()
            self._check(dev_handle)
            if ep != self.endpoint:
                raise usb.core.USBError("Pipe error (no such endpoint)", -9, errno.EPIPE)
            now = time.monotonic_ns()
            if self._out and now >= self._stall_until:
                with self._lock:
                    n = min(len(buff), len(self._out))
                    buff[:n] = array.array("B", self._out[:n])
                    del self._out[:n]
                return n
            if now >= end:
                raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
            wake = min(end, max(self.source.deadline_ns(self.source.next_seq), self._stall_until))
            time.sleep(max(0.0, min(wake - now, 5_000_000)) * 1e-9)


# --- command line -----------------------------------------------------------------------------

def counts_source(args):
    """(counts_fn, n_channels, rate_hz) for the command line's --scenario / --dump / ramp."""
    if args.dump:
        from armcapd import dumps as dump
        d = dump.read(args.dump)
        return looped(d.counts, args.start_seq), d.counts.shape[1], float(d.header.get("rate_hz", args.rate))
    if args.scenario:
        from armcapd.sim import synthesize
        s = synthesize(args.scenario, args.seed)
        return looped(s.counts, args.start_seq), s.counts.shape[1], float(s.rate_hz)
    return ramp, args.channels, args.rate


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--link", help="the symlink to the pty to create (default: in a temp folder)")
    p.add_argument("--channels", type=int, default=32, help="channels of the ramp source")
    p.add_argument("--rate", type=float, default=1000.0, help="samples per second (ramp source)")
    p.add_argument("--scenario", help="play the synthetic rig's scenario NAME")
    p.add_argument("--seed", type=int, default=0, help="the synthetic rig's seed")
    p.add_argument("--dump", help="play a recorded dump (.armcap or .csv), looped")
    p.add_argument("--start-seq", type=int, default=0, help="the first frame's sequence number")
    p.add_argument("--samples-per-frame", type=int, default=1)
    p.add_argument("--duration", type=float, help="quit after this many seconds")
    p.add_argument("--wait-start", action="store_true",
                   help="plug the pty in but sample nothing until the command 'start'")
    args = p.parse_args(argv)

    lock = threading.Lock()

    def emit(ev):
        with lock:
            print(json.dumps(ev), flush=True)

    fn, nch, rate = counts_source(args)
    src = FrameSource(fn, nch, rate, args.start_seq, args.samples_per_frame, on_event=emit)
    emu = PtyEmulator(src, args.link).start(sampling=not args.wait_start)
    print(emu.path, flush=True)

    def started():
        emit({"event": "started", "t0_ns": src.t0_ns, "rate_hz": rate, "channels": nch,
              "start_seq": args.start_seq, "samples_per_frame": args.samples_per_frame})

    if not args.wait_start:
        started()
    done = threading.Event()

    def commands():
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            try:
                if words[0] == "pause":
                    emit({"event": "paused", **emu.pause()})
                elif words[0] == "start":
                    emu.begin()
                    started()
                else:
                    emu.inject(words[0], float(words[1]) if len(words) > 1 else None)
            except (ValueError, IndexError) as e:
                emit({"event": "error", "message": str(e)})
        done.set()

    threading.Thread(target=commands, daemon=True).start()
    try:
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    emu.stop()
    emit({"event": "totals", **emu.totals()})


if __name__ == "__main__":
    main()
