"""The driver contract and the driver registry.

A driver knows bytes and devices, nothing of physics. It yields :class:`Block` s of raw ADC
counts; the public :meth:`Driver.recv` wraps the driver's private ``_recv_internal`` and does the
bookkeeping every driver shares (sequence gaps, counters), so a gap is reported, never hidden.

Each driver class declares its keyword options in ``OPTIONS`` (:mod:`armcapd.drivers.options`):
the same table checks the config's ``[driver.options]``, the keywords a driver is made with
and ``armcapd run -o KEY=VALUE``. :meth:`Driver.list_devices` returns :class:`Device` s, option
sets that open the device they describe (``cls(config, **device)``).

Drivers are found in a small table of built-ins plus the entry-point group ``armcapd.drivers``
and imported only when asked for: a driver whose dependency is missing fails alone, with
:class:`DriverImportError` naming what is missing; a name nobody provides is
:class:`UnknownDriverError`.
"""

from __future__ import annotations

import enum
import importlib
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from armcapd.drivers import options as _options
from armcapd.drivers.options import Option
from armcapd.errors import ArmcapError

log = logging.getLogger("armcapd.drivers")

ENTRY_POINT_GROUP = "armcapd.drivers"

#: name -> (module, class) of the built-in drivers, imported lazily.
BUILTIN = {
    "sim": ("armcapd.drivers.sim", "SimDriver"),
    "serial": ("armcapd.drivers.serialport", "SerialDriver"),
    "usb": ("armcapd.drivers.usbbulk", "UsbDriver"),
}


@dataclass(frozen=True)
class Clock:
    """The stream's linear time base: sample ``seq`` was taken at
    ``t0 + (seq - seq_origin) / rate_hz`` (s)."""

    t0: float
    seq_origin: int
    rate_hz: float

    def t_of(self, seq):
        """The time (s) of sample ``seq`` (int or array)."""
        return self.t0 + (seq - self.seq_origin) / self.rate_hz


@dataclass(frozen=True)
class Block:
    """Consecutive samples as they arrived from the converter, with their time origin.

    seq0: sequence number of the first sample (sample k of the block is seq0 + k).
    t_mono_ns: host CLOCK_MONOTONIC (ns) when the block arrived.
    counts: (n, channels) raw ADC counts, uint16 (uint32 for a converter of more than 16 bits).
    clock: the stream's :class:`Clock` (set by :meth:`Driver.recv`).
    t: (n,) float64 the samples' own times (s) where the source has them (a replayed file's),
    else None: the clock's.
    """

    seq0: int
    t_mono_ns: int
    counts: np.ndarray
    clock: Clock | None = None
    t: np.ndarray | None = None

    def __len__(self):
        return len(self.counts)

    def times(self) -> np.ndarray:
        """(n,) float64 the samples' times (s): ``t``, else the clock's at seq0, seq0 + 1, ..."""
        if self.t is not None:
            return self.t
        return self.clock.t_of(np.arange(self.seq0, self.seq0 + len(self.counts)))


class DriverState(enum.StrEnum):
    """Where a driver is; its value is the string status messages carry."""

    CLOSED = "closed"
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"   # the link went away; the driver is reconnecting
    ENDED = "ended"                 # the source has no more samples


@dataclass
class DriverStats:
    """Counters every driver keeps; published in the daemon's status."""

    samples: int = 0
    blocks: int = 0
    gaps: int = 0            # discontinuities in the sequence (a reconnect's included)
    lost: int = 0            # samples missing in those gaps (extra["lost_while_disconnected"]:
    #                          the part of them missed while the device was away)
    checksum_errors: int = 0
    reconnects: int = 0      # each one invalidates the tare
    state: DriverState = DriverState.CLOSED
    extra: dict = field(default_factory=dict)


class EndOfStream(Exception):
    """The source has no more samples (a replayed file reached its end)."""


class DriverError(ArmcapError):
    """A driver could not open or talk to its device; the message says which and why."""


class UnknownDriverError(DriverError):
    def __init__(self, name, known):
        super().__init__(f"unknown driver {name!r} (known: {', '.join(sorted(known))})")
        self.name = name


class DriverImportError(DriverError):
    def __init__(self, name, exc):
        missing = getattr(exc, "name", None) or str(exc)
        super().__init__(f"driver {name!r} is installed but failed to import: {exc}"
                         f" (missing: {missing})")
        self.name = name
        self.missing = missing


class Device(dict):
    """A device a driver sees: the options that open it (``cls(config, **device)``), and
    ``info``, what else is known of it (a description, USB ids, a bus address)."""

    def __init__(self, options: dict, **info):
        super().__init__(options)
        self.info = info


