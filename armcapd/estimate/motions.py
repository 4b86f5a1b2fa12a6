"""Positions corrected motion by motion, as soon as the still after each motion is anchored:
the one correction ``armcapd process`` (without ``--final-position``) and the daemon's
``motion`` topic share.

A still is a run of rows flagged STILL (with finite inputs) lasting at least ``min_still_s``
(a shorter pause counts as motion); its anchor is its first RETARE row, else its middle (known
when it ends). A motion is what lies between two consecutive stills' anchors: once the second
anchor is known its rows are corrected (:func:`correct`, the method of
:mod:`armcapd.offline` on that span alone) from the position the previous motion
ended at; nothing before the first still (the tare's) is a motion.

The accelerometer's bias carried: each motion's error model (:func:`basis`) is fitted with a
prior; the gyro's bias and the tilt start from zero at every span (the kernel re-tares them at
each still), the upper-arm accelerometer's bias (:data:`CARRIED`) from what the motion before
found, as wide as :data:`PRIOR` (the bias walks; one span's misjudgement is not believed). A
still alone cannot tell that bias from a tilt (the re-tare's tilt takes its horizontal part in);
only a motion's turning shows it, a little per motion. On the default rig's repeats
(``scripts/bench_default_rig.py``, 10 min, offline) it took the worst position error from
0.33 to 0.25 m. Each motion hands it on (:attr:`Motion.acc_bias`): the daemon takes it out of
the live position's acceleration (:func:`armcapd.estimate.kernels.set_motion_end`).

The shoulder held: where the rows give the arm (the vector from the shoulder to the upper-arm
sensor in the world, m), a motion through which the shoulder stays put is not integrated at
all: the sensor's world acceleration (corrected as above), less what the arm's turning about a
fixed shoulder explains (the second derivative of that vector), both averaged over
``SHOULDER_S``, stays below ``SHOULDER_ACC`` on every sample of the motion (a shoulder rotation,
an elbow flexion), so the sensor's positions are the arm's turning about the shoulder where the
motion began, as in ``[estimator] shoulder = "fixed"``, and nothing is left to drift. Elsewhere
(a throw's lunge: ~2 m/s^2; or the arm unknown) the motion is integrated. What calibration
leaves of a tilt error (0.5 deg: 0.09 m/s^2) and the sensor's noise over 0.1 s stay well below
the threshold; a shoulder moving faster than it is integrated.

:class:`Motions` takes the rows in order, a block at a time or all at once, and returns each
motion when it closes: ``armcapd process`` feeds it the whole trial, the daemon its blocks
(off the publishing path), so both get the same positions for the same samples.

World frame: the tare's (z up); m, m/s, m/s^2, s; rates rad/s in sensor 1's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd.units import G

#: stills shorter than this (s) count as motion; a still's acceleration is read this far (s)
#: from its ends
MIN_STILL_S, EDGE_S = 0.5, 0.25
#: the shoulder is held through a motion whose acceleration, averaged over SHOULDER_S (s),
#: stays below SHOULDER_ACC (m/s^2) once the arm's turning is taken out (see the module's doc)
SHOULDER_ACC, SHOULDER_S = 0.3, 0.1


@dataclass
class Motion:
    """One corrected motion: rows ``i0 .. i1`` (inclusive, indices into the rows fed; i0 the
    previous still's anchor, i1 this still's), ``p`` (i1 - i0 + 1, 3) the upper-arm sensor's
    position (m), ``v`` its velocity (m/s), ``info`` (its stretch and fitted error model)."""

    i0: int
    i1: int
    p: np.ndarray
    v: np.ndarray
    info: dict = field(default_factory=dict)
    #: the two stills' ``views`` and the ``motion`` (u, e) integrated (rows from i0), the
    #: ``stretch`` (the previous still's end, the next's start; rows fed)
    geometry: dict = field(default_factory=dict)
    #: the ``extra`` fed with rows i0 .. i1
    extra: np.ndarray | None = None
    #: the upper-arm accelerometer's bias (3,) the error model found, its frame, m/s^2
    acc_bias: np.ndarray | None = None


@dataclass
class _Still:
    a: int                 # first row
    ta: float              # its time, s
    b: int | None = None   # one past the last row (None: under way)
    retare: int | None = None
    anchor: int | None = None
    long: bool = False     # lasted min_still_s


def inputs_ok(E1, f1, w1):
    """Rows whose frame matrix (n, 3, 3), specific force and rate (n, 3) are all finite."""
    n = len(E1)
    return (np.all(np.isfinite(E1.reshape(n, 9)), axis=1) & np.all(np.isfinite(f1), axis=1)
            & np.all(np.isfinite(w1), axis=1))


class Motions:
    """The stills and motions of one tare's rows, fed in order (see the module's doc)."""

    COLS = ("t", "E1", "f1", "w1", "ok", "extra", "arm")

    def __init__(self, min_still_s: float = MIN_STILL_S, edge_s: float = EDGE_S):
        self.min_still_s, self.edge_s = min_still_s, edge_s
        self.n = 0                   # rows fed
        self.stills: list[_Still] = []
        self.bias = None             # mean rate over the first still (rad/s)
        self.m = None                # samples in edge_s
        self.p_end = np.zeros(3)     # position at the last anchor, m
        self.prior = None            # the next span's error-model prior mean (K,); None: 0
        self._chunks: list[tuple] = []   # (first row, arrays per COLS)
        self._base = 0               # rows before this are dropped

    # -- the rows -----------------------------------------------------------------------------
    def feed(self, t, E1, f1, w1, still, retare, extra=None, arm=None) -> list[Motion]:
        """Rows in order: t (n,) s, E1 (n, 3, 3) sensor 1 to world, f1 (n, 3) specific force
        (m/s^2) and w1 (n, 3) rate (rad/s) in sensor 1's frame, still, retare (n,) bool (the
        estimator's flags), ``extra`` (n, k) anything to be handed back with the motion's rows
        (:attr:`Motion.extra`), ``arm`` (n, 3) the shoulder to the upper-arm sensor in the
        world, m (pose rows' sensor1 - shoulder; None or nan: unknown, every motion
        integrated); returns the motions closed by them."""
        ok = inputs_ok(E1, f1, w1)
        k0 = self.n
        if extra is None:
            extra = np.empty((len(t), 0))
        if arm is None:
            arm = np.full((len(t), 3), np.nan)
        self._chunks.append((k0, (np.asarray(t, float), E1, f1, w1, ok, extra, arm)))
        self.n += len(t)
        s = (np.asarray(still, bool) & ok).tolist()
        r = np.asarray(retare, bool).tolist()
        tl = np.asarray(t, float).tolist()
        out = []
        for j, (sj, rj, tj) in enumerate(zip(s, r, tl)):
            k = k0 + j
            cur = self.stills[-1] if self.stills and self.stills[-1].b is None else None
            if sj:
                if cur is None:
                    cur = _Still(k, tj)
                    self.stills.append(cur)
                if rj and cur.retare is None:
                    cur.retare = k
                cur.long = cur.long or tj - cur.ta >= self.min_still_s
                if cur.long and cur.retare is not None and cur.anchor is None:
                    out += self._anchored(cur, cur.retare)
            elif cur is not None:
                cur.b = k
                out += self._ended(cur)
        return out

    def finish(self) -> list[Motion]:
        """The rows are all fed: a still under way ends with them."""
        if self.stills and self.stills[-1].b is None:
            cur = self.stills[-1]
            cur.b = self.n
            return self._ended(cur)
        return []

    def _ended(self, st) -> list[Motion]:
        if not st.long:
            self.stills.pop()           # a pause: motion
            return []
        out = []
        if st.anchor is None:
            out = self._anchored(st, st.retare if st.retare is not None else (st.a + st.b) // 2)
        if self.bias is None:           # the first still: the rates' bias, the edge in samples
            t, _, _, w1, ok, _, _ = self._rows(st.a, st.b - 1)
            self.bias = w1[ok].mean(axis=0)
            self.m = int(np.searchsorted(t, t[0] + self.edge_s))
            self._drop(st.anchor)
        return out

    def _anchored(self, st, k) -> list[Motion]:
        st.anchor = k
        longs = [s for s in self.stills if s.long and s.anchor is not None]
        if len(longs) < 2:
            return []
        prev = longs[-2]
        c, d, b, a2 = prev.anchor, k, prev.b, st.a
        m = self.m
        t, E1, f1, w1, ok, extra, arm = self._rows(c, d)
        loc = lambda i: i - c
        views = ((0, loc(max(b - m, c + 1))), (loc(min(a2 + m, d - 1)), loc(d)))
        u = min(max(c, b - m), d)
        e = max(min(a2 + m, d), u + 1)
        p, v, info, x = correct(t, E1, f1, w1 - self.bias, ok, views, (loc(u), loc(e)),
                                self.p_end, (loc(b), loc(a2)), arm, self.prior)
        self.prior = np.where(CARRIED_MASK, x, 0.0)
        self.p_end = p[-1].copy()
        self._drop(d)
        self.stills = [st]
        return [Motion(c, d, p, v, info, {"views": views, "motion": (loc(u), loc(e)),
                                          "stretch": (b, a2)}, extra, x[_ACC_BIAS])]

    def _rows(self, i0, i1):
        """The held rows i0 .. i1 (inclusive), per COLS."""
        parts = [(k, cols) for k, cols in self._chunks if k + len(cols[0]) > i0 and k <= i1]
        out = []
        for j in range(len(self.COLS)):
            x = np.concatenate([cols[j] for _, cols in parts])
            k = parts[0][0]
            out.append(x[i0 - k:i1 + 1 - k])
        return out

    @property
    def held(self) -> int:
        """Rows held (from the last anchor on)."""
        return self.n - self._base

    def _drop(self, i0):
        """Forget the rows before i0."""
        self._chunks = [(k, cols) for k, cols in self._chunks if k + len(cols[0]) > i0]
        self._base = i0

    def tail(self):
        """After the last row (:meth:`finish` called): the positions (n - i0, 3) of the rows
        after the last anchor ``i0``, and i0: held where the trial ends still, else integrated
        from rest (uncorrected) from the last still's end on. (None, n) before the first
        still's anchor."""
        last = [s for s in self.stills if s.anchor is not None]
        if not last:
            return None, self.n
        st = last[-1]
        c = st.anchor
        t, E1, f1, _, ok, _, _ = self._rows(c, self.n - 1)
        p = np.repeat(self.p_end[None, :], len(t), axis=0)
        if st.b is not None and st.b < self.n:    # the trial ends moving
            u = min(max(c, st.b - self.m), self.n - 1) - c
            acc = world_acc(E1, f1, ok)
            v = trapezoid(acc[u:], np.diff(t[u:]))
            p[u:] += trapezoid(v, np.diff(t[u:]))
        return p, c


