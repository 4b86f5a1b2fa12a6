"""Where a command writes, checked before it does any work: never one of its inputs (the same
file, also through links or another name), never an existing file without ``--force``, and only
into a folder that exists and can be written."""

from __future__ import annotations

import os
from pathlib import Path

from armcapd.errors import ArmcapError


def _same(a: Path, b: Path) -> bool:
    """One file under two names (st_dev and st_ino: hard links, symlinks, ``./``)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _writable_folder(folder: Path, what: str) -> None:
    if not folder.exists():
        raise ArmcapError(f"{what}: the folder {folder} does not exist")
    if not folder.is_dir():
        raise ArmcapError(f"{what}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ArmcapError(f"{what}: the folder {folder} cannot be written")


def add_force(parser) -> None:
    """The ``--force`` flag: replace an existing output file (never an input)."""
    parser.add_argument("--force", action="store_true",
                        help="replace an existing output file (never one of the inputs)")


def _not_an_input(out: Path, inputs, what: str, why: str = "") -> None:
    """Refuse ``out`` if it is one of ``inputs`` (the same file, also through links)."""
    for src in filter(None, inputs):
        if out.exists() and _same(out, Path(src)):
            raise ArmcapError(f"{what}: is the input {src}{why}")


def check_file(output, inputs=(), force=False, flag="-o") -> None:
    """Refuse ``output`` if it is one of ``inputs`` (paths; None ignored), a folder, an existing
    file without ``force``, or in a folder that is missing or read-only."""
    out = Path(output)
    what = f"{flag} {output}"
    _not_an_input(out, inputs, what, " (refusing to overwrite an input)")
    if out.is_dir():
        raise ArmcapError(f"{what}: is a folder, expected a file")
    if out.exists() and not force:
        raise ArmcapError(f"{what}: exists (pass --force to replace it)")
    _writable_folder(out.parent if str(out.parent) else Path("."), what)


def check_folder(outdir, inputs=(), flag="OUTDIR") -> None:
    """Refuse an output folder that is one of ``inputs``, is a file, or cannot be made or
    written (its parent must exist when it does not)."""
    out = Path(outdir)
    what = f"{flag} {outdir}"
    _not_an_input(out, inputs, what)
    if out.exists():
        if not out.is_dir():
            raise ArmcapError(f"{what}: is a file, expected a folder")
        _writable_folder(out, what)
    else:
        _writable_folder(out.parent if str(out.parent) else Path("."), what)
