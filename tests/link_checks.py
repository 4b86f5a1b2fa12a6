"""What the serial and USB driver tests share: the emulator's ramp restated (the ground truth of
every sample), a config for a driver, and collecting and checking what a driver received."""

import time
import tomllib

import numpy as np

from armcapd import config


def ramp(seq0, n, n_channels=32):
    """The emulator's counts, restated: channel c of sample s reads (s (c + 1) + 977 c) mod 2^16."""
    s = np.arange(seq0, seq0 + n, dtype=np.uint64)[:, None]
    c = np.arange(n_channels, dtype=np.uint64)[None, :]
    return ((s * (c + 1) + 977 * c) % 65536).astype(np.uint16)


def driver_config(name, **options):
    """The shipped config with ``[driver] name`` and its options."""
    raw = tomllib.loads(config.default_path().read_text())
    raw["driver"] = {"name": name, "options": options}
    return config.from_dict(raw, "<test>")


def collect(drv, seconds, blocks, states=None):
    """recv() for ``seconds``; every block is appended, and the driver state after each call."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b = drv.recv(timeout=0.05)
        if b is not None:
            blocks.append(b)
        if states is not None:
            states.append(drv.stats.state)
    return blocks


def check_exact(blocks):
    """Every sample is the ramp's value for its (extended) sequence number."""
    for b in blocks:
        assert b.counts.dtype == np.uint16 and b.counts.shape[1] == 32
        np.testing.assert_array_equal(b.counts, ramp(b.seq0, len(b)))


def seqs(blocks):
    return np.concatenate([np.arange(b.seq0, b.seq0 + len(b)) for b in blocks])
