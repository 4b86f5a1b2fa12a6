"""The daemon, in rooms: :mod:`.loop` (the acquisition loop, sockets, the per-block sinks),
:mod:`.status` (figures, ``status``, the watchdog), :mod:`.recording`, :mod:`.commands` (a
handler per control command), :mod:`.sequence` (the published seq's continuation),
:mod:`.realtime` (SCHED_FIFO), :mod:`.motions` and :mod:`.motion_worker` (the ``motion``
topic, corrected in a process of its own) and :mod:`.build` (:func:`open_daemon`). The block
step itself is :class:`armcapd.pipeline.Pipeline`'s.

The names below are imported when first used: the motion worker process imports this package
without the numba kernels."""

__all__ = ["Daemon", "make_fusion", "open_daemon", "true_calibration"]


def __getattr__(name):
    if name == "Daemon":
        from .loop import Daemon
        return Daemon
    if name in __all__:
        from . import build
        return getattr(build, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
