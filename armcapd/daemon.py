"""The acquisition loop: driver -> fusion -> estimator -> stream, for every sample.

Per driver block: fuse the counts, run the estimator, publish one ``pose`` per sample and one
``imu`` for the block (while somebody subscribes to it), and hand the block to the recorder.
Between blocks (never blocking): subscription messages (the ``meta`` cache), control requests,
the recorder's flush, and a ``status`` once a second. SIGINT and SIGTERM stop the loop; the recording is closed on the way
out. Times: ``t`` of a sample is the driver's ``t_of(seq)`` (s); ``t_mono_ns`` the block's arrival.
The published ``seq`` is the driver's, continued (never reset) if a device restarts its count.
With a ``sink`` (the LSL outlets, :class:`armcapd.lab.lsl.LslSink`) each block's pose rows and
arrival, and every marker, also go to it.

The per-block arrays (:class:`_Work`) and the packed pose maps
(:class:`armcapd.stream.messages.PoseBuffer`) are allocated once; a block's poses go out as soon
as it is estimated, before its ``imu`` message and the bookkeeping. ``[daemon]
realtime_priority`` (0: off) runs the acquisition thread and ZeroMQ's I/O thread SCHED_FIFO
where that is permitted.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import time

import numpy as np
import zmq

from armcapd import flags as F
from armcapd.drivers.base import Driver, EndOfStream
from armcapd.errors import ArmcapError
from armcapd.estimate import pose
from armcapd.live_kernel import SATURATED, live_block
from armcapd.sdnotify import Notifier
from armcapd.stream import messages
from armcapd.stream.control import ControlError, ControlServer
from armcapd.stream.publish import Publisher
from armcapd.stream.security import server_curve

log = logging.getLogger("armcapd.daemon")

STATUS_S = 1.0      # status period, s
LOG_S = 10.0        # a status log line this often, s
RECV_TIMEOUT_S = 0.05
CLOSE_LINGER_MS = 1000   # at the end, the last poses still queued get this long to go out


def _realtime(priority: int, context) -> int:
    """SCHED_FIFO at ``priority`` for the acquisition thread (set in :meth:`Daemon.run`) and for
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


class _Work:
    """The live path's arrays for blocks of exactly ``n`` samples, allocated once: t (s),
    dseq, fused acc (m/s^2) and gyro (rad/s) per sensor and axis, part flags, pose rows and
    their packed maps (``poses``, a :class:`~armcapd.stream.messages.PoseBuffer`)."""

    def __init__(self, n: int):
        self.t = np.empty(n)
        self.dseq = np.ones(n, np.int64)
        self.acc = np.empty((n, 2, 3))
        self.gyro = np.empty((n, 2, 3))
        self.flags = np.empty((n, 2), np.uint16)
        self.rows = np.empty((n, pose.WIDTH))
        self.poses = messages.PoseBuffer(n)
        self.arrays = (self.t, self.dseq, self.acc, self.gyro, self.flags, self.rows, self.poses.buf)


