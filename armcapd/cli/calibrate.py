"""``armcapd calibrate DUMP -c CFG [--static-hanging A:B] [--locked-elbow A:B]
[--elbow-flexion A:B] -o CAL.json``: the paper's calibration from a dump of the protocol."""

from __future__ import annotations

import numpy as np

from armcapd import config as _config
from armcapd import dump as _dump
from armcapd.errors import ArmcapError

WINDOWS = ("static_hanging", "locked_elbow", "elbow_flexion")


def register(sub):
    p = sub.add_parser("calibrate", help="fit E12, the elbow axis, the link directions and the "
                                         "sensors' corrections from a dump of the protocol")
    p.add_argument("dump", help="the dump (.armcap or .csv)")
    p.add_argument("-c", "--config", help="config TOML (default: the one in the dump's header)")
    for w in WINDOWS:
        p.add_argument(f"--{w.replace('_', '-')}", metavar="A:B",
                       help="the window, seconds on the dump's clock (found in the data if left out)")
    p.add_argument("-o", "--output", required=True, help="CAL.json to write")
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
    from armcapd.estimate import fit
    from armcapd.estimate.calibration import Calibration

    cfg = _config.load(args.config) if args.config else None
    d = _dump.read(args.dump, config=cfg)
    cfg = cfg or d.config
    if cfg is None:
        raise ArmcapError(f"{args.dump}: no config in the dump: give one with -c CFG")
    t = np.asarray(d.t, dtype=np.float64)
    given = {}
    for w in WINDOWS:
        v = getattr(args, w)
        if v is not None:
            given[w] = parse_window(v, f"--{w.replace('_', '-')}", t)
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
                      matching=res.matching.to_dict(), corrections=res.corrections.to_dict(),
                      quality=q)
    cal.save(args.output)
    print(f"wrote {args.output}")


def _v(x):
    return "(" + ", ".join(f"{c:+.3f}" for c in x) + ")"
