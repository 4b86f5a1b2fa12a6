"""The daemon, in rooms: :mod:`.loop` (the acquisition loop, sockets, the per-block sinks),
:mod:`.status` (figures, ``status``, the watchdog), :mod:`.recording`, :mod:`.commands` (a
handler per control command), :mod:`.sequence` (the published seq's continuation),
:mod:`.realtime` (SCHED_FIFO) and :mod:`.build` (:func:`open_daemon`). The block step itself
is :class:`armcapd.pipeline.Pipeline`'s."""

from .build import make_fusion, open_daemon, true_calibration
from .loop import Daemon

__all__ = ["Daemon", "make_fusion", "open_daemon", "true_calibration"]
