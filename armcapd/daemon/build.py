"""Building a run: the kernels warmed, the driver (or the replay) opened, the calibration
chosen, the pipeline and the :class:`~.loop.Daemon` made."""

from __future__ import annotations

import logging
import os
import stat
import time

import numpy as np

from armcapd import config as _config
from armcapd import live_kernel
from armcapd.drivers import base
from armcapd.dumps.imu_csv import SiFusion
from armcapd.errors import ArmcapError
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.fusion import Corrections, Fusion, Matching
from armcapd.pipeline import Pipeline
from armcapd.record import Recorder

from .loop import Daemon

log = logging.getLogger("armcapd.daemon")


def true_calibration(driver):
    """The synthetic rig's own whole calibration (of the open sim driver's scenario and seed):
    the arm's geometry and the fusion tables that undo its parts' true errors."""
    truth = driver.rig_calibration
    return Calibration.from_dict({**{k: np.asarray(truth[k]).tolist()
                                     for k in ("E12", "e1", "e2", "L1", "L2")},
                                  "matching": truth["matching"], "corrections": truth["corrections"]},
                                 f"the synthetic rig's {driver.scenario!r} (seed {driver.seed})")


def make_fusion(config, cal):
    """The Fusion of ``cal`` (its matching and corrections), or the nominal one for None; for an
    imu-csv config, whose replay blocks are SI already, :class:`armcapd.dumps.imu_csv.SiFusion`."""
    if config.physical:
        return SiFusion()
    if cal is None:   # uncalibrated: the parts' nominal characteristics
        return Fusion(config)
    return Fusion(config, Matching.from_dict(cal.matching) if cal.matching else None,
                  Corrections.from_dict(cal.corrections) if cal.corrections else None)


#: the largest CAL.json ``load_calibration`` reads, bytes
MAX_CALIBRATION_BYTES = 1_000_000


def check_calibration_file(path):
    """Refuse, without opening it, a path that is not a regular file or is over
    MAX_CALIBRATION_BYTES: a FIFO or a device would block or flood the acquisition loop."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise ArmcapError(f"{path}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ArmcapError(f"{path}: not a regular file")
    if st.st_size > MAX_CALIBRATION_BYTES:
        raise ArmcapError(f"{path}: {st.st_size} bytes, over the {MAX_CALIBRATION_BYTES} a CAL.json may have")


def open_daemon(config_path=None, calibration_path=None, replay=None, speed=None, start=None,
                end=None, loop=False, record=None, context=None, uncalibrated=False,
                wait_subscribers=0, driver=None, driver_options=None, lsl=False, stream=None) -> Daemon:
    """Warm the kernels, open the driver (or the replay), and make the :class:`Daemon`.

    Config: ``config_path``, else for a replay the dump's own, else the shipped one. Calibration:
    ``calibration_path``, else the synthetic rig's true one (a replay needs ``calibration_path``);
    none (poses nan and NO_TARE until ``load_calibration``) with ``uncalibrated`` or for a live
    device. Driver: ``driver`` (default the config's) with ``driver_options`` over the config's
    (for a replay: more options of the sim driver). LSL outlets with ``lsl`` or ``[lsl] enabled``
    (pylsl missing: a clear error before anything is opened). ``stream``: endpoints over the
    config's ``[stream]`` (``{"pub": E, "ctl": E}``, from ``run --pub/--ctl``).
    """
    t0 = time.monotonic()
    cfg = _config.load(config_path) if config_path else None
    if lsl or (cfg is not None and cfg.section("lsl")["enabled"]):
        from armcapd.lab import lsl as _lsl
        _lsl.require("--lsl" if lsl else f"{cfg.path}: lsl.enabled")
    cal = Calibration.load(calibration_path) if calibration_path else None
    physical = cfg is not None and cfg.physical
    if physical and not replay:
        raise ArmcapError(f"{cfg.path}: input.format is \"imu-csv\": no driver delivers physical "
                          f"units; replay a file with --replay FILE")
    if physical and record:
        raise ArmcapError(f"--record {record}: records ADC counts; {cfg.path} reads a CSV in "
                          f"physical units")
    # before the device is opened; an imu-csv replay has no counts: the estimator's kernels only
    warmed = live_kernel.warm(None if physical else cfg, parts_in_child=True)
    if replay:
        if cal is None and not uncalibrated:
            raise ArmcapError(f"--replay {replay}: give the calibration with --calibration CAL.json")
        opts = {"source": str(replay), "speed": speed, "start": start, "end": end, "loop": loop,
                **(driver_options or {})}
        driver = base.get_driver_class("sim")(cfg, **{k: v for k, v in opts.items() if v is not None})
        driver.open()
    else:
        driver = base.open_driver(cfg or _config.load_default(), driver, **(driver_options or {}))
    try:
        cfg = driver.config.with_section("stream", stream) if stream else driver.config
        if cal is None and (uncalibrated or not getattr(driver, "synthetic", False)):
            source = None
            log.warning("no calibration: poses are nan (NO_TARE) until one is loaded "
                        "(`armcapd ctl load-calibration CAL.json`, `armcapd calibrate --live`)")
        elif cal is None:
            cal = true_calibration(driver)
            source = f"synthetic rig {driver.scenario!r} (seed {driver.seed}), true calibration"
        else:
            source = str(calibration_path)
        fusion = make_fusion(cfg, cal)
        if fusion.count_dtype not in (None, warmed):   # a replay's own config, of a converter of another width
            live_kernel.warm(cfg)
        est = Estimator(cfg, cal)
        log.info("driver %s open, kernels warm in %.1f s; calibration: %s",
                 driver.name, time.monotonic() - t0, source)

        def load_calibration(path):
            check_calibration_file(path)
            c = Calibration.load(path)
            return {**c.to_dict(), "source": str(path)}, c, make_fusion(cfg, c)

        def recorder(path):
            if cfg.physical:
                raise ArmcapError(f"record {path}: records ADC counts; this replay is of a CSV "
                                  f"in physical units")
            return Recorder(path, cfg, driver.name, clock=driver)

        outlets = []
        if lsl or cfg.section("lsl")["enabled"]:
            from armcapd.lab.lsl import LslSink
            outlets.append(LslSink(cfg, driver))
            log.info("LSL outlets %r (source_id %s) and %r", outlets[0].name, outlets[0].source_id,
                     f"{outlets[0].name}-markers")
        return Daemon(cfg, driver, Pipeline(fusion, est),
                      {**(cal.to_dict() if cal else {}), "source": source},
                      load_calibration=load_calibration, recorder_factory=recorder, record=record,
                      context=context, wait_subscribers=wait_subscribers, outlets=outlets)
    except BaseException:
        driver.close()
        raise
