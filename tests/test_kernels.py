"""The estimator kernel against analytic motion (tests/analytic_arm.py): the orientation scheme,
orthonormality, block-size independence, gaps, the tare and the world-frame contract, the
heading fallback, stills and re-tares, position, the elbow angle, flags."""

import numpy as np
import pytest

from armcapd import flags
from armcapd import pose
from armcapd.estimate import kernels

import analytic_arm as A

RATE = 1000.0


def params_for(arm, retare=True, gyro_dps=6.0, acc_g=0.05, window_s=0.1, min_s=1.0, tare_s=0.5):
    return kernels.make_params(arm.rate, arm.e1, arm.e2, arm.L1, arm.L2, arm.l1, arm.l2, arm.d1,
                         gyro_dps, acc_g, window_s, min_s, tare_s, retare)


def run(params, t, gyro, acc, dseq=None, pflags=None, state=None, blocks=None):
    n = len(t)
    dseq = np.ones(n, np.int64) if dseq is None else dseq
    pflags = np.zeros((n, 2), np.uint16) if pflags is None else pflags
    state = kernels.new_state(params) if state is None else state
    out = np.empty((n, pose.WIDTH))
    edges = [0, n] if blocks is None else blocks
    for a, b in zip(edges[:-1], edges[1:]):
        kernels.integrate(t[a:b], dseq[a:b], gyro[a:b], acc[a:b], pflags[a:b], params, state, out[a:b])
    return out, state


def E_of(rows, which):
    return rows[:, pose.E1 if which == 1 else pose.E2].reshape(-1, 3, 3)


def fl(rows):
    return rows[:, pose.FLAGS].astype(np.int64)


# --- the orientation scheme ------------------------------------------------------------------

def _first_order(E0, w, h):
    E = E0.copy()
    for k in range(1, len(w)):
        E = E @ A.expm(h * w[k])
    return E


def _trapezoid_coning(E0, w, h):
    E = E0.copy()
    for k in range(1, len(w)):
        th = 0.5 * h * (w[k - 1] + w[k]) + h * h / 12 * np.cross(w[k - 1], w[k])
        E = E @ A.expm(th)
    return E


def _kernel_orientation(E10, E20, gyro, t, dseq=None):
    """Run the kernel from a given orientation (the state set as a finished tare)."""
    params = kernels.make_params(RATE, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6, 0.3,
                           6.0, 0.05, 0.1, 1.0, 0.5, False)
    state = kernels.new_state(params)
    state[kernels.S_TARE] = kernels.TARE_DONE
    state[kernels.S_E1:kernels.S_E1 + 9] = E10.ravel()
    state[kernels.S_E2:kernels.S_E2 + 9] = E20.ravel()
    acc = np.zeros_like(gyro)
    acc[:, :, 2] = A.G
    rows, _ = run(params, t, gyro, acc, dseq=dseq, state=state)
    return rows


def test_scheme_error_at_3000dps_is_below_0_01_deg_where_first_order_is_near_1_deg():
    rng = np.random.default_rng(2)
    t = np.arange(1001) / RATE
    motions = [A.random_sines(rng, 3000.0, fmax=8.0), A.random_sines(rng, 3000.0, fmax=8.0)]
    truth, gyro = [], []
    for m in motions:
        phi, phidot = m(t)
        truth.append(A.expm(phi))
        gyro.append(A.body_rate(phi, phidot))
    gyro = np.stack(gyro, 1)
    assert np.degrees(np.linalg.norm(gyro, axis=2).max()) == pytest.approx(3000, rel=0.02)
    rows = _kernel_orientation(truth[0][0], truth[1][0], gyro, t)
    h = 1 / RATE
    for s in (0, 1):
        ours = A.angle_deg(E_of(rows, s + 1)[-1], truth[s][-1])
        first = A.angle_deg(_first_order(truth[s][0], gyro[:, s], h), truth[s][-1])
        trap = A.angle_deg(_trapezoid_coning(truth[s][0], gyro[:, s], h), truth[s][-1])
        worst = A.angle_deg(E_of(rows, s + 1), truth[s]).max()
        print(f"sensor {s}: after 1 s first-order {first:.4f} deg, trapezoid+coning {trap:.5f} deg, "
              f"kernel {ours:.6f} deg (worst over the second {worst:.6f})")
        assert worst <= 0.01
        assert first >= 0.3
        assert ours < trap / 5


