"""The acquisition loop: driver blocks through the pipeline to the stream, and everything between.

Per driver block (:meth:`Daemon.process`): the published seq continued
(:mod:`.sequence`), :meth:`armcapd.pipeline.Pipeline.step`, the block's poses sent at once,
then every per-block sink in :attr:`Daemon.sinks` (``sink(block, poses)``: the ``imu``
message while somebody subscribes to it, the recording, the motions' worker process (:mod:`.motions`),
whatever a caller appends), then the figures (:mod:`.status`). Between blocks (never
blocking): subscription messages (the ``meta`` cache), control requests (:mod:`.commands`),
the motions corrected meanwhile (published, the live position carried on from them), the
recorder's flush, and a ``status`` once a second. SIGINT and SIGTERM stop the loop; the recording is closed on the way out.
``[daemon] realtime_priority`` (0: off) runs the acquisition thread and ZeroMQ's I/O thread
SCHED_FIFO where that is permitted (:mod:`.realtime`).
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import time

import zmq

from armcapd.drivers.base import EndOfStream
from armcapd.errors import ArmcapError
from armcapd.sdnotify import Notifier
from armcapd.stream import arrays, messages
from armcapd.stream.control import ControlServer
from armcapd.stream.publish import Publisher
from armcapd.stream.security import server_curve

from .commands import HANDLERS
from .motions import MotionWorker
from .realtime import Scheduling, realtime
from .recording import Recording
from .sequence import Continuation
from .status import Monitor

log = logging.getLogger("armcapd.daemon")

RECV_TIMEOUT_S = 0.05
CLOSE_LINGER_MS = 1000   # at the end, the last poses still queued get this long to go out


class Daemon:
    """One acquisition run.

    ``driver``: an open driver; ``pipeline``: an :class:`armcapd.pipeline.Pipeline` for the
    calibration described by ``calibration`` (a plain dict for ``meta`` and ``status``, with its
    ``source``); ``load_calibration(path) -> (calibration dict, Calibration, Fusion)``: what the
    control command uses; ``recorder_factory(path) -> Recorder``; ``sinks``: more per-block
    sinks, ``sink(block, poses)``, called in order after the built-in ones; ``outlets``: sinks
    that also take every marker (``.marker(label)``) and are closed with the daemon (``.close()``;
    the LSL outlets, :class:`armcapd.lab.lsl.LslSink`).
    """

    def __init__(self, config, driver, pipeline, calibration: dict, *, load_calibration,
                 recorder_factory, record: str | None = None, context=None,
                 wait_subscribers: int = 0, sinks=(), outlets=()):
        self.config = config
        self.driver = driver
        self.pipeline = pipeline
        self.calibration = calibration
        self.load_calibration = load_calibration
        self.wait_subscribers = wait_subscribers
        stream = config.section("stream")
        self._own_context = context is None
        self.realtime = realtime(config.raw.get("daemon", {}).get("realtime_priority", 0),
                                 context or zmq.Context.instance())
        self.recording = Recording(recorder_factory)
        curve = server_curve(stream, config.path, context)   # None: loopback only, no CURVE
        self.pub = Publisher(stream["pub"], stream["hwm"], context=context, curve=curve)
        try:
            self.ctl = ControlServer(stream["ctl"], self.handle, context=context, curve=curve)
        except ArmcapError:
            self.pub.close()
            raise
        self.pub.set_meta(self.meta())
        if record:
            try:
                self.recording.start(record)
            except BaseException:
                self.ctl.close()
                self.pub.close()
                raise
        self.notifier = Notifier()
        self.monitor = Monitor(driver, self.notifier)
        self.seq = Continuation(driver.name)
        self.stopping = False
        self._reconnects = driver.stats.reconnects
        #: per-block sinks, ``sink(block, poses)``: block the driver's as it came, poses the
        #: pipeline's (:class:`armcapd.pipeline.Poses`, valid during the call)
        self.outlets = list(outlets)
        #: the ``motion`` topic (its worker process corrects each motion off this path)
        self.motions = MotionWorker(pipeline, config.rate_hz, context)
        self.sinks = [self._send_imu, self.recording.write, self.motions, *sinks, *self.outlets]
        self.last_marker: dict | None = None   # {"label", "seq"} of the last marker
        self.trial: dict | None = None         # {"label", "seq"} of the trial under way

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> int:
        """Acquire until stopped (signal, ``shutdown``) or the end of a replay; returns 0."""
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        gc.collect()
        gc.freeze()   # what startup made (numba, llvmlite: ~1e5 objects) is never scanned again:
        #               a full collection of it takes tens of ms, a stall of the stream
        log.info("streaming on %s, control on %s, %s driver at %g Hz",
                 self.pub.last_endpoint, self.ctl.last_endpoint, self.driver.name, self.config.rate_hz)
        self.notifier.notify(ready=1, status=f"streaming on {self.pub.last_endpoint}")
        recv, pub, ctl, monitor, recording, motions = (self.driver.recv, self.pub, self.ctl,
                                                       self.monitor, self.recording, self.motions)
        try:
            with Scheduling(self.realtime):
                self._hold()
                while not self.stopping:
                    try:
                        block = recv(RECV_TIMEOUT_S)
                    except EndOfStream:
                        log.info("end of the replay")
                        break
                    if block is not None:
                        self.process(block)
                    pub.poll()
                    ctl.poll()
                    motions.poll(pub)
                    now = time.monotonic()
                    if monitor.due(now):
                        self._status(now)
                    recording.poll()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            gc.unfreeze()
            self.close()
        return 0

    def _hold(self):
        """Before the first block: serve subscriptions and control only, until
        ``wait_subscribers`` subscribers have the meta (and so every message after it)."""
        if self.pub.meta_served >= self.wait_subscribers:
            return
        log.info("waiting for %d subscriber(s) before the first sample", self.wait_subscribers)
        poller = zmq.Poller()
        for sock in (self.pub.sock, self.ctl.sock):
            poller.register(sock, zmq.POLLIN)
        while self.pub.meta_served < self.wait_subscribers and not self.stopping:
            poller.poll(int(RECV_TIMEOUT_S * 1000))
            self.pub.poll()
            self.ctl.poll()

    def _on_signal(self, signum, frame):
        log.info("%s: stopping", signal.Signals(signum).name)
        self.stopping = True

    def process(self, block):
        """One driver block: step, publish, the sinks, the figures."""
        if self.driver.stats.reconnects != self._reconnects:
            self._reconnects = self.driver.stats.reconnects
            self.pipeline.notify_reconnect()
            log.warning("%s reconnected: tare lost", self.driver.name)
        poses = self.pipeline.step(self.seq(block))
        self.pub.send_many(messages.POSE, poses.bodies)
        self.monitor.sent(block.t_mono_ns)
        for sink in self.sinks:
            sink(block, poses)
        self.monitor.block(poses)

    def _send_imu(self, block, poses):
        if self.pub.wanted(messages.IMU):
            self.pub.send(messages.IMU, messages.packb(arrays.imu_map(
                poses.seq0, poses.t, poses.t_mono_ns, poses.acc, poses.gyro, poses.part_flags)))

    # -- meta, status, control --------------------------------------------------------------
    def meta(self) -> dict:
        return messages.meta_map(self.config, self.calibration, driver=self.driver.name,
                                 source_id=f"armcapd-{os.uname().nodename}-{self.driver.name}")

    def status(self) -> dict:
        """The ``status`` map: rates (Hz; ``rate_hz`` over the last ~10 s of blocks, see
        :meth:`.status.Monitor.period`), driver counters, ``saturations`` (samples with any
        part beyond its range: a low-range part past its range, the high part then used, counts
        too, and the synthetic rig's fast throws do pass ±5 g and ±300 deg/s; the pose's
        ``INVALID`` flag marks a high-range one), subscribers, ``subscriptions_held`` and
        ``subscriptions_refused``, ``subscribers_dropped`` (connections shut down for a flood of
        refused subscriptions or of bytes; :class:`armcapd.stream.publish.Publisher`), CPU (% of one core),
        ``publish_lag_ms`` (a block's arrival to its poses sent: mean and max over the last
        period), calibration, tare and estimator state, ``recording`` (its file or None),
        ``recording_error`` (why the last recording stopped early, or None), markers,
        ``motions`` (the motion worker: :meth:`.motions.MotionWorker.summary`)."""
        m, st = self.monitor, self.driver.stats
        est = self.pipeline.estimator.summary()
        return {
            "v": messages.SCHEMA_VERSION, "t_mono_ns": time.monotonic_ns(),
            "uptime_s": time.monotonic() - m.started, "seq": self.seq.last,
            "rate_hz": m.rate, "nominal_rate_hz": self.config.rate_hz,
            "samples": st.samples, "gaps": st.gaps, "lost": st.lost,
            "checksum_errors": st.checksum_errors, "reconnects": st.reconnects,
            "driver": self.driver.name, "driver_state": st.state,
            "saturations": m.saturations, "subscribers": self.pub.subscribers,
            "subscriptions_held": self.pub.held, "subscriptions_refused": self.pub.refused,
            "subscribers_dropped": self.pub.dropped,
            "cpu_percent": m.cpu, "publish_lag_ms": m.lag_ms, "realtime_priority": self.realtime,
            "calibration": {"source": self.calibration["source"],
                            "quality": self.calibration.get("quality", {})},
            "tare": est["tare"], "estimator": est, "flags": m.last_flags,
            "recording": self.recording.path, "recording_error": self.recording.error,
            "markers": self.recording.markers, "last_marker": self.last_marker, "trial": self.trial,
            "motions": self.motions.summary(),
        }

    def mark(self, label: str) -> dict:
        """A marker at the last published sample: into the recording and every outlet."""
        seq = self.seq.last
        recorded = self.recording.marker(label, seq, None if seq is None else self.seq.driver_seq(seq))
        for outlet in self.outlets:
            outlet.marker(label)
        self.last_marker = {"label": label, "seq": seq}
        return {"seq": seq, "recorded": recorded}

    def _status(self, now):
        self.monitor.period(now)
        st = self.status()
        self.pub.send(messages.STATUS, messages.packb(st))
        self.monitor.report(now, st)

    def handle(self, cmd, **args) -> dict:
        """Run one checked control request (its handler in :mod:`.commands`)."""
        return HANDLERS[cmd](self, **args)

    def close(self):
        """Close the recording (flushed), the sockets and the driver."""
        self.notifier.notify(stopping=1)
        self.motions.close(self.pub)
        try:
            self.recording.close()
        finally:
            self.ctl.close()
            self.pub.close(CLOSE_LINGER_MS)
            if self._own_context:
                zmq.Context.instance().term()    # waits (up to the linger) for queued messages
            self.driver.close()
            for outlet in self.outlets:
                outlet.close()
            self.notifier.close()
            log.info("stopped after %d samples", self.driver.stats.samples)
