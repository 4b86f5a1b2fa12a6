"""``armcapd simulate OUTDIR --scenario NAME [--seed N]``: a synthetic session into a folder.

Writes the dump (``dump.armcap``), the config that describes it (``config.toml``) and its
ground truth (``truth.npz``: arrays at the dump's samples; ``truth.json``: windows, calibration,
parts), then prints what it wrote. Further outputs plug in through ``EXTRA_WRITERS``:
functions ``(session, outdir, args) -> {what: path}`` run after the four files are written
(``add_arguments(parser)`` of each, when present, adds its options).
"""

from __future__ import annotations

import argparse

from armcapd.errors import ArmcapError

from . import outputs

def _vicon_take(session, outdir, args):
    """vicon.csv and vicon.json: a lab's optical take of the truth (armcapd.sim.vicon)."""
    from armcapd.sim.vicon import write_simulated
    return write_simulated(session, outdir, args)


#: more outputs: callables (session, outdir, args) -> {what: path}; see the module docstring.
EXTRA_WRITERS: list = [_vicon_take]


def register(sub):
    from armcapd.sim import SCENARIOS

    lines = "\n".join(f"  {name}: {desc}" for name, desc in SCENARIOS.items())
    p = sub.add_parser("simulate", help="write a synthetic session (dump, config, ground truth)",
                       description="Write a synthetic session (the dump, its config and its ground truth) "
                       "into OUTDIR.\n\nscenarios:\n" + lines,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("outdir", metavar="OUTDIR", help="the folder to write (created if missing)")
    p.add_argument("--scenario", default="paper", choices=list(SCENARIOS), metavar="NAME",
                   help=f"one of {', '.join(SCENARIOS)} (default: paper)")
    p.add_argument("--seed", type=int, default=0, help="the seed (default 0)")
    p.add_argument("--force", action="store_true", help="replace the files of an earlier run in OUTDIR")
    for w in EXTRA_WRITERS:
        if hasattr(w, "add_arguments"):
            w.add_arguments(p)
    p.set_defaults(func=run)


def run(args):
    from armcapd.sim import synthesize, write_session

    outputs.check_folder(args.outdir)
    if not 0 <= args.seed < 2**63:
        raise ArmcapError(f"--seed: expected 0 to 2^63-1, got {args.seed}")
    s = synthesize(scenario=args.scenario, seed=args.seed)
    paths = write_session(s, args.outdir, overwrite=args.force)
    for w in EXTRA_WRITERS:
        paths.update(w(s, args.outdir, args) or {})
    print(summary(s, paths))
    return 0


def summary(s, paths) -> str:
    i = s.info
    out = [f"scenario {i['scenario']} (seed {i['seed']}): {i['description']}",
           f"{len(s.t)} samples at {s.rate_hz:g} Hz, {s.duration:.3f} s, "
           f"{s.counts.shape[1]} channels"]
    out += [f"  {what:<7} {p}" for what, p in paths.items()]
    w = i["windows"]
    fmt = lambda ab: f"{ab[0]:.3f}-{ab[1]:.3f} s"  # noqa: E731
    out.append("windows:")
    for k in ("static_hanging", "locked_elbow", "elbow_flexion", "final_still"):
        out.append(f"  {k:<15} {fmt(w[k])}")
    out.append(f"  {'stills':<15} " + ", ".join(fmt(ab) for ab in w["stills"]))
    out.append(f"  {'throws':<15} " + ", ".join(fmt(ab) for ab in w["throws"]))
    c = i["calibration"]
    out.append(f"calibration: mounts {c['mount_angle_deg'][0]:.1f} and {c['mount_angle_deg'][1]:.1f} deg "
               f"off aligned, elbow locked at {c['locked_elbow_deg']:g} deg")
    for name, pk in i["peaks"].items():
        out.append(f"peaks {name:<9} {pk['gyro_dps']:7.0f} deg/s {pk['acc_g']:6.1f} g")
    return "\n".join(out)
