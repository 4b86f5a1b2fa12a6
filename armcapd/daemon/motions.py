"""The ``motion`` topic: each motion corrected in a process of its own, and the live position
carried on from the correction.

:class:`MotionWorker` is a per-block sink: on the loop thread, after the block's poses are
sent, it only copies the block's rows into a batch held for the worker and, once the batch
holds :data:`BATCH_S` of samples, hands its tared rows as raw float64 buffers to a ZeroMQ
PAIR socket (never blocking: ZeroMQ's I/O thread carries them) to the worker process
(:mod:`.motion_worker`), which runs
:class:`armcapd.estimate.motions.Motions`, the correction ``armcapd process`` makes, and
answers each closed motion with the ``motion`` map's bytes. Between blocks
(:meth:`MotionWorker.poll`, on the loop thread) they are published and the estimator's
position is moved by what the correction changed at the motion's end
(:func:`armcapd.estimate.kernels.set_motion_end`): the live stream goes on from the corrected
end position and velocity, and its PROVISIONAL bit is cleared while the arm is still in the
still that anchored it. A new tare (or reconnect) starts the motions afresh; with
``[estimator] shoulder = "fixed"`` (nothing integrated) there are no motions and no worker.

A worker that exits (killed, crashed) is restarted (after 1 s, doubling up to 60 s while it
keeps dying young); meanwhile the blocks are not corrected (``dropped_blocks``) and the pose
stream goes on as ever; the new worker starts afresh from the live position at its first
still. The daemon's end stops it (and a worker whose daemon is gone stops by itself).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
import zmq

from armcapd import flags, pose
from armcapd.estimate import kernels
from armcapd.stream import messages

from . import motion_worker

log = logging.getLogger("armcapd.daemon")

#: a motion longer than this (s) is not corrected (its rows are dropped; the live stream goes on)
MAX_MOTION_S = 120.0
#: the worker's life is checked this often (s); a dead one is restarted after a delay of
#: RESTART_S, doubled at each death within LIVED_S of its start, up to RESTART_MAX_S
CHECK_S, RESTART_S, RESTART_MAX_S, LIVED_S = 0.5, 1.0, 60.0, 60.0
#: blocks held for a worker that is behind (or starting) before they are dropped
HWM = 20_000
#: the rows handed to the worker in batches of this long (s): one message (and one wake-up of
#: the worker) per batch, not per block; a motion's message is that much later at most
BATCH_S = 0.05
#: the worker's answers are looked for this often (s), not at every block: a look costs a
#: system call, and an answer comes a few times a minute
DRAIN_S = 0.02
_UNTARED = flags.NO_TARE | flags.IN_TARE
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)   # plain ints: no enum arithmetic per block
STOP_S = 5.0   # a worker told to stop (or whose input closed) gets this long before it is killed


class MotionWorker:
    """``MotionWorker(pipeline, rate_hz, context)``: call it with every block (a sink),
    :meth:`poll` between blocks with the publisher, :meth:`close` at the end."""

    def __init__(self, pipeline, rate_hz: float, context=None):
        self.pipeline = pipeline
        self.max_rows = int(MAX_MOTION_S * rate_hz)
        self._batch = _Batch(max(1, int(BATCH_S * rate_hz)))
        self.ctx = context or zmq.Context.instance()
        self._gen = 0                 # bumped at each new tare or rebase: older results are stale
        self._last_moving = -1        # seq of the last tared row not still
        self.published = 0
        self.restarts = 0
        self.dropped = 0              # blocks not corrected: the worker down, or far behind
        #: "starting" (spawned), "running" (warm), "down", "off" (a fixed shoulder: no motions,
        #: no worker)
        self.state = "down"
        self._resync = False          # rows were lost: the worker must start afresh
        self._spawns, self._delay, self._restart_at, self._next_check = 0, RESTART_S, 0.0, 0.0
        self._next_drain = 0.0
        self._proc = self._sock = self._dir = None
        if pipeline.estimator.fixed_shoulder:
            self.state = "off"
            return
        self._dir = tempfile.mkdtemp(prefix="armcapd-motions-")
        self._spawn()

    # -- the worker process --------------------------------------------------------------------
    def _spawn(self):
        self._spawns += 1
        endpoint = f"ipc://{self._dir}/worker-{self._spawns}"
        sock = self.ctx.socket(zmq.PAIR)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, HWM)
        sock.setsockopt(zmq.RCVHWM, 0)
        sock.connect(endpoint)   # the connecting side queues until the worker has bound
        self._sock = sock
        self._proc = subprocess.Popen([sys.executable, "-m", "armcapd.daemon.motion_worker",
                                       endpoint, str(self.max_rows)], stdin=subprocess.PIPE,
                                      env={**os.environ, **motion_worker.ONE_THREAD})
        self._t_spawn = time.monotonic()
        self._bye = False
        self.state = "starting"
        log.info("motion worker started (pid %d)", self._proc.pid)

    def _end_worker(self):
        """Close its socket and its input (it stops), reap it (killed if it lingers)."""
        if self._proc is None:
            return
        self._sock.close(linger=0)
        self._proc.stdin.close()
        try:
            self._proc.wait(timeout=STOP_S)
        except subprocess.TimeoutExpired:
            log.warning("motion worker (pid %d) still running: killed", self._proc.pid)
            self._proc.kill()
            self._proc.wait()
        self._proc = self._sock = None
        self.state = "down"

    def _check(self, now):
        if self._proc is not None:
            rc = self._proc.poll()
            if rc is None:
                return
            lived = now - self._t_spawn
            self._delay = RESTART_S if lived >= LIVED_S else min(2 * self._delay, RESTART_MAX_S)
            log.warning("motion worker (pid %d) exited (%s) after %.1f s: motions not corrected; "
                        "restarting it in %g s", self._proc.pid, rc, lived, self._delay)
            self._end_worker()
            self._restart_at = now + self._delay
        elif now >= self._restart_at:
            self.restarts += 1
            self._resync = True
            self._spawn()

    def _send(self, *frames) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.send_multipart(frames, zmq.NOBLOCK, copy=True)
            return True
        except zmq.Again:
            return False

    def _restart(self, kind) -> bool:
        """Tell the worker to start afresh (``kind`` TARE or REBASE); False if it cannot take it
        (then it starts afresh at the next rows handed over)."""
        self._gen += 1
        ok = self._send(kind, motion_worker.ints(self._gen))
        self._resync = not ok
        return ok

    # -- the loop thread ------------------------------------------------------------------------
    def __call__(self, block, poses):
        """Copy the block's rows into the batch (handed over once full); nothing else per block."""
        if self._dir is None:   # off
            return
        est = self.pipeline.estimator
        if est.state is None or est.params[kernels.P_ARM] != 1.0:   # uncalibrated, or a fixed shoulder
            return
        b, n = self._batch, len(poses)
        if not b.follows(poses.seq0, n):
            self._flush()
        b.add(poses.seq0, poses.rows, poses.acc, poses.gyro)
        if b.full:
            self._flush()

    def _flush(self):
        """Hand the batch's tared rows to the worker: those before a new tare, the tare, those
        after it (rows the worker cannot take are not corrected: ``dropped``)."""
        b = self._batch
        n = b.n
        if not n:
            return
        fl = b.rows[:n, pose.FLAGS].astype(np.int64)
        still = fl & flags.STILL
        if not still[-1]:
            self._last_moving = b.seq0 + n - 1
        elif not still.all():
            self._last_moving = b.seq0 + int(np.flatnonzero(still == 0)[-1])
        untared = np.flatnonzero(fl & _UNTARED)
        if len(untared):
            self._hand(b, 0, int(untared[0]))
            self._restart(motion_worker.TARE)
            self._hand(b, int(untared[-1]) + 1, n)
        else:
            self._hand(b, 0, n)
        b.clear()

    def _hand(self, b, i, j):
        """Rows ``i:j`` of batch ``b`` to the worker."""
        if i >= j:
            return
        if self._resync and not self._restart(motion_worker.REBASE) or not self._send(
                motion_worker.ROWS, motion_worker.ints(b.seq0 + i, j - i), b.rows[i:j], b.f1[i:j],
                b.w1[i:j]):
            self.dropped += b.blocks
            self._resync = True

    def poll(self, pub):
        """Publish the motions corrected meanwhile and carry the live position on from them;
        restart a worker that died."""
        if self._dir is None:   # off
            return
        now = time.monotonic()
        if now >= self._next_check:
            self._next_check = now + CHECK_S
            self._check(now)
        if now >= self._next_drain:
            self._next_drain = now + DRAIN_S
            self._drain(pub)

    def _drain(self, pub):
        # (a look at the socket's events first: an empty receive's zmq.Again costs ~10 us)
        while self._sock is not None and self._sock.getsockopt(_EVENTS) & _POLLIN:
            self._answer(self._sock.recv_multipart(zmq.NOBLOCK, copy=False), pub)

    def _answer(self, frames, pub):
        """One answer of the worker, its frames as received (zmq.Frame: a motion's body, up to
        MBs, goes on to the publisher as the same buffer, never copied on this thread)."""
        kind = frames[0].bytes
        if kind == motion_worker.READY:
            self.state = "running"
            log.info("motion worker ready (pid %d, %.1f s)", self._proc.pid,
                     time.monotonic() - self._t_spawn)
        elif kind == motion_worker.BYE:
            self._bye = True
        elif kind == motion_worker.MOTION:
            gen, seq1 = (int(x) for x in np.frombuffer(frames[1], np.int64))
            end = np.frombuffer(frames[3], np.float64)
            pub.send(messages.MOTION, frames[2])
            self.published += 1
            self._flush()   # the rows held: a new tare in them, the arm moving again since the anchor
            state = self.pipeline.estimator.state
            if gen != self._gen or state is None:
                return
            settled = self._last_moving < seq1
            kernels.set_motion_end(state, state[kernels.S_POS:kernels.S_POS + 3] + end[:3],
                                   end[3:6].copy() if settled else state[kernels.S_VEL:kernels.S_VEL + 3].copy(),
                                   settled, end[6:9].copy())

    def rebase(self):
        """The live position was reset (``reset-position``): the motions start afresh, from
        the live position at their first still."""
        self._flush()
        self._restart(motion_worker.REBASE)

    def summary(self) -> dict:
        """For ``status``: the worker's state and pid, its restarts, motions published, blocks
        not corrected."""
        return {"worker": self.state, "pid": self._proc.pid if self._proc else None,
                "restarts": self.restarts, "published": self.published,
                "dropped_blocks": self.dropped}

    def close(self, pub, timeout_s: float = 30.0):
        """Correct what is queued (up to ``timeout_s``), publish it, stop the worker."""
        if self._dir is None:   # off
            return
        try:
            self._flush()
            if self._send(motion_worker.STOP):
                deadline = time.monotonic() + timeout_s
                while not self._bye and self._proc.poll() is None and time.monotonic() < deadline:
                    if self._sock.poll(100):
                        self._drain(pub)
                self._drain(pub)
        except Exception:   # the daemon's end goes on
            log.exception("the last motions were not published")
        finally:
            self._end_worker()
            shutil.rmtree(self._dir, ignore_errors=True)


