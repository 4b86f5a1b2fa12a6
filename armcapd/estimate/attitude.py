"""Drift-bounded attitude (numba): gyro bias tracked at rest, gravity-aided tilt, held in fast motion.

Stage functions on one sensor's frame ``E`` (row-major 9: the sensor axes as columns in the world,
``v_world = E v_sensor``, world z up) and its small state array (layout ``S_*``), per sample, all
in SI (rad/s, m/s^2 specific force, +1 g up at rest, s). Every setting is in seconds or physical
units (``make_params``), never samples, so any rate works (BROAD 285.7 Hz, 50 Hz, the rig 1 kHz)
and a step may be of any length (gaps). No fastmath: the stages check for NaN.

At the tare, and at each re-tare of the kernel (a still after motion; its mean specific force
gives the tilt exactly, its mean rates the gyro bias, as in strapdown), :func:`anchor` takes
that bias, sets the tilt filter to steady state on gravity and starts the fresh hold (stage 3), counted from the still's end (the first sample beyond
rest_step's thresholds). From an anchor the frame is pure integration: through the rest of the
still (no tilt correction at rest while calm since the anchor) and into the motion after it for
``fresh_s`` (4 s) after the still's end, or ``fresh_integrated_s`` (30 s) where the kernel
double-integrates the upper-arm sensor's position (``integrated``: a calibrated arm with a free
shoulder). Why: each motion's position is corrected at the next still
(:mod:`armcapd.estimate.motions`) by a model of the sensor's errors acting on pure integration
from the still's anchor (a tilt growing with the gyro's bias and gain errors, accelerometer bias
and gain, a tilt at the anchor); a tilt correction inside the motion, or a frame change after
the anchor, is outside that model and is double-integrated (0.002 m/s^2 of world acceleration is
10 cm after 10 s): the simulated paper session's 10 s shoulder rotation ended 17 cm off with the
corrections acting from 4 s (the filter's leak of the arm's swing, 0.1-0.45 deg of tilt) and the
rest's tilt pull and bias taking in the motion's first samples, 3 cm with neither (strapdown's
figure). The rig's 2 s stills leave the rest stage ~0.5 s of rest, all of it dropped at the
rest's end: the re-tare's biases keep up with the parts' drift there (the default rig's
repeated sessions: 0.48 m off without them, limit 0.2 m). 30 s: the gyro's tilt error from what a rest leaves of the bias (``bias_rest_dps``,
0.01 deg/s) reaches the filter's own (its leak, ~0.3 deg: ``tau_acc_s``) only then; orientation
alone (no position, e.g. BROAD through ``process`` without a calibration) keeps 4 s (15 s there:
mean 0.84 deg against 0.79, 30 s 1.03).

Per sample, in this order (:func:`orientations` is the batch driver):

1. :func:`rest_step` - rest detection and the bias at rest. The rates and specific force are
   averaged over the current calm stretch (its mean, then first order with ``rest_tau_s``; a
   sample beyond the thresholds restarts it); the sensor is at rest after ``rest_min_s`` of
   samples each within ``rest_gyro_dps`` and ``rest_acc`` of those means, and with the mean rate
   within ``rest_bias_dps`` of the bias estimate (a slow steady turn is not a bias). **At rest**
   the bias moves toward the raw rate with gain ``dt / (W + dt)``, ``W`` the seconds of rest the
   estimate is worth: it grows by dt at rest up to ``bias_tau_s`` and decays in motion with
   ``bias_forget_s`` (the bias drifts). A rest's end is seen late (a smooth start stays within
   the thresholds for a few tenths of a second), so **when a rest ends** the bias falls back to
   its snapshot of ``rest_tau_s`` .. 2 ``rest_tau_s`` before (snapshots every ``rest_tau_s`` at
   rest): the motion's first samples never enter it (on the paper session they moved it by
   0.03 deg/s). Cost: ~20 flops.
2. the strapdown step (rotation's ``rotvec``/``rotate_flat``, the rates less the bias): always.
3. :func:`gate_step` - the hold: at rest while calm since an anchor (the anchor's tilt is
   exact), for ``fresh_s`` (``fresh_integrated_s``) after a rest ends or an anchor (a motion that
   short, a throw, is better integrated from the rest than corrected), and in fast motion, ``|w| >
   fast_dps`` or ``||f| - g| > fast_acc``, until ``fast_hold_s`` after it: no correction, the
   filter stands still and what the held samples' world specific force adds is handed to the
   first fed sample after (so a velocity change over the hold still cancels). Cost: ~15 flops.
4. :func:`tilt_step` - **only when not held**: the specific force in an almost-inertial frame
   (the world of the gyro integration alone: the stored filter state turns with every correction)
   is low-passed by a 2nd-order Butterworth filter of time constant ``tau_acc_s`` (cut-off
   sqrt(2)/(2 pi tau)); in that frame the body's acceleration integrates to its velocity change,
   so the filter keeps gravity and little else. E is then turned about a horizontal axis (heading
   untouched) by the smallest rotation taking the filtered vector onto +z. A held sample does
   not correct: a throw stays pure integration from before it. Cost: ~110 flops. **In motion**
   (not at rest, not held) :func:`motion_bias_step` then updates the bias from the correction's
   rate (a Kalman step on the bias' world-horizontal part; ``motion_bias``). Cost: ~150 flops.
   **At rest** (a rest not anchored: the batch driver's, a still the kernel does not re-tare)
   the specific force is gravity alone: the filter is pulled toward the rest's mean (world) with
   the rest detector's time constant and set to steady state there, so a still levels the tilt
   within ~1 s as the kernel's re-tare does. Cost: ~30 flops.

``attitude = "strapdown"`` (``aided`` 0) runs stage 2 alone: pure integration with the gyro
biases of the tare and of the kernel's re-tares. Measured cost: scripts/bench_attitude.py (ns/sample, aided and strapdown).

The stages every sample of the estimator kernel runs, :func:`rest_step` and :func:`hold_step`, are
``inline='always'`` (numba splices them into the caller: no call with its arrays passed field by
field); the others it calls are compiled without numba's reference counting (``_nrt=False``;
they allocate nothing and return no array): an array argument is otherwise an atomic
incref/decref pair per call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd.units import G

from .rotation import ORTHO_EVERY
from .rotation import orthonormalize_flat as _orthonormalize
from .rotation import rotate_flat as _rotate_body
from .rotation import rotvec as _rotvec

# --- params layout (make_params) -------------------------------------------------------------
P_AIDED = 0        # 1: stages 1, 3, 4 on; 0: strapdown (pure integration, biases from the (re-)tares)
P_REST_TAU = 1     # rest detector's low-pass time constant, s
P_REST_W = 2       # rest: |w - mean w| below this, rad/s
P_REST_A = 3       # rest: |f - mean f| below this, m/s^2
P_REST_DB = 4      # rest: |mean w - bias| below this, rad/s
P_REST_T = 5       # rest after this long within the thresholds, s
P_BIAS_TAU = 6     # the rest bias averages at most this long, s
P_BIAS_FORGET = 7  # the bias estimate's worth decays in motion with this time constant, s
P_FAST_W = 8       # fast motion: |w| above this, rad/s
P_FAST_A = 9       # fast motion: ||f| - g| above this, m/s^2
P_FAST_HOLD = 10   # the tilt stage stays held this long after fast motion, s
P_TAU_ACC = 11     # the tilt low-pass' time constant, s
P_BIAS_RW = 12     # the bias' random walk, (rad/s)^2 per s (its variance grows so in motion)
P_BIAS_P0 = 13     # the bias' variance after a rest, (rad/s)^2
P_CORR_S = 14      # the correction rate's disturbance, (rad/s)^2 s (a density: per sample / dt)
P_MOTION_BIAS = 15 # 1: the bias is also estimated in motion, from the tilt corrections
P_FRESH = 16       # the tilt stage stays held this long after a rest ends, s
P_SIZE = 17

# --- state layout (new_state) -----------------------------------------------------------------
S_BIAS = 0         # gyro bias (3), rad/s
S_WORTH = 3        # seconds of rest the bias estimate is worth
S_RW = 4           # rest low-pass of the rates (3), rad/s
S_RA = 7           # rest low-pass of the specific force (3), m/s^2
S_REST_T = 10      # seconds within the rest thresholds
S_REST = 11        # 1: at rest
S_HOLD = 12        # seconds the tilt stage stays held
S_LPN = 13         # 1: the tilt low-pass anchored (coefficients set), 2: motion_bias_step's too
S_LPY = 14         # its output (3), world, m/s^2
S_LPZ1 = 17        # its two state vectors (3 + 3), world (transposed direct form II)
S_LPZ2 = 20
S_LPDT = 23        # the step its coefficients are for, s
S_LPC = 24         # its coefficients b0, a1, a2 (b1 = 2 b0, b2 = b0)
S_W1 = 27          # bias-corrected rates of the previous sample (3), rad/s
S_W2 = 30          # ... of the sample before that (3)
S_HP = 33          # the previous step, s
S_NHIST = 34       # previous samples available to the interpolation (0, 1, 2)
S_NSTEP = 35       # steps integrated (re-orthonormalisation every ORTHO_EVERY)
S_CORR = 36        # the tilt correction applied at the last sample, rad
S_DV = 37          # world specific force less the filter's output, integrated over the hold (3), m/s
S_P = 40           # the bias' covariance (3 x 3, row-major), (rad/s)^2
S_LPE = 49         # low-pass (the tilt filter's) of E's rows x, y (6) and of (E b)_x,y (2): out,
S_NLPE = 8         # then its two state blocks (S_LPE + 8, S_LPE + 16)
S_WC = 73          # scratch: the current sample's bias-corrected rates (3)
S_TMP = 76         # scratch for motion_bias_step (20)
S_HELD = 96        # 1: the last sample was held (fast motion, or fresh from a rest)
S_FRESH = 97       # seconds the tilt stage stays held after the last rest
S_CALM = 98        # 1: calm (rest_step's thresholds) since the last anchor
S_BSNAP = 99       # the bias at the current rest's last snapshot (3), rad/s
S_BSNAP2 = 102     # ... at the snapshot before it (3): what a rest's end falls back to
S_SNAPT = 105      # seconds since the last snapshot
S_FDT = 106        # the step S_FDEC is for, s (0: none yet)
S_FDEC = 107       # exp(-S_FDT / bias_forget_s): the bias' worth's decay per step in motion
S_KDT = 108       # the step S_KREST is for, s (0: none yet)
S_KREST = 109     # the rest low-pass' gain dt / (rest_tau_s + dt) once the calm stretch is that long
S_SIZE = 110


def make_params(aided=True, rest_tau_s=0.5, rest_gyro_dps=3.0, rest_acc=0.7, rest_bias_dps=0.5,
                rest_min_s=1.5, bias_tau_s=10.0, bias_forget_s=60.0, fast_dps=1000.0,
                fast_acc_g=10.0, fast_hold_s=0.5, tau_acc_s=3.0, motion_bias=True,
                bias_rw_dps=0.01, bias_rest_dps=0.01, corr_noise_dps=0.3,
                fresh_s=4.0, integrated=False, fresh_integrated_s=30.0) -> np.ndarray:
    """The params array. Units: s, deg/s, m/s^2 (rest_acc), g (fast_acc_g). Why each default:

    - rest_gyro_dps 3, rest_acc 0.7 m/s^2: 5x the per-sample noise (rms per axis) of the noisiest
      parts expected (gyros 0.1-0.6 deg/s, accelerometers 7-14 mg), so that 1.5 s of noise at
      1 kHz rarely breaks a rest; far below any deliberate motion (3 deg/s for 1.5 s is 4.5 deg,
      and a slow steady turn is caught by rest_bias_dps).
    - rest_bias_dps 0.5: a bias instability of ~0.01 deg/s/sqrt(s) moves the bias by ~0.3 deg/s
      in 15 min; a larger mean rate is a slow turn, not the bias.
    - rest_tau_s 0.5, rest_min_s 1.5: the mean settles in ~3 tau; a hand's pause shorter than
      that is no rest.
    - bias_tau_s 10: 0.2 deg/s of noise averages to 0.004 deg/s over 10 s at 285 Hz, the size of
      the bias changes seen in ~20 s on real parts: averaging longer buys nothing.
    - bias_forget_s 60: after a minute of motion a new rest counts as much as the old estimate.
    - fast_dps 1000: beyond slow and handheld motion (a turn in 0.36 s); there a sensor 0.13 m from
      the axis already feels 4 g of centripetal force, so the rate gate fires before the
      accelerometer sees the throw, while the gyro over such a burst (~1 turn) errs by ~0.1 %
      of the angle. fast_acc_g 10: an order of magnitude above gravity, where the part's ~0.3 %
      gain error alone is 0.3 m/s^2 (~2 deg of apparent tilt) and the rig's +-120 g part, not
      its +-5 g one, is being read; handheld shaking and taps below it are left to the filter,
      in whose frame they cancel.
    - fresh_s 4: after a rest the tilt is right to ~0.02 deg and the gyro adds ~0.1 % of the
      angle turned (a throw: 1-2 turns, < 1 deg) and ~0.01 deg/s x t, while the filter's leak of
      a motion's acceleration is largest in its first seconds (the velocity has not come back
      yet); a throw from the wind-up to the end of the follow-through lasts 2-3.5 s, so it is
      pure integration from the rest before it.
    - fast_hold_s 0.5: a throw's follow-through decays over ~1 s; the hold covers its tail.
    - integrated, fresh_integrated_s 30: the hold after a still where the kernel double-integrates
      the position (the module's doc: its correction models pure integration from the anchor);
      the gyro's tilt error from a rest's bias uncertainty (bias_rest_dps: 0.01 deg/s x 30 s)
      reaches the filter's leak (~0.3 deg, tau_acc_s below) only then.
    - tau_acc_s 3: the tilt lag error is bias error x tau (0.01 deg/s -> 0.03 deg), the gain
      error x rate x tau (0.1 % x 300 deg/s x 3 s ~ 1 deg worst case, mostly averaged by the
      turning), while linear acceleration leaks as ~displacement x (sqrt(2)/tau)^2: 0.3 m ->
      0.07 m/s^2 -> 0.4 deg; shorter tau lets through more of the body's acceleration.
    - bias_rw_dps 0.01 deg/s/sqrt(s): MEMS bias instability (the simulated ENC-03M's): the bias
      may move 0.1 deg/s in 100 s of motion; bias_rest_dps 0.01: what a rest leaves of it.
    - corr_noise_dps 0.3: the tilt correction's rate not due to the bias, correlated over tau
      (density 0.3^2 x tau): mostly the gyro's gain error (~0.1 %) times the rate (~300 deg/s).
    """
    p = np.zeros(P_SIZE)
    p[P_AIDED] = 1.0 if aided else 0.0
    p[P_REST_TAU] = rest_tau_s
    p[P_REST_W] = math.radians(rest_gyro_dps)
    p[P_REST_A] = rest_acc
    p[P_REST_DB] = math.radians(rest_bias_dps)
    p[P_REST_T] = rest_min_s
    p[P_BIAS_TAU] = bias_tau_s
    p[P_BIAS_FORGET] = bias_forget_s
    p[P_FAST_W] = math.radians(fast_dps)
    p[P_FAST_A] = fast_acc_g * G
    p[P_FAST_HOLD] = fast_hold_s
    p[P_FRESH] = fresh_integrated_s if integrated else fresh_s
    p[P_TAU_ACC] = tau_acc_s
    p[P_MOTION_BIAS] = 1.0 if motion_bias else 0.0
    p[P_BIAS_RW] = math.radians(bias_rw_dps) ** 2
    p[P_BIAS_P0] = math.radians(bias_rest_dps) ** 2
    p[P_CORR_S] = math.radians(corr_noise_dps) ** 2 * tau_acc_s
    for name, v in (("rest_tau_s", rest_tau_s), ("rest_min_s", rest_min_s),
                    ("bias_tau_s", bias_tau_s), ("bias_forget_s", bias_forget_s),
                    ("tau_acc_s", tau_acc_s)):
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    return p


def new_state(params, dt, bias=(0.0, 0.0, 0.0), worth_s=0.0) -> np.ndarray:
    """A fresh state after a tare (params from :func:`make_params`, dt s the nominal step): the
    tare's bias (3, rad/s), worth ``worth_s`` seconds of rest, anchored (the tare's tilt)."""
    s = np.zeros(S_SIZE)
    b = np.asarray(bias, dtype=np.float64)
    reset(s, params, dt, b[0], b[1], b[2], worth_s)
    return s


@njit(cache=True, nogil=True, _nrt=False)
def reset(state, params, dt, b0, b1, b2, worth_s):
    """``state`` (S_SIZE, e.g. a block of the estimator kernel's state) made fresh in place at a
    tare: the tare's bias (b0, b1, b2) rad/s, worth ``worth_s`` seconds of rest; then
    :func:`anchor` (the tare's tilt is exact) at the nominal step dt s."""
    for j in range(S_SIZE):
        state[j] = 0.0
    state[S_BIAS], state[S_BIAS + 1], state[S_BIAS + 2] = b0, b1, b2
    state[S_WORTH] = worth_s
    for j in range(3):
        state[S_P + 4 * j] = (0.5 * math.pi / 180.0) ** 2   # a tare's bias: ~0.5 deg/s unknown
    anchor(state, params, dt, b0, b1, b2)


@njit(cache=True, nogil=True, _nrt=False)
def anchor(state, params, dt, b0, b1, b2):
    """The frame's tilt was just set exactly from a still's mean specific force and the gyro
    bias (b0, b1, b2) rad/s from its mean rates (the tare, a re-tare; dt s the nominal step):
    the bias (and a rest's fallback, rest_step) is that one, the tilt filter is set to steady
    state on gravity, (0, 0, g) in the world, nothing carried over a hold, and the fresh hold
    starts (``fresh_s``: the motion after a still is integrated from that exact tilt, not
    corrected; it counts down from the first sample beyond rest_step's thresholds, the still's
    end)."""
    state[S_BIAS], state[S_BIAS + 1], state[S_BIAS + 2] = b0, b1, b2
    for o in (S_BSNAP, S_BSNAP2):
        state[o], state[o + 1], state[o + 2] = b0, b1, b2
    if state[S_LPN] == 0.0:
        _butter_coeffs(state, params[P_TAU_ACC], dt)
        state[S_LPN] = 1.0
    b0, a2 = state[S_LPC], state[S_LPC + 2]
    for j in range(3):
        y = G if j == 2 else 0.0
        state[S_LPY + j] = y
        state[S_LPZ1 + j] = (1.0 - b0) * y
        state[S_LPZ2 + j] = (b0 - a2) * y
        state[S_DV + j] = 0.0
    state[S_FRESH] = params[P_FRESH]
    state[S_CALM] = 1.0


@njit(cache=True, nogil=True, inline='always')
def rest_step(state, params, w0, w1, w2, f0, f1, f2, dt):
    """Rest detection and the bias at rest for one sample: (w0, w1, w2) raw rates rad/s,
    (f0, f1, f2) m/s^2, dt s since the previous sample. Updates the state; returns True at
    rest."""
    rt = state[S_REST_T]
    tau = params[P_REST_TAU]
    if rt == 0.0:     # motion: the mean restarts (dt / (0 + dt) is 1 exactly)
        k = 1.0
    elif rt >= tau and dt == state[S_KDT]:
        k = state[S_KREST]
    else:
        k = dt / (min(rt, tau) + dt)  # the calm stretch's mean
        if rt >= tau:
            state[S_KDT] = dt
            state[S_KREST] = k
    rw0 = state[S_RW] + k * (w0 - state[S_RW])
    rw1 = state[S_RW + 1] + k * (w1 - state[S_RW + 1])
    rw2 = state[S_RW + 2] + k * (w2 - state[S_RW + 2])
    ra0 = state[S_RA] + k * (f0 - state[S_RA])
    ra1 = state[S_RA + 1] + k * (f1 - state[S_RA + 1])
    ra2 = state[S_RA + 2] + k * (f2 - state[S_RA + 2])
    state[S_RW], state[S_RW + 1], state[S_RW + 2] = rw0, rw1, rw2
    state[S_RA], state[S_RA + 1], state[S_RA + 2] = ra0, ra1, ra2
    b0, b1, b2 = state[S_BIAS], state[S_BIAS + 1], state[S_BIAS + 2]
    dw2 = (w0 - rw0) * (w0 - rw0) + (w1 - rw1) * (w1 - rw1) + (w2 - rw2) * (w2 - rw2)
    da2 = (f0 - ra0) * (f0 - ra0) + (f1 - ra1) * (f1 - ra1) + (f2 - ra2) * (f2 - ra2)
    db2 = (rw0 - b0) * (rw0 - b0) + (rw1 - b1) * (rw1 - b1) + (rw2 - b2) * (rw2 - b2)
    pw, pa, pb = params[P_REST_W], params[P_REST_A], params[P_REST_DB]
    if dw2 < pw * pw and da2 < pa * pa and db2 < pb * pb:
        rt += dt
    else:
        rt = 0.0
        state[S_CALM] = 0.0
    state[S_REST_T] = rt
    rest = rt >= params[P_REST_T]
    was = state[S_REST] != 0.0
    state[S_REST] = 1.0 if rest else 0.0
    if rest and not was:   # a rest begins: its snapshots
        for j in range(3):
            state[S_BSNAP + j] = state[S_BSNAP2 + j] = state[S_BIAS + j]
        state[S_SNAPT] = 0.0
    elif was and not rest:  # its end is seen late: its last rest_tau_s..2 rest_tau_s are dropped
        for j in range(3):
            state[S_BIAS + j] = state[S_BSNAP2 + j]
    if rest or state[S_CALM] != 0.0:
        state[S_FRESH] = params[P_FRESH]
    elif state[S_FRESH] > 0.0:
        state[S_FRESH] -= dt
    if rest:
        state[S_SNAPT] += dt
        if state[S_SNAPT] >= tau:
            for j in range(3):
                state[S_BSNAP2 + j] = state[S_BSNAP + j]
                state[S_BSNAP + j] = state[S_BIAS + j]
            state[S_SNAPT] = 0.0
        worth = min(state[S_WORTH] + dt, params[P_BIAS_TAU])
        state[S_WORTH] = worth
        g = dt / worth
        state[S_BIAS] += g * (w0 - state[S_BIAS])
        state[S_BIAS + 1] += g * (w1 - state[S_BIAS + 1])
        state[S_BIAS + 2] += g * (w2 - state[S_BIAS + 2])
        pr = min(params[P_BIAS_P0] * params[P_BIAS_TAU] / worth, (0.5 * math.pi / 180.0) ** 2)
        for j in range(9):
            state[S_P + j] = pr if j % 4 == 0 else 0.0
    else:
        if dt != state[S_FDT]:
            state[S_FDT] = dt
            state[S_FDEC] = math.exp(-dt / params[P_BIAS_FORGET])
        state[S_WORTH] *= state[S_FDEC]
    return rest


@njit(cache=True, nogil=True, _nrt=False)
def gate_step(state, params, w, f, dt):
    """The hold for one sample (w rad/s bias-corrected, f m/s^2, dt s): True while the tilt
    stage is held: fast now, or within ``fast_hold_s`` after, or within ``fresh_s`` after a
    rest (rest_step counts that down)."""
    w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    f2 = f[0] * f[0] + f[1] * f[1] + f[2] * f[2]   # ||f| - g| > fast_a, without the root:
    hi = G + params[P_FAST_A]
    lo = G - params[P_FAST_A]
    if w2 > params[P_FAST_W] * params[P_FAST_W] or f2 > hi * hi or (lo > 0.0 and f2 < lo * lo):
        state[S_HOLD] = params[P_FAST_HOLD]
        return True
    if state[S_HOLD] > 0.0:
        state[S_HOLD] -= dt
        return True
    return state[S_FRESH] > 0.0 and (state[S_REST] == 0.0 or state[S_CALM] != 0.0)


@njit(cache=True, nogil=True, _nrt=False)
def _butter_coeffs(state, tau, dt):
    """The 2nd-order Butterworth low-pass' coefficients (b0, a1, a2) for time constant tau s at
    step dt s (cut-off sqrt(2)/(2 pi tau), bilinear transform), into the state with that step."""
    fc = math.sqrt(2.0) / (2.0 * math.pi * tau)
    c = math.tan(math.pi * min(fc * dt, 0.45))
    d = c * c + math.sqrt(2.0) * c + 1.0
    state[S_LPC] = c * c / d
    state[S_LPC + 1] = 2.0 * (c * c - 1.0) / d
    state[S_LPC + 2] = (1.0 - math.sqrt(2.0) * c + c * c) / d
    state[S_LPDT] = dt


@njit(cache=True, nogil=True, inline='always')
def hold_step(E, state, f, dt):
    """A held sample: the filter stands still; what the world specific force E f (f (3) m/s^2,
    sensor frame) differs from its output is integrated over dt s, for the next fed sample."""
    for j in range(3):
        x = E[3 * j] * f[0] + E[3 * j + 1] * f[1] + E[3 * j + 2] * f[2]
        state[S_DV + j] += (x - state[S_LPY + j]) * dt


@njit(cache=True, nogil=True, _nrt=False)
def tilt_step(E, state, params, f, dt):
    """The gravity-aided tilt correction for one sample: f (3) m/s^2 in the sensor frame, dt s.
    Feeds E f to the low-pass (world-stored; the first sample after a hold also carries the
    hold's integral, so the body's velocity change over it still cancels in the filter), then
    turns E (and the filter's state with it) by the smallest rotation taking the filtered vector
    onto +z. Returns that angle, rad."""
    if state[S_REST] != 0.0:  # a rest ends a hold: the filter re-anchors to gravity below
        state[S_DV] = state[S_DV + 1] = state[S_DV + 2] = 0.0
    idt = 1.0 / dt
    x0 = E[0] * f[0] + E[1] * f[1] + E[2] * f[2] + state[S_DV] * idt
    x1 = E[3] * f[0] + E[4] * f[1] + E[5] * f[2] + state[S_DV + 1] * idt
    x2 = E[6] * f[0] + E[7] * f[1] + E[8] * f[2] + state[S_DV + 2] * idt
    state[S_DV] = state[S_DV + 1] = state[S_DV + 2] = 0.0
    # fixed coefficients (changing them would kick the filter): a step of m nominal steps
    # (a gap) is m updates with this input held
    b0, a1, a2 = state[S_LPC], state[S_LPC + 1], state[S_LPC + 2]
    m = max(1, int(round(dt / state[S_LPDT])))
    for _ in range(m):
        for j, x in enumerate((x0, x1, x2)):
            y = b0 * x + state[S_LPZ1 + j]
            state[S_LPZ1 + j] = 2.0 * b0 * x - a1 * y + state[S_LPZ2 + j]
            state[S_LPZ2 + j] = b0 * x - a2 * y
            state[S_LPY + j] = y
    if state[S_REST] != 0.0:  # at rest f is gravity alone: pull toward the rest's mean
        k = dt / (params[P_REST_TAU] + dt)
        for j in range(3):
            m = E[3 * j] * state[S_RA] + E[3 * j + 1] * state[S_RA + 1] \
                + E[3 * j + 2] * state[S_RA + 2]
            y = state[S_LPY + j] + k * (m - state[S_LPY + j])
            state[S_LPY + j] = y
            state[S_LPZ1 + j] = (1.0 - b0) * y
            state[S_LPZ2 + j] = (b0 - a2) * y
    u0, u1, u2 = state[S_LPY], state[S_LPY + 1], state[S_LPY + 2]
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    if not nu > 0.0:
        return 0.0
    u0, u1, u2 = u0 / nu, u1 / nu, u2 / nu
    if u2 <= 0.0:  # the filter points down: no small correction exists; integrate on
        return 0.0
    # R = I + [a]x + [a]x^2 / (1 + u.z), a = u x z = (u1, -u0, 0): horizontal, heading kept
    a0, a1 = u1, -u0
    q = 1.0 / (1.0 + u2)
    R00, R01, R02 = 1.0 - q * a1 * a1, q * a0 * a1, a1
    R10, R11, R12 = R01, 1.0 - q * a0 * a0, -a0
    R20, R21, R22 = -a1, a0, 1.0 - q * (a0 * a0 + a1 * a1)
    for j in range(3):
        x, y, z = E[j], E[3 + j], E[6 + j]
        E[j] = R00 * x + R01 * y + R02 * z
        E[3 + j] = R10 * x + R11 * y + R12 * z
        E[6 + j] = R20 * x + R21 * y + R22 * z
    for o in (S_LPY, S_LPZ1, S_LPZ2):
        x, y, z = state[o], state[o + 1], state[o + 2]
        state[o] = R00 * x + R01 * y + R02 * z
        state[o + 1] = R10 * x + R11 * y + R12 * z
        state[o + 2] = R20 * x + R21 * y + R22 * z
    sa = math.sqrt(a0 * a0 + a1 * a1)
    ang = math.asin(min(1.0, sa))
    if params[P_MOTION_BIAS] != 0.0 and state[S_REST] == 0.0:
        k = ang / (sa * dt) if sa > 0.0 else 0.0
        motion_bias_step(E, state, params, a0 * k, a1 * k, dt)
    return ang


@njit(cache=True, nogil=True, _nrt=False)
def motion_bias_step(E, state, params, c0, c1, dt):
    """The bias in motion from the tilt correction's rate c = (c0, c1) rad/s (world, horizontal;
    applied to E over dt s): in steady state c = LP(E (b_est - b))_xy, LP the tilt filter, so
    LP(E b_est)_xy - c = LP(E)_xy b observes the bias' two world-horizontal components (a
    Kalman update; the vertical one only as the sensor turns). Cost ~150 flops."""
    b0, a1, a2 = state[S_LPC], state[S_LPC + 1], state[S_LPC + 2]
    x = state[S_TMP:S_TMP + S_NLPE]
    for i in range(2):
        for j in range(3):
            x[3 * i + j] = E[3 * i + j]
        x[6 + i] = E[3 * i] * state[S_BIAS] + E[3 * i + 1] * state[S_BIAS + 1] \
            + E[3 * i + 2] * state[S_BIAS + 2]
    o1, o2 = S_LPE + S_NLPE, S_LPE + 2 * S_NLPE
    if state[S_LPN] < 2.0:  # start in steady state
        for j in range(S_NLPE):
            state[S_LPE + j] = x[j]
            state[o1 + j] = (1.0 - b0) * x[j]
            state[o2 + j] = (b0 - a2) * x[j]
        state[S_LPN] = 2.0
    else:
        for _ in range(max(1, int(round(dt / state[S_LPDT])))):  # as the tilt filter steps
            for j in range(S_NLPE):
                y = b0 * x[j] + state[o1 + j]
                state[o1 + j] = 2.0 * b0 * x[j] - a1 * y + state[o2 + j]
                state[o2 + j] = b0 * x[j] - a2 * y
                state[S_LPE + j] = y
    P = state[S_P:S_P + 9]
    q = params[P_BIAS_RW] * dt
    for j in range(3):
        P[4 * j] += q
    H = state[S_LPE:S_LPE + 6]          # (2, 3) row-major
    bb = state[S_BIAS:S_BIAS + 3]
    e0 = state[S_LPE + 6] - c0 - (H[0] * bb[0] + H[1] * bb[1] + H[2] * bb[2])
    e1 = state[S_LPE + 7] - c1 - (H[3] * bb[0] + H[4] * bb[1] + H[5] * bb[2])
    lim = params[P_REST_DB]
    e0 = max(-lim, min(lim, e0))
    e1 = max(-lim, min(lim, e1))
    # PH = P H^T (3, 2); S = H P H^T + r I (2, 2)
    r = params[P_CORR_S] / dt
    ph = state[S_TMP + 8:S_TMP + 14]
    for i in range(3):
        for m in range(2):
            ph[2 * i + m] = P[3 * i] * H[3 * m] + P[3 * i + 1] * H[3 * m + 1] + P[3 * i + 2] * H[3 * m + 2]
    s00 = H[0] * ph[0] + H[1] * ph[2] + H[2] * ph[4] + r
    s01 = H[0] * ph[1] + H[1] * ph[3] + H[2] * ph[5]
    s11 = H[3] * ph[1] + H[4] * ph[3] + H[5] * ph[5] + r
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    K = state[S_TMP + 14:S_TMP + 20]    # (3, 2) = PH S^-1
    for i in range(3):
        K[2 * i] = ph[2 * i] * i00 + ph[2 * i + 1] * i01
        K[2 * i + 1] = ph[2 * i] * i01 + ph[2 * i + 1] * i11
    for i in range(3):
        bb[i] += K[2 * i] * e0 + K[2 * i + 1] * e1
    # P <- P - K H P = P - K (PH)^T
    for i in range(3):
        for j in range(3):
            P[3 * i + j] -= K[2 * i] * ph[2 * j] + K[2 * i + 1] * ph[2 * j + 1]


@njit(cache=True, nogil=True)
def step(E, state, params, w, f, h):
    """One sample through all stages: w (3) raw rates rad/s, f (3) m/s^2, h s since the previous
    sample (0 for the first). Returns False (nothing done) when a value is not finite."""
    for j in range(3):
        if not (math.isfinite(w[j]) and math.isfinite(f[j])):
            return False
    aided = params[P_AIDED] != 0.0
    if aided and h > 0.0:
        rest_step(state, params, w[0], w[1], w[2], f[0], f[1], f[2], h)
    wc = state[S_WC:S_WC + 3]
    for j in range(3):
        wc[j] = w[j] - state[S_BIAS + j]
    if state[S_NHIST] >= 1 and h > 0.0:
        quadratic = state[S_NHIST] >= 2
        ihp = 1.0 / state[S_HP] if quadratic else 0.0
        iden = 1.0 / (h + state[S_HP]) if quadratic else 0.0
        r0, r1, r2 = _rotvec(state[S_W2:S_W2 + 3], state[S_W1:S_W1 + 3], wc, h, 1.0 / h,
                             ihp, iden, quadratic)
        _rotate_body(E, r0, r1, r2)
        state[S_NSTEP] += 1.0
        if int(state[S_NSTEP]) % ORTHO_EVERY == 0:
            _orthonormalize(E)
    for j in range(3):
        state[S_W2 + j] = state[S_W1 + j]
        state[S_W1 + j] = wc[j]
    state[S_HP] = h
    if state[S_NHIST] < 2:
        state[S_NHIST] += 1.0
    state[S_CORR] = 0.0
    state[S_HELD] = 0.0
    if aided and h > 0.0:
        if gate_step(state, params, wc, f, h):
            hold_step(E, state, f, h)
            state[S_HELD] = 1.0
        else:
            state[S_CORR] = tilt_step(E, state, params, f, h)
    return True


@njit(cache=True, nogil=True)
def run(E, state, params, t, gyro, acc, qout, corr, rest, held, bias):
    """Run :func:`step` over samples at times t (n,) s with rates gyro (n, 3) rad/s and specific
    force acc (n, 3) m/s^2; writes the orientation quaternions qout (n, 4) (w, x, y, z, sensor to
    world, w >= 0; nan where a value is not finite), the tilt correction corr (n,) rad and the
    rest and hold flags rest, held (n,) and the bias estimate bias (n, 3) rad/s per sample. A
    non-finite sample is skipped (its period joins the next)."""
    n = t.shape[0]
    tprev = np.nan
    for k in range(n):
        h = 0.0 if math.isnan(tprev) else t[k] - tprev
        ok = step(E, state, params, gyro[k], acc[k], h)
        if ok:
            tprev = t[k]
            _quat(E, qout[k])
        else:
            qout[k, :] = np.nan
        corr[k] = state[S_CORR] if ok else 0.0
        rest[k] = state[S_REST] != 0.0
        held[k] = state[S_HELD] != 0.0
        for j in range(3):
            bias[k, j] = state[S_BIAS + j]


@njit(cache=True, nogil=True)
def _quat(E, q):
    """q (4) <- the unit quaternion (w >= 0) of the rotation E (row-major 9)."""
    tr = E[0] + E[4] + E[8]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q[0], q[1], q[2], q[3] = 0.25 * s, (E[7] - E[5]) / s, (E[2] - E[6]) / s, (E[3] - E[1]) / s
    elif E[0] > E[4] and E[0] > E[8]:
        s = 2.0 * math.sqrt(1.0 + E[0] - E[4] - E[8])
        q[0], q[1], q[2], q[3] = (E[7] - E[5]) / s, 0.25 * s, (E[1] + E[3]) / s, (E[2] + E[6]) / s
    elif E[4] > E[8]:
        s = 2.0 * math.sqrt(1.0 + E[4] - E[0] - E[8])
        q[0], q[1], q[2], q[3] = (E[2] - E[6]) / s, (E[1] + E[3]) / s, 0.25 * s, (E[5] + E[7]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + E[8] - E[0] - E[4])
        q[0], q[1], q[2], q[3] = (E[3] - E[1]) / s, (E[2] + E[6]) / s, (E[5] + E[7]) / s, 0.25 * s
    if q[0] < 0.0:
        for j in range(4):
            q[j] = -q[j]
    nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for j in range(4):
        q[j] /= nq


def tare_frame(f):
    """E (3, 3) whose vertical is the mean specific force f (3, sensor frame) and whose world x
    is the sensor's x axis made horizontal (its y axis if x is near vertical)."""
    z = np.asarray(f, dtype=float) / np.linalg.norm(f)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.999 else np.array([0.0, 1.0, 0.0])
    x = a - (a @ z) * z
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def orientations(t_or_rate, gyro, acc, params, tare_s=0.5, trace=False):
    """Sensor-to-world quaternions (n, 4) (w, x, y, z; Hamilton; world z up) of one sensor.

    t_or_rate: the sample times (n,) s, or the rate Hz of consecutive samples; gyro (n, 3) rad/s
    and acc (n, 3) m/s^2 in the sensor frame; params from :func:`make_params`. The tare: the
    first ``tare_s`` s give the initial tilt (world x the sensor's x made horizontal) and the
    bias (the sensor is assumed still then); integration runs from sample 0. With ``trace`` also
    a dict of per-sample arrays: ``correction`` (rad, the tilt correction at each sample),
    ``rest``, ``held`` (bool: at rest; the tilt stage held), ``bias`` (n, 3) rad/s."""
    gyro = np.ascontiguousarray(gyro, dtype=np.float64)
    acc = np.ascontiguousarray(acc, dtype=np.float64)
    n = len(gyro)
    if gyro.shape != (n, 3) or acc.shape != (n, 3):
        raise ValueError(f"gyro and acc must be (n, 3), got {gyro.shape} and {acc.shape}")
    if np.ndim(t_or_rate) == 0:
        t = np.arange(n) / float(t_or_rate)
    else:
        t = np.ascontiguousarray(t_or_rate, dtype=np.float64)
        if t.shape != (n,):
            raise ValueError(f"t must be ({n},), got {t.shape}")
    first = t <= t[0] + tare_s
    ok = first & np.all(np.isfinite(gyro) & np.isfinite(acc), axis=1)
    E = np.ascontiguousarray(tare_frame(acc[ok].mean(axis=0)).ravel())
    params = np.asarray(params, dtype=np.float64)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0
    state = new_state(params, dt, gyro[ok].mean(axis=0), min(tare_s, params[P_BIAS_TAU]))
    q = np.empty((n, 4))
    corr = np.empty(n)
    rest = np.empty(n, dtype=np.bool_)
    held = np.empty(n, dtype=np.bool_)
    bias = np.empty((n, 3))
    run(E, state, params, t, gyro, acc, q, corr, rest, held, bias)
    return (q, {"correction": corr, "rest": rest, "held": held, "bias": bias}) if trace else q


def warm():
    """Compile (or load from the numba cache) the stages on a tiny input."""
    acc = np.zeros((4, 3))
    acc[:, 2] = G
    orientations(100.0, np.zeros((4, 3)), acc, make_params())
