"""``armcapd convert IN OUT``: native (.armcap) <-> CSV (.csv), told by extension; bit-exact
(counts, seq, t, the markers, and the header with its config; CSV carries the header and the
markers in ``#`` comment lines)."""

from pathlib import Path

from armcapd import dumps
from armcapd.errors import ArmcapError, DataError


def register(sub):
    p = sub.add_parser("convert", help="convert a dump between native .armcap and .csv")
    p.add_argument("input", help="the dump to read (.armcap or .csv)")
    p.add_argument("output", help="the dump to write, its format by suffix (never overwritten)")
    p.set_defaults(func=run)


def convert(src, dst):
    """Convert one dump; returns the Dump read (its warnings say what a damaged input lost)."""
    if Path(dst).exists():
        raise ArmcapError(f"{dst}: exists (convert never overwrites)")
    try:
        d = dumps.read(src)
    except DataError as e:
        if Path(src).suffix.lower() == dumps.CSV_EXT:   # perhaps a CSV in physical units
            raise DataError(f"{e} (convert is for ADC count dumps; a CSV in physical units is "
                            f"read as it is by calibrate, process and run --replay with its "
                            f"config)") from None
        raise
    dumps.write(dst, d.header, d.seq, d.counts, d.t, d.markers)
    return d


def run(args):
    d = convert(args.input, args.output)
    for w in d.warnings:
        print(f"warning: {w}")
    marks = f", {len(d.markers)} markers" if d.markers else ""
    print(f"{args.output}: {len(d)} samples x {d.n_channels} channels{marks} from {args.input}")
