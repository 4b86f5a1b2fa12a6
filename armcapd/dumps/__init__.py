"""Dumps: raw ADC counts in the native ``.armcap`` format (:mod:`.native`) or the CSV dump
(:mod:`.csv`), both contracts (docs/dump-format.md), told apart by suffix; what they share
(header, count width, clock, :class:`Dump`) is in :mod:`.base`.

Input of another kind is chosen by the config's ``[input] format`` (:data:`INPUT_FORMATS`):
``"counts"``, the default, is an ADC dump read here; another format names the module of this
package that reads it.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from armcapd import config as _config
from armcapd.dumps import csv, native
from armcapd.dumps.base import (FORMAT, VERSION, Dump, block_bounds, canonical_t, count_dtype,
                                make_header, width_fields)
from armcapd.dumps.native import NativeWriter
from armcapd.errors import ArmcapError, DataError

__all__ = ["FORMAT", "VERSION", "NATIVE_EXT", "CSV_EXT", "Dump", "NativeWriter", "block_bounds",
           "canonical_t", "count_dtype", "make_header", "read", "read_input", "read_with_config",
           "write"]

NATIVE_EXT = native.SUFFIX
CSV_EXT = csv.SUFFIX
#: suffix -> the module that reads (``read(path, config)``) and writes
#: (``write(path, header, seq, counts, t, markers)``) ADC dumps of that format
ADC_FORMATS = {NATIVE_EXT: native, CSV_EXT: csv}
#: ``[input] format`` -> module path (imported when asked for) with ``read(path, config)``
INPUT_FORMATS = {"counts": __name__, "imu-csv": "armcapd.dumps.imu_csv"}


def _format_of(path):
    ext = Path(path).suffix.lower()
    if ext not in ADC_FORMATS:
        raise DataError(f"{path}: unknown dump format {ext!r} (expected {NATIVE_EXT} or {CSV_EXT})")
    return ADC_FORMATS[ext]


def read(path, config=None) -> Dump:
    """Read a native or CSV dump (by suffix). ``config`` gives a foreign CSV its rate and bits."""
    return _format_of(path).read(path, config)


def read_input(path, config=None):
    """Read ``path`` as the config's ``[input] format`` says (default ``"counts"``: :func:`read`)."""
    fmt = ((config.raw.get("input") or {}).get("format") if config is not None else None) or "counts"
    if fmt not in INPUT_FORMATS:
        raise ArmcapError(f"input.format: unknown {fmt!r} (known: {', '.join(INPUT_FORMATS)})")
    return importlib.import_module(INPUT_FORMATS[fmt]).read(path, config)


def read_with_config(path, config_path=None):
    """The dump and the config it is to be read with: ``config_path`` (a TOML file) if given,
    else the config in the dump's header. Returns (Dump, Config)."""
    cfg = _config.load(config_path) if config_path else None
    d = read(path, config=cfg)
    cfg = cfg or d.config
    if cfg is None:
        raise ArmcapError(f"{path}: no config in the dump: give one with -c CFG")
    return d, cfg


def write(path, header, seq, counts, t=None, markers=()) -> None:
    """Write a whole dump, native or CSV by suffix. ``seq``: (n,) int64, or the first seq
    (consecutive); ``t``: (n,) s, default the header's clock (:func:`canonical_t`); ``markers``:
    [(seq, label)], as :class:`Dump` holds them. The header
    gets ``seq_first`` and ``t0`` of the first sample, and ``count_dtype`` when its bits exceed 16
    and it has none (counts are stored wide, never wrapped)."""
    fmt = _format_of(path)
    counts = np.asarray(counts)
    if np.isscalar(seq):
        seq = int(seq) + np.arange(len(counts), dtype=np.int64)
    seq = np.asarray(seq, dtype=np.int64)
    if seq.shape != (len(counts),) or (t is not None and np.shape(t) != seq.shape):
        raise ValueError("seq, counts and t differ in length")
    t = canonical_t(header, seq) if t is None else np.asarray(t, dtype=np.float64)
    header = {**width_fields(int(header["bits"])), **header}
    if len(seq):
        header["seq_first"], header["t0"] = int(seq[0]), float(t[0])
    fmt.write(path, header, seq, counts, t, [(int(s), str(label)) for s, label in markers])
