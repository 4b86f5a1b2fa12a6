"""Read a motion-capture take, the format chosen by the file's suffix: ``.c3d`` (:mod:`.c3d`),
anything else a Vicon Nexus CSV export (:mod:`.nexus_csv`)."""

from __future__ import annotations

from pathlib import Path

from . import c3d, nexus_csv
from .take import Take

#: suffix (lower case) -> reader; the rest go to the Nexus CSV reader.
READERS = {".c3d": c3d.read}


def read(path) -> Take:
    """The take in ``path`` (see :class:`armcapd.evaluate.take.Take`)."""
    return READERS.get(Path(path).suffix.lower(), nexus_csv.read)(path)
