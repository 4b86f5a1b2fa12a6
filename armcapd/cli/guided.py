"""``armcapd calibrate --live``: the console and the daemon's side of the guided calibration.

The steps (:class:`armcapd.estimate.guided.Guide`) read the daemon's ``imu`` stream while the
daemon records the raw blocks (control ``record_start``); at the end the fit runs on that
recording (:func:`armcapd.estimate.guided.fit_recording`), CAL.json is written and loaded into
the daemon (control ``load_calibration``).
"""

from __future__ import annotations

import os
import sys
import time

from armcapd import config as _config
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.guided import Guide, GuidedError, fit_recording, warm
from armcapd.stream import control
from armcapd.stream.client import Subscriber

BAR = 30             # progress bar width, characters


class Console:
    """Prompts, progress bars (on a terminal) or plain lines (otherwise) on ``out``; Enter
    read from ``stdin``."""

    def __init__(self, out=None, yes=False, stdin=None):
        self.out = out or sys.stdout
        self.stdin = stdin or sys.stdin
        self.tty = self.out.isatty()
        self.yes = yes
        self._bar = None

    def line(self, text):
        self._end_bar()
        print(text, file=self.out, flush=True)

    def ready(self):
        """Wait for Enter (unless ``yes``)."""
        if not self.yes:
            self._end_bar()
            self.out.write("  press Enter when ready ")
            self.out.flush()
            if not self.stdin.readline():
                raise GuidedError("no answer on stdin (closed): give --yes to go on without "
                                  "waiting for Enter")

    def progress(self, frac, text):
        if not self.tty:
            return
        n = int(round(BAR * min(max(frac, 0.0), 1.0)))
        self._bar = f"\r  [{'#' * n}{'.' * (BAR - n)}] {text}"
        self.out.write(self._bar + "\x1b[K")
        self.out.flush()

    def _end_bar(self):
        if self._bar is not None:
            self.out.write("\n")
            self._bar = None


class DaemonLink:
    """The daemon whose stream is ``pub`` and control ``ctl``: its ``imu`` maps (the steps'
    source) and its control. ``config``: the config (default: the daemon's, from its ``meta``);
    ``timeout`` (s): the longest wait for the daemon's stream or reply."""

    def __init__(self, pub, ctl, config=None, timeout=10.0, context=None):
        self.pub, self.ctl, self.timeout, self.context = pub, ctl, timeout, context
        self.after_seq = -1   # imu maps that end at or before this seq came before the recording
        self.sub = Subscriber(pub, topics=("imu",), context=context)
        meta = self.sub.wait_meta(timeout)
        if meta is None:
            self.sub.close()
            raise GuidedError(f"no stream from the daemon at {pub} within {timeout:g} s "
                              f"(is `armcapd run` running?)")
        self.cfg = config or _config.from_dict(meta["config"], f"the daemon's config ({pub})")

    def request(self, cmd, **args):
        return control.request(self.ctl, cmd, timeout=self.timeout, context=self.context, **args)

    def imu(self) -> dict:
        """The next ``imu`` map sent since the recording began."""
        while True:
            got = self.sub.recv(timeout=self.timeout)
            if got is None:
                raise GuidedError(f"no imu from the daemon at {self.pub} for {self.timeout:g} s")
            topic, m = got
            if topic == "imu" and m["seq"] + m["n"] - 1 > self.after_seq:
                return m

    def drain(self):
        while self.sub.recv(timeout=0) is not None:
            pass

    def close(self):
        self.sub.close()


def run(pub, ctl, output, record=None, config=None, attempts=3, yes=False, timeout=10.0,
        out=None, context=None) -> Calibration:
    """The whole guided calibration (see the module's doc): writes ``output`` (CAL.json) and
    loads it into the daemon; ``record``: the recording's path (default beside ``output``,
    ``CAL-session-<local time>.armcap``)."""
    ui = Console(out, yes)
    output = os.path.abspath(output)
    if record is None:
        record = f"{os.path.splitext(output)[0]}-session-{time.strftime('%Y%m%dT%H%M%S')}.armcap"
    record = os.path.abspath(record)
    warm()       # before subscribing: a rig waiting for a subscriber starts then
    link = DaemonLink(pub, ctl, config, timeout, context)
    guide = Guide(link.cfg, link, ui, attempts)
    try:
        link.request("record_start", file=record)
        try:
            seq = link.request("status")["seq"]
            link.after_seq = -1 if seq is None else int(seq)
            ui.line(f"recording the session to {record}")
            guide.run_steps()
        finally:
            link.request("record_stop")
    finally:
        link.close()
    ui.line("fitting the calibration to the recording")
    res, _ = fit_recording(link.cfg, record, guide.windows, guide.stills)
    q = res.quality
    ui.line(f"  E12: rotation {q['E12']['angle_deg']:.2f} deg, residual {q['E12']['residual_dps']:.2f} "
            f"deg/s; elbow axis spread {q['elbow_axis']['spread_deg']:.2f} deg; mount angles "
            f"{q['mount_angle_deg']['upper_arm']:.1f}, {q['mount_angle_deg']['forearm']:.1f} deg")
    cal = Calibration(E12=res.E12, e1=res.e1, e2=res.e2, L1=res.L1, L2=res.L2,
                      matching=res.matching.to_dict(), corrections=res.corrections.to_dict(),
                      quality=q)
    cal.save(output)
    ui.line(f"wrote {output}")
    reply = link.request("load_calibration", path=output)
    ui.line(f"loaded into the daemon: {reply['calibration']['source']}")
    return cal