class _Batch:
    """Consecutive blocks' rows held for the worker, allocated once: ``rows`` (n, pose.WIDTH),
    sensor 1's specific force ``f1`` and rate ``w1`` (n, 3; m/s^2, rad/s), seqs ``seq0`` on,
    of ``blocks`` blocks."""

    def __init__(self, size: int):
        self._alloc(size)
        self.n = self.seq0 = self.blocks = 0

    def _alloc(self, size: int):
        self.size = size
        self.rows = np.empty((size, pose.WIDTH))
        self.f1 = np.empty((size, 3))
        self.w1 = np.empty((size, 3))

    @property
    def full(self) -> bool:
        return self.n >= self.size

    def clear(self):
        self.n = self.blocks = 0

    def follows(self, seq0: int, m: int) -> bool:
        """Whether ``m`` rows from ``seq0`` on continue the batch and fit in it."""
        return self.n == 0 or (seq0 == self.seq0 + self.n and self.n + m <= self.size)

    def add(self, seq0: int, rows, acc, gyro):
        """Append a block's rows from seq ``seq0`` on (acc, gyro (n, 2, 3)), which
        :meth:`follows` the batch (a block alone over its size: arrays of the block's size)."""
        n0, m = self.n, len(rows)
        if n0 == 0:
            self.seq0 = seq0
            if m > self.size:
                self._alloc(m)
        self.rows[n0:n0 + m] = rows
        self.f1[n0:n0 + m] = acc[:, 0]
        self.w1[n0:n0 + m] = gyro[:, 0]
        self.n = n0 + m
        self.blocks += 1
