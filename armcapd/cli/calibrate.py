"""``armcapd calibrate DUMP -c CFG [--static-hanging A:B] [--locked-elbow A:B]
[--elbow-flexion A:B] -o CAL.json``: the paper's calibration from a dump of the protocol.

``armcapd calibrate DUMP -c CFG --free-motion [--start S] [--end S] -o CAL.json``: the elbow axis
from arbitrary motion of both segments (:mod:`armcapd.estimate.free_motion`), with what the data
determine of E12, L1, L2 (null where they do not); a joint that is not a hinge, or too little
excitation, is refused (exit 2, nothing written).

``armcapd calibrate --live [--endpoint E] [--ctl E] [--yes] -o CAL.json``: the same, guided
step by step with the running daemon (:mod:`armcapd.cli.guided`), loaded into it at the end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from armcapd import config as _config
from armcapd.config import SCHEMA
from armcapd.errors import ArmcapError

from . import inputs, outputs, values

WINDOWS = ("static_hanging", "locked_elbow", "elbow_flexion")


def register(sub):
    p = sub.add_parser("calibrate", help="fit E12, the elbow axis, the link directions and the "
                                         "sensors' corrections from a dump of the protocol")
    p.add_argument("dump", nargs="?", help="the dump (.armcap or .csv), or a CSV in physical units "
                   "(a config with [input] format = \"imu-csv\": no matching of the parts, no "
                   "fit of the sensors' gains and biases); not with --live")
    p.add_argument("-c", "--config", help="config TOML (default: the one in the dump's header; "
                                          "with --live the daemon's)")
    for w in WINDOWS:
        p.add_argument(f"--{w.replace('_', '-')}", metavar="A:B",
                       help="the window, seconds on the dump's clock (found in the data if left out)")
    p.add_argument("-o", "--output", required=True, help="CAL.json to write")
    outputs.add_force(p)
    f = p.add_argument_group("from free motion")
    f.add_argument("--free-motion", action="store_true", help="the elbow axis (and what the data "
                   "determine of E12, L1, L2) from arbitrary motion of both segments")
    f.add_argument("--start", type=float, metavar="S", help="with --free-motion: from S seconds "
                   "on the dump's clock (default: its start)")
    f.add_argument("--end", type=float, metavar="S", help="with --free-motion: up to S seconds "
                   "(default: its end)")
    g = p.add_argument_group("guided, with the running daemon")
    g.add_argument("--live", action="store_true", help="walk through the protocol's steps with the "
                   "daemon, check each at once, save CAL.json and load it into the daemon")
    g.add_argument("--endpoint", metavar="E", help=f"the daemon's stream (default: the config's, "
                   f"else {SCHEMA['stream']['pub'].default})")
    g.add_argument("--ctl", metavar="E", help=f"the daemon's control (default: the config's, else "
                   f"{SCHEMA['stream']['ctl'].default})")
    g.add_argument("--record", metavar="FILE", help="the daemon records the session here (.armcap; "
                   "default: beside CAL.json, CAL-session-<time>.armcap)")
    g.add_argument("--attempts", type=int, default=3, metavar="N", help="tries per step (default 3)")
    g.add_argument("--yes", action="store_true", help="do not wait for Enter before each step")
    g.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="the longest wait for the daemon, s (default 10)")
    p.set_defaults(func=run)


def parse_window(text, flag, t):
    """'A:B' seconds -> (start, stop) sample indices into t (s)."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise ArmcapError(f"{flag}: expected A:B in seconds, got {text!r}") from None
    if not a < b:
        raise ArmcapError(f"{flag}: A must be below B, got {text!r}")
    if a < t[0] or b > t[-1]:
        raise ArmcapError(f"{flag}: {text} lies outside the dump ({t[0]:g}:{t[-1]:g} s)")
    return int(np.searchsorted(t, a)), int(np.searchsorted(t, b))


def run(args):
    if args.live:
        return run_live(args)
    if args.dump is None:
        raise ArmcapError("give the DUMP to calibrate from, or --live for the guided calibration")
    live_only = [o for o in ("endpoint", "ctl", "record") if getattr(args, o) is not None]
    if live_only or args.yes:
        raise ArmcapError(f"--{', --'.join(live_only + (['yes'] if args.yes else []))}: only with --live")
    outputs.check_file(args.output, (args.dump, args.config), args.force)
    if args.free_motion:
        return run_free_motion(args)
    if args.start is not None or args.end is not None:
        raise ArmcapError("--start, --end: only with --free-motion")
    from armcapd.estimate import fit
    from armcapd.estimate.calibration import Calibration

    d, cfg = inputs.read(args.dump, args.config)
    inputs.warn(d, cfg)
    t = np.asarray(d.t, dtype=np.float64)
    given = {}
    for w in WINDOWS:
        v = getattr(args, w)
        if v is not None:
            given[w] = parse_window(v, f"--{w.replace('_', '-')}", t)
    if cfg.physical:
        res = fit.calibrate_si(cfg, d.gyro, d.acc, given, t0=float(t[0]))
        if res.quality["missing_filled"]:
            print(f"{args.dump}: {res.quality['missing_filled']} samples with missing values "
                  f"interpolated for the fits")
    else:
        res = fit.calibrate(cfg, d.counts, given, t0=float(t[0]))
    print(f"{args.dump}: found {fit.describe(res.found, cfg.rate_hz, float(t[0])) or 'no windows'}")
    for w in WINDOWS:
        a, b = res.windows[w]
        how = "given" if w in given else "found"
        print(f"  used {w.replace('_', '-')}: {t[a]:.2f}:{t[min(b, len(t) - 1)]:.2f} s ({how})")
    q = res.quality
    print(f"  E12: rotation {q['E12']['angle_deg']:.2f} deg, residual {q['E12']['residual_dps']:.2f} deg/s, "
          f"excitation {', '.join(f'{x:.0f}' for x in q['E12']['excitation_dps'])} deg/s")
    print(f"  elbow axis: e1 {_v(res.e1)}, e2 {_v(res.e2)}, spread {q['elbow_axis']['spread_deg']:.2f} deg, "
          f"excursion {q['elbow_axis']['excursion_deg']:.0f} deg")
    print(f"  links: L1 {_v(res.L1)}, L2 {_v(res.L2)}; mount angles "
          f"{q['mount_angle_deg']['upper_arm']:.1f}, {q['mount_angle_deg']['forearm']:.1f} deg")
    cal = Calibration(E12=res.E12, e1=res.e1, e2=res.e2, L1=res.L1, L2=res.L2,
                      matching=res.matching.to_dict() if res.matching else None,
                      corrections=res.corrections.to_dict() if res.corrections else None,
                      quality=q)
    cal.save(args.output)
    print(f"wrote {args.output}")