def test_frames_stay_orthonormal_over_a_minute_of_fast_motion():
    rng = np.random.default_rng(2)
    t = np.arange(60001) / RATE
    m = A.random_sines(rng, 2000.0, duration=60.0)
    phi, phidot = m(t)
    w = A.body_rate(phi, phidot)
    R0 = A.expm(phi[:1])[0]
    rows = _kernel_orientation(R0, R0, np.stack([w, -w], 1), t)
    for s in (1, 2):
        E = E_of(rows, s)
        err = np.abs(np.swapaxes(E, 1, 2) @ E - np.eye(3)).max()
        assert err < 1e-12
        assert np.allclose(np.linalg.det(E), 1.0, atol=1e-12)


def test_a_gap_is_integrated_over_its_real_duration():
    """The rates are constant over a gap: leaving its samples out (dseq = 31) must give the same
    orientation as integrating every sample; counting it as one period must not."""
    rng = np.random.default_rng(3)
    t = np.arange(1201) / RATE
    m = A.random_sines(rng, 1000.0)
    phi, phidot = m(t)
    w = A.body_rate(phi, phidot)
    hold = (t >= 0.5) & (t <= 0.6)           # rates constant over [0.5, 0.6] s
    w[hold] = w[np.argmax(hold)]
    gyro = np.stack([w, 0.5 * w[:, [1, 2, 0]]], 1)
    R0 = A.expm(phi[:1])[0]
    full = _kernel_orientation(R0, R0, gyro, t)
    keep = ~((t > 0.52) & (t < 0.551))       # 30 samples missing
    idx = np.flatnonzero(keep)
    dseq = np.diff(np.concatenate([[-1], idx])).astype(np.int64)
    assert dseq.max() == 31
    gap = _kernel_orientation(R0, R0, gyro[idx], t[idx], dseq)
    one = _kernel_orientation(R0, R0, gyro[idx], t[idx])
    for s in (1, 2):
        assert A.angle_deg(E_of(gap, s)[-1], E_of(full, s)[-1]) < 1e-9
        assert A.angle_deg(E_of(one, s)[-1], E_of(full, s)[-1]) > 1.0
    after = np.flatnonzero(dseq > 1)
    assert (fl(gap)[after] & flags.GAP).all()
    assert not (np.delete(fl(gap), after) & flags.GAP).any()


# --- an arm: tare, world frame, elbow ----------------------------------------------------------

def flexing_arm(rng, axis_tilt_deg=0.0, theta_max=np.radians(90), hyper=np.radians(-10)):
    """Hanging still 1 s, the elbow flexes to theta_max over [1, 2] s, back through straight to
    ``hyper`` (hyperextension) over [2, 3] s, still after; the upper arm still throughout."""
    b = np.radians(axis_tilt_deg)
    axis = np.array([0.0, -np.cos(b), np.sin(b)])

    def elbow(t):
        s1, d1 = A.smoothstep(t, 1.0, 2.0)
        s2, d2 = A.smoothstep(t, 2.0, 3.0)
        return theta_max * s1 + (hyper - theta_max) * s2, theta_max * d1 + (hyper - theta_max) * d2

    return A.Arm(A.still_upper, elbow, A.random_rotation(rng), A.random_rotation(rng), axis)


