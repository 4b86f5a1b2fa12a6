"""The motion worker: a process of its own that corrects each motion for the daemon's ``motion``
topic, so the correction never holds the publishing process's interpreter.

``python -m armcapd.daemon.motion_worker ENDPOINT MAX_ROWS`` (started by
:class:`.motions.MotionWorker`; a motion of more than MAX_ROWS samples is not corrected):
binds a ZeroMQ PAIR socket at ``ENDPOINT`` (``ipc://``, a private folder) and feeds the rows it
gets to :class:`armcapd.estimate.motions.Motions`; each closed motion goes back as the
``motion`` map's bytes ready to publish. It runs SCHED_BATCH (its wake-ups never preempt the
daemon's threads; a fair share of the CPU all the same), niced by :data:`NICE`, BLAS single-threaded,
and ends when told (:data:`STOP`, after answering what came before) or when its standard input
closes (the daemon gone, even killed: then it removes the daemon's folder of endpoints); SIGINT (Ctrl-C in the daemon's terminal reaches both) is
the daemon's to act on. Its warnings go to its standard error (the daemon's).

The wire, every number native float64/int64 raw bytes (nothing pickled):

- daemon -> worker: ``[TARE, gen]`` (a new tare: the motions start afresh from the origin),
  ``[REBASE, gen]`` (start afresh from the live position at the first anchor: after a
  ``reset-position``, a restart or rows lost), ``[ROWS, (seq0, n), rows (n, pose.WIDTH),
  f1 (n, 3), w1 (n, 3)]`` (consecutive tared pose rows, a batch of :data:`.motions.BATCH_S`,
  sensor 1's specific force m/s^2 and rate rad/s),
  ``[STOP]``;
- worker -> daemon: ``[READY]`` (warm), ``[MOTION, (gen, seq1), body, (delta, v_end,
  acc_bias)]`` (the ``motion`` map's bytes; the anchor's seq; the position change there and
  the end velocity, m and m/s, world frame; the upper-arm accelerometer's bias the correction
  found, m/s^2, its frame), ``[BYE]`` (stopped).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import sys

import numpy as np
import zmq

from armcapd import flags, pose
from armcapd.estimate.motions import Motions
from armcapd.stream import arrays, messages

log = logging.getLogger("armcapd.motions")

TARE, REBASE, ROWS, STOP, READY, MOTION, BYE = (b"tare", b"rebase", b"rows", b"stop", b"ready",
                                                b"motion", b"bye")
#: the worker's niceness: below the daemon's publishing path when the cores are contended
NICE = 5
#: the worker's environment over the daemon's: its BLAS single-threaded (OpenBLAS's thread
#: would spin on the second core after each call, taking it from the publishing path)
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_EXTRA = (pose.SENSOR1, pose.SHOULDER, pose.ELBOW_POS, pose.WRIST)


def ints(*x) -> bytes:
    return np.array(x, np.int64).tobytes()


def floats(*x) -> bytes:
    return np.concatenate([np.asarray(a, np.float64).ravel() for a in x]).tobytes()


class Corrector:
    """The motions of one worker: a tracker per tare, each closed motion packed."""

    def __init__(self, max_rows: int):
        self.max_rows = max_rows
        self.gen, self.tracker, self.offset = 0, Motions(), np.zeros(3)

    def restart(self, gen: int, from_origin: bool):
        """Afresh: from the origin (a tare) or from the live position at the first anchor."""
        self.gen, self.tracker = gen, Motions()
        self.offset = np.zeros(3) if from_origin else None

    def rows(self, seq0: int, rows, f1, w1) -> list[list[bytes]]:
        """Feed tared rows; the MOTION messages of the motions they close."""
        out = []
        try:
            fl = rows[:, pose.FLAGS].astype(np.int64)
            seq = seq0 + np.arange(len(rows), dtype=np.float64)
            extra = np.column_stack([seq, rows[:, pose.T]] + [rows[:, sl] for sl in _EXTRA])
            for mv in self.tracker.feed(rows[:, pose.T], rows[:, pose.E1].reshape(-1, 3, 3), f1, w1,
                                        (fl & flags.STILL) != 0, (fl & flags.RETARE) != 0, extra,
                                        rows[:, pose.SENSOR1] - rows[:, pose.SHOULDER]):
                if self.offset is None:   # rebased: from the live position at the first anchor
                    self.offset = mv.extra[0, 2:5] - mv.p[0]
                mv.p = mv.p + self.offset
                out.append(self.pack(mv))
            if self.tracker.held > self.max_rows:
                log.warning("a motion longer than %d samples: not corrected", self.max_rows)
                self.restart(self.gen, False)
        except Exception:   # never the worker's end: the motions start afresh
            log.exception("motion correction failed; starting afresh")
            self.restart(self.gen, False)
        return out

    def pack(self, mv) -> list[bytes]:
        seq, t, live = mv.extra[:, 0], mv.extra[:, 1], mv.extra[:, 2:].reshape(-1, 4, 3)
        shift = mv.p - live[:, 0]
        pos = {key: live[1:, i] + shift[1:] for i, key in enumerate(messages.MOTION_VECTORS)}
        body = arrays.pack_motion(int(seq[1]), int(seq[-1]), t[1:], pos)
        return [MOTION, ints(self.gen, int(seq[-1])), body, floats(shift[-1], mv.v[-1], mv.acc_bias)]


def warm():
    """Run one synthetic motion (a still, a swing, a still) through a Corrector: numpy's and
    LAPACK's first calls are made before the first real motion."""
    n = 3000
    t = np.arange(n) / 1000.0
    rows = np.zeros((n, pose.WIDTH))
    rows[:, pose.T] = t
    rows[:, pose.E1] = np.eye(3).ravel()
    still = (t < 1.0) | (t >= 2.0)
    rows[:, pose.FLAGS] = np.where(still, flags.STILL, 0) | np.where((t > 0.6) & still, flags.RETARE, 0)
    f1 = np.tile([0.0, 0.0, 9.81], (n, 1))
    f1[~still, 0] = np.sin(2 * np.pi * (t[~still] - 1.0))
    out = Corrector(n).rows(0, rows, f1, np.zeros((n, 3)))
    assert out, "the warm-up motion was not corrected"


