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
        return _dump.read_with_config(path, config_path)
    except DataError as e:
        if config_path is None and str(path).lower().endswith(".csv"):
            raise DataError(f"{e} (a CSV in physical units is read with its config: -c CFG with "
                            f"[input] format = \"imu-csv\")") from None
        raise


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
