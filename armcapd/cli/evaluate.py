"""``armcapd evaluate POSE.csv --vicon FILE -c CFG -o DIR``: compare a pose file with a Vicon take."""

from __future__ import annotations

import logging

from armcapd import config
from armcapd.errors import ArmcapError

from . import outputs

log = logging.getLogger("armcapd.evaluate")

#: the widest --search, s: the offset is searched on a 2 ms grid
SEARCH_MAX_S = 600.0


def register(sub):
    p = sub.add_parser("evaluate", help="compare a POSE.csv with optical motion capture (Vicon)",
                       description="Sync a Vicon take (Nexus CSV export or C3D) with a POSE.csv, align the "
                                   "frames, and write the paper's metrics (metrics.json), figures and a "
                                   "report into DIR.")
    p.add_argument("pose", metavar="POSE.csv", help="the pose rows written by armcapd process")
    p.add_argument("--vicon", required=True, metavar="FILE", help="Vicon Nexus CSV export (or .c3d)")
    p.add_argument("-c", "--config", metavar="CFG", help="the rig's config (default: the shipped one)")
    p.add_argument("--markers", default="", metavar="shoulder=SHO,elbow=ELB,wrist=WRI,sensor1=S1",
                   help="marker names, with or without the Subject: prefix (default: these)")
    p.add_argument("--vicon-start", type=float, default=0.0, metavar="S",
                   help="the take's first frame is at S on the dump's clock, nominally (default 0)")
    p.add_argument("--search", type=float, default=1.0, metavar="S",
                   help="search the time offset within +-S of --vicon-start (default 1 s, at most "
                        f"{SEARCH_MAX_S:g})")
    p.add_argument("--max-gap", type=float, default=0.05, metavar="S",
                   help="bridge occlusions up to S, leave longer ones out (default 0.05 s)")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def parse_markers(text: str) -> dict[str, str]:
    from armcapd.evaluate.evaluation import KEYS

    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, sep, name = item.partition("=")
        if not sep or not name.strip():
            raise ArmcapError(f"--markers: expected KEY=NAME, got {item!r}")
        if key.strip() not in KEYS:
            raise ArmcapError(f"--markers: unknown key {key.strip()!r} (known: {', '.join(KEYS)})")
        out[key.strip()] = name.strip()
    return out


def run(args):
    from armcapd.evaluate import posefile, report, takes
    from armcapd.evaluate.evaluation import evaluate

    markers = parse_markers(args.markers)
    cfg = config.load(args.config) if args.config else config.load_default()
    if not 0 < args.search <= SEARCH_MAX_S or not 0 <= args.max_gap < float("inf"):
        raise ArmcapError(f"--search must be above 0 and at most {SEARCH_MAX_S:g} s, --max-gap "
                          f"finite and not negative")
    if not abs(args.vicon_start) < float("inf"):
        raise ArmcapError(f"--vicon-start: expected a finite number, got {args.vicon_start}")
    outputs.check_folder(args.out, (args.pose, args.vicon, args.config), flag="-o")
    pose = posefile.read(args.pose)
    if abs(pose.rate_hz - cfg.rate_hz) > 0.01 * cfg.rate_hz:
        log.warning("%s: pose rows at %.1f Hz, the config says %g Hz", args.pose, pose.rate_hz, cfg.rate_hz)
    take = takes.read(args.vicon)
    for note in take.notes:
        log.warning("%s: %s", args.vicon, note)
    ev = evaluate(pose, take, markers, args.vicon_start, args.max_gap, args.search)
    for w in ev.warnings:
        log.warning("%s", w)
    m = ev.metrics
    for seg, key in (("upper_arm", "upper_length_m"), ("forearm", "fore_length_m")):
        link = cfg.sensors[seg].link_length_m
        if abs(m[key] - link) > 0.1 * link:
            log.warning("%s: the markers make the %s %.3f m long, the config's link is %.3f m "
                        "(right markers?)", args.vicon, seg, m[key], link)
    paths = report.write(ev, args.out, args.pose, args.vicon)
    print(report.tables(m), end="")
    print("\nwrote " + ", ".join(str(p) for p in paths.values()))
