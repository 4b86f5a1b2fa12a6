"""``armcapd process DUMP -c CFG [--calibration CAL.json] [--start S] [--end S]
[--final-position X Y Z] -o POSE.csv``: a dump to poses, one row per sample, orientation causal
as live, positions with look-ahead (:mod:`armcapd.offline`); without a calibration the
orientations only (the arm's columns nan)."""

from __future__ import annotations

from armcapd.errors import ArmcapError

from . import inputs, outputs, values


def register(sub):
    p = sub.add_parser("process", help="estimate the arm's poses over a dump into POSE.csv")
    p.add_argument("dump", help="the dump (.armcap or .csv), or a CSV in physical units "
                                "(a config with [input] format = \"imu-csv\")")
    p.add_argument("-c", "--config", help="config TOML (default: the one in the dump's header)")
    p.add_argument("--calibration", metavar="CAL.json",
                   help="without it only each sensor's orientation is estimated (q1, q2; world x "
                        "the sensor's x axis made horizontal at the tare)")
    p.add_argument("--start", type=float, metavar="S", help="trial start, s on the dump's clock")
    p.add_argument("--end", type=float, metavar="S", help="trial end, s on the dump's clock")
    p.add_argument("--final-position", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="the upper-arm sensor's measured displacement from the tare at the end, "
                        "world frame, m")
    p.add_argument("-o", "--output", required=True, metavar="POSE.csv",
                   help="the poses, one row per input sample (never one of the inputs; an existing "
                        "file only with --force)")
    outputs.add_force(p)
    p.set_defaults(func=run)


def run(args):
    from armcapd import offline, pose
    from armcapd.estimate.calibration import Calibration

    if args.start is not None and args.end is not None and args.end <= args.start:
        raise ArmcapError(f"--end ({args.end:g}) must be after --start ({args.start:g})")
    for flag in ("start", "end"):
        values.finite(getattr(args, flag), f"--{flag}")
    for x in args.final_position or ():
        values.finite(x, "--final-position")
    outputs.check_file(args.output, (args.dump, args.config, args.calibration), args.force)
    d, cfg = inputs.read(args.dump, args.config)
    inputs.warn(d, cfg)
    cal = None if args.calibration is None else Calibration.load(args.calibration)
    if cal is not None and cfg.physical and (cal.matching or cal.corrections):
        print(f"note: {args.calibration}: its matching and corrections are for ADC counts, "
              f"not applied to the physical-unit input")
    res = offline.process(d, cfg, cal, args.start, args.end, args.final_position)
    with open(args.output, "w", encoding="utf-8") as f:
        pose.write_csv(f, res.rows)
    print(f"{args.dump}: {len(res.rows)} rows (the tare at {res.info['tare_start_s']:.3f} s"
          f"{'' if cal else ', orientations only'}) to {args.output}")