def test_tare_world_frame_contract_and_elbow_sign():
    rng = np.random.default_rng(4)
    arm = flexing_arm(rng)
    t = np.arange(4000) / RATE
    gyro, acc = arm.signals(t)
    rows, state = run(params_for(arm), t, gyro, acc)
    f = fl(rows)
    nwin, ntare = 100, 500
    # before the still is detected: NO_TARE; then IN_TARE until the tare's last sample
    assert (f[:nwin - 1] & flags.NO_TARE).all() and not (f[:nwin - 1] & flags.IN_TARE).any()
    assert (f[nwin - 1:ntare - 1] & flags.IN_TARE).all()
    assert np.isnan(rows[:ntare - 1, 1:pose.FLAGS]).all() and np.isnan(rows[:ntare - 1, pose.E1]).all()
    assert not (f[ntare - 1:] & (flags.NO_TARE | flags.IN_TARE)).any()
    assert np.isfinite(rows[ntare - 1:]).all()
    assert rows[ntare - 1, pose.T] == t[ntare - 1]
    # the world is the arm's (contract) frame: frames, vectors, positions match the truth
    Ru, Rf, E1, E2 = arm.frames(t)
    k = slice(ntare - 1, None)
    assert A.angle_deg(E_of(rows, 1)[k], E1[k]).max() < 1e-6
    assert A.angle_deg(E_of(rows, 2)[k], E2[k]).max() < 1e-3
    s1, _, el, wr = arm.positions(t)
    assert np.abs(rows[k, pose.WRIST] - (wr[k] - s1[ntare - 1])).max() < 1e-4
    assert np.abs(rows[k, pose.ELBOW_POS] - (el[k] - s1[ntare - 1])).max() < 1e-6
    assert np.abs(rows[k, pose.SHOULDER] - (0 - s1[ntare - 1])).max() < 1e-6
    # flexing from the tare pose moves the hand toward +x
    i = np.searchsorted(t, 1.3)
    dw = rows[i, pose.WRIST] - rows[ntare - 1, pose.WRIST]
    assert dw[0] > 0.05 and abs(dw[1]) < 1e-4
    # elbow: positive in flexion, negative in hyperextension, the truth's angle
    el_deg = rows[k, pose.ELBOW]
    assert np.abs(el_deg - arm.elbow_deg(t)[k]).max() < 1e-3
    assert el_deg.max() == pytest.approx(90, abs=0.01) and el_deg.min() == pytest.approx(-10, abs=0.01)


def test_tilted_elbow_axis_keeps_the_contract():
    """Elbow axis 25 deg out of horizontal: x must still be z x e_h (the direction the hand
    starts to move when the elbow flexes from the hanging pose)."""
    rng = np.random.default_rng(5)
    arm = flexing_arm(rng, axis_tilt_deg=25.0)
    t = np.arange(1500) / RATE
    gyro, acc = arm.signals(t)
    rows, _ = run(params_for(arm), t, gyro, acc)
    assert not (fl(rows)[-1] & flags.HEADING_FALLBACK)
    _, _, E1, E2 = arm.frames(t)
    assert A.angle_deg(E_of(rows, 1)[-1], E1[-1]) < 1e-6
    i = np.searchsorted(t, 1.02)
    dw = rows[i, pose.WRIST] - rows[499, pose.WRIST]
    assert dw[0] > 0 and abs(dw[1]) < 1e-3 * dw[0]


def test_heading_fallback_when_the_elbow_axis_is_vertical():
    """The arm held out horizontally with the elbow axis vertical (5 deg off): HEADING_FALLBACK,
    and each sensor's i axis has its horizontal part along world x."""
    rng = np.random.default_rng(6)
    axis = A.rot([1, 0, 0], np.radians(5)) @ np.array([0.0, 1, 0])
    # the upper arm turned 90 deg about x: its link (-z) along +y, the axis (y) near vertical
    arm = A.Arm(lambda t: (np.tile([np.pi / 2, 0, 0], (len(t), 1)), np.zeros((len(t), 3))),
                A.still_elbow, A.random_rotation(rng), A.random_rotation(rng), axis)
    t = np.arange(700) / RATE
    gyro, acc = arm.signals(t)
    rows, _ = run(params_for(arm), t, gyro, acc)
    f = fl(rows)
    assert (f[499:] & flags.HEADING_FALLBACK).all() and not (f[:499] & flags.HEADING_FALLBACK).any()
    _, _, E1, E2 = arm.frames(t)
    for s, E in ((1, E1), (2, E2)):
        Ee = E_of(rows, s)[-1]
        assert abs(Ee[1, 0]) < 1e-9 and Ee[0, 0] > 0          # i axis: horizontal part along +x
        assert np.allclose(Ee[2], E[-1][2], atol=1e-9)          # tilt from gravity
    # a near-vertical axis beyond 10 deg does not fall back
    arm.axis = A.rot([1, 0, 0], np.radians(12)) @ np.array([0.0, 1, 0])
    rows, _ = run(params_for(arm), t, *arm.signals(t))
    assert not (fl(rows) & flags.HEADING_FALLBACK).any()