def world_acc(E1, f1, ok):
    """The upper-arm sensor's acceleration in the world (n, 3), m/s^2 (0 where not ok)."""
    acc = np.einsum("kij,kj->ki", np.where(ok[:, None, None], E1, 0.0),
                    np.where(ok[:, None], f1, 0.0)) - np.array([0.0, 0.0, G])
    acc[~ok] = 0.0
    return acc


def trapezoid(x, dt):
    """Running trapezoid integral of x (n, ...) over steps dt (n-1,), starting at 0."""
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * dt.reshape((-1,) + (1,) * (x.ndim - 1)), axis=0)
    return out


#: The error model's prior standard deviations (what calibration leaves, per sensor axis) and
#: the observations' noise; SI (rad/s, m/s^2, rad, m/s, m), gains as fractions. In the
#: report (``info["error_model"]``) biases are deg/s and mg, tilts deg.
PRIOR = {"gyro_gain": 3e-3, "gyro_bias": np.radians(0.05), "acc_bias": 2e-3 * G,
         "acc_gain": 3e-3, "tilt": np.radians(0.5)}
NOISE = {"still_acc": 1e-3 * G, "velocity": 0.005, "position": 0.002}
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
#: the error model's parameters per span: (name, count)
PARAMS = (("gyro_gain", 6), ("gyro_bias", 3), ("acc_bias", 3), ("acc_gain", 9), ("tilt", 2))
#: the error that persists from span to span, the accelerometer's bias (the kernel re-tares the
#: gyro's bias and the tilt at every still): each span's prior is centred on the last span's
#: estimate of it, as wide as PRIOR (the bias walks; a span that misjudged it is not believed)
CARRIED = ("acc_bias",)


