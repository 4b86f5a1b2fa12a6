"""``armcapd ctl COMMAND``: send one control request to the running daemon."""

import json
import os

from armcapd.config import SCHEMA
from armcapd.stream import control

DEFAULT_CTL = SCHEMA["stream"]["ctl"].default

#: command line name -> (request, argument name, help); paths are sent absolute
ACTIONS = {
    "status": ("status", None, "the daemon's status"),
    "tare": ("tare", None, "tare now (hold the arm still)"),
    "reset-position": ("reset_position", None, "zero the position and velocity"),
    "load-calibration": ("load_calibration", "path", "load CAL.json into the daemon"),
    "record-start": ("record_start", "file", "start recording to FILE"),
    "record-stop": ("record_stop", None, "stop recording"),
    "marker": ("marker", "label", "put a labelled marker into the recording"),
    "trial-start": ("trial_start", "label", "start a trial: the marker trial-start:LABEL "
                    "(LABEL optional)"),
    "trial-stop": ("trial_stop", None, "end the trial: the marker trial-stop"),
    "shutdown": ("shutdown", None, "stop the daemon"),
}
PATHS = ("path", "file")
OPTIONAL = {"trial-start"}   # their argument may be left out


def register(sub):
    p = sub.add_parser("ctl", help="control the running daemon (status, tare, record, ...)")
    p.add_argument("--endpoint", default=DEFAULT_CTL, metavar="E", help=f"default: {DEFAULT_CTL}")
    p.add_argument("--keys", metavar="DIR", help="CURVE keys for a daemon that uses them: DIR/server.key "
                   "and DIR/client.key_secret (from `armcapd keys generate`)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the reply")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, (_, arg, text) in ACTIONS.items():
        a = csub.add_parser(name, help=text)
        if arg:
            a.add_argument(arg, metavar=arg.upper(), nargs="?" if name in OPTIONAL else None)
    p.set_defaults(func=run)


def run(args):
    cmd, arg, _ = ACTIONS[args.action]
    kw = {}
    if arg:
        value = getattr(args, arg)
        if value is not None:
            kw[arg] = os.path.abspath(value) if arg in PATHS else value
    reply = control.request(args.endpoint, cmd, timeout=args.timeout, keys=args.keys, **kw)
    reply.pop("ok")
    if args.json:
        print(json.dumps(reply, default=str))
        return
    for k, v in reply.items():
        print(f"{k}: {json.dumps(v, default=str) if isinstance(v, (dict, list)) else v}")
    if not reply:
        print("ok")
