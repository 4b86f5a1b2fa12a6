"""Kinematics of the two-link arm, in closed form: frames, rates, accelerations, specific force.

Frames (all right-handed, orthonormal):

- World: armcapd's world-frame contract at the tare (the first hanging still): z up; x the
  horizontal direction in which the hand moves when the elbow flexes from the tare pose; y = z x x;
  origin the upper-arm sensor's position at the tare.
- Upper-arm segment frame U: rotates about the shoulder; it coincides with the world at the tare.
  In U the link (shoulder -> elbow) is ``LINK = -z`` and the elbow hinge axis is ``ELBOW_AXIS = -y``
  (so a positive rotation about it, flexion, moves the hand toward +x: the contract's sign).
- Forearm segment frame F = U rotated about ``ELBOW_AXIS`` by the elbow angle (0 at full
  extension, positive in flexion); in F the link (elbow -> wrist) is also ``-z``.
- Sensor frame (its low-range gyroscope's axes): ``E = R_segment @ mount``; ``mount``'s columns
  are the sensor's axes in its segment frame. The sensors sit on the link axis, the upper one
  ``sensor_distance_m`` from the shoulder, the forearm one from the elbow.

The upper arm's orientation is a chain of three rotations about the shoulder, Rz(q1) Ry(q2)
Rx(q3) (axes of the frame they act in), the forearm's one more about the elbow axis. For such a
chain the angular velocity is ``sum_k z_k dq_k`` and the angular acceleration
``sum_k (z_k ddq_k + w_{k-1} x z_k dq_k)`` (z_k the k-th joint axis in the world, w_{k-1} the rate
of the chain before it), so rates and accelerations are exact, not differenced.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armcapd.units import G

from .motion import Signal

LINK = np.array([0.0, 0.0, -1.0])         # link direction in its segment frame
ELBOW_AXIS = np.array([0.0, -1.0, 0.0])   # hinge axis in both segment frames (+ = flexion)
GRAVITY = np.array([0.0, 0.0, -G])        # g_world: the specific force at rest is -g = +1 g up
SHOULDER_AXES = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))

#: the aligned mount: sensor x along the link, y along the elbow axis, z = x cross y (the normal,
#: perpendicular to both); mount angles are measured from it.
MOUNT0 = np.column_stack([LINK, ELBOW_AXIS, np.cross(LINK, ELBOW_AXIS)])


# --- rotations ---------------------------------------------------------------------------

def skew(v):
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def axis_angle(axis, angle):
    """Rotation matrices about a fixed unit ``axis`` by ``angle`` (rad, array): (..., 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    K = skew(axis)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def expm_so3(rotvec):
    """Rodrigues: the rotation matrices of rotation vectors (..., 3) (rad)."""
    rotvec = np.asarray(rotvec, dtype=float)
    th = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    K = skew(rotvec)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_angle_deg(R):
    """The angle (deg) of rotation matrices (..., 3, 3)."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def random_rotation(rng, angle_deg):
    """A rotation by ``angle_deg`` about a uniformly random axis."""
    axis = rng.normal(size=3)
    return axis_angle(axis / np.linalg.norm(axis), np.radians(angle_deg))


def mount_about_normal(angle_deg):
    """The aligned mount turned by ``angle_deg`` about the sensor's normal (its z axis): the
    paper's mounting. Then L = (cos a, -sin a, 0) and e = (sin a, cos a, 0) in the sensor frame."""
    return MOUNT0 @ axis_angle([0.0, 0.0, 1.0], np.radians(angle_deg))


def mount_angle_deg(mount):
    """How far a mount is turned from the aligned one (deg)."""
    return float(rotation_angle_deg(MOUNT0.T @ mount))


# --- the arm -----------------------------------------------------------------------------

@dataclass
class Arm:
    """The two-link arm and its motion; :meth:`evaluate` gives the ground truth at any times.

    ``shoulder_angles``: Signals (rad) of the chain Rz(q1) Ry(q2) Rx(q3); ``humeral``: Signal
    (rad), the upper arm's twist about its own link after that chain (humeral rotation, + about
    ``LINK``; it turns the elbow's hinge axis with it); ``elbow``: Signal (rad), the hinge angle;
    ``shoulder_pos``: Signals (m) of the shoulder's world x, y, z.
    """

    l1: float
    d1: float
    l2: float
    d2: float
    mount1: np.ndarray
    mount2: np.ndarray
    shoulder_angles: list = field(default_factory=lambda: [Signal(), Signal(), Signal()])
    humeral: Signal = field(default_factory=Signal)
    elbow: Signal = field(default_factory=Signal)
    shoulder_pos: list = field(default_factory=lambda: [Signal(), Signal(), Signal()])

    def end(self) -> float:
        sigs = [*self.shoulder_angles, self.humeral, self.elbow, *self.shoulder_pos]
        return max(s.end() for s in sigs)

    def evaluate(self, t) -> dict:
        """The truth at times ``t`` (s): the keys of ``Session.truth`` plus ``omega1``,
        ``omega2`` (n, 3, segment rates in the world, rad/s), ``acc_world1``, ``acc_world2``
        (n, 3, the sensors' accelerations in the world, m/s^2) and ``elbow_rate`` (n, rad/s)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = len(t)
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        w = np.zeros((n, 3))
        al = np.zeros((n, 3))
        for axis, sig in (*zip(SHOULDER_AXES, self.shoulder_angles), (LINK, self.humeral)):
            q, dq, ddq = sig(t)
            z = R @ axis
            al = al + z * ddq[:, None] + np.cross(w, z) * dq[:, None]
            w = w + z * dq[:, None]
            R = R @ axis_angle(axis, q)
        RU, wU, aU = R, w, al
        th, dth, ddth = self.elbow(t)
        z = RU @ ELBOW_AXIS
        aF = aU + z * ddth[:, None] + np.cross(wU, z) * dth[:, None]
        wF = wU + z * dth[:, None]
        RF = RU @ axis_angle(ELBOW_AXIS, th)

        pos = [s(t) for s in self.shoulder_pos]          # per axis: (value, d/dt, d2/dt2)
        p_sh = np.stack([p[0] for p in pos], axis=1)
        a_sh = np.stack([p[2] for p in pos], axis=1)

        rU = RU @ LINK
        rF = RF @ LINK

        def accel(w_, a_, r):   # acceleration of the point at r (world vector) on a rigid body
            return np.cross(a_, r) + np.cross(w_, np.cross(w_, r))

        elbow = p_sh + self.l1 * rU
        a_elbow = a_sh + self.l1 * accel(wU, aU, rU)
        s1 = p_sh + self.d1 * rU
        a1 = a_sh + self.d1 * accel(wU, aU, rU)
        s2 = elbow + self.d2 * rF
        a2 = a_elbow + self.d2 * accel(wF, aF, rF)
        wrist = elbow + self.l2 * rF

        E1 = RU @ self.mount1
        E2 = RF @ self.mount2
        gyro = np.stack([np.einsum("nji,nj->ni", E1, wU), np.einsum("nji,nj->ni", E2, wF)], axis=1)
        acc = np.stack([np.einsum("nji,nj->ni", E1, a1 - GRAVITY),
                        np.einsum("nji,nj->ni", E2, a2 - GRAVITY)], axis=1)
        return {
            "t": t, "E1": E1, "E2": E2, "upper": rU, "fore": rF, "elbow_deg": np.degrees(th),
            "sensor1": s1, "sensor2": s2, "shoulder": p_sh, "elbow": elbow, "wrist": wrist,
            "gyro": gyro, "acc": acc,
            "omega1": wU, "omega2": wF, "acc_world1": a1, "acc_world2": a2, "elbow_rate": dth,
        }

    # calibration quantities (see Session.info["calibration"])
    def calibration(self, locked_rad: float) -> dict:
        M1, M2 = self.mount1, self.mount2
        E12 = M1.T @ axis_angle(ELBOW_AXIS, locked_rad) @ M2
        return {"E12": E12, "e1": M1.T @ ELBOW_AXIS, "e2": M2.T @ ELBOW_AXIS,
                "L1": M1.T @ LINK, "L2": M2.T @ LINK, "mount1": M1, "mount2": M2}
