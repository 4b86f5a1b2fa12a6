"""The ``armcapd`` command: one entry point, one module per subcommand; wiring only.

Each module in ``COMMANDS`` has ``register(subparsers)``, which adds its parser and sets
``func`` to the function that runs it. A user error (:class:`armcapd.errors.ArmcapError`)
prints its message, without a traceback, and exits 2; so does an OS error on a file the user
named. A reader that closes the pipe (``armcapd ctl status | head -1``) ends the command quietly.
A subcommand imports the heavy parts (numba's kernels, the daemon, matplotlib) inside the
function that runs it, so that ``armcapd --help`` and the light commands start at once.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from armcapd import __version__
from armcapd.errors import ArmcapError

#: subcommand modules, in the order ``armcapd --help`` lists them.
COMMANDS = [
    "armcapd.cli.config_cmd",
    "armcapd.cli.devices",
    "armcapd.cli.simulate",
    "armcapd.cli.evaluate",
    "armcapd.cli.vicon",
    "armcapd.cli.record",
    "armcapd.cli.convert",
    "armcapd.cli.calibrate",
    "armcapd.cli.process",
    "armcapd.cli.run",
    "armcapd.cli.tail",
    "armcapd.cli.view",
    "armcapd.cli.ctl",
    "armcapd.cli.keys",
    "armcapd.cli.warm",
]


class HelpFormatter(argparse.HelpFormatter):
    """Help lines that end in the argument's default, where it has one worth saying."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (default in (None, False, [], argparse.SUPPRESS) or "default" in text.lower()
                or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (where to find the usage) and exit 2,
    and whose help shows defaults."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="armcapd", description="Real-time 3D arm motion from two body-mounted inertial sensors.")
    parser.add_argument("--version", action="version", version=f"armcapd {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug log lines")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=Parser)
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args) or 0
    except ArmcapError as e:
        print(f"armcapd: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader left: no more output, and none at exit (stdout's flush would raise again)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:
        if e.filename is None:
            raise
        print(f"armcapd: error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
