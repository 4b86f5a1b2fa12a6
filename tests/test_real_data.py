"""armcapd on real recordings with optical ground truth (../shared/data: BROAD and a hinge rig).

Orientation: the gyro integrated with the estimator's own step (kernels.integrate_frames), bias
from the initial rest, tilt from the rest's specific force, heading 0 (a constant heading offset
is removed in the metric), against the optical reference over BROAD's movement phase. Hinge: the
axis by fit_elbow_axis on w2 - R21 w1 with R21 from the two integrated gyros (the optics used
once, for the relative orientation at sample 0), against the optical relative rotation's axis.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
if not DATA.is_dir():
    pytest.skip("../shared/data is absent", allow_module_level=True)

from armcapd import pose  # noqa: E402
from armcapd.estimate import kernels  # noqa: E402
from armcapd.estimate.rotation import integrate_frames  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "bench_real_data", Path(__file__).resolve().parents[1] / "scripts" / "bench_real_data.py")
B = sys.modules["bench_real_data"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(B)

ROTATION = ["02_undisturbed_slow_rotation_B", "07_undisturbed_fast_rotation_B"]
HINGE_1D = ["data_1D_01", "data_1D_02", "data_1D_03"]
#: the axis accuracy asked of the hinge calibration (deg): the paper's own rig ended ~3 deg off
AXIS_DEG = 5.0
#: a hinge-model check above this (deg) says the joint is no hinge
HINGE_CHECK_DEG = 2 * AXIS_DEG


def test_integrate_frames_on_an_analytic_rotation():
    """R(t) = Rz(a t) Rx(b t): body rate Rx(b t)^T (0, 0, a) + (b, 0, 0); the estimator's step
    follows it to well below the first-order map's error."""
    a, b, dt, n = 3.0, 5.0, 1.0 / 285.714, 2000
    t = np.arange(n) * dt
    c, s = np.cos(b * t), np.sin(b * t)
    w = np.column_stack([np.full(n, b), a * s, a * c])
    truth = np.einsum("kij,kjl->kil", np.stack([B.rz(x) for x in a * t]),
                      np.stack([[[1, 0, 0], [0, ci, -si], [0, si, ci]] for ci, si in zip(c, s)]))
    E = integrate_frames(np.eye(3), w, dt)
    err = np.degrees(B.rot_angle(np.einsum("kji,kjl->kil", truth, E))).max()
    E1 = B.first_order(w, dt)
    err1 = np.degrees(B.rot_angle(np.einsum("kji,kjl->kil", truth, E1))).max()
    assert err < 1e-3
    assert err1 > 100 * err


def test_integrate_frames_is_the_estimator_kernels_step(rotation):
    """On a real trial's rates: the estimator kernel (state set as tared, no re-tares) and
    integrate_frames give the same frames, to rounding."""
    b, _ = rotation
    n = 20000
    w = np.ascontiguousarray(b.gyro[:n] - b.gyro[b.rest].mean(axis=0))
    E0 = B.tilt_frame(b.acc[b.rest].mean(axis=0))
    params = kernels.make_params(1.0 / b.dt, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6,
                           0.3, 6.0, 0.05, 0.1, 1.0, 0.5, False)
    state = kernels.new_state(params)
    state[kernels.S_TARE] = kernels.TARE_DONE
    state[kernels.S_E1:kernels.S_E1 + 9] = E0.ravel()
    state[kernels.S_E2:kernels.S_E2 + 9] = E0.ravel()
    out = np.empty((n, pose.WIDTH))
    kernels.integrate(np.arange(n) * b.dt, np.ones(n, np.int64), np.stack([w, w], axis=1),
                np.ascontiguousarray(np.stack([b.acc[:n]] * 2, axis=1)), np.zeros((n, 2), np.uint16),
                params, state, out)
    E = integrate_frames(E0, w, b.dt)
    assert np.abs(out[:, pose.E1].reshape(n, 3, 3) - E).max() < 1e-9
    assert np.degrees(B.rot_angle(E[-1:] @ E0.T)).max() > 10.0  # it did turn


@pytest.fixture(scope="module", params=ROTATION)
def rotation(request):
    b = B.broad_trial(DATA / "broad" / f"{request.param}.csv")
    return b, B.broad_table(b, B.broad_estimates(b, with_filters=False))


def test_bias_from_rest_keeps_the_error_under_the_drift_bound(rotation):
    """Total (heading offset removed) and inclination RMS over the movement below the bound from
    the gyro's noise, the bias change across the rest, the angle turned and the trial's length."""
    b, tab = rotation
    bound = B.drift_bound_deg(b)
    tot, _, inc = tab["armcapd"]
    assert tot < bound, (tot, bound)
    assert inc < bound, (inc, bound)


def test_high_order_step_not_worse_than_first_order(rotation):
    _, tab = rotation
    assert tab["armcapd"][0] <= tab["first-order"][0]
    assert tab["armcapd"][2] <= tab["first-order"][2]


def test_without_the_rest_bias_the_error_is_much_larger(rotation):
    _, tab = rotation
    assert tab["armcapd, no bias"][0] > 2 * tab["armcapd"][0]
    assert tab["armcapd, no bias"][2] > 2 * tab["armcapd"][2]


@pytest.fixture(scope="module")
def hinges():
    return {n: B.hinge_table(B.hinge_trial(DATA / "hinge" / f"{n}.csv"))
            for n in HINGE_1D + ["data_2D_01"]}


@pytest.mark.parametrize("name", HINGE_1D)
@pytest.mark.parametrize("method", ["imu-only", "gyro"])
def test_hinge_axis_from_the_gyros(hinges, name, method):
    """The axis in each IMU frame within AXIS_DEG of the optical one, the fit hinge-like."""
    e1_err, e2_err, check, _ = hinges[name][method]
    assert e1_err < AXIS_DEG and e2_err < AXIS_DEG, (e1_err, e2_err)
    assert check < AXIS_DEG


def test_hinge_joint_angle_follows_the_optics(hinges):
    """The joint angle from the gyros (integrated, no drift correction): RMS within 10 deg of the
    optical one over 60 s of arbitrary motion at 50 Hz."""
    for name in HINGE_1D:
        for method in ("imu-only", "gyro"):
            assert hinges[name][method][3] < 10.0, (name, method)


@pytest.mark.parametrize("method", ["imu-only", "gyro", "optical"])
def test_the_2dof_joint_is_noticed_as_no_hinge(hinges, method):
    """The hinge-model check (the constraint's residual; the principal axis' spread) is below
    HINGE_CHECK_DEG on every 1-DOF trial and above it, by a factor 4 over the largest 1-DOF
    figure, on the 2-DOF one."""
    one = max(hinges[n][method][2] for n in HINGE_1D)
    two = hinges["data_2D_01"][method][2]
    assert one < HINGE_CHECK_DEG < two and two > 4 * one, (one, two)


def test_reference_offset_found_from_the_rates_beats_the_readme_lag(rotation):
    """The offset at which the optics' body rate matches the gyro is a small one, and comparing
    there gives a smaller error than at the +2 samples the data's README states."""
    b, tab = rotation
    assert abs(b.lag) <= 3
    b2 = B.broad_trial(DATA / "broad" / f"{b.name}.csv", lag=2)
    assert tab["armcapd"][0] < B.broad_table(b2, B.broad_estimates(b2, False))["armcapd"][0]