class Driver:
    """Base class: subclasses declare ``OPTIONS`` and implement ``_recv_internal`` and, where
    they can, ``_open``, ``_close`` and ``list_devices``.

    ``config`` is the validated :class:`armcapd.config.Config`; ``options`` come from the
    config's ``[driver.options]`` and the command line, checked against ``OPTIONS``: an unknown
    one, a wrong type or a value out of range is a DriverError naming each. ``self.options``
    holds them, with the defaults of those not given.
    """

    name = "base"
    #: name -> :class:`Option`: every keyword option the driver takes
    OPTIONS: dict[str, Option] = {}

    #: the time from a block's last sample being taken to the block's arrival at the host, s,
    #: where the driver knows it (a converter's FIFO, a transfer); the LSL time stamps use it
    latency_s = 0.0

    def __init__(self, config, **options):
        self.config = config
        self.options, found = _options.problems(self.OPTIONS, options)
        if found:
            raise DriverError(f"driver {self.name!r}: option " + "; option ".join(found))
        self.stats = DriverStats()
        self._next_seq: int | None = None
        self._reconnected = False           # mark_reconnected since the last block
        #: time base: t(seq) = t0 + (seq - seq_origin) / rate_hz. A live driver leaves t0 = 0 and
        #: seq_origin to the first block; a replay sets both so that t is the file's own t. Fixed
        #: at the first block after open, as the :class:`Clock` every block carries.
        self.t0 = 0.0
        self.seq_origin: int | None = None
        self._clock: Clock | None = None

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    @property
    def n_channels(self) -> int:
        return self.config.n_channels

    # -- lifecycle --------------------------------------------------------------------
    def open(self):
        self._clock = None
        self._open()
        self.stats.state = DriverState.CONNECTED
        return self

    def close(self):
        if self.stats.state != DriverState.CLOSED:
            self._close()
            self.stats.state = DriverState.CLOSED

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def _open(self):
        """Open the device; raise DriverError with a clear message when it cannot."""

    def _close(self):
        """Release the device."""

    # -- data ---------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> Block | None:
        """The next block (with the stream's :class:`Clock`), or None when none arrived within
        ``timeout`` seconds.

        Raises EndOfStream when the source is exhausted.
        """
        block = self._recv_internal(timeout)
        if block is None:
            return None
        n = len(block.counts)
        if self._clock is None:
            if self.seq_origin is None:
                self.seq_origin = block.seq0
            self._clock = Clock(float(self.t0), int(self.seq_origin), float(self.rate_hz))
        if self._next_seq is not None and block.seq0 != self._next_seq:
            self.stats.gaps += 1
            missing = block.seq0 - self._next_seq
            if missing > 0:
                self.stats.lost += missing
                if self._reconnected:
                    extra = self.stats.extra
                    extra["lost_while_disconnected"] = extra.get("lost_while_disconnected", 0) + missing
            log.warning("%s: sequence gap: expected %d, got %d (%+d samples)",
                        self.name, self._next_seq, block.seq0, missing)
        self._reconnected = False
        self._next_seq = block.seq0 + n
        self.stats.samples += n
        self.stats.blocks += 1
        return Block(block.seq0, block.t_mono_ns, block.counts, self._clock, block.t)

    def _recv_internal(self, timeout: float | None) -> Block | None:
        raise NotImplementedError

    def mark_reconnected(self):
        """Called by a driver after it reopened its device: the tare is no longer valid. The
        samples missed meanwhile count as a gap at the next block (the driver numbers it on the
        device's or the host's clock), also in ``extra["lost_while_disconnected"]``."""
        self.stats.reconnects += 1
        self.stats.state = DriverState.CONNECTED
        self._reconnected = True

    @classmethod
    def list_devices(cls) -> list[Device]:
        """What this driver can see on this machine: per device, the options that open it."""
        return []


def now_ns() -> int:
    """Host CLOCK_MONOTONIC, ns (what every Block's t_mono_ns is)."""
    return time.monotonic_ns()


# --- registry ----------------------------------------------------------------------------

def _entry_points() -> dict:
    # imported here, when a driver is looked up: importing the config (and armcapd.client) stays light
    from importlib.metadata import entry_points
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def known_drivers() -> list[str]:
    return sorted(set(BUILTIN) | set(_entry_points()))


def get_driver_class(name: str) -> type[Driver]:
    """The driver class called ``name``, imported now."""
    if name in BUILTIN:
        module, cls = BUILTIN[name]
        try:
            return getattr(importlib.import_module(module), cls)
        except ImportError as e:
            raise DriverImportError(name, e) from e
    eps = _entry_points()
    if name in eps:
        try:
            return eps[name].load()
        except ImportError as e:
            raise DriverImportError(name, e) from e
    raise UnknownDriverError(name, known_drivers())


def option_problems(name: str, options: dict, prefix: str = "") -> list[str]:
    """What is wrong with ``options`` for the driver ``name``, one line per problem, each
    starting with its key path (``prefix`` + key); UnknownDriverError / DriverImportError when
    the driver cannot be had."""
    return _options.problems(get_driver_class(name).OPTIONS, options, prefix)[1]


def parse_options(name: str, texts) -> dict:
    """Command-line ``KEY=VALUE`` options of the driver ``name``, typed as it declares them."""
    try:
        return _options.parse_assignments(get_driver_class(name).OPTIONS, texts)
    except ValueError as e:
        raise DriverError(f"driver {name!r}: {e}") from None


def open_driver(config, name: str | None = None, **overrides) -> Driver:
    """Make and open the driver the config names (or ``name``), options from the config
    overridden by ``overrides``."""
    section = config.section("driver")
    name = name or section["name"]
    options = dict(section["options"]) if name == section["name"] else {}
    options.update({k: v for k, v in overrides.items() if v is not None})
    return get_driver_class(name)(config, **options).open()