class Daemon:
    """One acquisition run.

    ``driver``: an open driver; ``fusion``, ``estimator``: built for the calibration described by
    ``calibration`` (a plain dict for ``meta`` and ``status``, with its ``source``);
    ``load_calibration(path) -> (calibration dict, Calibration, Fusion)``: what the control
    command uses; ``recorder_factory(path) -> Recorder``.
    """

    def __init__(self, config, driver, fusion, estimator, calibration: dict, *,
                 load_calibration, recorder_factory, record: str | None = None, context=None,
                 wait_subscribers: int = 0, sink=None):
        self.config = config
        self.driver = driver
        self.fusion = fusion
        self.est = estimator
        self.calibration = calibration
        self._load_calibration = load_calibration
        self._recorder_factory = recorder_factory
        self.wait_subscribers = wait_subscribers
        self.sink = sink   # .block(rows, t_mono_ns), .marker(label), .close(); or None
        stream = config.section("stream")
        self._own_context = context is None
        self.realtime = _realtime(config.raw.get("daemon", {}).get("realtime_priority", 0),
                                  context or zmq.Context.instance())
        self.recorder = None
        self.record_path = None
        curve = server_curve(stream, config.path, context)   # None: loopback only, no CURVE
        self.pub = Publisher(stream["pub"], stream["hwm"], context=context, curve=curve)
        try:
            self.ctl = ControlServer(stream["ctl"], self.handle, context=context, curve=curve)
        except ArmcapError:
            self.pub.close()
            raise
        self.pub.set_meta(self._meta())
        if record:
            try:
                self._record_start(record)
            except BaseException:
                self.ctl.close()
                self.pub.close()
                raise
        self.notifier = Notifier()
        self.stopping = False
        self.last_seq: int | None = None   # the last published seq
        self.seq_offset = 0                # published seq - driver seq
        self.last_flags = F.NO_TARE
        self.saturations = 0
        self.markers = 0
        self.last_marker: dict | None = None   # {"label", "seq"} of the last marker
        self.trial: dict | None = None         # {"label", "seq"} of the trial under way
        self.started = time.monotonic()
        self._reconnects = driver.stats.reconnects
        self._cpu0 = time.process_time()
        self._status_at = self._log_at = self.started
        self._samples_at = 0
        self.rate = 0.0
        self.cpu = 0.0
        self._lag_sum = self._lag_n = self._lag_max = 0   # block arrival -> its poses sent, ns
        self.lag_ms = {"mean": 0.0, "max": 0.0}
        self._works: dict[int, _Work] = {}   # by block length
        self._linear_clock = getattr(driver, "linear_clock", type(driver).t_of is Driver.t_of)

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
        recv, pub, ctl = self.driver.recv, self.pub, self.ctl
        sched = os.sched_getscheduler(0), os.sched_getparam(0)
        if self.realtime:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime))
        try:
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
                now = time.monotonic()
                if now >= self._status_at + STATUS_S:
                    self._status(now)
                if self.recorder is not None:
                    self.recorder.poll()
        finally:
            os.sched_setscheduler(0, *sched)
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
        """Fuse, estimate, publish and record one driver block."""
        n = len(block)
        if self.driver.stats.reconnects != self._reconnects:
            self._reconnects = self.driver.stats.reconnects
            self.est.notify_reconnect()
            log.warning("%s reconnected: tare lost", self.driver.name)
        seq0 = block.seq0 + self.seq_offset
        dseq0 = 1
        if self.last_seq is not None:
            if seq0 <= self.last_seq:   # the device restarted its count: the stream's seq goes on
                self.seq_offset += self.last_seq + 1 - seq0
                log.warning("%s: seq went back from %d to %d; published seq continues",
                            self.driver.name, self.last_seq, seq0)
                seq0 = self.last_seq + 1
            dseq0 = seq0 - self.last_seq
        w = self._works.get(n)
        if w is None:
            w = self._works[n] = _Work(n)
        drv, est, fusion, pub = self.driver, self.est, self.fusion, self.pub
        if self._linear_clock:   # the base driver's t0 + (seq - seq_origin) / rate; the types
            #                      fixed (a config's rate may be an int): one compiled live_block
            clock = (float(drv.t0), int(drv.seq_origin), float(drv.rate_hz), 1.0)
        else:
            clock = (0.0, 0, 1.0, 0.0)
            w.t[:] = drv.t_of(np.arange(seq0, seq0 + n))
        counts = block.counts
        if est.state is not None and counts.dtype == fusion.count_dtype \
                and counts.flags.c_contiguous and counts.shape[1] >= fusion.n_channels:
            tares = est.tares
            saturated, flags = live_block(counts, fusion.kernel_args, clock, seq0, dseq0,
                                          block.t_mono_ns, est.params, est.state, w.arrays,
                                          messages.POSE_PACKER)
            if est.tares != tares:
                est.log_tare()
            bodies = w.poses.bodies
        else:   # uncalibrated, or counts to check (a clear error on bad ones) and convert
            saturated, flags, bodies = self._process_checked(counts, w, seq0, dseq0, block.t_mono_ns)
        pub.send_many(messages.POSE, bodies)
        lag = time.monotonic_ns() - block.t_mono_ns
        self._lag_sum += lag
        self._lag_n += 1
        self._lag_max = max(self._lag_max, lag)
        if self.sink is not None:
            self.sink.block(w.rows, block.t_mono_ns)
        if pub.wanted(messages.IMU):
            pub.send(messages.IMU, messages.packb(
                messages.imu_map(seq0, w.t, block.t_mono_ns, w.acc, w.gyro, w.flags)))
        if self.recorder is not None:
            self.recorder.write(block)
        self.saturations += saturated
        last = seq0 + n - 1
        if (flags ^ self.last_flags) & (F.NO_TARE | F.IN_TARE) or self.last_seq is None:
            log.info("seq %d: %s", last, "no tare yet (waiting for a still)" if flags & F.NO_TARE
                     else "tare under way" if flags & F.IN_TARE else "tared")
        self.last_flags = flags
        self.last_seq = last

    def _process_checked(self, counts, w, seq0, dseq0, t_mono_ns):
        """:meth:`process`'s steps one call each: fusion with its checks, the estimator (also
        uncalibrated), the packing; returns (saturated samples, the last flags, the bodies)."""
        f = self.fusion.convert(counts)
        w.acc[:], w.gyro[:], w.flags[:] = f.acc, f.gyro, f.flags
        w.dseq[0] = dseq0
        if self._linear_clock:   # what live_block computes (process() left it to the kernel)
            w.t[:] = self.driver.t_of(np.arange(seq0, seq0 + len(w.t)))
        self.est.update_into(w.t, w.dseq, w.gyro, w.acc, w.flags, w.rows)
        saturated = int(np.count_nonzero((w.flags & SATURATED).any(axis=1)))
        return (saturated, int(w.rows[-1, pose.FLAGS]),
                w.poses.fill(seq0, w.t, t_mono_ns, w.rows))

    # -- status and meta --------------------------------------------------------------------
    def _meta(self) -> dict:
        return messages.meta_map(self.config, self.calibration, driver=self.driver.name,
                                 source_id=f"armcapd-{os.uname().nodename}-{self.driver.name}")

    def status(self) -> dict:
        """The ``status`` map: rates (Hz), driver counters, saturated samples, subscribers, CPU
        (% of one core), ``publish_lag_ms`` (a block's arrival to its poses sent: mean and max
        over the last period), calibration, tare and estimator state, recording, markers."""
        st = self.driver.stats
        est = self.est.summary()
        return {
            "v": messages.SCHEMA_VERSION, "t_mono_ns": time.monotonic_ns(),
            "uptime_s": time.monotonic() - self.started, "seq": self.last_seq,
            "rate_hz": self.rate, "nominal_rate_hz": self.config.rate_hz,
            "samples": st.samples, "gaps": st.gaps, "lost": st.lost,
            "checksum_errors": st.checksum_errors, "reconnects": st.reconnects,
            "driver": self.driver.name, "driver_state": st.state,
            "saturations": self.saturations, "subscribers": self.pub.subscribers,
            "cpu_percent": self.cpu, "publish_lag_ms": self.lag_ms, "realtime_priority": self.realtime,
            "calibration": {"source": self.calibration["source"],
                            "quality": self.calibration.get("quality", {})},
            "tare": est["tare"], "estimator": est, "flags": self.last_flags,
            "recording": self.record_path, "markers": self.markers,
            "last_marker": self.last_marker, "trial": self.trial,
        }

    def _status(self, now):
        dt = now - self._status_at
        cpu = time.process_time()
        samples = self.driver.stats.samples
        self.rate = (samples - self._samples_at) / dt
        self.cpu = 100.0 * (cpu - self._cpu0) / dt
        self._status_at, self._cpu0, self._samples_at = now, cpu, samples
        if self._lag_n:
            self.lag_ms = {"mean": self._lag_sum / self._lag_n / 1e6, "max": self._lag_max / 1e6}
        self._lag_sum = self._lag_n = self._lag_max = 0
        st = self.status()
        self.pub.send(messages.STATUS, messages.packb(st))
        if self.rate > 0:   # the watchdog is fed only while samples flow
            self.notifier.notify(watchdog=1, status=f"{self.rate:.0f} Hz, {st['subscribers']} "
                                 f"subscribers, tare {st['tare']}")
        else:
            self.notifier.notify(status=f"no samples from the {self.driver.name} driver")
        if now >= self._log_at + LOG_S:
            self._log_at = now
            log.info("%d samples, %.1f Hz, %d gaps (%d lost), %d checksum errors, %d saturated, "
                     "%d subscribers, CPU %.1f %%, tare %s%s", st["samples"], st["rate_hz"],
                     st["gaps"], st["lost"], st["checksum_errors"], st["saturations"],
                     st["subscribers"], st["cpu_percent"], st["tare"],
                     f", recording {self.record_path}" if self.record_path else "")

    # -- control ----------------------------------------------------------------------------
    def handle(self, cmd, **args) -> dict:
        """Run one checked control request (see armcapd.stream.control)."""
        if cmd == "status":
            return self.status()
        if cmd == "tare":
            self.est.request_tare()
            log.info("tare requested")
            return {}
        if cmd == "reset_position":
            self.est.reset_position()
            log.info("position reset")
            return {}
        if cmd == "load_calibration":
            self.calibration, cal, self.fusion = self._load_calibration(args["path"])
            self.est.load_calibration(cal)
            self.pub.set_meta(self._meta())
            log.info("calibration loaded from %s", args["path"])
            return {"calibration": self.calibration}
        if cmd == "record_start":
            return {"file": self._record_start(args["file"])}
        if cmd == "record_stop":
            if self.recorder is None:
                raise ControlError("record_stop: not recording")
            return {"file": self._record_stop()}
        if cmd == "marker":
            return self._marker(args["label"])
        if cmd == "trial_start":
            if self.trial is not None:
                raise ControlError(f"trial {self.trial['label']!r} is under way since "
                                   f"seq {self.trial['seq']} (trial-stop first)")
            label = args.get("label", "")
            reply = self._marker(f"trial-start:{label}" if label else "trial-start")
            self.trial = {"label": label, "seq": reply["seq"]}
            return reply
        if cmd == "trial_stop":
            if self.trial is None:
                raise ControlError("no trial under way")
            self.trial = None
            return self._marker("trial-stop")
        if cmd == "shutdown":
            log.info("shutdown requested")
            self.stopping = True
            return {"stopping": True}
        raise ControlError(f"unknown command {cmd!r}")

    def _marker(self, label: str) -> dict:
        """A marker at the last published sample: into the recording, to the sink, counted."""
        seq = self.last_seq
        recorded = self.recorder is not None and seq is not None
        if recorded:
            self.recorder.marker(seq - self.seq_offset, label)
        if self.sink is not None:
            self.sink.marker(label)
        self.markers += 1
        self.last_marker = {"label": label, "seq": seq}
        log.info("marker %r at seq %s%s", label, seq, "" if recorded else " (not recording)")
        return {"seq": seq, "recorded": recorded}

    def _record_start(self, path: str) -> str:
        if self.recorder is not None:
            raise ControlError(f"record_start: already recording to {self.record_path}")
        self.recorder = self._recorder_factory(path)
        self.record_path = str(path)
        log.info("recording to %s", path)
        return self.record_path

    def _record_stop(self) -> str:
        path, rec = self.record_path, self.recorder
        self.recorder = self.record_path = None
        rec.close()
        log.info("recording closed: %s", path)
        return path

    def close(self):
        """Close the recording (flushed), the sockets and the driver."""
        self.notifier.notify(stopping=1)
        try:
            if self.recorder is not None:
                self._record_stop()
        finally:
            self.ctl.close()
            self.pub.close(CLOSE_LINGER_MS)
            if self._own_context:
                zmq.Context.instance().term()    # waits (up to the linger) for queued messages
            self.driver.close()
            if self.sink is not None:
                self.sink.close()
            self.notifier.close()
            log.info("stopped after %d samples", self.driver.stats.samples)


