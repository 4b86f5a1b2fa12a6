"""The Lab Streaming Layer outlets of a run: the pose stream and the marker stream.

Pose stream (a contract): name ``[lsl] name`` (``armcapd``), type ``MoCap``, the ADC's nominal
rate, one float64 channel per POSE.csv column but ``t`` (:data:`CHANNELS`, in POSE.csv order),
each described as the XDF MoCap metadata has it (``desc/channels/channel``: ``label`` the column,
``marker``, ``type``, ``unit``), and a ``source_id`` made from the config's rig (the same across
restarts of the same rig, so that an inlet recovers). Marker stream: ``NAME-markers``, type
``Markers``, irregular rate, one string channel. Both outlets exist once :class:`LslSink` is made.

Time stamps are on LSL's clock (``pylsl.local_clock()``, s) for the moment a sample was taken:
sample k of a block of n that arrived at ``t_mono_ns`` (host CLOCK_MONOTONIC) was taken at
``arrival - latency - (n - 1 - k) / rate``, ``latency`` being the driver's ``latency_s`` (the
time from a block's last sample to its arrival; 0 when the driver does not know it).
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np

from armcapd.errors import ArmcapError
from armcapd import pose
from armcapd.stream import messages

INSTALL_HINT = "pip install 'armcapd[lsl]' (in a checkout: .venv/bin/pip install -e '.[lsl]')"

#: the pose stream's channels: the POSE.csv columns but ``t``, in that order
CHANNELS = [c for c in pose.CSV_COLUMNS if c != "t"]
_INDEX = np.array([pose.COL[c] for c in CHANNELS])


def require(what: str = "--lsl"):
    """pylsl, or an ArmcapError saying how to install the extra (exit 2)."""
    try:
        import pylsl
    except ImportError as e:
        raise ArmcapError(f"{what}: the LSL outlet needs pylsl, which is not installed ({e}); "
                          f"install the extra: {INSTALL_HINT}") from None
    return pylsl


def source_id(config, driver_name: str) -> str:
    """``armcapd-`` and a digest of the rig (the ADC, the sensors' channel map and the driver's
    name): the same for every run of the same rig; ``[lsl] source_id`` when set."""
    given = config.section("lsl")["source_id"]
    if given:
        return given
    rig = {"adc": config.raw["adc"], "sensors": config.raw["sensors"], "driver": driver_name}
    return "armcapd-" + hashlib.sha256(json.dumps(rig, sort_keys=True).encode()).hexdigest()[:16]


def channel_descriptions() -> list[dict]:
    """The channels' XDF MoCap metadata (label, marker, type, unit), in :data:`CHANNELS` order."""
    by_label = {c["label"]: c for c in messages.pose_channels()}
    return [by_label[c] for c in CHANNELS]


def clock_offset(local_clock, tries: int = 20) -> float:
    """LSL's clock minus CLOCK_MONOTONIC, s (both steady; on Linux the same clock, so ~0): read
    between two monotonic readings, the tightest pair of ``tries``."""
    best = None
    for _ in range(tries):
        a = time.monotonic_ns()
        lsl_now = local_clock()
        b = time.monotonic_ns()
        if best is None or b - a < best[0]:
            best = (b - a, lsl_now - (a + b) / 2e9)
    return best[1]


class LslSink:
    """The two outlets of one run of ``driver`` (open, so its rate is known) with ``config``.

    :meth:`block` pushes a block's pose rows, :meth:`marker` one marker; :meth:`close` destroys
    the outlets (an inlet then sees the streams go). It is one of the daemon's outlets: called
    as a per-block sink ``outlet(block, poses)``.
    """

    def __init__(self, config, driver):
        lsl = require()
        self._lsl = lsl
        sec = config.section("lsl")
        self.rate_hz = float(driver.rate_hz)
        self.latency_s = float(driver.latency_s)
        self.source_id = source_id(config, driver.name)
        self.name = sec["name"]
        info = lsl.StreamInfo(self.name, "MoCap", len(CHANNELS), self.rate_hz, lsl.cf_double64,
                              self.source_id)
        desc = info.desc()
        chans = desc.append_child("channels")
        for c in channel_descriptions():
            ch = chans.append_child("channel")
            for key in ("label", "marker", "type", "unit"):
                ch.append_child_value(key, c[key])
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "armcapd")
        acq.append_child_value("model", f"two-IMU arm, {driver.name} driver")
        setup = desc.append_child("setup").append_child("markers")
        for marker in ("upper_arm sensor", "shoulder", "elbow", "wrist"):
            setup.append_child("marker").append_child_value("label", marker)
        self.pose_outlet = lsl.StreamOutlet(info, chunk_size=0, max_buffered=360)
        minfo = lsl.StreamInfo(f"{self.name}-markers", "Markers", 1, lsl.IRREGULAR_RATE,
                               lsl.cf_string, f"{self.source_id}-markers")
        self.marker_outlet = lsl.StreamOutlet(minfo)
        self.clock_offset_s = clock_offset(lsl.local_clock)

    def last_sample_time(self, t_mono_ns: int) -> float:
        """LSL time stamp (s) of a block's last sample, the block having arrived at ``t_mono_ns``."""
        return t_mono_ns / 1e9 + self.clock_offset_s - self.latency_s

    def block(self, rows: np.ndarray, t_mono_ns: int):
        """Push a block: ``rows`` (n, pose.WIDTH) float64 pose rows, arrived at ``t_mono_ns``.
        liblsl stamps sample k of the n at ``last - (n - 1 - k) / rate`` (the nominal rate)."""
        self.pose_outlet.push_chunk(np.ascontiguousarray(rows[:, _INDEX]),
                                    self.last_sample_time(t_mono_ns))

    def __call__(self, block, poses):
        self.block(poses.rows, block.t_mono_ns)

    def marker(self, label: str):
        """Push one marker, stamped now."""
        self.marker_outlet.push_sample([label], self._lsl.local_clock())

    def close(self):
        self.pose_outlet = self.marker_outlet = None   # pylsl destroys an outlet with its object
