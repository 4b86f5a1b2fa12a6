"""What the daemon does for each control command of :data:`armcapd.stream.control.COMMANDS`.

A handler is ``fn(daemon, **arguments) -> dict`` (the reply's fields), registered with
:func:`handles`; a command in the table without a handler here is an error at import. To add
a command: a row in the table (``armcapd ctl`` gets its subcommand from it), a handler here.
"""

from __future__ import annotations

import logging

from armcapd.stream.control import COMMANDS, ControlError, short

log = logging.getLogger("armcapd.daemon")

HANDLERS: dict = {}


def handles(name: str):
    """Register the decorated function as the handler of command ``name``."""
    if name not in COMMANDS:
        raise ValueError(f"no control command {name!r} in armcapd.stream.control.COMMANDS")

    def register(fn):
        HANDLERS[name] = fn
        return fn
    return register


@handles("status")
def _status(d) -> dict:
    return d.status()


@handles("tare")
def _tare(d) -> dict:
    d.pipeline.estimator.request_tare()
    log.info("tare requested")
    return {}


@handles("reset_position")
def _reset_position(d) -> dict:
    d.pipeline.estimator.reset_position()
    d.motions.rebase()   # the motions after it go on from the new origin
    log.info("position reset")
    return {}


@handles("load_calibration")
def _load_calibration(d, path) -> dict:
    d.calibration, cal, fusion = d.load_calibration(path)
    d.pipeline.load_calibration(cal, fusion)
    d.pub.set_meta(d.meta())
    log.info("calibration loaded from %s", short(path))
    return {"calibration": d.calibration}


@handles("record_start")
def _record_start(d, file) -> dict:
    return {"file": d.recording.start(file)}


@handles("record_stop")
def _record_stop(d) -> dict:
    return {"file": d.recording.stop()}


@handles("marker")
def _marker(d, label) -> dict:
    return d.mark(label)


@handles("trial_start")
def _trial_start(d, label="") -> dict:
    if d.trial is not None:
        raise ControlError(f"trial {d.trial['label']!r} is under way since seq {d.trial['seq']} "
                           f"(trial-stop first)")
    reply = d.mark(f"trial-start:{label}" if label else "trial-start")
    d.trial = {"label": label, "seq": reply["seq"]}
    return reply


@handles("trial_stop")
def _trial_stop(d) -> dict:
    if d.trial is None:
        raise ControlError("no trial under way")
    d.trial = None
    return d.mark("trial-stop")


@handles("shutdown")
def _shutdown(d) -> dict:
    log.info("shutdown requested")
    d.stopping = True
    return {"stopping": True}


_missing = set(COMMANDS) - set(HANDLERS)
if _missing:
    raise ImportError(f"control command(s) without a handler: {', '.join(sorted(_missing))}")
