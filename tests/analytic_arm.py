"""Analytic motion for the estimator's tests: exact frame matrices, body rates and specific forces.

A rotation is exp([phi(t)]x) with phi given in closed form; its body rate is J_r(phi) phi'
(J_r the right Jacobian of SO(3)), exact. The two-link arm lives in the contract world frame of
its tare (z up, links along -z when hanging, elbow axis with its horizontal part along -y, so that
flexion moves the hand toward +x); the shoulder is fixed at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G = 9.80665
UP = np.array([0.0, 0.0, G])


def hat(v):
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def expm(phi):
    """Rotation matrices exp([phi]x), phi (..., 3) rad."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = hat(phi)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-8, np.sin(th) / th, 1.0 - th ** 2 / 6)
        b = np.where(th > 1e-8, (1 - np.cos(th)) / th ** 2, 0.5 - th ** 2 / 24)
    return np.eye(3) + a * K + b * (K @ K)


def right_jacobian(phi):
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = hat(phi)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-6, (1 - np.cos(th)) / th ** 2, 0.5 - th ** 2 / 24)
        b = np.where(th > 1e-6, (th - np.sin(th)) / th ** 3, 1 / 6 - th ** 2 / 120)
    return np.eye(3) - a * K + b * (K @ K)


def body_rate(phi, phidot):
    """Body-frame angular rate (rad/s) of exp([phi]x): J_r(phi) phi'."""
    return np.einsum("...ij,...j->...i", right_jacobian(phi), phidot)


def angle_deg(Ra, Rb):
    """Angle of the rotation Ra^T Rb, deg (stacked)."""
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def rot(axis, angle):
    axis = np.asarray(axis, dtype=float)
    return expm(axis / np.linalg.norm(axis) * angle)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_sines(rng, peak_dps, duration=1.0, n=4, fmin=0.5, fmax=4.0):
    """phi(t), phi'(t) of smooth random motion (sums of sines per axis) whose body rate peaks at
    about ``peak_dps``: returned as a function t -> (phi, phidot)."""
    f = rng.uniform(fmin, fmax, (n, 3))
    p = rng.uniform(0, 2 * np.pi, (n, 3))
    a = rng.normal(size=(n, 3)) / f

    def motion(t, scale=1.0):
        arg = 2 * np.pi * f[None] * t[:, None, None] + p[None]
        phi = scale * (a[None] * np.sin(arg)).sum(1)
        phidot = scale * (a[None] * 2 * np.pi * f[None] * np.cos(arg)).sum(1)
        return phi, phidot

    tt = np.linspace(0, duration, 20001)
    scale = 1.0
    for _ in range(4):
        peak = np.degrees(np.linalg.norm(body_rate(*motion(tt, scale)), axis=1).max())
        scale *= peak_dps / peak
    return lambda t: motion(np.asarray(t, dtype=float), scale)


def smoothstep(t, t0, t1):
    """Quintic 0 -> 1 over [t0, t1] (zero first and second derivatives at both ends) and its
    derivative, 1/s."""
    T = t1 - t0
    u = np.clip((t - t0) / T, 0, 1)
    return 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5, (30 * u ** 2 - 60 * u ** 3 + 30 * u ** 4) / T


def bump(t, t0, t1):
    """Bump 0 -> 1 -> 0 over [t0, t1], 64 u^3 (1 - u)^3 (zero first and second derivatives at
    both ends), and its derivative, 1/s."""
    T = t1 - t0
    u = np.clip((t - t0) / T, 0, 1)
    return 64 * u ** 3 * (1 - u) ** 3, 192 * u ** 2 * (1 - u) ** 2 * (1 - 2 * u) / T


@dataclass
class Arm:
    """A two-link arm; angles in rad, lengths in m. ``upper(t) -> (phi, phidot)`` of the upper
    arm's rotation about the fixed shoulder, ``elbow(t) -> (theta, thetadot)``; M1, M2 the
    sensors' mounts (segment <- sensor); ``axis`` the elbow axis in the upper-arm segment frame."""

    upper: object
    elbow: object
    M1: np.ndarray
    M2: np.ndarray
    axis: np.ndarray
    l1: float = 0.6
    l2: float = 0.6
    d1: float = 0.3
    d2: float = 0.3
    rate: float = 1000.0

    @property
    def e1(self):
        return self.M1.T @ self.axis

    @property
    def e2(self):
        return self.M2.T @ self.axis

    @property
    def L1(self):
        return self.M1.T @ np.array([0.0, 0, -1])

    @property
    def L2(self):
        return self.M2.T @ np.array([0.0, 0, -1])

    def frames(self, t):
        """Ru, Rf (segments) and E1, E2 (sensors), (n, 3, 3), in the world."""
        Ru = expm(self.upper(t)[0])
        Rf = Ru @ expm(self.elbow(t)[0][:, None] * self.axis)
        return Ru, Rf, Ru @ self.M1, Rf @ self.M2

    def positions(self, t):
        """Sensor 1, sensor 2, elbow, wrist positions (n, 3), m."""
        Ru, Rf, _, _ = self.frames(t)
        down = np.array([0.0, 0, -1])
        elbow = Ru @ (down * self.l1)
        return (Ru @ (down * self.d1), elbow + Rf @ (down * self.d2), elbow,
                elbow + Rf @ (down * self.l2))

    def signals(self, t):
        """gyro (n, 2, 3) rad/s and acc (n, 2, 3) m/s^2 in the sensors' frames (exact rates;
        accelerations by a 4th-order central difference of the exact positions)."""
        phi, phidot = self.upper(t)
        th, thdot = self.elbow(t)
        wu = body_rate(phi, phidot)
        Rel = expm(th[:, None] * self.axis)
        wf = np.einsum("nji,nj->ni", Rel, wu) + thdot[:, None] * self.axis
        gyro = np.stack([wu @ self.M1, wf @ self.M2], axis=1)
        d = 1e-3
        pos = [np.stack(self.positions(t + k * d)[:2], 1) for k in (-2, -1, 0, 1, 2)]
        a = (-pos[0] + 16 * pos[1] - 30 * pos[2] + 16 * pos[3] - pos[4]) / (12 * d * d)
        _, _, E1, E2 = self.frames(t)
        f = a + UP
        acc = np.stack([np.einsum("nji,nj->ni", E1, f[:, 0]), np.einsum("nji,nj->ni", E2, f[:, 1])], 1)
        return gyro, acc

    def elbow_deg(self, t):
        """The signed angle between the upper-arm and forearm vectors (positive in flexion)."""
        Ru, Rf, _, _ = self.frames(t)
        u, f = Ru[:, :, 2] * -1, Rf[:, :, 2] * -1
        c = np.cross(u, f)
        ang = np.degrees(np.arctan2(np.linalg.norm(c, axis=1), (u * f).sum(1)))
        return np.where((c * (Ru @ self.axis)).sum(1) >= 0, ang, -ang)


def still_upper(t):
    t = np.asarray(t, dtype=float)
    return np.zeros((len(t), 3)), np.zeros((len(t), 3))


def still_elbow(t):
    t = np.asarray(t, dtype=float)
    return np.zeros(len(t)), np.zeros(len(t))
