"""Every subcommand and every argument has a help line; defaults are shown (issue 14 item 11)."""

from __future__ import annotations

import argparse
import subprocess
import sys

from armcapd.cli import build_parser


def _walk(parser, name, found):
    """(command path, subcommand and argument, its help) of every action, recursively."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {c.dest: c.help for c in action._choices_actions}
            for cname, sub in action.choices.items():
                found.append((name, cname, helps.get(cname)))
                _walk(sub, f"{name} {cname}", found)
        else:
            found.append((name, "/".join(action.option_strings) or action.dest, action.help))
    return found


def test_every_command_and_argument_has_a_help_line():
    found = _walk(build_parser(), "armcapd", [])
    assert len(found) > 100                          # the whole tree was walked
    missing = [f"{n}: {a}" for n, a, h in found if not h or h == argparse.SUPPRESS]
    assert not missing, missing


def test_help_shows_defaults_in_a_real_process():
    out = subprocess.run([sys.executable, "-m", "armcapd", "ctl", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0
    flat = " ".join(out.stdout.split())
    assert "seconds to wait for the reply (default: 5.0)" in flat
    run = subprocess.run([sys.executable, "-m", "armcapd", "run", "--help"], capture_output=True,
                         text=True, timeout=120)
    flat = " ".join(run.stdout.split())
    assert run.returncode == 0 and "--pub E" in flat and "--ctl E" in flat
