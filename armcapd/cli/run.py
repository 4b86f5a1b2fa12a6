"""``armcapd run``: the live daemon (driver -> fusion -> estimator -> pose stream), in the foreground.

With no arguments: the synthetic rig, the shipped config and the rig's own true calibration,
until Ctrl-C. With ``--replay FILE``: a dump replayed through the same path; exits 0 at its end
(or at ``--end``) unless ``--loop``.
"""

from armcapd import daemon
from armcapd.errors import ArmcapError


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
    p.add_argument("--replay", metavar="FILE", help="replay a dump (.armcap or .csv) instead of the driver")
    p.add_argument("--speed", type=speed, metavar="X|max", help="replay speed (default 1: real time)")
    p.add_argument("--start", type=float, metavar="S", help="replay from t = S (s, the file's clock)")
    p.add_argument("--end", type=float, metavar="S", help="replay up to t = S")
    p.add_argument("--loop", action="store_true", help="replay the file over and over")
    p.add_argument("--wait-subscribers", type=int, metavar="N", help="start acquiring (or the "
                   "replay) once N subscribers have joined: each gets every sample from the first")
    p.add_argument("--record", metavar="FILE", help="record the raw blocks to FILE (.armcap)")
    p.add_argument("--lsl", action="store_true", help="publish the poses and markers over Lab "
                   "Streaming Layer too (as [lsl] enabled = true; needs the extra `lsl`)")
    p.set_defaults(func=run)


def run(args):
    replay_only = [o for o in ("speed", "start", "end") if getattr(args, o) is not None]
    if args.loop:
        replay_only.append("loop")
    if replay_only and not args.replay:
        raise ArmcapError(f"--{', --'.join(replay_only)}: only with --replay FILE")
    if args.uncalibrated and args.calibration:
        raise ArmcapError("--uncalibrated and --calibration exclude each other")
    d = daemon.open_daemon(config_path=args.config, calibration_path=args.calibration,
                           replay=args.replay, speed=args.speed, start=args.start, end=args.end,
                           loop=args.loop, record=args.record, uncalibrated=args.uncalibrated,
                           wait_subscribers=args.wait_subscribers or 0, lsl=args.lsl)
    return d.run()
