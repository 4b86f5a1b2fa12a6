"""No command overwrites its input (issue 14 item 6): armcapd.cli.outputs, checked before the
work, through links too; and a reader that leaves the pipe ends a command quietly."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from armcapd.cli import outputs
from armcapd.errors import ArmcapError


def test_an_input_is_refused_by_any_name(tmp_path):
    src = tmp_path / "d.armcap"
    src.write_bytes(b"the dump")
    (tmp_path / "sym.armcap").symlink_to(src)
    os.link(src, tmp_path / "hard.armcap")
    for out in (src, tmp_path / "sym.armcap", tmp_path / "hard.armcap", tmp_path / "." / "d.armcap"):
        with pytest.raises(ArmcapError, match="input"):
            outputs.check_file(out, [src], force=True)
    with pytest.raises(ArmcapError, match="input"):   # the output names the input through a link
        outputs.check_file(src, [tmp_path / "sym.armcap"], force=True)
    assert src.read_bytes() == b"the dump"


def test_an_existing_file_needs_force_and_a_folder_must_be_writable(tmp_path):
    old = tmp_path / "cal.json"
    old.write_text("{}")
    with pytest.raises(ArmcapError, match="--force"):
        outputs.check_file(old, [tmp_path / "other"])
    outputs.check_file(old, [tmp_path / "other"], force=True)
    outputs.check_file(tmp_path / "new.json")
    with pytest.raises(ArmcapError, match="does not exist"):
        outputs.check_file(tmp_path / "missing" / "cal.json", force=True)
    with pytest.raises(ArmcapError, match="folder"):
        outputs.check_file(tmp_path, force=True)
    with pytest.raises(ArmcapError, match="is a file"):
        outputs.check_folder(old)
    outputs.check_folder(tmp_path / "new")
    with pytest.raises(ArmcapError, match="does not exist"):
        outputs.check_folder(tmp_path / "a" / "b")


def test_process_and_calibrate_leave_their_inputs_whole(tmp_path):
    """In a real process: the input, by its own name and through a symlink, stays as it was."""
    dump = tmp_path / "d.armcap"
    dump.write_bytes(b"not read: refused before")
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    (tmp_path / "link.json").symlink_to(cal)
    for argv in (["calibrate", "d.armcap", "-o", "d.armcap", "--force"],
                 ["process", "d.armcap", "--calibration", "cal.json", "-o", "link.json", "--force"],
                 ["process", "d.armcap", "--calibration", "cal.json", "-o", "d.armcap"]):
        p = subprocess.run([sys.executable, "-m", "armcapd", *argv], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and "input" in p.stderr, (argv, p.stderr)
    assert dump.read_bytes() == b"not read: refused before" and cal.read_text() == "{}"


def test_a_closed_pipe_is_no_traceback():
    """``armcapd config show | head -1``: the reader has gone before the command writes."""
    r, w = os.pipe()
    os.close(r)
    p = subprocess.run([sys.executable, "-m", "armcapd", "config", "show"], stdout=w,
                       stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(w)
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert p.returncode == 141
