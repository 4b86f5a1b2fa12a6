"""The simulated driver: stands in for the CONTEC card, with two sources.

- ``source="synthetic"`` (default): the synthetic rig (:func:`armcapd.sim.synthesize` of
  ``scenario``, ``seed``, with the driver's config as its channel map), its session repeated
  until stopped, seq continuing across repeats, paced like a replay (``speed``). Each repeat
  is the session measured again by the same parts (:func:`armcapd.sim.played_again`: their
  bias drift walking on, new noise), computed on a worker thread while the one before plays.
- ``source=PATH``: replay of a native (``.armcap``) or CSV dump (or, for an imu-csv config, of
  a CSV in physical units: its blocks hold :data:`armcapd.dumps.imu_csv.SAMPLE` records, SI,
  in place of counts), paced against absolute
  deadlines: the block ending with sample k is released at
  ``start_mono + (t_k - t_first) / speed`` (no per-block sleeps to accumulate drift).

Options: :attr:`SimDriver.OPTIONS` (``armcapd devices --options`` lists them).
Gaps in a file come out as gaps; at the end :class:`EndOfStream` is raised.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from armcapd.drivers.base import Block, Device, Driver, DriverError, DriverState, EndOfStream, now_ns
from armcapd.drivers.options import Option

#: samples per block: 5 ms at 1 kHz, within the 1-5 samples a converter's FIFO typically hands over
DEFAULT_BLOCK = 5


def _scenarios() -> tuple:
    from armcapd.sim import SCENARIOS   # the synthetic rig: imported only when asked for
    return tuple(SCENARIOS)


class SimDriver(Driver):
    """Synthetic rig or dump replay (see the module docstring). ``config`` may be None for a
    replay (the dump's own config is used) or for the synthetic rig (the scenario's)."""

    name = "sim"
    OPTIONS = {
        "source": Option(str, "synthetic", "", "'synthetic' (the synthetic rig) or the path of a "
                         "dump to replay (.armcap or .csv)"),
        "scenario": Option(str, "paper", "", "the synthetic rig's scenario (`armcapd devices` lists them)",
                           choices=_scenarios),
        "seed": Option(int, 0, "", "the synthetic rig's random seed", minimum=0),
        "speed": Option(float, 1.0, "x real time", "pace of the samples, or 'max': as fast as read",
                        above=0, words=("max",)),
        "start": Option(float, None, "s", "replay the samples from t = start (the file's clock)"),
        "end": Option(float, None, "s", "replay the samples before t = end"),
        "loop": Option(bool, False, "", "replay over and over (seq keeps increasing)"),
        "block": Option(int, DEFAULT_BLOCK, "samples", "samples per block", minimum=1),
    }

    def __init__(self, config=None, **options):
        super().__init__(config, **options)
        o = self.options
        self.source, self.scenario, self.seed = o["source"], o["scenario"], o["seed"]
        self.speed = None if o["speed"] == "max" else o["speed"]
        self.start, self.end, self.loop, self.block = o["start"], o["end"], o["loop"], o["block"]
        if self.start is not None and self.end is not None and not self.end > self.start:
            raise DriverError(f"driver 'sim': option end ({self.end}) must be after start ({self.start})")
        self._t = None         # (n,) the replayed samples' own t, s (replay only)
        self._seq = None       # (n,) their seq (replay only)
        self._counts = None    # (n, ch) uint16 (uint32 beyond 16 bits): the samples played
        self._rate = None
        self.rig_calibration = None   # the synthetic rig's true E12, e1, e2, L1, L2 (once open)
        self._again = None     # the synthetic rig's next repeats (played_again), being computed

    @property
    def synthetic(self) -> bool:
        return self.source == "synthetic"

    @property
    def rate_hz(self) -> float:
        return self._rate if self._rate is not None else self.config.rate_hz

    @property
    def n_channels(self) -> int:
        if self.config is not None and self.config.physical:
            return 0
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
        counts = np.ascontiguousarray(s.counts)
        self._adopt(s.config, s.rate_hz, counts.shape[1], f"scenario {self.scenario!r}")
        self.rig_calibration = s.info["calibration"]
        self._counts = counts
        self._again = _Repeats(sim.played_again(s))
        n = len(counts)
        self._bounds = [(a, min(a + self.block, n)) for a in range(0, n, self.block)]
        self._span_seq = n
        self.t0, self.seq_origin = 0.0, 0

    def _open_replay(self):
        from armcapd import dumps
        if self.config is not None and self.config.physical:   # SI samples, not counts
            from armcapd.dumps import imu_csv
            d = imu_csv.read(self.source, self.config)
            self._rate, payload = float(self.config.rate_hz), d.samples()
        else:
            d = dumps.read(self.source, self.config)
            self._adopt(d.config, d.rate_hz, d.n_channels, self.source)
            payload = d.counts
        keep = np.ones(len(d), bool)
        if self.start is not None:
            keep &= d.t >= self.start
        if self.end is not None:
            keep &= d.t < self.end
        if not keep.any():
            raise DriverError(f"sim: {self.source}: no samples between start={self.start} and "
                              f"end={self.end} (the file covers t = {d.t[0] if len(d) else 0:g} .. "
                              f"{d.t[-1] if len(d) else 0:g} s)")
        self._seq, self._t, self._counts = d.seq[keep], d.t[keep], payload[keep]
        self._bounds = list(dumps.block_bounds(self._seq, self.block))
        self._span_seq = int(self._seq[-1] - self._seq[0]) + 1
        self._span_t = float(self._t[-1] - self._t[0]) + 1.0 / self._rate
        self.t0, self.seq_origin = float(d.t[0]), int(d.seq[0])
        self.stats.extra["warnings"] = list(d.warnings)

    def _close(self):
        self._pending = None
        if self._again is not None:
            self._again.close()
            self._again = None

    # -- data -------------------------------------------------------------------------------
    def _next(self):
        """The next (seq0, counts, t, deadline_ns) to release; t the file's own times in the
        first pass of a replay, else None (the stream's clock: a loop's samples go on from it)."""
        if self._j == len(self._bounds):
            if not (self.loop or self.synthetic):
                self.stats.state = DriverState.ENDED
                raise EndOfStream(self.source)
            self._j = 0
            self._loop_i += 1
            if self.synthetic:
                self._counts = self._again.next()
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
    def list_devices(cls) -> list[Device]:
        """The synthetic rig, once per scenario (a dump is replayed with ``source=PATH``)."""
        from armcapd import sim
        return [Device({"source": "synthetic", "scenario": name}, device=f"synthetic:{name}", about=about)
                for name, about in sim.SCENARIOS.items()]


class _Repeats:
    """The synthetic rig's repeats (an iterator of counts), each computed on a worker thread
    while the one before plays (~0.15 s for the paper session: not on the pacing path)."""

    def __init__(self, counts_iter):
        self._it = counts_iter
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="sim-repeats")
        self._future = self._pool.submit(self._make)

    def _make(self):
        return np.ascontiguousarray(next(self._it))

    def next(self) -> np.ndarray:
        counts = self._future.result()
        self._future = self._pool.submit(self._make)
        return counts

    def close(self):
        self._future.cancel()
        self._pool.shutdown(wait=False)