# --- stills, re-tares, position ----------------------------------------------------------------

def swinging_arm(rng, still_after=2.0):
    """Still 1 s, the upper arm swings (3D) over [1, 2] s to a new pose, still after; elbow
    locked at 30 deg."""
    v = np.array([0.6, -0.3, 0.4])
    wv = np.array([0.2, 0.5, -0.3])

    def upper(t):
        s, ds = A.smoothstep(t, 1.0, 2.0)
        b, db = A.bump(t, 1.0, 2.0)
        return s[:, None] * v + b[:, None] * wv, ds[:, None] * v + db[:, None] * wv

    def elbow(t):
        return np.full(len(t), np.radians(30)), np.zeros(len(t))

    return A.Arm(upper, elbow, A.random_rotation(rng), A.random_rotation(rng),
                 np.array([0.0, -1, 0]))


def expected_still(gyro, acc, E1, tared, nwin, thr_rad, thr_acc):
    """The documented still rule, restated with numpy (the rates here have no bias): every rate in
    the trailing window below the threshold (before the tare: within it of the trailing window's
    mean), each sensor's mean specific force within the threshold of g and, once tared, the
    upper-arm sensor's world acceleration (rotated by the previous sample's E1) changing by less
    than the threshold between the window's older and newer halves."""
    n = len(gyro)
    was_tared = np.concatenate([[False], tared[:-1]])
    calm = np.zeros(n, bool)
    for k in range(n):
        ref = 0.0 if was_tared[k] else gyro[max(0, k - nwin + 1):k + 1].mean(0)
        calm[k] = (np.linalg.norm(gyro[k] - ref, axis=1) < thr_rad).all()
    aw = np.zeros((n, 3))
    aw[1:] = np.einsum("nij,nj->ni", E1[:-1], acc[1:, 0]) - A.UP
    aw[~was_tared] = 0.0
    half = nwin // 2
    still = np.zeros(n, bool)
    for k in range(nwin - 1, n):
        if calm[k - nwin + 1:k + 1].all():
            m = acc[k - nwin + 1:k + 1].mean(0)
            still[k] = (np.abs(np.linalg.norm(m, axis=1) - A.G) < thr_acc).all()
            if was_tared[k]:
                w = aw[k - nwin + 1:k + 1]
                still[k] &= np.linalg.norm(w[-half:].mean(0) - w[:-half].mean(0)) < thr_acc
    return still


