"""``[daemon] realtime_priority``: SCHED_FIFO for the acquisition thread and ZeroMQ's I/O thread."""

from __future__ import annotations

import logging
import os

import zmq

log = logging.getLogger("armcapd.daemon")


def realtime(priority: int, context) -> int:
    """SCHED_FIFO at ``priority`` for the acquisition thread (set by :class:`Scheduling`) and for
    ZeroMQ's I/O thread (a context option, before its first socket starts the thread): the
    priority, once it is known to be permitted (set on this thread and undone), else 0 with a
    warning. 0 asks for ordinary scheduling."""
    if not priority:
        return 0
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        log.warning("daemon.realtime_priority = %d not permitted (%s): ordinary scheduling; it needs "
                    "CAP_SYS_NICE or RLIMIT_RTPRIO >= %d (systemd: LimitRTPRIO=)", priority, e, priority)
        return 0
    os.sched_setscheduler(0, *old)
    context.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)   # libzmq aborts if this is refused:
    context.set(zmq.THREAD_PRIORITY, priority)             # hence the check above
    log.info("SCHED_FIFO priority %d for the acquisition and ZeroMQ I/O threads", priority)
    return priority


class Scheduling:
    """``with Scheduling(priority):`` this thread SCHED_FIFO ``priority`` (0: unchanged),
    its scheduling restored on the way out."""

    def __init__(self, priority: int):
        self.priority = priority

    def __enter__(self):
        self._old = os.sched_getscheduler(0), os.sched_getparam(0)
        if self.priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
        return self

    def __exit__(self, *exc):
        os.sched_setscheduler(0, *self._old)
