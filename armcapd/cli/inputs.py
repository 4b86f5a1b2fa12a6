"""The recording a command reads, as its config says (``[input] format``): an ADC dump (native
or CSV counts, :mod:`armcapd.dumps`) or a CSV in physical units (:mod:`armcapd.dumps.imu_csv`)."""

from __future__ import annotations

from armcapd import config as _config
from armcapd import dumps as _dump
from armcapd.errors import ArmcapError, DataError


def read(path, config_path=None):
    """(the data, its Config): an :class:`~armcapd.dumps.imu_csv.ImuCsv` for an imu-csv config
    (``config_path`` needed: such a file carries none), else the :class:`~armcapd.dumps.Dump`
    with ``config_path`` or the config in its header."""
    cfg = _config.load(config_path) if config_path else None
    if cfg is not None and cfg.physical:
        from armcapd.dumps import imu_csv
        return imu_csv.read(path, cfg), cfg
    try:
        d, cfg = _dump.read_with_config(path, config_path)
    except DataError as e:
        if config_path is None and str(path).lower().endswith(".csv"):
            raise DataError(f"{e} (a CSV in physical units is read with its config: -c CFG with "
                            f"[input] format = \"imu-csv\")") from None
        raise
    agrees(d, cfg, path)
    if len(d) == 0:
        raise DataError(f"{path}: no samples")
    return d, cfg


def agrees(d, cfg, path):
    """A config given for a dump must describe it: its ``adc.rate_hz`` and ``adc.channels``
    those of the dump's own header, else an error (positions at a wrong rate are metres off)."""
    adc = cfg.raw["adc"]
    if abs(float(adc["rate_hz"]) - d.rate_hz) > 1e-9 * d.rate_hz:
        raise DataError(f"{cfg.path}: adc.rate_hz = {adc['rate_hz']:g}, but {path} was sampled at "
                        f"{d.rate_hz:g} Hz (its header)")
    if int(adc["channels"]) != d.n_channels:
        raise DataError(f"{cfg.path}: adc.channels = {adc['channels']}, but {path} has "
                        f"{d.n_channels} channels")


#: what acquisition can run with: the ADC's rate (Hz) and the stream's high-water mark (messages)
RATE_RANGE = (1.0, 1e6)
HWM_MAX = 2**31 - 1


def acquirable(cfg):
    """An error naming the key for a config that acquisition cannot run with (a rate of nan,
    inf, 1e300 or 1e-300 Hz; a high-water mark ZeroMQ cannot hold)."""
    rate = (cfg.raw.get("adc") or {}).get("rate_hz")   # none in a config of physical units
    lo, hi = RATE_RANGE
    if rate is not None and not lo <= rate <= hi:   # false for nan too
        raise ArmcapError(f"{cfg.path}: adc.rate_hz = {rate}: expected {lo:g} to {hi:g} Hz")
    hwm = cfg.section("stream").get("hwm")
    if hwm is not None and not 0 <= hwm <= HWM_MAX:
        raise ArmcapError(f"{cfg.path}: stream.hwm = {hwm}: expected 0 to {HWM_MAX}")


def warn(data, cfg):
    """Print what reading an imu-csv file left out (a cut last line)."""
    if cfg.physical:
        for w in data.warnings:
            print(f"warning: {w}")


def refuse_physical(cfg, command):
    """``command`` works on ADC counts only: a clear error for an imu-csv config."""
    if cfg is not None and cfg.physical:
        raise ArmcapError(f"{cfg.path}: input.format is \"imu-csv\": {command} works on ADC "
                          f"counts only (calibrate, process and run --replay read the CSV as it is)")
