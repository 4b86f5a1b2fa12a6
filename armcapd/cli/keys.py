"""``armcapd keys generate [DIR]``: CURVE keys for a daemon that serves other machines."""

from armcapd.stream import security

DEFAULT_DIR = "keys"


def register(sub):
    p = sub.add_parser("keys", help="CURVE keys for binding the stream and control beyond loopback")
    ksub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    g = ksub.add_parser("generate", help="write a server and a client keypair (ZeroMQ Z85 certificates)")
    g.add_argument("dir", nargs="?", default=DEFAULT_DIR, metavar="DIR",
                   help=f"where to write them (default: ./{DEFAULT_DIR}; made 0700 if new)")
    g.add_argument("--force", action="store_true", help="replace keys already in DIR")
    p.set_defaults(func=run)


def run(args):
    files = security.generate(args.dir, force=args.force)
    for role, path in files.items():
        print(f"{role}: {path}")
    print(f"daemon: [stream] keys_dir = \"{files['server_secret'].parent.resolve()}\"; a client: "
          f"server.key and client.key_secret in a directory given as --keys DIR")
