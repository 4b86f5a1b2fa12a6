"""Smooth scalar motions of time, with their first and second derivatives in closed form.

A :class:`Signal` is a constant plus a sum of primitives, each zero (or constant) outside its
own interval and C3 where it joins the rest (value, velocity, acceleration and jerk continuous),
so every motion built from them has continuous acceleration, and the kinematics built on them
(:mod:`armcapd.sim.arm`) get exact rates and accelerations with no numerical differentiation.

- :class:`Step`: ``delta * S(u)``, S the septic smoothstep (C3, zero velocity at both ends).
- :class:`Bump`: ``amp * 256 u^4 (1 - u)^4`` (0 at both ends, ``amp`` at the middle).
- :class:`Osc`: ``amp * W(t) * sin(2 pi f (t - t0) + phase)``, W a C3 window rising over
  ``ramp`` s at the start and falling over ``ramp`` s at the end.

``u = (t - t0) / (t1 - t0)`` clipped to [0, 1]; every function is evaluated on arrays of t.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _u(t, t0, t1):
    return np.clip((np.asarray(t, dtype=float) - t0) / (t1 - t0), 0.0, 1.0)


def smoothstep(u):
    """Septic smoothstep and its first two derivatives (w.r.t. u), u in [0, 1]."""
    s = u ** 4 * (35.0 - 84.0 * u + 70.0 * u ** 2 - 20.0 * u ** 3)
    v = u * (1.0 - u)
    ds = 140.0 * v ** 3
    dds = 420.0 * v ** 2 * (1.0 - 2.0 * u)
    return s, ds, dds


def bump(u):
    """256 u^4 (1-u)^4 and its first two derivatives (w.r.t. u)."""
    v = u * (1.0 - u)
    b = 256.0 * v ** 4
    db = 1024.0 * v ** 3 * (1.0 - 2.0 * u)
    ddb = 1024.0 * v ** 2 * (3.0 * (1.0 - 2.0 * u) ** 2 - 2.0 * v)
    return b, db, ddb


@dataclass(frozen=True)
class Step:
    """From 0 to ``delta`` between t0 and t1 (stays at ``delta`` after t1)."""

    t0: float
    t1: float
    delta: float

    def __call__(self, t):
        T = self.t1 - self.t0
        s, ds, dds = smoothstep(_u(t, self.t0, self.t1))
        return self.delta * s, self.delta * ds / T, self.delta * dds / T ** 2


@dataclass(frozen=True)
class Bump:
    """Out and back: 0 at t0, ``amp`` at the middle, 0 again from t1 on."""

    t0: float
    t1: float
    amp: float

    def __call__(self, t):
        T = self.t1 - self.t0
        b, db, ddb = bump(_u(t, self.t0, self.t1))
        return self.amp * b, self.amp * db / T, self.amp * ddb / T ** 2


@dataclass(frozen=True)
class Osc:
    """A sinusoid of ``freq`` Hz, faded in and out over ``ramp`` s; 0 outside [t0, t1]."""

    t0: float
    t1: float
    amp: float
    freq: float
    phase: float = 0.0
    ramp: float = 1.0

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        r = self.ramp
        sa, dsa, ddsa = smoothstep(np.clip((t - self.t0) / r, 0.0, 1.0))
        sb, dsb, ddsb = smoothstep(np.clip((self.t1 - t) / r, 0.0, 1.0))
        w = sa * sb
        dw = (dsa * sb - sa * dsb) / r
        ddw = (ddsa * sb - 2.0 * dsa * dsb + sa * ddsb) / r ** 2
        om = 2.0 * np.pi * self.freq
        arg = om * (t - self.t0) + self.phase
        s, c = np.sin(arg), np.cos(arg)
        a = self.amp
        return a * w * s, a * (dw * s + w * om * c), a * (ddw * s + 2.0 * dw * om * c - w * om ** 2 * s)


@dataclass
class Signal:
    """``value0`` plus the sum of ``terms``; calling it on t gives (q, dq/dt, d2q/dt2)."""

    value0: float = 0.0
    terms: list = field(default_factory=list)

    def add(self, *terms):
        self.terms.extend(terms)
        return self

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        q = np.full(t.shape, float(self.value0))
        dq = np.zeros(t.shape)
        ddq = np.zeros(t.shape)
        for term in self.terms:
            a, b, c = term(t)
            q += a
            dq += b
            ddq += c
        return q, dq, ddq

    def final(self) -> float:
        """The value after every term has ended."""
        return float(self(np.array([self.end() + 1.0]))[0][0])

    def end(self) -> float:
        """The time the last term ends (0 when there are none)."""
        return max((term.t1 for term in self.terms), default=0.0)
