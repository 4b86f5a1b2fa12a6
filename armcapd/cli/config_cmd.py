"""``armcapd config check FILE``: validate a config (its driver's options too) and report every problem."""

from armcapd import config
from armcapd.drivers import base
from armcapd.errors import ConfigError


def register(sub):
    p = sub.add_parser("config", help="check a config file")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    c = csub.add_parser("check", help="validate FILE; exit 2 listing every problem")
    c.add_argument("file")
    c.set_defaults(func=check)
    s = csub.add_parser("show", help="print the shipped default config (or FILE, normalised)")
    s.add_argument("file", nargs="?")
    s.set_defaults(func=show)


def check(args):
    cfg = config.load(args.file)
    try:
        base.get_driver_class(cfg.section("driver")["name"])
    except base.DriverError as e:
        raise ConfigError(args.file, [f"driver.name: {e}"]) from None
    if cfg.physical:
        inp = cfg.section("input")
        time = f"time column {inp['time']!r}" if inp["time"] else "no time column"
        print(f"{args.file}: ok (imu-csv, {len(cfg.sensors)} sensors, {time}, {cfg.rate_hz:g} Hz)")
        return
    n = sum(len(p.channels) for s in cfg.sensors.values() for p in s.parts.values())
    print(f"{args.file}: ok ({len(cfg.sensors)} sensors, {n} channels of {cfg.n_channels}, "
          f"{cfg.rate_hz:g} Hz)")


def show(args):
    if args.file:
        print(config.dumps(config.load(args.file).raw), end="")
    else:
        print(config.default_path().read_text(), end="")
