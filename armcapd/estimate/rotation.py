"""Rotations (numba): 3x3 helpers, the one rotation integrator, quaternions.

Frame matrices ``E`` are (3, 3) float64 arrays mapping sensor vectors into the world,
``v_world = E @ v_sensor`` (columns: the sensor axes in the world). Rates rad/s, times s,
rotation vectors rad (body frame).

The integrator (the estimator's step, :func:`integrate_frames` and the calibration fits all
use it): per step the body rates are interpolated by the quadratic through the last three
samples (the line through the last two right after a start), the step's rotation vector is its
Magnus expansion to second order, ``theta = int w + 1/2 int alpha x w`` (alpha the running
integral of w), applied with the exact exponential map; the frames are re-orthonormalised every
ORTHO_EVERY samples (a product of rotations drifts by ~1e-16 per step in rounding).

The small helpers are plain ``njit(_nrt=False)``, compiled once each; LLVM inlines them into
their callers. :func:`magnus`, :func:`orthonormalize` and :func:`quaternion`, too large for
LLVM's inliner and run on every sample of the estimator's kernel, are ``inline='always'``
(numba splices their IR into the caller), as are the two that allocate (``*_flat``). numba's
cache is keyed by each caller's file: a change here is seen by a cached caller only after a
change to its file or a cleared cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

ORTHO_EVERY = 8  # samples between re-orthonormalisations of the frames


@njit(cache=True, nogil=True, _nrt=False)
def mat_vec(M, x, y, z):
    """M @ (x, y, z), as a tuple."""
    return (M[0, 0] * x + M[0, 1] * y + M[0, 2] * z,
            M[1, 0] * x + M[1, 1] * y + M[1, 2] * z,
            M[2, 0] * x + M[2, 1] * y + M[2, 2] * z)


@njit(cache=True, nogil=True, _nrt=False)
def dot(a0, a1, a2, b0, b1, b2):
    """a . b of two 3-vectors given by their components."""
    return a0 * b0 + a1 * b1 + a2 * b2


@njit(cache=True, nogil=True, _nrt=False)
def cross(a0, a1, a2, b0, b1, b2):
    """a x b of two 3-vectors given by their components, as a tuple."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, nogil=True, _nrt=False)
def mul_right9(E, R00, R01, R02, R10, R11, R12, R20, R21, R22):
    """E <- E @ R, in place, R given by its nine entries (row-major): scalars stay in registers
    where E's stores could otherwise alias an array R."""
    for i in range(3):
        x, y, z = E[i, 0], E[i, 1], E[i, 2]
        E[i, 0] = x * R00 + y * R10 + z * R20
        E[i, 1] = x * R01 + y * R11 + z * R21
        E[i, 2] = x * R02 + y * R12 + z * R22


@njit(cache=True, nogil=True, _nrt=False)
def mul_right(E, R):
    """E <- E @ R, in place (R another (3, 3) array)."""
    mul_right9(E, R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])


@njit(cache=True, nogil=True, _nrt=False)
def mul_left(R, E):
    """E <- R @ E, in place (R another (3, 3) array)."""
    for j in range(3):
        x, y, z = E[0, j], E[1, j], E[2, j]
        for i in range(3):
            E[i, j] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z


@njit(cache=True, nogil=True, _nrt=False)
def magnus_terms(h):
    """The step length's powers the Magnus expansion weighs (h s): (i2, i3, k3, k4, k5), see
    :func:`magnus` (the kernel computes them once per distinct step length)."""
    h2 = h * h
    return h2 * 0.5, h2 * h / 3.0, h2 * h / 12.0, h2 * h2 / 12.0, h2 * h2 * h / 60.0