def test_still_flags_retare_levels_tilt_keeps_heading_and_holds_velocity():
    rng = np.random.default_rng(7)
    arm = swinging_arm(rng)
    # the start with the wrong rotation interpretation: elbow locked with the tare at 30 deg
    t = np.arange(4000) / RATE
    gyro, acc = arm.signals(t)
    bad = gyro.copy()
    bad[:, 0] *= 1.02                                   # 2 % scale error on the upper arm
    bad[:, 1] *= 0.98
    params = params_for(arm)
    params[kernels.P_SHACC] = 0.0   # the integration's own zero-velocity rule (no shoulder hold)
    rows, state = run(params, t, bad, acc)
    f = fl(rows)
    tared = ~np.isnan(rows[:, pose.ELBOW])
    still = expected_still(bad, acc, E_of(rows, 1), tared, 100, np.radians(6.0), 0.05 * A.G)
    assert np.array_equal((f & flags.STILL) != 0, still)
    start = np.flatnonzero(~still[:-1] & still[1:])[-1] + 1 - 99   # the last still's beginning
    assert 1.8 < t[start] < 2.05
    retare = np.flatnonzero(f & flags.RETARE)
    assert list(retare) == [start + 1000 - 1]
    _, _, E1, E2 = arm.frames(t)
    k = retare[0]
    for s, E in ((1, E1), (2, E2)):
        Ee = E_of(rows, s)
        up = lambda M: M[..., 2, :]  # world z in sensor coordinates: the tilt
        tilt = lambda i: np.degrees(np.arccos(np.clip(np.dot(up(Ee[i]), up(E[i])), -1, 1)))
        assert tilt(k - 1) > 0.3
        assert tilt(k) < 1e-4
        R = Ee[k] @ Ee[k - 1].T                         # the correction: about a horizontal axis
        assert abs(R[0, 1] - R[1, 0]) < 1e-12
    # velocity: held at zero once the still has lasted two windows if it is below V_ZUPT then,
    # else from n_min on. The scale error leaves more than V_ZUPT here; the exact rates do not.
    s1 = rows[:, pose.SENSOR1]
    assert np.abs(np.diff(s1[k:], axis=0)).max() == 0.0
    assert np.abs(s1[k] - s1[start + 200]).max() > 1e-3
    good, _ = run(params, t, gyro, acc)
    g_still = (fl(good) & flags.STILL) != 0
    g_start = np.flatnonzero(~g_still[:-1] & g_still[1:])[-1] + 1 - 99
    s1 = good[:, pose.SENSOR1]
    assert np.abs(np.diff(s1[g_start + 199:], axis=0)).max() == 0.0
    assert np.abs(s1[g_start + 150] - s1[g_start + 199]).max() > 0.0
    # retare off: no re-tare, and the tilt error stays
    rows_off, _ = run(params_for(arm, retare=False), t, bad, acc)
    assert not (fl(rows_off) & flags.RETARE).any()
    assert np.array_equal(fl(rows_off) & flags.STILL, f & flags.STILL)


def test_position_double_integration_on_an_analytic_swing():
    """The exact rates and specific forces of a 3D swing: the upper-arm sensor's position, its
    shoulder, elbow and wrist follow the truth. With a tight gyro threshold the still ends where
    the swing begins (trapezoid error only); with the default 6 deg/s the swing's first ~50 ms
    fall inside the still, and the velocity restarts from the window's integral."""
    rng = np.random.default_rng(8)
    arm = swinging_arm(rng)
    t = np.arange(3000) / RATE
    gyro, acc = arm.signals(t)
    s1, _, el, wr = arm.positions(t)
    k = slice(499, None)
    o = s1[499]
    moved = np.abs(s1[k] - o).max()
    assert moved > 0.1
    for gyro_dps, tol in ((0.02, 1e-4), (6.0, 1e-3)):
        rows, _ = run(params_for(arm, gyro_dps=gyro_dps), t, gyro, acc)
        err = np.abs(rows[k, pose.SENSOR1] - (s1[k] - o)).max()
        print(f"gyro threshold {gyro_dps} deg/s: sensor 1 moved {moved:.3f} m, max position "
              f"error {err * 1e6:.1f} um")
        assert err < tol
        assert np.abs(rows[k, pose.SHOULDER] + o).max() < tol
        assert np.abs(rows[k, pose.ELBOW_POS] - (el[k] - o)).max() < tol
        assert np.abs(rows[k, pose.WRIST] - (wr[k] - o)).max() < tol
        assert np.abs(rows[k, pose.ELBOW] - 30.0).max() < 1e-3


# --- block independence, flags ------------------------------------------------------------------

