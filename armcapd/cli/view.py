"""``armcapd view``: the live 3D view of the arm in a browser, on http://127.0.0.1:8710/."""

import argparse

from armcapd.stream.client import DEFAULT_PUB

DEFAULT_PORT = 8710


def port(text):
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}")
    return value


def register(sub):
    p = sub.add_parser("view", help="serve a live 3D view of the arm to a browser")
    p.add_argument("--endpoint", default=DEFAULT_PUB, metavar="E",
                   help=f"the daemon's stream (default: {DEFAULT_PUB})")
    p.add_argument("--port", type=port, default=DEFAULT_PORT, metavar="PORT",
                   help=f"the page's port on 127.0.0.1 (default: {DEFAULT_PORT}; 0: a free one)")
    p.add_argument("--keys", metavar="DIR", help="CURVE keys for a daemon that uses them "
                   "(as for `armcapd tail`)")
    p.set_defaults(func=run)


def run(args):
    from armcapd.view.server import ViewServer

    server = ViewServer(args.endpoint, args.port, keys=args.keys)
    print(f"armcapd view: {server.url} (the daemon's stream {args.endpoint}); Ctrl-C stops",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0
