"""``armcapd ctl COMMAND``: send one control request to the running daemon."""

import json
import os

from armcapd.endpoints import DEFAULT_CTL
from armcapd.stream import control

from . import values


def register(sub):
    p = sub.add_parser("ctl", help="control the running daemon (status, tare, record, ...)")
    p.add_argument("--endpoint", default=DEFAULT_CTL, metavar="E", help=f"default: {DEFAULT_CTL}")
    p.add_argument("--keys", metavar="DIR", help="CURVE keys for a daemon that uses them: DIR/server.key "
                   "and DIR/client.key_secret (from `armcapd keys generate`)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the reply")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for command in control.COMMANDS.values():   # the one table of the protocol and the daemon
        a = csub.add_parser(command.cli_name, help=command.help)
        for arg in command.args:
            a.add_argument(arg.name, metavar=arg.name.upper(), nargs=None if arg.required else "?",
                           help=arg.help)
        a.set_defaults(ctl_command=command)
    p.set_defaults(func=run)


def run(args):
    values.endpoint(args.endpoint)
    values.finite(args.timeout, "--timeout", 0)
    command = args.ctl_command
    kw = {}
    for arg in command.args:
        value = getattr(args, arg.name)
        if value is not None:
            kw[arg.name] = os.path.abspath(value) if arg.path else value
    reply = control.request(args.endpoint, command.name, timeout=args.timeout, keys=args.keys, **kw)
    reply.pop("ok")
    if args.json:
        print(json.dumps(reply, default=str))
        return
    for k, v in reply.items():
        print(f"{k}: {json.dumps(v, default=str) if isinstance(v, (dict, list)) else v}")
    if not reply:
        print("ok")