# --- building a run ----------------------------------------------------------------------------

def true_calibration(driver):
    """The synthetic rig's own calibration (of the open sim driver's scenario and seed)."""
    from armcapd.estimate.calibration import Calibration

    truth = driver.rig_calibration
    return Calibration.from_dict({k: np.asarray(truth[k]).tolist() for k in ("E12", "e1", "e2", "L1", "L2")},
                                 f"the synthetic rig's {driver.scenario!r} (seed {driver.seed})")


def make_fusion(config, cal):
    from armcapd.fusion import Corrections, Fusion, Matching

    if cal is None:   # uncalibrated: the parts' nominal characteristics
        return Fusion(config)
    return Fusion(config, Matching.from_dict(cal.matching) if cal.matching else None,
                  Corrections.from_dict(cal.corrections) if cal.corrections else None)


def open_daemon(config_path=None, calibration_path=None, replay=None, speed=None, start=None,
                end=None, loop=False, record=None, context=None, uncalibrated=False,
                wait_subscribers=0, lsl=False) -> Daemon:
    """Warm the kernels, open the driver (or the replay), and make the :class:`Daemon`.

    Config: ``config_path``, else for a replay the dump's own, else the shipped one. Calibration:
    ``calibration_path``, else the synthetic rig's true one (a replay needs ``calibration_path``);
    none (poses nan and NO_TARE until ``load_calibration``) with ``uncalibrated`` or for a live
    device. LSL outlets with ``lsl`` or ``[lsl] enabled`` (pylsl missing: a clear error first).
    """
    from armcapd import config as _config
    from armcapd import live_kernel
    from armcapd.drivers import base
    from armcapd.estimate.calibration import Calibration
    from armcapd.estimate.estimator import Estimator
    from armcapd.record import Recorder

    t0 = time.monotonic()
    cfg = _config.load(config_path) if config_path else None
    if lsl or (cfg is not None and cfg.section("lsl")["enabled"]):
        from armcapd.lab import lsl as _lsl
        _lsl.require("--lsl" if lsl else f"{cfg.path}: lsl.enabled")
    cal = Calibration.load(calibration_path) if calibration_path else None
    warmed = live_kernel.warm(cfg, parts_in_child=True)   # before the device is opened
    if replay:
        if cal is None and not uncalibrated:
            raise ArmcapError(f"--replay {replay}: give the calibration with --calibration CAL.json")
        opts = {"source": str(replay), "speed": speed, "start": start, "end": end, "loop": loop}
        driver = base.get_driver_class("sim")(cfg, **{k: v for k, v in opts.items() if v is not None})
        driver.open()
    else:
        driver = base.open_driver(cfg or _config.load_default())
    try:
        cfg = driver.config
        if cal is None and (uncalibrated or not getattr(driver, "synthetic", False)):
            source = None
            log.warning("no calibration: poses are nan (NO_TARE) until one is loaded "
                        "(`armcapd ctl load-calibration CAL.json`, `armcapd calibrate --live`)")
        elif cal is None:
            cal = true_calibration(driver)
            source = f"synthetic rig {driver.scenario!r} (seed {driver.seed}), true calibration"
        else:
            source = str(calibration_path)
        fusion = make_fusion(cfg, cal)
        if fusion.count_dtype != warmed:   # a replay's own config, of a converter of another width
            live_kernel.warm(cfg)
        est = Estimator(cfg, cal)
        log.info("driver %s open, kernels warm in %.1f s; calibration: %s",
                 driver.name, time.monotonic() - t0, source)

        def load_calibration(path):
            c = Calibration.load(path)
            return {**c.to_dict(), "source": str(path)}, c, make_fusion(cfg, c)

        def recorder(path):
            return Recorder(path, cfg, driver.name, clock=driver)

        sink = None
        if lsl or cfg.section("lsl")["enabled"]:
            from armcapd.lab.lsl import LslSink
            sink = LslSink(cfg, driver)
            log.info("LSL outlets %r (source_id %s) and %r", sink.name, sink.source_id,
                     f"{sink.name}-markers")
        return Daemon(cfg, driver, fusion, est, {**(cal.to_dict() if cal else {}), "source": source},
                      load_calibration=load_calibration, recorder_factory=recorder, record=record,
                      context=context, wait_subscribers=wait_subscribers, sink=sink)
    except BaseException:
        driver.close()
        raise
