"""``armcapd record FILE [-c CFG] [--duration S]``: raw blocks from the config's driver to a
native ``.armcap`` file (rotating by size or duration); Ctrl-C or SIGTERM stops cleanly."""

import signal

from armcapd import config as _config
from armcapd.drivers import base
from armcapd.drivers.base import EndOfStream
from armcapd.record import Recorder

from . import inputs, outputs, values


def register(sub):
    p = sub.add_parser("record", help="record raw ADC blocks to a .armcap file")
    p.add_argument("file", help="output file, ending in .armcap (never overwritten)")
    p.add_argument("-c", "--config", help="config file (default: the shipped synthetic rig)")
    p.add_argument("--duration", type=float, help="stop after this many seconds of samples")
    p.add_argument("--rotate-mb", type=float, help="start a new file past this size, MB (0: never)")
    p.add_argument("--rotate-s", type=float, help="start a new file past this duration, s (0: never)")
    p.set_defaults(func=run)


def run(args):
    values.finite(args.duration, "--duration", 0, low_open=True)
    outputs.check_file(args.file, (args.config,), flag="FILE")
    cfg = _config.load(args.config) if args.config else _config.load_default()
    inputs.refuse_physical(cfg, "record")
    inputs.acquirable(cfg)
    stop = []
    handler = lambda signum, frame: stop.append(signum)  # noqa: E731
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    driver_name = cfg.section("driver")["name"]
    rec = Recorder(args.file, cfg, driver_name, args.rotate_mb, args.rotate_s)
    drv = base.open_driver(cfg)
    rec.clock = drv
    limit = None if args.duration is None else round(args.duration * cfg.rate_hz)
    try:
        while not stop and (limit is None or rec.samples < limit):
            try:
                block = drv.recv(0.05)
            except EndOfStream:
                break
            if block is not None:
                rec.write(block)
            rec.poll()
    finally:
        rec.close()
        drv.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"{args.file}: {rec.summary()}")
    return 0
