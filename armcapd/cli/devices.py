"""``armcapd devices``: what each driver can see on this machine, as the options that open it
(``armcapd run --driver NAME -o KEY=VALUE ...``); ``--options``: the options each driver takes."""

import json

from armcapd.drivers import base


def register(sub):
    p = sub.add_parser("devices", help="list what each driver can see (and, with --options, the "
                                       "options each takes)")
    p.add_argument("--json", action="store_true", help="one JSON object per device: the driver, "
                   "what is known of the device, and under \"options\" the options that open it")
    p.add_argument("--options", action="store_true", help="list each driver's declared options "
                   "(type, unit, default, meaning) instead")
    p.set_defaults(func=run)


def run(args):
    for name in base.known_drivers():
        try:
            cls = base.get_driver_class(name)
            devices = [] if args.options else cls.list_devices()
        except base.DriverError as e:
            print(f"{name}: unavailable: {e}")
            continue
        if args.options:
            print(f"{name}: {len(cls.OPTIONS)} option(s)")
            for key, opt in cls.OPTIONS.items():
                print(f"  {key}: {opt.describe()}")
            continue
        if args.json:
            for d in devices:
                print(json.dumps({"driver": name, **d, **d.info, "options": dict(d)}))
            continue
        print(f"{name}: {len(devices)} device(s)")
        for d in devices:
            print("  " + "  ".join(f"{k}={v}" for k, v in {**d, **d.info}.items()))
