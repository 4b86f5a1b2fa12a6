"""The simulated driver: stands in for the CONTEC card, with two sources.

- ``source="synthetic"`` (default): the synthetic rig (:func:`armcapd.sim.synthesize` of
  ``scenario``, ``seed``, with the driver's config as its channel map), its session repeated
  until stopped, seq continuing across repeats, paced like a replay (``speed``).
- ``source=PATH``: replay of a native (``.armcap``) or CSV dump, paced against absolute
  deadlines: the block ending with sample k is released at
  ``start_mono + (t_k - t_first) / speed`` (no per-block sleeps to accumulate drift).

Options: ``source``, ``scenario``, ``seed`` (synthetic), ``speed`` (1.0 = real time, or
``"max"``), ``start``, ``end`` (s, on the file's clock: samples with start <= t < end), ``loop``
(bool; seq keeps increasing across loops), ``block`` (samples per block, default
:data:`DEFAULT_BLOCK`).
Gaps in a file come out as gaps; at the end :class:`EndOfStream` is raised.
"""

from __future__ import annotations

import time

import numpy as np

from armcapd.drivers.base import Block, Driver, DriverError, EndOfStream, now_ns

OPTIONS = ("source", "scenario", "seed", "speed", "start", "end", "loop", "block")
#: samples per block: 5 ms at 1 kHz, within the 1-5 samples a converter's FIFO typically hands over
DEFAULT_BLOCK = 5


def _number(name, value, *, positive=False, allow_none=True):
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise DriverError(f"sim: option {name}: expected a number, got {value!r}") from None
    if positive and not v > 0:
        raise DriverError(f"sim: option {name}: must be positive, got {value!r}")
    return v