def _mask(names):
    """The parameters (K,) of the PARAMS named."""
    return np.concatenate([np.full(m, k in names) for k, m in PARAMS])


CARRIED_MASK = _mask(CARRIED)
_ACC_BIAS = _mask(("acc_bias",))
_SCALE = {"gyro_bias": np.degrees(1.0), "acc_bias": 1e3 / G, "tilt": np.degrees(1.0)}


def basis(t, E, f, w, fw):
    """The world acceleration error (K, n, 3) per unit of each parameter of the upper-arm
    sensor's error model over one span (its first row the anchor), and the parameters' prior
    standard deviations (K,): ``PARAMS`` in order: gyro gain (symmetric, 6) and bias (3), whose
    tilt error ``dtheta`` grows from the anchor as the integral of E times the rate error and
    acts as ``dtheta x f_world``; accelerometer bias (3) and gain (3x3), acting as
    ``E (b + A f)``; a tilt at the anchor (about x and y). E (n, 3, 3), f, w (n, 3) sensor
    frame, fw = E f."""
    dt = np.diff(t)
    rates = []                               # body-frame rate error per parameter
    for i, j in _SYM:
        r = np.zeros_like(w)
        r[:, i] += w[:, j]
        if i != j:
            r[:, j] += w[:, i]
        rates.append(r)
    rates += [np.broadcast_to(np.eye(3)[j], w.shape) for j in range(3)]
    terms = [np.cross(trapezoid(np.einsum("kij,kj->ki", E, r), dt), fw) for r in rates]
    terms += [E[:, :, j] for j in range(3)]
    terms += [E[:, :, i] * f[:, j:j + 1] for i in range(3) for j in range(3)]
    terms += [np.cross(np.eye(3)[ax], fw) for ax in range(2)]
    sigma = [PRIOR[k] for k, m in PARAMS for _ in range(m)]
    return np.stack(terms), np.array(sigma)


