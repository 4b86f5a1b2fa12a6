"""``armcapd devices``: what each driver can see on this machine."""

import json

from armcapd.drivers import base


def register(sub):
    p = sub.add_parser("devices", help="list what each driver can see")
    p.add_argument("--json", action="store_true", help="one JSON object per device")
    p.set_defaults(func=run)


def run(args):
    for name in base.known_drivers():
        try:
            devices = base.get_driver_class(name).list_devices()
        except base.DriverError as e:
            print(f"{name}: unavailable: {e}")
            continue
        if args.json:
            for d in devices:
                print(json.dumps({"driver": name, **d}))
            continue
        print(f"{name}: {len(devices)} device(s)")
        for d in devices:
            print("  " + "  ".join(f"{k}={v}" for k, v in d.items()))