def test_output_does_not_depend_on_how_the_stream_is_cut():
    rng = np.random.default_rng(9)
    arm = swinging_arm(rng)
    t = np.arange(3500) / RATE
    gyro, acc = arm.signals(t)
    gyro = gyro + rng.normal(0, 0.01, gyro.shape)
    acc = acc + rng.normal(0, 0.05, acc.shape)
    keep = np.ones(len(t), bool)
    keep[1500:1507] = False
    idx = np.flatnonzero(keep)
    dseq = np.diff(np.concatenate([[-1], idx])).astype(np.int64)
    pf = np.zeros((len(idx), 2), np.uint16)
    pf[1700:1710, 1] = flags.GYRO_LOW_SAT
    g = gyro[idx]
    g[2000, 0, 1] = np.nan                    # a skipped sample
    args = (t[idx], g, acc[idx])
    params = params_for(arm, min_s=0.6)
    whole, sw = run(params, *args, dseq=dseq, pflags=pf)
    assert (fl(whole) & flags.RETARE).any() and (fl(whole) & flags.GAP).any()
    assert fl(whole)[2000] & flags.INVALID
    ones, s1 = run(params, *args, dseq=dseq, pflags=pf, blocks=list(range(len(idx) + 1)))
    cuts = np.unique(np.concatenate([[0, len(idx)], rng.integers(0, len(idx), 60)]))
    rand, sr = run(params, *args, dseq=dseq, pflags=pf, blocks=list(cuts))
    np.testing.assert_array_equal(ones, whole)
    np.testing.assert_array_equal(rand, whole)
    np.testing.assert_array_equal(s1, sw)
    np.testing.assert_array_equal(sr, sw)


def test_causal_a_later_sample_never_changes_an_earlier_row():
    rng = np.random.default_rng(10)
    arm = swinging_arm(rng)
    t = np.arange(2500) / RATE
    gyro, acc = arm.signals(t)
    params = params_for(arm)
    a, _ = run(params, t, gyro, acc)
    gyro2 = gyro.copy()
    gyro2[1500:] += 1.0
    b, _ = run(params, t, gyro2, acc)
    np.testing.assert_array_equal(a[:1500], b[:1500])
    assert not np.allclose(a[1500:, pose.E1], b[1500:, pose.E1])


def test_part_flags_saturation_and_non_finite_samples():
    rng = np.random.default_rng(11)
    arm = swinging_arm(rng)
    t = np.arange(2200) / RATE
    gyro, acc = arm.signals(t)
    pf = np.zeros((len(t), 2), np.uint16)
    pf[1200, 1] = flags.GYRO_LOW_SAT
    pf[1300, 0] = flags.ACC_HIGH_SAT
    pf[1400, 1] = flags.GYRO_HIGH_SAT | flags.ACC_LOW_SAT
    gyro_nan = gyro.copy()
    gyro_nan[1600, 1, 2] = np.nan
    rows, _ = run(params_for(arm), t, gyro_nan, acc, pflags=pf)
    f = fl(rows)
    assert f[1200] & flags.GYRO_LOW_SAT and not f[1200] & flags.INVALID
    assert f[1300] & flags.ACC_HIGH_SAT and f[1300] & flags.INVALID
    assert f[1400] & (flags.GYRO_HIGH_SAT | flags.ACC_LOW_SAT) == flags.GYRO_HIGH_SAT | flags.ACC_LOW_SAT
    assert f[1400] & flags.INVALID
    assert f[1600] & flags.INVALID
    bad = {1300, 1400, 1600}
    assert not any(f[k] & flags.INVALID for k in range(len(t)) if k not in bad)
    # the non-finite sample is skipped and its period joins the next step: the pose stays finite
    # and close to the truth
    assert np.isfinite(rows[499:, :pose.FLAGS]).all()
    _, _, E1, E2 = arm.frames(t)
    assert A.angle_deg(E_of(rows, 2)[-1], E2[-1]) < 0.05