def fit_errors(B, sigma, obs, mean=None):
    """The error parameters' posterior mean (K,) given linear observations ``obs``: a list of
    (H (m, K), y (m,), noise sd): a ridge (Gaussian prior: ``mean``, default 0, and sd
    ``sigma``) least squares."""
    mean = np.zeros(len(sigma)) if mean is None else mean
    H = np.vstack([h / s for h, _, s in obs] + [np.diag(1.0 / sigma)])
    y = np.concatenate([yy / s for _, yy, s in obs] + [mean / sigma])
    return np.linalg.lstsq(H, y, rcond=None)[0]


def still_obs(B, acc, views, motion, t):
    """The observations of one span: the world acceleration in the two stills' views (zero in
    truth) and the velocity over the motion (u, e) (zero at its end)."""
    obs = [(B[:, p:q].mean(axis=1).T, acc[p:q].mean(axis=0), NOISE["still_acc"])
           for p, q in views]
    u, e = motion
    dt = np.diff(t[u:e + 1])
    vb = np.einsum("k,pkj->pj", np.r_[0.5 * dt, 0] + np.r_[0, 0.5 * dt], B[:, u:e + 1])
    obs.append((vb.T, np.trapezoid(acc[u:e + 1], t[u:e + 1], axis=0), NOISE["velocity"]))
    return obs


