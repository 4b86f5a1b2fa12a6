"""Guided calibration's steps (``armcapd calibrate --live``), on samples from any ``imu`` source.

The protocol's steps, in order: the arm hanging still; the shoulder rotated with the elbow
locked; still; the elbow flexed and extended with the shoulder still; still. Each step is
detected on the daemon's ``imu`` stream (fused SI per sensor, each in its own frame) and timed
on the stream's ``t`` (s); each is checked at once with the checks the fit uses
(:func:`windows.classify`, :func:`fit.fit_e12`, :func:`fit.fit_elbow_axis`) and a weak one is
asked again. The fit (:func:`fit.calibrate`) then runs on the session's recording with the
windows the steps found (:func:`fit_recording`). The daemon's side (its stream and control, the
recording, CAL.json loaded into it) and the console are :mod:`armcapd.cli.guided`'s.

Stills are :func:`armcapd.still.trailing`'s (the estimator kernel's test, with the config's
``[still]`` thresholds) as the samples come; like the kernel, a still is taken to begin
``window - 1`` samples before it is detected (every sample of its first full window was calm), so
each step's window is placed from where its still began, not where it was detected: a still
step's window is the still's calm samples, a motion's ends where the still after it began.

Step lengths come from the config's ``[guided]`` table, still thresholds from ``[still]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd import dumps as _dump
from armcapd import still as _still
from armcapd.errors import ArmcapError
from armcapd.units import DEG, G

from . import fit
from .windows import LOCK_DPS, classify, rest_levels

REST_EVERY_S = 0.5   # before the hanging still is found, the rest levels are re-estimated this often, s
REST_KEEP_S = 10.0   # ... over this much of the latest data, s


class GuidedError(ArmcapError):
    """The guided calibration cannot go on (no daemon, a step failed too often)."""


@dataclass(frozen=True)
class Step:
    """One protocol step: ``key`` (still steps: ``hang`` | ``still``; motions: ``rotation`` |
    ``flexion``), its title and what the user is asked to do."""

    key: str
    title: str
    prompt: str

    @property
    def still(self) -> bool:
        return self.key in ("hang", "still")


STEPS = (
    Step("hang", "hanging still", "let the arm hang straight down, elbow extended, and hold it still"),
    Step("rotation", "shoulder rotation, elbow locked",
         "keep the elbow locked and turn the whole arm about the shoulder, in every direction"),
    Step("still", "still", "hold the arm still"),
    Step("flexion", "elbow flexion, shoulder still",
         "keep the upper arm still and flex and extend the elbow, several times"),
    Step("still", "still", "hold the arm still"),
)


def warm():
    """Compile (or load from numba's cache) the steps' still test: its first call takes ~1 s,
    which the steps would lose from a stream that does not wait for them."""
    _still.trailing(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), 1, 1.0, 1.0, np.zeros((2, 3)), np.full(2, G))


class Samples:
    """The ``imu`` samples of one attempt: ``seq`` (n,), ``t`` (n,) s, ``gyro``, ``acc`` (n, 2, 3)
    rad/s, m/s^2, and ``still`` (n,): both sensors still by :func:`armcapd.still.trailing` over
    the config's ``[still]`` window about the rest levels. A sample with no full window before
    it in the buffer is not still, nor known to move: ``whole`` is the first sample that has one."""

    def __init__(self, cfg):
        st = cfg.section("still")
        self.rate = cfg.rate_hz
        self.nwin = max(int(round(st["window_s"] * self.rate)), 1)
        self.gthr, self.athr = np.radians(st["gyro_dps"]), st["acc_g"] * G
        self.bias, self.g_ref = np.zeros((2, 3)), np.full(2, G)
        self.n = 0
        self.whole = self.nwin - 1
        self._a = {"seq": np.empty(1024, np.int64), "t": np.empty(1024), "gyro": np.empty((1024, 2, 3)),
                   "acc": np.empty((1024, 2, 3)), "still": np.empty(1024, bool)}

    def __len__(self):
        return self.n

    def __getattr__(self, name):
        a = self.__dict__.get("_a")
        if a is None or name not in a:
            raise AttributeError(name)
        return a[name][:self.n]

    def add(self, m) -> int:
        """Append one ``imu`` map; returns how many samples came."""
        k = int(m["n"])
        if self.n + k > len(self._a["t"]):
            cap = 2 * (self.n + k)
            for key, x in self._a.items():
                y = np.empty((cap,) + x.shape[1:], x.dtype)
                y[:self.n] = x[:self.n]
                self._a[key] = y
        sl = slice(self.n, self.n + k)
        a = self._a
        a["seq"][sl] = m["seq"] + np.arange(k)
        a["t"][sl] = m["t"]
        a["gyro"][sl] = np.asarray(m["gyro"], float).reshape(k, 2, 3)
        a["acc"][sl] = np.asarray(m["acc"], float).reshape(k, 2, 3)
        self.n += k
        a["still"][sl] = self._still(self.n - k)
        return k

    def began(self, k) -> int:
        """Where the still detected at sample k began: ``nwin - 1`` samples before (not before
        the buffer's first sample)."""
        return max(int(k) - (self.nwin - 1), 0)

    def keep_from(self, k):
        """Drop the samples before k."""
        k = min(max(k, 0), self.n)
        for x in self._a.values():
            x[:self.n - k] = x[k:self.n]
        self.n -= k
        self.whole = max(self.whole - k, 0)

    def copy_from(self, other, k):
        """This buffer holds ``other``'s samples from k on (rest levels kept)."""
        for key in self._a:
            self._a[key] = getattr(other, key)[k:].copy()
        self.n = len(self._a["t"])
        self.set_rest(other.bias, other.g_ref)

    def set_rest(self, bias, g_ref):
        """What a still sensor reads (gyro (2, 3) rad/s, |f| (2,) m/s^2); re-tests every sample."""
        self.bias, self.g_ref = np.asarray(bias, float), np.asarray(g_ref, float)
        self._a["still"][:self.n] = self._still(0)
        self.whole = self.nwin - 1

    def _still(self, k0):
        """The still test for samples k0.. (each over its trailing window, from the samples
        before k0 in the buffer)."""
        a = max(k0 - self.nwin + 1, 0)
        st = _still.trailing(self.gyro[a:], self.acc[a:], self.nwin, self.gthr, self.athr,
                             self.bias, self.g_ref)
        return st[k0 - a:].all(axis=1)


class Guide:
    """The protocol's steps, each checked as it comes and asked again when weak.

    ``cfg``: the config of the stream (``[guided]`` step lengths, ``[still]`` thresholds);
    ``source``: where the ``imu`` maps come from (``imu()``: the next map, raising GuidedError
    when none comes; ``drain()``: drop what is queued); ``ui``: the console (``line(text)``,
    ``ready()``, ``progress(frac, text)``, ``yes``); ``attempts``: tries per step before giving up.
    """

    def __init__(self, cfg, source, ui, attempts=3):
        self.cfg, self.source, self.ui, self.attempts = cfg, source, ui, attempts
        self.g = self.cfg.section("guided")
        self.rate = self.cfg.rate_hz
        self.min_still = self.cfg.section("still")["min_s"]
        self.rest = None      # (bias (2, 3), |f| (2,)) from the hanging still
        self.E12 = None
        self.windows = {}     # kind -> (seq_start, seq_stop)
        self.stills = []      # (seq_start, seq_stop) of each still step

    # -- the stream ---------------------------------------------------------------------------
    def _samples(self, buf):
        """Wait for the next ``imu`` message into ``buf``; returns the samples added."""
        return buf.add(self.source.imu())

    def _buffer(self):
        buf = Samples(self.cfg)
        if self.rest is not None:
            buf.set_rest(*self.rest)
        return buf

    # -- steps ----------------------------------------------------------------------------------
    def run_steps(self):
        """Every step, each repeated until it passes (at most ``attempts`` times)."""
        buf = None
        for i, step in enumerate(STEPS):
            for attempt in range(1, self.attempts + 1):
                again = " (again)" if attempt > 1 else ""
                self.ui.line(f"step {i + 1}/{len(STEPS)}, {step.title}{again}: {step.prompt}")
                # a still step goes on from the motion before it; a motion starts when the user
                # is ready (nothing before that counts)
                if buf is None or (not step.still and not self.ui.yes):
                    self.ui.ready()
                    self.source.drain()
                    buf = self._buffer()
                ok, why, buf = (self._still_step if step.still else self._motion_step)(step, buf)
                if ok:
                    self.ui.line(f"  ok: {why}")
                    break
                if attempt < self.attempts:
                    self.ui.line(f"  repeat: {why}")
            else:
                raise GuidedError(f"step {i + 1} ({step.title}) failed {self.attempts} times: {why}")

    def _still_step(self, step, buf):
        """Wait for a still, then hold it ``hang_s`` / ``still_s``; (ok, text, buffer)."""
        need = self.g["hang_s"] if step.key == "hang" else self.g["still_s"]
        rest_at = None
        det = None        # where the still under way was detected (it began at buf.began(det))
        while True:
            self._samples(buf)
            if self.rest is None and (rest_at is None or buf.t[-1] >= rest_at):
                # before the hanging still, what the sensors read at rest is estimated as it comes
                rest_at = buf.t[-1] + REST_EVERY_S
                buf.keep_from(len(buf) - int(REST_KEEP_S * self.rate))
                buf.set_rest(*rest_levels(buf.gyro, buf.acc, self.rate))
                det = None
            st = buf.still
            moving = np.flatnonzero(~st)
            if det is not None and len(moving) and moving[-1] >= det:
                held = buf.t[moving[-1]] - buf.t[buf.began(det)]
                return False, f"not still long enough: {held:.1f} of {need:g} s; hold the arm still", buf
            if st[-1]:
                if det is None:
                    det = int(moving[-1]) + 1 if len(moving) else 0
                a = buf.began(det)
                if buf.t[-1] - buf.t[a] >= need:
                    end = a + int(np.searchsorted(buf.t[a:], buf.t[a] + need)) + 1
                    return self._still_done(step, buf, a, min(end, len(buf)))
            elif self.rest is not None:
                buf.keep_from(len(buf) - buf.nwin)
            held = 0.0 if det is None else buf.t[-1] - buf.t[buf.began(det)]
            self.ui.progress(held / need, f"{held:.1f} / {need:g} s still" if det is not None
                             else "waiting for the arm to be still")

    def _still_done(self, step, buf, a, b):
        if step.key == "hang":
            if self.rest is None:
                self.rest = (buf.gyro[a:b].mean(axis=0), np.linalg.norm(buf.acc[a:b], axis=2).mean(axis=0))
            _, q1 = fit.fit_link(buf.acc[a:b, 0], buf.gyro[a:b, 0] - self.rest[0][0])
            _, q2 = fit.fit_link(buf.acc[a:b, 1], buf.gyro[a:b, 1] - self.rest[0][1])
            text = (f"{buf.t[b - 1] - buf.t[a]:.1f} s still, rms rate {q1['stillness_dps']:.2f} and "
                    f"{q2['stillness_dps']:.2f} deg/s")
        else:
            text = f"{buf.t[b - 1] - buf.t[a]:.1f} s still"
        self.stills.append((int(buf.seq[a]), int(buf.seq[b - 1]) + 1))
        if step.key == "hang":
            self.windows["static_hanging"] = self.stills[-1]
        # the motion that follows starts from this still: the next step's buffer goes on from it
        nxt = self._buffer()
        nxt.copy_from(buf, max(b - buf.nwin, 0))
        nxt.set_rest(*self.rest)
        return True, text, nxt

    def _motion_step(self, step, buf):
        """From the still: wait for the motion, then for the still that ends it (``[still]
        min_s`` from where it began); check the samples between them; (ok, text, buffer
        starting where that still began)."""
        need = self.g["rotation_s"] if step.key == "rotation" else self.g["flexion_s"]
        a = None      # the motion's first sample
        e = None      # where the still that may end it began (the motion's end)
        while True:
            k0 = len(buf)
            self._samples(buf)
            for k in range(k0, len(buf)):
                if a is None:
                    if k >= buf.whole and not buf.still[k]:
                        a = k
                    continue
                if buf.still[k]:
                    e = max(buf.began(k), a + 1) if e is None else e
                    if buf.t[k] - buf.t[e] >= self.min_still:
                        ok, text = self._check(step, buf, a, e, need)
                        nxt = self._buffer()
                        nxt.copy_from(buf, e)
                        return ok, text, nxt
                else:
                    e = None
            if a is None:
                buf.keep_from(len(buf) - buf.nwin)
                self.ui.progress(0.0, "waiting for the motion to start")
            else:
                moved = buf.t[-1 if e is None else e] - buf.t[a]
                self.ui.progress(moved / need, f"{moved:.1f} s moving (at least {need:g} s), then "
                                 f"hold still")

    def _check(self, step, buf, a, b, need):
        """The motion samples [a, b) against the fit's checks; (ok, text)."""
        gyro = buf.gyro[a:b] - self.rest[0]
        span = buf.t[b - 1] - buf.t[a]
        what = f"the {step.title} at {buf.t[a]:.2f}:{buf.t[b - 1]:.2f} s"
        if span < need:
            return False, f"too short: {span:.1f} s, at least {need:g} s"
        kinds = classify(gyro, self.rate, lock_min_s=need)
        if step.key == "rotation":
            lock = [(c, d) for kind, c, d in kinds if kind == "locked_elbow"]
            if not lock:
                n1, n2 = (np.linalg.norm(gyro[:, i], axis=1) for i in (0, 1))
                same = float(np.mean(np.abs(n1 - n2) < np.radians(LOCK_DPS)))
                return False, (f"the elbow did not stay locked for {need:g} s (both sensors turned "
                               f"alike {same:.0%} of the time) or the arm hardly turned: keep the "
                               f"elbow locked and turn the arm about the shoulder")
            c, d = lock[0]
            try:
                self.E12, q = fit.fit_e12(gyro[c:d, 0], gyro[c:d, 1], what)
            except fit.CalibrationError as e:
                return False, str(e)
            self.windows["locked_elbow"] = (int(buf.seq[a + c]), int(buf.seq[a + d - 1]) + 1)
            return True, (f"{(d - c) / self.rate:.1f} s locked, excitation "
                          f"{', '.join(f'{x:.0f}' for x in q['excitation_dps'])} deg/s, residual "
                          f"{q['residual_dps']:.1f} deg/s")
        if not any(kind == "elbow_flexion" for kind, _, _ in kinds):
            n1, n2 = (np.sqrt(np.mean(np.sum(gyro[:, i] ** 2, axis=1))) / DEG for i in (0, 1))
            return False, (f"not an elbow flexion (upper arm {n1:.0f} deg/s rms, forearm {n2:.0f}: "
                           f"the upper arm must stay still and the forearm turn about one axis)")
        try:
            _, _, q = fit.fit_elbow_axis(gyro[:, 0], gyro[:, 1], self.E12, self.rate, what)
        except fit.CalibrationError as e:
            return False, str(e)
        if q["excursion_deg"] < self.g["excursion_deg"]:
            return False, (f"the elbow flexed through {q['excursion_deg']:.0f} deg, at least "
                           f"{self.g['excursion_deg']:g} needed: flex it further")
        self.windows["elbow_flexion"] = (int(buf.seq[a]), int(buf.seq[b - 1]) + 1)
        return True, (f"{span:.1f} s, excursion {q['excursion_deg']:.0f} deg, axis spread "
                      f"{q['spread_deg']:.1f} deg")

def fit_recording(cfg, path, windows, stills):
    """:func:`fit.calibrate` over the recording ``path`` from the hanging still to the end of
    the last still step, with the steps' windows (kind -> (seq_start, seq_stop)); returns
    (fit.Result, t0 of the part fitted). The windows are where the steps' stills began and
    ended (see the module's doc), taken as they are."""
    d = _dump.read(path, config=cfg)
    seq = np.asarray(d.seq)
    c0 = int(np.searchsorted(seq, windows["static_hanging"][0]))
    c1 = int(np.searchsorted(seq, stills[-1][1]))
    edge = int(fit.STILL_EDGE_S * cfg.rate_hz)
    given = {}
    for kind, (a, b) in windows.items():
        i, j = int(np.searchsorted(seq, a)) - c0, int(np.searchsorted(seq, b)) - c0
        if kind == "static_hanging" and j - i > 4 * edge:
            i, j = i + edge, j - edge       # the still test lags a motion's slow start and end
        given[kind] = (i, j)
    t0 = float(d.t[c0])
    return fit.calibrate(cfg, d.counts[c0:c1], given, t0=t0), t0