@pytest.mark.parametrize("motion", ["steady_rotation", "pushed"])
def test_tare_waits_for_a_still_that_is_quiet_throughout(motion):
    """Before the tare the gyro biases are unknown, so a steady rotation passes the rate test,
    and a push barely changes |f|: neither is a tare. The tare is the real still after."""
    n_move, n = 800, 2000
    t = np.arange(n) / RATE
    gyro = np.zeros((n, 2, 3))
    acc = np.zeros((n, 2, 3))
    if motion == "steady_rotation":                   # 20 deg/s about x, then still
        ang = np.radians(20.0) * np.minimum(t, t[n_move])
        gyro[:n_move, :, 0] = np.radians(20.0)
        f = np.stack([np.zeros(n), A.G * np.sin(ang), A.G * np.cos(ang)], axis=1)
    else:                       # pushed along x: up to 0.25 g and back, smoothly, then still
        a = 2.5 * np.where(np.arange(n) < n_move, np.sin(np.pi * t / t[n_move]) ** 2, 0.0)
        f = np.stack([a, np.zeros(n), np.full(n, A.G)], axis=1)
    acc[:] = f[:, None, :]
    params = kernels.make_params(RATE, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6, 0.3,
                           6.0, 0.05, 0.1, 1.0, 0.5, True)
    rows, _ = run(params, t, gyro, acc)
    f_rows = fl(rows)
    # the still test alone passes the motion: rates steady, ||f| - g| below its 0.05 g
    assert np.abs(np.linalg.norm(f[:n_move], axis=1) - A.G).max() < 0.05 * A.G
    # the tare that completed began within the motion's last window at the earliest
    first_pose = np.flatnonzero(~np.isnan(rows[:, pose.ELBOW]))[0]
    assert f_rows[first_pose - 1] & flags.IN_TARE
    begun = np.flatnonzero((f_rows[:first_pose] & flags.IN_TARE) == 0)[-1] + 1
    assert begun >= n_move - 100, begun
    # its tilt is the still's: world z along the still's specific force (after the push the
    # still's first window may hold the push's last, slowest part, below the threshold)
    E1 = E_of(rows, 1)[first_pose]
    up = f[-1] / np.linalg.norm(f[-1])
    tilt = np.degrees(np.arccos(np.clip(E1[2] @ up, -1, 1)))
    assert tilt < (1e-6 if motion == "steady_rotation" else 1.0), tilt


# --- the aided attitude (attitude = "aided") ---------------------------------------------------

def test_aided_tracks_a_bias_change_at_rest_and_strapdown_keeps_the_tare():
    """Both sensors at rest (z up) for 40 s; each gyro's bias steps by 0.3 deg/s after 2 s. The
    aided kernel's bias follows it at rest (within 0.05 deg/s at the end) and its heading drifts
    less than the strapdown's, which keeps the tare's bias and turns at the full 0.3 deg/s."""
    n = int(40 * RATE)
    t = np.arange(n) / RATE
    b0 = np.radians([0.2, -0.1, 0.05])
    step = np.radians([0.3, 0.0, -0.3]) / np.sqrt(2)
    gyro = np.tile(b0, (n, 2, 1))
    gyro[int(2 * RATE):] += step
    acc = np.zeros((n, 2, 3))
    acc[:, :, 2] = 9.80665
    heading = {}
    for mode in ("aided", "strapdown"):
        p = kernels.make_params(RATE, (0, 1, 0), (0, 1, 0), (1, 0, 0), (1, 0, 0), 0.3, 0.3, 0.15,
                          6.0, 0.05, 0.1, 1.0, 0.5, True, attitude=mode)
        rows, st = run(p, t, gyro, acc)
        bias = st[kernels.S_BIAS:kernels.S_BIAS + 6].reshape(2, 3)
        if mode == "aided":
            assert np.degrees(np.abs(bias - (b0 + step)).max()) < 0.05, np.degrees(bias)
        else:
            assert np.degrees(np.abs(bias - b0).max()) < 1e-9
        tared = np.flatnonzero(~np.isnan(rows[:, pose.ELBOW]))
        E = E_of(rows[[tared[0], -1]], 1)
        yaw = np.degrees(np.arctan2(E[:, 1, 0], E[:, 0, 0]))
        heading[mode] = abs(yaw[1] - yaw[0])
    # strapdown: the z rate error 0.21 deg/s over ~38 s; aided: only until the bias is learnt
    assert heading["strapdown"] > 6.0
    assert heading["aided"] < 0.5 * heading["strapdown"], heading