def run_free_motion(args):
    from armcapd.estimate import free_motion

    wins = [f"--{w.replace('_', '-')}" for w in WINDOWS if getattr(args, w) is not None]
    if wins:
        raise ArmcapError(f"{', '.join(wins)}: not with --free-motion (use --start, --end)")
    d, cfg = inputs.read(args.dump, args.config)
    inputs.warn(d, cfg)
    t = np.asarray(d.t, dtype=np.float64)
    a = 0 if args.start is None else int(np.searchsorted(t, args.start))
    b = len(t) if args.end is None else int(np.searchsorted(t, args.end))
    if args.start is not None and not t[0] <= args.start < t[-1]:
        raise ArmcapError(f"--start {args.start:g}: outside the dump ({t[0]:g}:{t[-1]:g} s)")
    if b <= a:
        raise ArmcapError(f"--end {args.end:g}: must lie after --start and the dump's start "
                          f"({t[0]:g}:{t[-1]:g} s)")
    what = f"{args.dump} {t[a]:.2f}:{t[b - 1]:.2f} s"
    if cfg.physical:
        fit, tables = free_motion.calibrate_si(cfg, d.gyro, d.acc, d.seq, a, b, what), (None, None)
    else:
        fit, *tables = free_motion.calibrate_counts(cfg, d.counts, a, b, what)
    write_free_motion(fit, *tables, args.output, what)


def write_free_motion(fit, matching, corrections, output, what):
    """Print the fit's summary and write CAL.json (null where not determined)."""
    from armcapd.estimate import free_motion

    q = fit.quality
    print(f"{what}: elbow axis e1 {_v(fit.e1)}, e2 {_v(fit.e2)}, uncertainty "
          f"{', '.join(f'{x:.2f}' for x in q['axis_uncertainty_deg'])} deg, hinge residual "
          f"{q['hinge_residual_deg']:.2f} deg")
    print(f"  excitation: upper arm {', '.join(f'{x:.0f}' for x in q['excitation_dps']['upper arm'])}, "
          f"forearm {', '.join(f'{x:.0f}' for x in q['excitation_dps']['forearm'])} deg/s; "
          f"flexion {q['flexion_dps']:.0f} deg/s")
    if fit.L1 is None:
        print("  joint centre not determined: E12, L1, L2 null")
    else:
        print(f"  joint centre r1 {_v(fit.r1)}, r2 {_v(fit.r2)} m; L1 {_v(fit.L1)}, L2 {_v(fit.L2)}")
    for name, qs in (q.get("sensor_errors") or {}).items():
        if qs["gain_fitted"]:
            print(f"  {name.replace('_', ' ')}: accelerometer axes {qs['acc_axes_rotation_deg']:.2f} deg "
                  f"off the gyro's (+-{qs['acc_rotation_se_deg']:.2f}), gyro scale "
                  f"{', '.join(f'{x:.3f}' for x in qs['gyro_scale'])}")
        else:
            print(f"  {name.replace('_', ' ')}: gains not fitted ({qs['reason']})")
    Path(output).write_text(json.dumps(free_motion.cal_dict(fit, matching, corrections), indent=2)
                            + "\n", encoding="utf-8")
    print(f"wrote {output}")


def run_live(args):
    from . import guided

    if args.dump is not None:
        raise ArmcapError(f"--live calibrates from the daemon's stream, not from {args.dump}")
    wins = [f"--{w.replace('_', '-')}" for w in WINDOWS if getattr(args, w) is not None]
    if wins:
        raise ArmcapError(f"{', '.join(wins)}: not with --live (the steps find the windows)")
    if args.attempts < 1:
        raise ArmcapError(f"--attempts must be at least 1, got {args.attempts}")
    outputs.check_file(args.output, (args.config, args.record), args.force)
    for flag in ("endpoint", "ctl"):
        if getattr(args, flag) is not None:
            values.endpoint(getattr(args, flag), f"--{flag}")
    values.finite(args.timeout, "--timeout", 0, low_open=True)
    cfg = _config.load(args.config) if args.config else None
    stream = cfg.section("stream") if cfg else {k: v.default for k, v in SCHEMA["stream"].items()}
    guided.run(args.endpoint or stream["pub"], args.ctl or stream["ctl"], args.output,
               record=args.record, config=cfg, attempts=args.attempts, yes=args.yes,
               timeout=args.timeout)


def _v(x):
    return "(" + ", ".join(f"{c:+.3f}" for c in x) + ")"
