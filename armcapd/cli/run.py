"""``armcapd run``: the live daemon (driver -> fusion -> estimator -> pose stream), in the foreground.

With no arguments: the synthetic rig, the shipped config and the rig's own true calibration,
until Ctrl-C. With ``--replay FILE``: a dump replayed through the same path; exits 0 at its end
(or at ``--end``) unless ``--loop``. ``--driver NAME -o KEY=VALUE ...`` picks the driver and its
options (over the config's ``[driver]``); ``--replay FILE`` is short for
``--driver sim -o source=FILE``, ``--speed`` etc. for the sim driver's options of those names.
"""

from armcapd import config as _config
from armcapd import daemon, endpoints
from armcapd.drivers import base
from armcapd.errors import ArmcapError

from . import inputs, outputs

#: the replay flags: short forms of the sim driver's options of these names
REPLAY_FLAGS = ("speed", "start", "end", "loop")


def speed(text):
    return "max" if text == "max" else float(text)


def register(sub):
    p = sub.add_parser("run", help="run the daemon: acquire, estimate, publish poses over ZeroMQ")
    p.add_argument("-c", "--config", metavar="CFG",
                   help="config file (default: the shipped synthetic rig; for --replay the dump's own)")
    p.add_argument("--calibration", metavar="CAL.json", help="calibration to use (default: the synthetic "
                   "rig's true one; none for a live device until `armcapd ctl load-calibration`)")
    p.add_argument("--uncalibrated", action="store_true", help="start without a calibration: imu "
                   "published, poses nan (NO_TARE) until one is loaded (`armcapd calibrate --live`)")
    p.add_argument("--driver", metavar="NAME", help="the driver (default: the config's [driver] name; "
                   "`armcapd devices` lists each one's devices, `--options` its options)")
    p.add_argument("-o", "--driver-option", dest="driver_options", action="append", default=[],
                   metavar="KEY=VALUE", help="a driver option, over the config's [driver.options] "
                   "(repeatable; the value is read as the option's declared type)")
    p.add_argument("--replay", metavar="FILE", help="replay a dump (.armcap or .csv) instead of the "
                   "driver (short for --driver sim -o source=FILE)")
    p.add_argument("--speed", type=speed, metavar="X|max", help="replay speed (default 1: real time)")
    p.add_argument("--start", type=float, metavar="S", help="replay from t = S (s, the file's clock)")
    p.add_argument("--end", type=float, metavar="S", help="replay up to t = S")
    p.add_argument("--loop", action="store_true", help="replay the file over and over")
    p.add_argument("--wait-subscribers", type=int, metavar="N", help="start acquiring (or the "
                   "replay) once N subscribers have joined: each gets every sample from the first")
    p.add_argument("--record", metavar="FILE", help="record the raw blocks to FILE (.armcap)")
    p.add_argument("--pub", metavar="E", help="the pose stream's endpoint, over the config's "
                   "[stream] pub (e.g. tcp://127.0.0.1:5565 for a second rig)")
    p.add_argument("--ctl", metavar="E", help="the control endpoint, over the config's [stream] ctl")
    p.add_argument("--lsl", action="store_true", help="publish the poses and markers over Lab "
                   "Streaming Layer too (as [lsl] enabled = true; needs the extra `lsl`)")
    p.set_defaults(func=run)


def driver_choice(args):
    """(driver name or None for the config's, its typed options, the replayed file or None)."""
    if args.replay and args.driver not in (None, "sim"):
        raise ArmcapError(f"--replay is the sim driver's source option, not one of --driver {args.driver}'s")
    name = "sim" if args.replay else args.driver
    effective = name
    if args.driver_options and effective is None:
        effective = (_config.load(args.config) if args.config else _config.load_default()).section("driver")["name"]
    options = base.parse_options(effective, args.driver_options) if effective else {}
    if args.replay:
        if "source" in options:
            raise ArmcapError("--replay FILE and -o source=...: say it once")
        options["source"] = args.replay
    replay = None
    if effective == "sim" and options.get("source", "synthetic") != "synthetic":
        replay = options.pop("source")
    flags = [f for f in REPLAY_FLAGS if (args.loop if f == "loop" else getattr(args, f) is not None)]
    if flags and not replay:
        raise ArmcapError(f"--{', --'.join(flags)}: only with --replay FILE")
    twice = [f for f in flags if f in options]
    if twice:
        raise ArmcapError(f"--{twice[0]} and -o {twice[0]}=...: say it once")
    options.update({f: getattr(args, f) for f in flags})
    return name, options, replay


def run(args):
    if args.uncalibrated and args.calibration:
        raise ArmcapError("--uncalibrated and --calibration exclude each other")
    if args.wait_subscribers is not None and args.wait_subscribers < 0:
        raise ArmcapError(f"--wait-subscribers: must be 0 or more, got {args.wait_subscribers}")
    if args.record:
        outputs.check_file(args.record, (args.config, args.calibration, args.replay), flag="--record")
    inputs.acquirable(_config.load(args.config) if args.config else _config.load_default())
    stream = {k: getattr(args, k) for k in ("pub", "ctl") if getattr(args, k) is not None}
    for k, ep in stream.items():
        why = endpoints.problem(ep)
        if why:
            raise ArmcapError(f"--{k}: {why}")
    name, options, replay = driver_choice(args)
    d = daemon.open_daemon(config_path=args.config, calibration_path=args.calibration,
                           replay=replay, record=args.record, uncalibrated=args.uncalibrated,
                           wait_subscribers=args.wait_subscribers or 0, driver=name,
                           driver_options=options, lsl=args.lsl, stream=stream)
    return d.run()