def report(x) -> dict:
    """The fitted parameters of one span, per PARAMS name (deg/s, mg, deg as documented)."""
    split = np.split(x, np.cumsum([m for _, m in PARAMS])[:-1])
    return {k: (v * _SCALE.get(k, 1.0)).tolist() for (k, _), v in zip(PARAMS, split)}


def closed_velocity(t, acc, u, e):
    """Velocity (n, 3) from rest at u over u .. e, of acc (n, 3), ending at rest: what is left
    at e is removed as a constant acceleration; zero elsewhere. Returns v and that drift."""
    v = np.zeros_like(acc)
    seg = trapezoid(acc[u:e + 1], np.diff(t[u:e + 1]))
    drift = seg[-1].copy()
    seg -= drift[None, :] * ((t[u:e + 1] - t[u]) / (t[e] - t[u]))[:, None]
    v[u:e + 1] = seg
    return v, drift


def shoulder_acc(t, acc, arm):
    """The largest acceleration (m/s^2) of the shoulder over a span, from the upper-arm
    sensor's world acceleration ``acc`` (n, 3) m/s^2 and the arm (n, 3) m, both averaged over
    SHOULDER_S (the span's ends, half of that, left out); inf where the arm is unknown or the
    span too short."""
    w = max(1, int(round(SHOULDER_S / np.median(np.diff(t))))) if len(t) > 1 else 1
    if len(t) < 3 * w or not np.all(np.isfinite(arm)):
        return np.inf
    box = np.ones(w) / w
    mean = lambda x: np.stack([np.convolve(x[:, j], box, mode="valid") for j in range(3)], 1)
    tm = np.convolve(t, box, mode="valid")
    turning = np.gradient(np.gradient(mean(arm), tm, axis=0), tm, axis=0)
    return float(np.linalg.norm(mean(acc) - turning, axis=1).max())


def correct(t, E1, f1, w, ok, views, motion, p0, stretch, arm=None, prior=None):
    """One span's positions (n, 3), velocities and report: rows from the previous still's
    anchor to the next's; w the rates less the tare still's mean; ``views`` the two stills'
    (start, stop) rows, ``motion`` (u, e) where the velocity is integrated, ``stretch`` (the
    previous still's end, the next's start), all local; p0 the position at the first row;
    ``arm`` (n, 3) m, the shoulder to the sensor in the world: the shoulder held where it
    stays put (see the module's doc); ``prior`` (K,) the error model's prior mean (None: 0).
    Also returns the fitted parameters (K,), PARAMS in order, SI."""
    E1 = np.where(ok[:, None, None], E1, 0.0)
    f1 = np.where(ok[:, None], f1, 0.0)
    w = np.where(ok[:, None], w, 0.0)
    fw = np.einsum("kij,kj->ki", E1, f1)
    acc = world_acc(E1, f1, ok)
    B, sigma = basis(t, E1, f1, w, fw)
    x = fit_errors(B, sigma, still_obs(B, acc, views, motion, t), prior)
    acc = acc - np.einsum("k,kij->ij", x, B)
    v, drift = closed_velocity(t, acc, *motion)
    # the last row is the next still's anchor, its frame re-tared: a step, not a motion
    sh = np.inf if arm is None or not ok.all() else shoulder_acc(t[:-1], acc[:-1], arm[:-1])
    if sh < SHOULDER_ACC:   # the arm turning about a shoulder that stays where it was
        p = p0[None, :] + (arm - arm[0])
        v = np.gradient(arm, t, axis=0)
    else:
        p = p0[None, :] + trapezoid(v, np.diff(t))
    m0, m1 = stretch
    info = {"start_s": float(t[m0]), "stop_s": float(t[m1]), "velocity_drift_ms": drift.tolist(),
            "error_model": report(x), "shoulder_held": bool(sh < SHOULDER_ACC),
            "shoulder_acc_ms2": float(sh) if np.isfinite(sh) else None}
    return p, v, info, x