@njit(cache=True, nogil=True, inline='always')
def magnus(wa0, wa1, wa2, a0, a1, a2, wc0, wc1, wc2, h, terms, ih, ihp, iden, quadratic):
    """:func:`rotvec` on the rates' components (wa at t_b - hp, a = wb at t_b, wc at t_c), with
    ``terms`` = magnus_terms(h)."""
    i2, i3, k3, k4, k5 = terms
    f0 = (wc0 - a0) * ih
    f1 = (wc1 - a1) * ih
    f2 = (wc2 - a2) * ih
    if quadratic:
        c0 = (f0 - (a0 - wa0) * ihp) * iden
        c1 = (f1 - (a1 - wa1) * ihp) * iden
        c2 = (f2 - (a2 - wa2) * ihp) * iden
    else:
        c0 = c1 = c2 = 0.0
    b0, b1, b2 = f0 - c0 * h, f1 - c1 * h, f2 - c2 * h
    # w(tau) = a + b tau + c tau^2 on [0, h]
    r0 = a0 * h + b0 * i2 + c0 * i3
    r1 = a1 * h + b1 * i2 + c1 * i3
    r2 = a2 * h + b2 * i2 + c2 * i3
    # 1/2 int alpha x w = (a x b) h^3/12 + (a x c) h^4/12 + (b x c) h^5/60
    r0 += (a1 * b2 - a2 * b1) * k3 + (a1 * c2 - a2 * c1) * k4 + (b1 * c2 - b2 * c1) * k5
    r1 += (a2 * b0 - a0 * b2) * k3 + (a2 * c0 - a0 * c2) * k4 + (b2 * c0 - b0 * c2) * k5
    r2 += (a0 * b1 - a1 * b0) * k3 + (a0 * c1 - a1 * c0) * k4 + (b0 * c1 - b1 * c0) * k5
    return r0, r1, r2


@njit(cache=True, nogil=True, _nrt=False)
def rotvec(wa, wb, wc, h, ih, ihp, iden, quadratic):
    """Rotation vector (rad, body frame) of the step from t_b to t_c = t_b + h, from the rates
    wa at t_b - hp, wb at t_b and wc at t_c (rad/s, 3 each): the second-order Magnus expansion
    of the quadratic through the three (``quadratic``) or of the line through the last two.
    ih = 1/h, ihp = 1/hp, iden = 1/(h + hp)."""
    return magnus(wa[0], wa[1], wa[2], wb[0], wb[1], wb[2], wc[0], wc[1], wc[2], h,
                  magnus_terms(h), ih, ihp, iden, quadratic)


@njit(cache=True, nogil=True, _nrt=False)
def expmap9(r0, r1, r2):
    """exp([r]x) (Rodrigues), r a rotation vector, rad: its nine entries, row-major."""
    th2 = r0 * r0 + r1 * r1 + r2 * r2
    if th2 < 0.0625:  # |r| < 0.25 rad: the series, truncation below 1e-17
        s = 1.0 + th2 * (-1.0 / 6.0 + th2 * (1.0 / 120.0 + th2 * (-1.0 / 5040.0 + th2 * (
            1.0 / 362880.0 - th2 * (1.0 / 39916800.0)))))
        c = 0.5 + th2 * (-1.0 / 24.0 + th2 * (1.0 / 720.0 + th2 * (-1.0 / 40320.0 + th2 * (
            1.0 / 3628800.0 - th2 * (1.0 / 479001600.0)))))
    else:
        th = math.sqrt(th2)
        s = math.sin(th) / th
        c = (1.0 - math.cos(th)) / th2
    # R = I + s K + c K^2, K = [r]x
    return (1.0 - c * (r1 * r1 + r2 * r2), c * r0 * r1 - s * r2, c * r0 * r2 + s * r1,
            c * r0 * r1 + s * r2, 1.0 - c * (r0 * r0 + r2 * r2), c * r1 * r2 - s * r0,
            c * r0 * r2 - s * r1, c * r1 * r2 + s * r0, 1.0 - c * (r0 * r0 + r1 * r1))


@njit(cache=True, nogil=True, _nrt=False)
def expmap(r0, r1, r2, R):
    """R <- exp([r]x) (Rodrigues), r a rotation vector, rad."""
    (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
     R[2, 0], R[2, 1], R[2, 2]) = expmap9(r0, r1, r2)


@njit(cache=True, nogil=True, inline='always')
def orthonormalize(E, N):
    """One symmetric step E <- E (3 I - E^T E) / 2 (N a (3, 3) scratch): removes the rounding
    drift of the products of rotations, keeping E closest to the rotation it drifted from."""
    for i in range(3):
        for j in range(i, 3):
            m = E[0, i] * E[0, j] + E[1, i] * E[1, j] + E[2, i] * E[2, j]
            N[i, j] = N[j, i] = (1.5 if i == j else 0.0) - 0.5 * m
    mul_right(E, N)


