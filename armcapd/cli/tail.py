"""``armcapd tail``: print the daemon's stream (POSE.csv rows, or one JSON map a line).

``--topic motion --format csv``: each motion's rows (one per sample) in POSE.csv's columns,
nan where ``motion`` carries none (the orientations, the elbow angle, the flags)."""

import json
import logging
import math
import sys

from armcapd.errors import ArmcapError
from armcapd import pose
from armcapd.stream import arrays, messages
from armcapd.stream.client import DEFAULT_PUB, Subscriber

from . import values

log = logging.getLogger("armcapd.tail")

TOPICS = [t.decode() for t in messages.TOPICS]
WAIT_WARN_S = 3.0


def register(sub):
    p = sub.add_parser("tail", help="print the live stream (pose as POSE.csv rows, or JSON)")
    p.add_argument("--topic", default="pose", choices=TOPICS, help="default: pose")
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    p.add_argument("--format", default="csv", choices=("csv", "json"),
                   help="csv: the columns and number format of `armcapd process` (pose, and "
                        "motion: a row per sample, nan where motion carries no value)")
    p.add_argument("--endpoint", default=DEFAULT_PUB, metavar="E", help=f"default: {DEFAULT_PUB}")
    p.add_argument("--keys", metavar="DIR", help="CURVE keys for a daemon that uses them: DIR/server.key "
                   "and DIR/client.key_secret (from `armcapd keys generate`)")
    p.set_defaults(func=run)


CSV_TOPICS = ("pose", "motion")
_FLAGS_CELL = pose.CSV_COLUMNS.index("flags")


def _motion_line(row) -> str:
    """A motion's row as a POSE.csv line: its flags cell nan (a motion carries none)."""
    row = row.copy()
    row[pose.FLAGS] = 0
    cells = pose.format_csv_row(row).split(",")
    cells[_FLAGS_CELL] = "nan"
    return ",".join(cells)


def _json_safe(v):
    if isinstance(v, float):
        return None if math.isnan(v) or math.isinf(v) else v
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    return v


def run(args):
    if args.format == "csv" and args.topic not in CSV_TOPICS:
        raise ArmcapError(f"--format csv is the POSE.csv format, for --topic pose or motion only "
                          f"(got {args.topic})")
    if args.count is not None and args.count < 1:
        raise ArmcapError(f"--count must be at least 1, got {args.count}")
    values.endpoint(args.endpoint)
    out = sys.stdout
    n = 0
    warned = False
    with Subscriber(args.endpoint, topics=(args.topic,), keys=args.keys) as sub:
        if args.format == "csv":
            out.write(pose.CSV_HEADER + "\n")
            out.flush()
        while args.count is None or n < args.count:
            got = sub.recv(timeout=WAIT_WARN_S)
            if got is None:
                if not warned:
                    log.warning("nothing on %s yet (is `armcapd run` running?)", args.endpoint)
                    warned = True
                continue
            topic, m = got
            if topic != args.topic:
                continue
            if args.format == "csv" and topic == "motion":
                out.writelines(_motion_line(r) + "\n" for r in arrays.motion_rows(m))
            elif args.format == "csv":
                out.write(pose.format_csv_row(arrays.pose_row(m)) + "\n")
            else:
                out.write(json.dumps(_json_safe(m), separators=(",", ":")) + "\n")
            out.flush()
            n += 1
        if sub.lost:
            log.warning("%d samples lost (from seq)", sub.lost)
