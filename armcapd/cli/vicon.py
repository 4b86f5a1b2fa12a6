"""``armcapd vicon info FILE [--json]``: what a motion-capture take holds, before evaluating against it.

The JSON (a contract), alone on stdout: ``{"format": "nexus-csv" | "c3d", "rate_hz", "frames",
"first_frame", "units": "m", "sections": [...], "markers": [{"name", "visible"}]}``; ``visible``
is the fraction of frames with a position. What the reader assumed or left out goes to stderr.
"""

from __future__ import annotations

import json
import logging
import os
import sys

log = logging.getLogger("armcapd.vicon")


def register(sub):
    p = sub.add_parser("vicon", help="inspect optical motion-capture takes (Nexus CSV, C3D)",
                       description="Inspect optical motion-capture takes (Vicon Nexus CSV exports, C3D files).")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    info = actions.add_parser("info", help="the format, rate, frames, sections and markers of a take",
                              description="Print what a take holds: format, rate, frames, first frame, "
                                          "sections, and each marker with the fraction of frames it is seen in.")
    info.add_argument("file", metavar="FILE", help="a Vicon Nexus CSV export or a C3D file")
    info.add_argument("--json", action="store_true", help="one JSON object on stdout")
    info.set_defaults(func=run_info)


def summary(take) -> dict:
    """The contract's JSON object for a take."""
    return {"format": take.format, "rate_hz": float(take.rate_hz), "frames": int(take.n_frames),
            "first_frame": int(take.first_frame), "units": "m", "sections": list(take.sections),
            "markers": [{"name": name, "visible": take.visible(name)} for name in take.markers]}


def table(s: dict, take) -> str:
    """The summary as a readable page: a header, then one line per marker."""
    out = [f"{take.path}: {s['format']}, {s['rate_hz']:g} Hz, {s['frames']} frames "
           f"({s['frames'] / s['rate_hz']:.2f} s) from frame {s['first_frame']}, units m",
           f"sections: {', '.join(s['sections'])}",
           f"markers: {len(s['markers'])}" + (f" (model outputs left out: {len(take.outputs)})" if take.outputs else ""),
           ""]
    width = max(len("marker"), *(len(m["name"]) for m in s["markers"]))
    out.append(f"  {'marker':<{width}}  visible  description")
    for m in s["markers"]:
        desc = take.descriptions.get(m["name"], "")
        out.append(f"  {m['name']:<{width}}  {100 * m['visible']:6.1f} %  {desc}".rstrip())
    return "\n".join(out)


def run_info(args):
    from armcapd.evaluate import takes

    take = takes.read(args.file)
    for note in take.notes:
        log.warning("%s: %s", args.file, note)
    s = summary(take)
    try:
        print(json.dumps(s) if args.json else table(s, take), flush=True)
    except BrokenPipeError:             # the reader went away (| head): no traceback at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