@njit(cache=True, nogil=True, _nrt=False)
def level(E, f, R):
    """Tilt from f, heading kept: E <- R E, R the smallest rotation taking E f / |E f| onto +z
    (f (3,) a specific force in the sensor frame; R a (3, 3) scratch)."""
    u0, u1, u2 = mat_vec(E, f[0], f[1], f[2])
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    u0, u1, u2 = u0 / nu, u1 / nu, u2 / nu
    if u2 <= -0.999999:
        return
    # a = u x z, R = I + [a]x + [a]x^2 / (1 + u.z)
    a0, a1 = u1, -u0
    q = 1.0 / (1.0 + u2)
    R[0, 0], R[0, 1], R[0, 2] = 1.0 - q * a1 * a1, q * a0 * a1, a1
    R[1, 0], R[1, 1], R[1, 2] = q * a0 * a1, 1.0 - q * a0 * a0, -a0
    R[2, 0], R[2, 1], R[2, 2] = -a1, a0, 1.0 - q * (a0 * a0 + a1 * a1)
    mul_left(R, E)


@njit(cache=True, nogil=True, inline='always')
def quaternion(E):
    """The unit quaternion (w, x, y, z) of the rotation E (Hamilton: ``v_world = q v q*``),
    w >= 0 (Shepperd's method: from the largest of the four, e.g. ``4 w^2 = 1 + tr E``; the
    four taken unnormalised, times 4 w, so one square root and one division normalise them)."""
    tr = E[0, 0] + E[1, 1] + E[2, 2]
    if tr > 0.0:
        w, x, y, z = 1.0 + tr, E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]
    elif E[0, 0] > E[1, 1] and E[0, 0] > E[2, 2]:
        w, x, y, z = E[2, 1] - E[1, 2], 1.0 + E[0, 0] - E[1, 1] - E[2, 2], E[0, 1] + E[1, 0], E[0, 2] + E[2, 0]
    elif E[1, 1] > E[2, 2]:
        w, x, y, z = E[0, 2] - E[2, 0], E[0, 1] + E[1, 0], 1.0 + E[1, 1] - E[0, 0] - E[2, 2], E[1, 2] + E[2, 1]
    else:
        w, x, y, z = E[1, 0] - E[0, 1], E[0, 2] + E[2, 0], E[1, 2] + E[2, 1], 1.0 + E[2, 2] - E[0, 0] - E[1, 1]
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return w * n, x * n, y * n, z * n


@njit(cache=True, nogil=True)
def integrate_frames(E0, gyro, dt):
    """One sensor's frame matrices E[k] (n, 3, 3) from E0 (3, 3) at sample 0 and the rates gyro
    (n, 3) rad/s in its frame (bias already removed), samples dt s apart: the module's
    integrator. ``w_world = E[k] @ w_sensor``; with E0 = I, E[k] is the attitude at sample k
    relative to sample 0."""
    n = gyro.shape[0]
    out = np.empty((n, 3, 3))
    E = np.empty((3, 3))
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            E[i, j] = E0[i, j]
    ih = 1.0 / dt
    iden = 1.0 / (2.0 * dt)
    for k in range(n):
        if k >= 1:
            wa = gyro[k - 2] if k >= 2 else gyro[k - 1]
            r0, r1, r2 = rotvec(wa, gyro[k - 1], gyro[k], dt, ih, ih, iden, k >= 2)
            expmap(r0, r1, r2, R)
            mul_right(E, R)
            if k % ORTHO_EVERY == 0:
                orthonormalize(E, R)
        out[k] = E
    return out


@njit(cache=True, nogil=True, inline='always')
def rotate_flat(E, r0, r1, r2):
    """E <- E exp([r]x) for a frame kept row-major in 9 floats of a state vector (a view of it
    as (3, 3) is rotated in place); r the body-frame rotation vector, rad."""
    R = np.empty((3, 3))
    expmap(r0, r1, r2, R)
    mul_right(E.reshape((3, 3)), R)


@njit(cache=True, nogil=True, inline='always')
def orthonormalize_flat(E):
    """:func:`orthonormalize` of a frame kept row-major in 9 floats."""
    orthonormalize(E.reshape((3, 3)), np.empty((3, 3)))
