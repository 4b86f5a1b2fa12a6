"""``armcapd config check FILE``: validate a config (its driver's options too) and report every problem."""

from armcapd import config
from armcapd.drivers import base
from armcapd.errors import ConfigError


def register(sub):
    p = sub.add_parser("config", help="check a config file, or show one with every default")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    c = csub.add_parser("check", help="validate FILE; exit 2 listing every problem")
    c.add_argument("file", help="the config file (TOML)")
    c.set_defaults(func=check)
    s = csub.add_parser("show", help="print the config, every section with its defaults filled in "
                        "and each key's meaning (default: the shipped one)")
    s.add_argument("file", nargs="?", help="the config to show (default: the shipped one)")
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
    cfg = config.load(args.file) if args.file else config.load_default()
    print(f"# {cfg.path}, every key (defaults filled in)\n")
    print(config.documented(cfg), end="")