def serve(endpoint: str, max_rows: int, stdin_fd: int) -> int:
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PAIR)
    sock.setsockopt(zmq.LINGER, 5000)   # the last answers reach the daemon before the exit
    sock.setsockopt(zmq.SNDHWM, 0)
    sock.setsockopt(zmq.RCVHWM, 0)
    sock.bind(endpoint)
    warm()
    sock.send_multipart([READY])
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    poller.register(stdin_fd, zmq.POLLIN)
    c = Corrector(max_rows)
    try:
        while True:
            ready = dict(poller.poll())
            if stdin_fd in ready and not os.read(stdin_fd, 4096):
                log.warning("the daemon is gone: stopping")
                shutil.rmtree(os.path.dirname(endpoint.removeprefix("ipc://")), ignore_errors=True)
                return 0
            if sock not in ready:
                continue
            frames = sock.recv_multipart(copy=True)
            kind = frames[0]
            if kind == ROWS:
                seq0, n = np.frombuffer(frames[1], np.int64)
                rows = np.frombuffer(frames[2], np.float64).reshape(n, pose.WIDTH)
                f1, w1 = (np.frombuffer(f, np.float64).reshape(n, 3) for f in frames[3:5])
                for msg in c.rows(int(seq0), rows, f1, w1):
                    sock.send_multipart(msg)
            elif kind in (TARE, REBASE):
                c.restart(int(np.frombuffer(frames[1], np.int64)[0]), kind == TARE)
            elif kind == STOP:
                sock.send_multipart([BYE])
                return 0
    finally:
        sock.close()
        ctx.term()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s armcapd motion worker: %(message)s")
    try:   # (started from a SCHED_FIFO thread, a restart, it does not keep that)
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    os.nice(NICE)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    return serve(argv[0], int(argv[1]), sys.stdin.fileno())


if __name__ == "__main__":
    sys.exit(main())