class SimDriver(Driver):
    """Synthetic rig or dump replay (see the module docstring). ``config`` may be None for a
    replay (the dump's own config is used) or for the synthetic rig (the scenario's)."""

    name = "sim"

    def __init__(self, config=None, **options):
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise DriverError(f"sim: unknown option(s) {', '.join(unknown)} (known: {', '.join(OPTIONS)})")
        super().__init__(config, **options)
        self.source = str(options.get("source", "synthetic"))
        self.scenario = str(options.get("scenario", "paper"))
        seed = options.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise DriverError(f"sim: option seed: expected an integer, got {seed!r}")
        self.seed = int(seed)
        speed = options.get("speed", 1.0)
        self.speed = None if str(speed).lower() == "max" else _number("speed", speed, positive=True)
        self.start = _number("start", options.get("start"))
        self.end = _number("end", options.get("end"))
        if self.start is not None and self.end is not None and not self.end > self.start:
            raise DriverError(f"sim: option end ({self.end}) must be after start ({self.start})")
        self.loop = options.get("loop", False)
        if not isinstance(self.loop, bool):
            raise DriverError(f"sim: option loop: expected true or false, got {self.loop!r}")
        block = options.get("block", DEFAULT_BLOCK)
        if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
            raise DriverError(f"sim: option block: expected a positive integer, got {block!r}")
        self.block = int(block)
        self._t = None         # (n,) the replayed samples' own t, s (replay only)
        self._seq = None       # (n,) their seq (replay only)
        self._counts = None    # (n, ch) uint16: the samples played
        self._rate = None
        self.rig_calibration = None   # the synthetic rig's true E12, e1, e2, L1, L2 (once open)

    @property
    def synthetic(self) -> bool:
        return self.source == "synthetic"

    @property
    def rate_hz(self) -> float:
        return self._rate if self._rate is not None else self.config.rate_hz

    @property
    def n_channels(self) -> int:
        return self._counts.shape[1] if self._counts is not None else self.config.n_channels

    # -- lifecycle ------------------------------------------------------------------------
    def _open(self):
        if self.synthetic:
            self._open_synthetic()
        else:
            self._open_replay()
        self._loop_i = 0
        self._j = 0
        self._start_ns = None
        self._pending = None

    def _adopt(self, src_config, rate, nch, what):
        if self.config is None:
            if src_config is None:
                raise DriverError(f"sim: {what} carries no config and none was given")
            self.config = src_config
        if self.config.n_channels != nch:
            raise DriverError(f"sim: {what} has {nch} channels, the config {self.config.path} "
                              f"has {self.config.n_channels}")
        if abs(self.config.rate_hz - rate) > 1e-9 * rate:
            raise DriverError(f"sim: {what} is sampled at {rate:g} Hz, the config {self.config.path} "
                              f"says {self.config.rate_hz:g} Hz")
        self._rate = float(rate)

    def _open_synthetic(self):
        from armcapd import sim  # the synthetic rig: imported only when played
        try:
            s = sim.synthesize(scenario=self.scenario, seed=self.seed, config=self.config)
        except sim.UnknownScenario as e:
            raise DriverError(f"sim: {e}") from None
        counts = np.ascontiguousarray(s.counts, dtype=np.uint16)
        self._adopt(s.config, s.rate_hz, counts.shape[1], f"scenario {self.scenario!r}")
        self.rig_calibration = s.info["calibration"]
        self._counts = counts
        n = len(counts)
        self._bounds = [(a, min(a + self.block, n)) for a in range(0, n, self.block)]
        self._span_seq = n
        self.t0, self.seq_origin = 0.0, 0

    def _open_replay(self):
        from armcapd import dump
        d = dump.read(self.source, self.config)
        self._adopt(d.config, d.rate_hz, d.n_channels, self.source)
        keep = np.ones(len(d), bool)
        if self.start is not None:
            keep &= d.t >= self.start
        if self.end is not None:
            keep &= d.t < self.end
        if not keep.any():
            raise DriverError(f"sim: {self.source}: no samples between start={self.start} and "
                              f"end={self.end} (the file covers t = {d.t[0] if len(d) else 0:g} .. "
                              f"{d.t[-1] if len(d) else 0:g} s)")
        self._seq, self._t, self._counts = d.seq[keep], d.t[keep], d.counts[keep]
        self._bounds = list(dump.block_bounds(self._seq, self.block))
        self._span_seq = int(self._seq[-1] - self._seq[0]) + 1
        self._span_t = float(self._t[-1] - self._t[0]) + 1.0 / self._rate
        self.t0, self.seq_origin = float(d.t[0]), int(d.seq[0])
        self.stats.extra["warnings"] = list(d.warnings)

    def _close(self):
        self._pending = None

    # -- data -------------------------------------------------------------------------------
    def _next(self):
        """The next (seq0, counts, t, deadline_ns) to release; t the file's own times in the
        first pass of a replay, else None (the stream's clock: a loop's samples go on from it)."""
        if self._j == len(self._bounds):
            if not (self.loop or self.synthetic):
                self.stats.state = "ended"
                raise EndOfStream(self.source)
            self._j = 0
            self._loop_i += 1
        a, b = self._bounds[self._j]
        self._j += 1
        t = None
        if self.synthetic:
            seq0 = a + self._loop_i * self._span_seq
            offset_s = (seq0 + (b - a) - 1) / self._rate
        else:
            seq0 = int(self._seq[a]) + self._loop_i * self._span_seq
            offset_s = float(self._t[b - 1] - self._t[0]) + self._loop_i * self._span_t
            if self._loop_i == 0:
                t = self._t[a:b]
        deadline = 0 if self.speed is None else self._start_ns + round(offset_s / self.speed * 1e9)
        return seq0, self._counts[a:b], t, deadline

    def _recv_internal(self, timeout):
        if self._start_ns is None:
            self._start_ns = now_ns()
        if self._pending is None:
            self._pending = self._next()
        seq0, counts, t, deadline = self._pending
        wait_s = (deadline - now_ns()) / 1e9
        if wait_s > 0:
            if timeout is not None and wait_s > timeout:
                time.sleep(max(0.0, timeout))
                return None
            time.sleep(wait_s)
        self._pending = None
        return Block(seq0, now_ns(), counts, t=t)

    @classmethod
    def list_devices(cls) -> list[dict]:
        from armcapd import sim
        devices = [{"device": f"synthetic:{name}", "source": "synthetic", "scenario": name,
                    "about": about} for name, about in sim.SCENARIOS.items()]
        devices.append({"device": "replay", "source": "PATH (.armcap or .csv)",
                        "about": "replays a dump; options speed, start, end, loop"})
        return devices
