"""The causal estimator kernel (numba): frame matrices, tare, stills, re-tares, position.

One pure function, :func:`integrate`, runs over a block of samples with the state in and out; the
pose of sample k uses samples up to k only and the output does not depend on how the stream is cut
into blocks. ``run`` and ``process`` call it the same way (through
:class:`armcapd.estimate.estimator.Estimator`).

Units SI: rad/s, m/s^2 (specific force, +g up at rest), m, s. Frames: a sensor's frame is its
low-range gyroscope's axes; ``E = [i j k]`` (columns: the sensor axes in the world) maps sensor
vectors into the world, ``w_world = E @ w_sensor``. World (the tare's): z up, x the horizontal
direction the hand moves when the elbow flexes from the tare pose, y = z x x; origin the upper-arm
sensor at the tare. Sensor 0 is the upper arm, 1 the forearm. Orientation-only params
(:func:`orientation_params`, no calibration): x is each sensor's own x axis made horizontal at
the tare (its y axis if x is vertical); only the orientations are estimated (the arm's columns
nan).

Orientation: :mod:`armcapd.estimate.rotation`'s integrator on the bias-corrected rates. A gap
of k-1 missing samples (``dseq = k``) is one step of k sample periods on the same interpolation.

Position (``[estimator] shoulder = "fixed"``: the sensor at d1 along the upper arm from the
shoulder, held at the world origin, nothing integrated; else): the upper-arm sensor's specific
force rotated into the world plus ``(0, 0, -g)``, integrated twice by the trapezoid rule; the
accelerometer's bias a corrected motion found (``ABIAS``, from :func:`set_motion_end`) is
taken out of the specific force, and the part of it the last re-tare's tilt took in
(``ATILT``, the horizontal part of ``E1 ABIAS`` then) put back, so that only what the correction
could not see drifts. The velocity is held at zero in a still once it has lasted two windows,
if the velocity is below V_ZUPT then, else once it has lasted
:data:`~armcapd.estimate.motions.MIN_STILL_S` (or ``n_min`` if shorter: a pause of the arm while
the body carries it looks still for a moment, but a still that long is one for the motions'
correction too, and what the live velocity still has then is the motion's drift); when such a
still ends the velocity restarts from the integral of the acceleration over
the window (the motion may have begun there, below the thresholds).

The shoulder held (the links known, ``P_SHACC`` > 0): from each still on, while the shoulder's
acceleration as the data show it (the sensor's world acceleration less the turning of the arm
``d1 E1 L1`` about a fixed shoulder, low-passed with ``P_SHTAU``) stays below ``P_SHACC``, the
sensor's position is the arm turning about the shoulder where the still left it (the double
integral goes on beside it, and is set there when the still comes); once it exceeds that, the
position is the double integral until the next still: within ``SHOULDER_TRUST_S`` of the
still the integral since the still (which has the shoulder's first motion), later the held
position with the arm's turning velocity plus what the shoulder gathered over the last
``SHOULDER_HANDOFF_S``. The same test as the motion correction's
(:mod:`armcapd.estimate.motions`), causal.

Stills (:mod:`armcapd.still`'s trailing test, plus the world-acceleration test once tared): a
sample is still when, over the trailing ``window`` samples, every bias-corrected rate of
both sensors is below the gyro threshold (before the tare, whose biases are not known yet: every
rate within the threshold of the trailing window's mean rate, so a steady rotation at the very
start would pass for a still), each sensor's mean specific force is within the
accelerometer threshold of g in magnitude and, once tared, the upper-arm sensor's acceleration in
the world (its specific force rotated by the previous sample's E1, minus g) changes by less than
the accelerometer threshold across the window (mean of the newer half minus mean of the older
half: a constant offset, gravity leaking through a tilt error, does not count). A still is taken to begin ``window - 1`` samples before it is
detected. The tare is the first still met while waiting for one (at the start, after
:func:`request <armcapd.estimate.estimator.Estimator.request_tare>`, after a reconnect); it averages
the rates (gyro bias) and specific forces (tilt) over the still's first ``n_tare`` samples, and the
rows up to its last sample are nan. A still that reaches ``n_min`` samples after motion re-tares
each sensor's tilt (heading kept) from its mean specific force over the still's last ``n_tare``
samples (the whole still when it is shorter than ``n_tare + window``), flag RETARE; it also
takes each sensor's gyro biases from its mean raw rates over the same samples (within
``ZARU_MAX`` of the biases it had: the parts' biases drift, the tare's would not hold for long),
and, aided, anchors the attitude on them.

Hinge hold (the params' HINGE block on, ``[estimator] hinge = "hold"``): after the position,
:func:`armcapd.estimate.hinge.hold` turns the forearm's frame toward the hinge and the elbow
angle is the held angle about it (else the signed angle between the links).

Flags (armcapd.flags), per row: both sensors' part bits ORed; INVALID where a high-range part
saturated or a value was not finite; GAP after missing samples; STILL; RETARE; NO_TARE before a
tare is under way, IN_TARE during it (both with nan values); HEADING_FALLBACK on every row of a
tare that used the paper's heading rule; RECONNECTED (set by :func:`reconnect`) until the next
tare; PROVISIONAL (free shoulder) from the first row of motion after the tare on, until
:func:`set_motion_end` settles it (the motion corrected, the arm still). The orientations q1, q2
are nan before and during the tare and on INVALID rows.

Layouts: ``params`` (float64, :func:`make_params`) and ``state`` (float64, :func:`new_state`) are
generated from the tables :data:`PARAMS` and :data:`STATE` (:class:`~armcapd.estimate.layout.Layout`)
as the module's ``P_*`` and ``S_*`` offsets; frame matrices are stored row-major; counters and
enums are whole numbers stored as floats. Every change of the state between blocks (a tare
request, a position reset, a reconnect, a new calibration) is a function of this module.

The kernel, :func:`integrate`, is one loop over the samples calling its stages in turn:
:func:`_sample_flags`, :func:`_finite` (else :func:`_skip`), :func:`_ring`, :func:`_still`,
:func:`_orientation` (:func:`_frame_step` per sensor; aided, :func:`_aided_rest` before and
:func:`_aided_tilt` after), :func:`_still_count`, :func:`_tare` (its end :func:`_tare_done`),
:func:`_retare`, :func:`_position`, :func:`_write_pose`. The stages every sample runs are
``inline='always'`` (numba splices their IR into the loop: no call); each is spliced in once,
the per-sensor ones inside a loop over both sensors (views of the state's E1/E2 and ATT1/ATT2
blocks, which are adjacent), because numba's IR inlining copies the callee's IR per call site
and re-types it with the caller, the larger part of the cold compile. The small helpers they
call (:mod:`armcapd.estimate.rotation`'s 3x3 products, :mod:`armcapd.still`'s tests,
:func:`_ring_put`, :func:`_joints`) and the stages that run on few samples (:func:`_skip`,
:func:`_tare_done`, :func:`_retare`, :func:`_ring_resum`) are plain ``njit``, compiled once
each and linked: LLVM inlines the small ones itself. All of them are ``_nrt=False`` or
allocate nothing, so a call passes its arrays without reference counting (what made an earlier
split of the stages cost ~35 %); the helpers are called with no literal arguments (a literal
int is a separate compile of the callee). A step of the nominal length
``1/rate`` reuses the integrator's reciprocals and Magnus weights computed once per block,
and the 3x3 products take the rotation as nine scalars (``rotation.expmap9``,
``mul_right9``), which the frames' stores cannot alias; the rows are bit-identical to the
loop written out (``scripts/check_kernel_rows.py``) but for the quaternion columns, which
``rotation.quaternion`` now normalises with one square root and one division (their last
bits, <= 3.4e-16).

``integrate`` is compiled without numba's reference counting (``_nrt=False``): every array a
helper receives (inlined or called) is otherwise an atomic incref/decref pair per call wherever
the helper branches, ~30 % of the strapdown kernel's time (perf). So it allocates nothing (its scratch is
the state's ``TMP`` block), returns nothing, and its arrays are the caller's and views of them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from armcapd import flags as _flags
from armcapd import pose as _pose
from armcapd.estimate import attitude as _att
from armcapd.estimate import hinge as _hg
from armcapd.estimate.layout import Layout
from armcapd.estimate.motions import MIN_STILL_S, SHOULDER_ACC, SHOULDER_S
from armcapd.estimate.rotation import (ORTHO_EVERY, cross, dot, expmap9, level, magnus,
                                       magnus_terms, mat_vec, mul_right9, orthonormalize,
                                       quaternion)
from armcapd.still import gravity_level, rate_calm
from armcapd.units import G


#: params (float64): one row per block, (name, size, unit, meaning)
PARAMS = Layout("P_", (
    ("RATE", 1, "Hz", "sample rate"),
    ("E1", 3, "unit", "elbow axis in sensor 1's frame"),
    ("E2", 3, "unit", "elbow axis in sensor 2's frame"),
    ("L1", 3, "unit", "upper-arm link direction (shoulder -> elbow) in sensor 1's frame"),
    ("L2", 3, "unit", "forearm link direction (elbow -> wrist) in sensor 2's frame"),
    ("LEN1", 1, "m", "upper-arm link length l1"),
    ("LEN2", 1, "m", "forearm link length l2"),
    ("D1", 1, "m", "distance of the upper-arm sensor from the shoulder"),
    ("GYRO", 1, "rad/s", "still threshold on |w|"),
    ("ACC", 1, "m/s^2", "still threshold on ||mean f| - g|"),
    ("NWIN", 1, "samples", "still window"),
    ("NMIN", 1, "samples", "a still this long after motion re-tares"),
    ("NTARE", 1, "samples", "the tare averages this many samples"),
    ("RETARE", 1, "0/1", "1: re-tare in stills after motion"),
    ("NZUPT", 1, "samples", "the velocity is held at zero once a still has lasted this long"),
    ("NHOLD", 1, "samples", "... whatever the velocity is, once it has lasted this long"),
    ("ARM", 1, "enum", "1: a calibration (the arm; heading from the elbow axis), 0: orientations "
                       "only, ARM_FIXED_SHOULDER: the arm with the shoulder at the world origin"),
    ("AIDED", 1, "0/1", "1: attitude aided (attitude.py's stages per sensor), 0: strapdown"),
    ("ATT", _att.P_SIZE, "SI", "the aided attitude's params (attitude.make_params)"),
    ("HINGE", _hg.HP_SIZE, "SI", "the hinge hold's params (hinge.make_params; hinge.HP_ON 0: off)"),
    ("SHACC", 1, "m/s^2", "the shoulder is held while its acceleration stays below this (0: off)"),
    ("SHTAU", 1, "s", "the low-pass of the shoulder's acceleration"),
    ("SHDECAY", 2, "1", "per sample, exp(-1 / (rate SHTAU)) and the same of SHOULDER_HANDOFF_S"),
))

#: state (float64): one row per block; the ring (RING_STRIDE values per sample, ``window``
#: samples: raw rates (6), specific forces (6), the upper-arm sensor's acceleration in the world
#: (3; 0 before the tare)) follows at S_RING
STATE = Layout("S_", (
    ("E1", 9, "1", "E1, row-major"),
    ("E2", 9, "1", "E2, row-major"),
    ("W1", 6, "rad/s", "raw rates of the previous sample, both sensors"),
    ("W2", 6, "rad/s", "raw rates of the sample before that"),
    ("HP", 1, "s", "length of the previous step"),
    ("NHIST", 1, "count", "previous samples available to the interpolation (0, 1, 2)"),
    ("BIAS", 6, "rad/s", "gyro biases from the tare, both sensors"),
    ("POS", 3, "m", "upper-arm sensor position"),
    ("VEL", 3, "m/s", "its velocity"),
    ("ACC", 3, "m/s^2", "its acceleration at the previous sample"),
    ("TARE", 1, "enum", "TARE_NONE: waiting for a still, TARE_RUNNING, TARE_DONE"),
    ("TAREN", 1, "count", "samples averaged so far in the tare"),
    ("TSUM", 12, "SI", "tare sums: raw rates (6), specific forces (6)"),
    ("CALM", 1, "count", "consecutive samples whose rates are below the threshold"),
    ("STILLN", 1, "count", "samples in the current still, from its beginning (0: not still)"),
    ("MOVED", 1, "0/1", "1: motion since the last tare or re-tare"),
    ("SSUM", 12, "SI", "sums over the re-tare's part of the still: specific forces (6, m/s^2), "
                       "raw rates (6, rad/s)"),
    ("PERSIST", 1, "bits", "flags set on every row until the next tare"),
    ("PEND", 1, "samples", "sample periods of skipped (non-finite) samples not yet integrated"),
    ("RI", 1, "index", "next write index of the ring"),
    ("RN", 1, "count", "samples in the ring"),
    ("NSAMP", 1, "count", "samples seen"),
    ("NSTILL", 1, "count", "stills begun"),
    ("NRETARE", 1, "count", "re-tares applied"),
    ("NTARES", 1, "count", "tares done"),
    ("SCOUNT", 1, "count", "samples in the SSUM sums"),
    ("RSUM", 15, "SI", "sums over the ring (RING_STRIDE)"),
    ("RWRAPS", 1, "count", "the ring's wraps since its sums were last recomputed exactly"),
    ("HSUM", 3, "m/s^2", "sum of the ring's world accelerations over its newest half"),
    ("ZUPT", 1, "0/1", "1: the velocity was held at zero at the previous sample"),
    ("ATT1", _att.S_SIZE, "SI", "sensor 1's aided attitude state (attitude.py's S_* within)"),
    ("ATT2", _att.S_SIZE, "SI", "sensor 2's"),
    ("HINGE", _hg.HS_SIZE, "SI", "the hinge hold's state (hinge.py's HS_* within)"),
    ("SHREF", 3, "m", "the held shoulder's position"),
    ("VSH", 3, "m/s", "the shoulder's acceleration less the arm's turning, leaky-integrated "
                      "(P_SHTAU): the shoulder's velocity gathered lately"),
    ("VSH2", 3, "m/s", "the same over SHOULDER_HANDOFF_S: the velocity the integration starts "
                       "from when the shoulder moves"),
    ("ARMV", 3, "m/s", "the arm's turning velocity at the previous sample, d/dt (d1 E1 L1)"),
    ("SHELD", 1, "0/1", "1: the shoulder held since the last still"),
    ("SHT", 1, "s", "time since the last still (the velocity held at zero)"),
    ("PINT", 3, "m", "the double integral of the sensor's acceleration (POS where the shoulder "
                     "is not held)"),
    ("VINT", 3, "m/s", "its velocity"),
    ("ABIAS", 3, "m/s^2", "the upper-arm accelerometer's bias (its frame) the last corrected "
                          "motion found (set_motion_end; 0 from the tare): taken out of the "
                          "position's acceleration"),
    ("ATILT", 3, "m/s^2", "the horizontal part of E1 ABIAS at the last re-tare (its tilt took "
                          "that in): put back into the position's acceleration"),
    ("TMP", 39, "SI", "scratch of the current sample (a 3x3 rotation, 3-vectors; meaningless "
                      "between samples): integrate allocates nothing"),
))
RING_STRIDE = 15
#: the ring's running sums are recomputed exactly every this many wraps (their rounding drift is
#: ~1 ulp of the sums per sample; the re-sum, a serial chain of RING_STRIDE x window adds, cost
#: ~7 % of the kernel done at every wrap)
RESUM_WRAPS = 64
assert STATE.offsets["E2"] == STATE.offsets["E1"] + 9   # integrate's views of both sensors'
assert STATE.offsets["ATT2"] == STATE.offsets["ATT1"] + _att.S_SIZE   # frames and aided states
S_RING = STATE.size
globals().update(PARAMS.constants())
globals().update(STATE.constants())
__doc__ += ("\nparams (offset, size, name, unit, meaning):\n\n" + PARAMS.table()
            + "\n\nstate:\n\n" + STATE.table() + f"\n    {S_RING:3d}      S_RING     the ring\n")

TARE_NONE, TARE_RUNNING, TARE_DONE = 0, 1, 2
ARM_FIXED_SHOULDER = 2.0   # P_ARM: positions from the orientations, no integration
V_ZUPT = 0.1     # m/s: a still younger than n_min holds the velocity at zero only from below this
#: rad/s: a re-tare takes a sensor's gyro biases from the still's mean raw rates when
#: they are within this of the biases it has (a slow turn passing for a still is not a bias)
ZARU_MAX = math.radians(0.5)
FALLBACK_SIN = math.sin(math.radians(10.0))  # elbow axis within 10 deg of vertical
#: s: the shoulder's velocity when it starts to move is its acceleration (less the arm's
#: turning) leaky-integrated over this (a tilt error's 0.1 m/s^2 adds at most 0.05 m/s)
SHOULDER_HANDOFF_S = 0.5
#: s: a shoulder that starts to move within this of the still goes on from the double integral
#: since the still (which has its first motion); later, from the held position and that velocity
SHOULDER_TRUST_S = 1.5

# flag bits and pose columns as compile-time constants
NO_TARE = _flags.NO_TARE
IN_TARE = _flags.IN_TARE
STILL = _flags.STILL
RETARE = _flags.RETARE
GAP = _flags.GAP
HEADING_FALLBACK = _flags.HEADING_FALLBACK
INVALID = _flags.INVALID
RECONNECTED = _flags.RECONNECTED
PROVISIONAL = _flags.PROVISIONAL
SATURATION_INVALID = _flags.SATURATION_INVALID
WIDTH = _pose.WIDTH
C_T = _pose.T
C_ELBOW = _pose.ELBOW
C_FLAGS = _pose.FLAGS
C_UPPER = _pose.UPPER.start
C_FORE = _pose.FORE.start
C_SENSOR1 = _pose.SENSOR1.start
C_SHOULDER = _pose.SHOULDER.start
C_ELBOW_POS = _pose.ELBOW_POS.start
C_WRIST = _pose.WRIST.start
C_E1 = _pose.E1.start
C_E2 = _pose.E2.start
C_Q1 = _pose.Q1.start
C_Q2 = _pose.Q2.start
assert C_Q2 == C_Q1 + 4 and C_E2 == C_E1 + 9   # _write_pose loops over both sensors
#: the arm's columns: nan in orientation-only mode
C_ARM = tuple(c for c in range(_pose.ELBOW, _pose.FLAGS))


def make_params(rate, e1, e2, L1, L2, l1, l2, d1, gyro_dps, acc_g, window_s, min_s, tare_s,
                retare, arm=True, attitude="strapdown", fixed_shoulder=False,
                hinge=None) -> np.ndarray:
    """The params array: rate Hz; e1, e2, L1, L2 unit vectors in their sensors' frames; l1, l2, d1
    m; still thresholds deg/s and g, durations s (rounded to samples; the tare and the re-tare
    still last at least the window); retare bool; ``arm`` False: orientations only (see
    :func:`orientation_params`); ``attitude`` "aided" (attitude.py's stages on each sensor, its
    default settings) or "strapdown" (integration from the tare, tilt re-tared in stills); ``fixed_shoulder``:
    the shoulder held at the world origin, the upper-arm sensor at ``d1`` along the upper arm's
    link from it (no double integration); ``hinge``: the hinge hold's params
    (:func:`armcapd.estimate.hinge.params_for`; None: no hold, the elbow from the links)."""
    if attitude not in ("aided", "strapdown"):
        raise ValueError(f"attitude must be 'aided' or 'strapdown', got {attitude!r}")
    p = np.zeros(P_SIZE)
    p[P_RATE] = rate
    for off, v in ((P_E1, e1), (P_E2, e2), (P_L1, L1), (P_L2, L2)):
        v = np.asarray(v, dtype=float)
        p[off:off + 3] = v / np.linalg.norm(v)
    p[P_LEN1], p[P_LEN2], p[P_D1] = l1, l2, d1
    p[P_GYRO] = math.radians(gyro_dps)
    p[P_ACC] = acc_g * G
    nwin = max(1, round(window_s * rate))
    p[P_NWIN] = nwin
    p[P_NMIN] = max(nwin, round(min_s * rate))
    p[P_NTARE] = max(nwin, round(tare_s * rate))
    p[P_RETARE] = 1.0 if retare else 0.0
    p[P_NZUPT] = 2 * nwin
    p[P_NHOLD] = min(p[P_NMIN], max(p[P_NZUPT], round(MIN_STILL_S * rate)))
    p[P_ARM] = (ARM_FIXED_SHOULDER if fixed_shoulder else 1.0) if arm else 0.0
    p[P_AIDED] = 1.0 if attitude == "aided" else 0.0
    p[P_ATT:P_ATT + _att.P_SIZE] = _att.make_params(aided=attitude == "aided",
                                                    integrated=arm and not fixed_shoulder)
    p[P_HINGE:P_HINGE + _hg.HP_SIZE] = _hg.off_params() if hinge is None else hinge
    held = arm and not fixed_shoulder and math.isfinite(l1) and d1 > 0.0
    p[P_SHACC] = SHOULDER_ACC if held else 0.0
    p[P_SHTAU] = 0.5 * SHOULDER_S   # a first-order low-pass as late as a box of SHOULDER_S
    p[P_SHDECAY] = math.exp(-1.0 / (rate * p[P_SHTAU]))
    p[P_SHDECAY + 1] = math.exp(-1.0 / (rate * SHOULDER_HANDOFF_S))
    return p


def orientation_params(rate, gyro_dps, acc_g, window_s, min_s, tare_s, retare,
                       attitude="strapdown") -> np.ndarray:
    """Params without a calibration: each sensor's orientation from the tare on, the world's x
    axis the sensor's own x axis made horizontal at the tare (its y axis if x is vertical); the
    arm's columns nan."""
    x = (1.0, 0.0, 0.0)
    return make_params(rate, x, x, x, x, 0.0, 0.0, 0.0, gyro_dps, acc_g, window_s, min_s, tare_s,
                       retare, arm=False, attitude=attitude)


def state_size(params) -> int:
    """The length of a state for ``params`` (the ring's depends on the window)."""
    return S_RING + RING_STRIDE * int(params[P_NWIN])


def new_state(params) -> np.ndarray:
    """A fresh state for ``params``: no tare, no history."""
    return np.zeros(state_size(params))


# --- what the estimator does to the state between blocks -------------------------------------

def request_tare(state):
    """Start a new tare at the next still (the pose is nan until it is done)."""
    state[S_TARE] = TARE_NONE


def reset_position(state):
    """Make the upper-arm sensor's current position the origin, velocity zero."""
    for o in (S_SHREF, S_PINT):
        state[o:o + 3] -= state[S_POS:S_POS + 3]
    state[S_POS:S_POS + 3] = 0.0
    state[S_VEL:S_VEL + 3] = 0.0
    state[S_VINT:S_VINT + 3] = 0.0


def set_motion_end(state, p, v, settled, acc_bias):
    """Go on from the upper-arm sensor's position ``p`` (3,) m and velocity ``v`` (3,) m/s
    (a corrected motion's end carried to now); ``settled``: the arm is still, its position is
    no longer provisional (PROVISIONAL off until it moves again), and ``acc_bias`` (3,) m/s^2,
    the upper-arm accelerometer's bias (its frame) the correction found, is taken out of the
    live position's acceleration from now on (ABIAS; ATILT from the frame now, the still's
    since its re-tare; not settled: left for the next correction)."""
    d = np.asarray(p) - state[S_POS:S_POS + 3]
    for o in (S_SHREF, S_PINT):
        state[o:o + 3] += d
    state[S_POS:S_POS + 3] = p
    state[S_VEL:S_VEL + 3] = v
    if settled:
        state[S_VINT:S_VINT + 3] = v
        state[S_PERSIST] = float(int(state[S_PERSIST]) & ~PROVISIONAL)
        state[S_ABIAS:S_ABIAS + 3] = acc_bias
        _absorbed_tilt(state, state[S_E1:S_E1 + 9].reshape(3, 3))


def reconnect(state):
    """The device was reopened: drop the history and the tare (RECONNECTED until re-tared)."""
    for i in (S_NHIST, S_CALM, S_STILLN, S_ZUPT, S_RI, S_RN, S_PEND):
        state[i] = 0.0
    state[S_RSUM:S_RSUM + RING_STRIDE] = 0.0
    state[S_RING:] = 0.0
    state[S_HSUM:S_HSUM + 3] = 0.0
    request_tare(state)
    state[S_PERSIST] = float(int(state[S_PERSIST]) | RECONNECTED)


def load_calibration(state, params) -> np.ndarray:
    """The state to go on with under new ``params`` (a new calibration): a new tare follows
    (the elbow axis defines the heading); a fresh state when ``state`` is None or does not
    fit ``params``' window."""
    if state is None or len(state) != state_size(params):
        return new_state(params)
    request_tare(state)
    return state


def tares(state) -> int:
    """Tares completed."""
    return int(state[S_NTARES])


def summary(state) -> dict:
    """JSON-able counters: tare state ("none" | "in_tare" | "tared"), tares, samples, stills,
    retares, heading_fallback."""
    return {"tare": ("none", "in_tare", "tared")[int(state[S_TARE])], "tares": tares(state),
            "samples": int(state[S_NSAMP]), "stills": int(state[S_NSTILL]),
            "retares": int(state[S_NRETARE]),
            "heading_fallback": bool(int(state[S_PERSIST]) & HEADING_FALLBACK)}


# --- helpers ------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _tare_frame(E, f, e, fallback):
    """E (3, 3) from the mean specific force f (sensor frame) and the elbow axis e
    (sensor frame, unit): rows x', y', z' = the world axes in sensor coordinates, z' = f/|f|;
    x' along z' x (horizontal part of e), or with ``fallback`` along the horizontal part of the
    sensor's i axis (its j axis if i is vertical)."""
    nf = math.sqrt(dot(f[0], f[1], f[2], f[0], f[1], f[2]))
    z0, z1, z2 = f[0] / nf, f[1] / nf, f[2] / nf
    if fallback:
        if abs(z0) < 0.999:
            x0, x1, x2 = 1.0 - z0 * z0, -z0 * z1, -z0 * z2
        else:
            x0, x1, x2 = -z1 * z0, 1.0 - z1 * z1, -z1 * z2
    else:
        d = dot(e[0], e[1], e[2], z0, z1, z2)
        x0, x1, x2 = cross(z0, z1, z2, e[0] - d * z0, e[1] - d * z1, e[2] - d * z2)
    nx = math.sqrt(dot(x0, x1, x2, x0, x1, x2))
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    E[0, 0], E[0, 1], E[0, 2] = x0, x1, x2
    E[1, 0], E[1, 1], E[1, 2] = cross(z0, z1, z2, x0, x1, x2)
    E[2, 0], E[2, 1], E[2, 2] = z0, z1, z2


@njit(cache=True, nogil=True)
def _horizontal_sin(f, e):
    """|horizontal part| of the unit axis e, vertical along f (both in the sensor frame)."""
    nf = math.sqrt(dot(f[0], f[1], f[2], f[0], f[1], f[2]))
    d = dot(e[0], e[1], e[2], f[0], f[1], f[2]) / nf
    return math.sqrt(max(0.0, 1.0 - d * d))


@njit(cache=True, nogil=True)
def _ring_resum(state, nwin, ri):
    """Recompute the ring's sums exactly (no rounding drift); ri the next write index."""
    for j in range(RING_STRIDE):
        s = 0.0
        for i in range(nwin):
            s += state[S_RING + RING_STRIDE * i + j]
        state[S_RSUM + j] = s
    for j in range(3):
        s = 0.0
        for i in range(1, nwin // 2 + 1):
            s += state[S_RING + RING_STRIDE * ((ri - i) % nwin) + 12 + j]
        state[S_HSUM + j] = s


@njit(cache=True, nogil=True, inline='always')
def _tare_quiet(state, nwin, gthr2, athr):
    """True while the tare's still stays quiet: each sensor's rates and specific force over the
    trailing window within the still thresholds of their means since the tare began (a pause
    of the rotation while the arm still accelerates, or a rotation still slowing, is no tare)."""
    irn = 1.0 / nwin
    itn = 1.0 / state[S_TAREN]
    for s in range(2):
        qg = 0.0
        qa = 0.0
        for j in range(3):
            o = 3 * s + j
            v = state[S_RSUM + o] * irn - state[S_TSUM + o] * itn
            qg += v * v
            v = state[S_RSUM + 6 + o] * irn - state[S_TSUM + 6 + o] * itn
            qa += v * v
        if qg >= gthr2 or qa >= athr * athr:
            return False
    return True


# --- stages of integrate, in the order the loop runs them -----------------------------------------
# Hot stages are ``inline='always'``, each spliced in once (see the module's doc); the small
# helpers and the stages that run on few samples (a skipped sample, the tare's end, a re-tare,
# the ring's re-sum) are plain njit, called (compiled once each).

@njit(cache=True, nogil=True, inline='always')
def _sample_flags(part_flags, dseq, k):
    """Sample k's flags from its parts (INVALID where a high-range part saturated) and GAP."""
    fl = np.int64(part_flags[k, 0]) | np.int64(part_flags[k, 1])
    if fl & SATURATION_INVALID:
        fl |= INVALID
    if dseq[k] > 1:
        fl |= GAP
    return fl


@njit(cache=True, nogil=True, inline='always')
def _finite(gyro, acc, k):
    """Every rate and specific force of sample k finite (no early exit: no branches)."""
    ok = True
    for s in range(2):
        for j in range(3):
            ok &= math.isfinite(gyro[k, s, j]) & math.isfinite(acc[k, s, j])
    return ok


@njit(cache=True, nogil=True, _nrt=False)
def _skip(state, ds):
    """A sample with a non-finite value (ds sample periods since the last one): its period
    joins the next step; the still detection restarts (ring, counts); motion is assumed."""
    state[S_PEND] += ds
    state[S_CALM] = 0.0
    if state[S_RN] != 0.0:   # else no sample went in since it was last zeroed (a run of skips)
        for o in range(S_RING, state.shape[0]):
            state[o] = 0.0
    state[S_RN] = 0.0
    state[S_RI] = 0.0
    for o in range(RING_STRIDE):
        state[S_RSUM + o] = 0.0
    for o in range(3):
        state[S_HSUM + o] = 0.0
    state[S_STILLN] = 0.0
    state[S_ZUPT] = 0.0
    state[S_MOVED] = 1.0


@njit(cache=True, nogil=True, _nrt=False)
def _ring_put(state, base, o, x):
    """Ring slot base + o <- x, its sum updated (the old value out first: 0 until the ring is
    full, its slots zeroed where the ring restarts)."""
    state[S_RSUM + o] = (state[S_RSUM + o] - state[base + o]) + x
    state[base + o] = x


@njit(cache=True, nogil=True, inline='always')
def _ring(state, gyro, acc, k, E1, tared, nwin, half):
    """Sample k into the ring of the last nwin samples and its sums (RSUM; HSUM: the world
    accelerations' newest half)."""
    ri = int(state[S_RI])
    base = S_RING + RING_STRIDE * ri
    rn = state[S_RN]
    full = rn >= nwin
    for s in range(2):
        for j in range(3):
            _ring_put(state, base, 3 * s + j, gyro[k, s, j])
    for s in range(2):
        for j in range(3):
            _ring_put(state, base, 6 + 3 * s + j, acc[k, s, j])
    if tared:
        a0, a1, a2 = mat_vec(E1, acc[k, 0, 0], acc[k, 0, 1], acc[k, 0, 2])
        a2 -= G
    else:
        a0 = a1 = a2 = 0.0
    for j, x in enumerate((a0, a1, a2)):
        _ring_put(state, base, 12 + j, x)
    if half >= 1:
        d = ri - half   # (ri - half) mod nwin: ri < nwin, half <= nwin / 2
        if d < 0:
            d += nwin
        drop = S_RING + RING_STRIDE * d + 12
        for j, x in enumerate((a0, a1, a2)):   # (the dropped slot is 0 until half are in)
            state[S_HSUM + j] = (state[S_HSUM + j] + x) - state[drop + j]
    ri += 1
    if ri == nwin:
        ri = 0
    state[S_RI] = ri
    if not full:
        rn += 1.0
        state[S_RN] = rn
    if ri == 0 and rn >= nwin:
        w = state[S_RWRAPS] + 1.0
        if w >= RESUM_WRAPS:
            _ring_resum(state, nwin, ri)
            w = 0.0
        state[S_RWRAPS] = w


@njit(cache=True, nogil=True, inline='always')
def _still(state, gyro, k, tared, nwin, half, gthr2, athr):
    """The trailing still test at sample k (see the module's doc); counts CALM."""
    calm = True
    for s in range(2):
        o = 3 * s
        if tared:
            b0, b1, b2 = state[S_BIAS + o], state[S_BIAS + o + 1], state[S_BIAS + o + 2]
        else:   # before the tare: the window's mean rate
            irn = 1.0 / state[S_RN]
            b0, b1, b2 = (state[S_RSUM + o] * irn, state[S_RSUM + o + 1] * irn,
                          state[S_RSUM + o + 2] * irn)
        if not rate_calm(gyro[k, s, 0] - b0, gyro[k, s, 1] - b1, gyro[k, s, 2] - b2, gthr2):
            calm = False
    cn = state[S_CALM] + 1.0 if calm else 0.0
    state[S_CALM] = cn
    if not (cn >= nwin and state[S_RN] >= nwin):
        return False
    for s in range(2):
        o = S_RSUM + 6 + 3 * s
        if not gravity_level(state[o], state[o + 1], state[o + 2], nwin, G, athr):
            return False
    if tared and half >= 1:
        q = 0.0
        for j in range(3):
            hs = state[S_HSUM + j]
            v = hs / half - (state[S_RSUM + 12 + j] - hs) / (nwin - half)
            q += v * v
        if q >= athr * athr:
            return False
    return True


@njit(cache=True, nogil=True, inline='always')
def _frame_step(E, state, gyro, k, s, h, terms, ih, ihp, iden, quadratic, rv):
    """Sensor s's frame E rotated by this step (its bias-corrected rates at the last three
    samples); the step's rotation vector into rv[3 s:3 s + 3]."""
    o = 3 * s
    b0, b1, b2 = state[S_BIAS + o], state[S_BIAS + o + 1], state[S_BIAS + o + 2]
    r0, r1, r2 = magnus(state[S_W2 + o] - b0, state[S_W2 + o + 1] - b1, state[S_W2 + o + 2] - b2,
                        state[S_W1 + o] - b0, state[S_W1 + o + 1] - b1, state[S_W1 + o + 2] - b2,
                        gyro[k, s, 0] - b0, gyro[k, s, 1] - b1, gyro[k, s, 2] - b2,
                        h, terms, ih, ihp, iden, quadratic)
    rv[o], rv[o + 1], rv[o + 2] = r0, r1, r2
    R00, R01, R02, R10, R11, R12, R20, R21, R22 = expmap9(r0, r1, r2)
    mul_right9(E, R00, R01, R02, R10, R11, R12, R20, R21, R22)


@njit(cache=True, nogil=True, inline='always')
def _aided_rest(state, gyro, acc, k, h, A, ap, s):
    """Aided, before the step: sensor s's rest and bias (attitude.rest_step); the bias the
    integration's."""
    _att.rest_step(A, ap, gyro[k, s, 0], gyro[k, s, 1], gyro[k, s, 2], acc[k, s, 0],
                   acc[k, s, 1], acc[k, s, 2], h)
    for j in range(3):
        state[S_BIAS + 3 * s + j] = A[_att.S_BIAS + j]


@njit(cache=True, nogil=True, inline='always')
def _aided_tilt(state, gyro, acc, k, h, F, A, ap, s, wv, fv):
    """Aided, after the step: sensor s's hold, else the gravity-aided tilt (and the bias in
    motion), attitude.py's gate, hold and tilt stages."""
    for j in range(3):
        wv[j] = gyro[k, s, j] - state[S_BIAS + 3 * s + j]
        fv[j] = acc[k, s, j]
    A[_att.S_CORR] = 0.0
    A[_att.S_HELD] = 0.0
    if _att.gate_step(A, ap, wv, fv, h) and A[_att.S_LPN] != 0.0:
        _att.hold_step(F, A, fv, h)
        A[_att.S_HELD] = 1.0
    else:
        A[_att.S_CORR] = _att.tilt_step(F, A, ap, fv, h)


@njit(cache=True, nogil=True, inline='always')
def _orientation(state, gyro, acc, k, h, tared, aided, E12, F12, A12, ap, M, rv, wv,
                 fv, h1, terms1, ih1, iden1):
    """Both frames through sample k's step of h s (once tared, from the second sample); then
    the rates' history (M (3, 3) scratch). E12 (2, 3, 3) and F12 (2, 9) both frames, A12 (2, .)
    both aided states (views of the state; a loop over the sensors compiles each stage once).
    h1, terms1, ih1, iden1: the nominal step 1/rate and its magnus_terms, 1/h1, 1/(2 h1) (a step
    of that length reuses them)."""
    if tared and state[S_NHIST] >= 1:
        if aided:
            for s in range(2):
                _aided_rest(state, gyro, acc, k, h, A12[s], ap, s)
        quadratic = state[S_NHIST] >= 2
        hp = state[S_HP]
        if h == h1 and (hp == h1 or not quadratic):
            terms, ih = terms1, ih1
            ihp = ih1 if quadratic else 0.0
            iden = iden1 if quadratic else 0.0
        else:
            terms, ih = magnus_terms(h), 1.0 / h
            ihp = 1.0 / hp if quadratic else 0.0
            iden = 1.0 / (h + hp) if quadratic else 0.0
        for s in range(2):
            _frame_step(E12[s], state, gyro, k, s, h, terms, ih, ihp, iden, quadratic, rv)
        if int(state[S_NSAMP]) % ORTHO_EVERY == 0:
            for s in range(2):
                orthonormalize(E12[s], M)
        if aided:
            for s in range(2):
                _aided_tilt(state, gyro, acc, k, h, F12[s], A12[s], ap, s, wv, fv)
    for s in range(2):
        for j in range(3):
            o = 3 * s + j
            state[S_W2 + o] = state[S_W1 + o]
            state[S_W1 + o] = gyro[k, s, j]
    state[S_HP] = h
    if state[S_NHIST] < 2:
        state[S_NHIST] += 1.0


@njit(cache=True, nogil=True, inline='always')
def _still_count(state, gyro, acc, k, still, nwin, nmin, ntare, nzupt, nhold):
    """The current still's length (STILLN, from its beginning nwin - 1 samples back), its
    re-tare sums (SSUM) and the velocity hold; returns (was_zupt, zupt): the hold at the
    previous sample and now."""
    was_zupt = state[S_ZUPT] != 0.0
    if still:
        if state[S_STILLN] == 0.0:
            state[S_STILLN] = nwin
            state[S_NSTILL] += 1.0
            state[S_SCOUNT] = nwin
            for o in range(6):
                state[S_SSUM + o] = state[S_RSUM + 6 + o]
                state[S_SSUM + 6 + o] = state[S_RSUM + o]
        else:
            state[S_STILLN] += 1.0
            if state[S_STILLN] == nmin - ntare + 1:  # the re-tare's part begins
                state[S_SCOUNT] = 0.0
                for o in range(12):
                    state[S_SSUM + o] = 0.0
            state[S_SCOUNT] += 1.0
            for s in range(2):
                for j in range(3):
                    state[S_SSUM + 3 * s + j] += acc[k, s, j]
                    state[S_SSUM + 6 + 3 * s + j] += gyro[k, s, j]
    else:
        state[S_STILLN] = 0.0
        state[S_MOVED] = 1.0
    sn = state[S_STILLN]
    if sn >= nzupt and not was_zupt and sn < nhold:
        q = 0.0
        for j in range(3):
            q += state[S_VEL + j] * state[S_VEL + j]
        zupt = q < V_ZUPT * V_ZUPT
    else:
        zupt = sn >= nzupt
    state[S_ZUPT] = 1.0 if zupt else 0.0
    return was_zupt, zupt


@njit(cache=True, nogil=True, inline='always')
def _tare(state, gyro, acc, k, still, tare, nwin, gthr2, athr):
    """The tare's stage at sample k: begun by a still, its sums grown while it stays quiet, else
    dropped; returns the tare's state (TARE_RUNNING until :func:`_tare_done`)."""
    if tare == TARE_NONE and still:
        state[S_TAREN] = nwin
        for o in range(12):
            state[S_TSUM + o] = state[S_RSUM + o]
        return TARE_RUNNING
    if tare == TARE_RUNNING:
        if still and _tare_quiet(state, nwin, gthr2, athr):
            state[S_TAREN] += 1.0
            for s in range(2):
                for j in range(3):
                    state[S_TSUM + 3 * s + j] += gyro[k, s, j]
                    state[S_TSUM + 6 + 3 * s + j] += acc[k, s, j]
        else:
            return TARE_NONE
    return tare


@njit(cache=True, nogil=True, _nrt=False)
def _tare_done(state, params, E1, E2, f1, f2, ap, A1, A2):
    """The tare's end: the gyro biases and each frame from its sums (heading from the elbow
    axis, or the paper's fallback), the aided attitude reset; f1, f2 (3,) scratch."""
    rate = params[P_RATE]
    e1 = params[P_E1:P_E1 + 3]
    e2 = params[P_E2:P_E2 + 3]
    arm = params[P_ARM] != 0.0
    nt = state[S_TAREN]
    for o in range(6):
        state[S_BIAS + o] = state[S_TSUM + o] / nt
    for j in range(3):
        f1[j] = state[S_TSUM + 6 + j] / nt
        f2[j] = state[S_TSUM + 9 + j] / nt
    fallback = arm and (_horizontal_sin(f1, e1) < FALLBACK_SIN
                        or _horizontal_sin(f2, e2) < FALLBACK_SIN)
    _tare_frame(E1, f1, e1, fallback or not arm)
    _tare_frame(E2, f2, e2, fallback or not arm)
    state[S_PERSIST] = HEADING_FALLBACK if fallback else 0.0
    worth = min(nt / rate, ap[_att.P_BIAS_TAU])
    _att.reset(A1, ap, 1.0 / rate, state[S_BIAS], state[S_BIAS + 1], state[S_BIAS + 2], worth)
    _att.reset(A2, ap, 1.0 / rate, state[S_BIAS + 3], state[S_BIAS + 4], state[S_BIAS + 5], worth)
    state[S_NTARES] += 1.0
    state[S_MOVED] = 0.0
    for j in range(3):
        state[S_ABIAS + j] = 0.0
        state[S_ATILT + j] = 0.0


@njit(cache=True, nogil=True, _nrt=False)
def _absorbed_tilt(state, E1):
    """ATILT: what a tilt levelled on the mean specific force took in of the accelerometer's
    bias ABIAS, the horizontal part of E1 ABIAS (m/s^2, world)."""
    ax, ay, _ = mat_vec(E1, state[S_ABIAS], state[S_ABIAS + 1], state[S_ABIAS + 2])
    state[S_ATILT], state[S_ATILT + 1], state[S_ATILT + 2] = ax, ay, 0.0


@njit(cache=True, nogil=True, _nrt=False)
def _retare(state, params, E1, E2, M, fm, A1, A2):
    """A re-tare (a still of n_min after motion): each frame's tilt from the still's mean
    specific force (heading kept) and the gyro biases from the same samples' mean rates (within
    ZARU_MAX); aided, the attitude anchored on them. M (3, 3), fm (3,) scratch."""
    aided = params[P_AIDED] != 0.0
    ap = params[P_ATT:P_ATT + _att.P_SIZE]
    rate = params[P_RATE]
    sn = state[S_SCOUNT]
    for j in range(3):
        fm[j] = state[S_SSUM + j] / sn
    level(E1, fm, M)
    _absorbed_tilt(state, E1)
    for j in range(3):
        fm[j] = state[S_SSUM + 3 + j] / sn
    level(E2, fm, M)
    # the gyro biases too, from the same samples (the rates are zero at rest)
    for s in range(2):
        q = 0.0
        for j in range(3):
            d = state[S_SSUM + 6 + 3 * s + j] / sn - state[S_BIAS + 3 * s + j]
            q += d * d
        if q < ZARU_MAX * ZARU_MAX:
            for j in range(3):
                state[S_BIAS + 3 * s + j] = state[S_SSUM + 6 + 3 * s + j] / sn
    if aided:   # anchored on the re-tare's tilt and biases
        _att.anchor(A1, ap, 1.0 / rate, state[S_BIAS], state[S_BIAS + 1], state[S_BIAS + 2])
        _att.anchor(A2, ap, 1.0 / rate, state[S_BIAS + 3], state[S_BIAS + 4], state[S_BIAS + 5])
    state[S_MOVED] = 0.0
    state[S_NRETARE] += 1.0


@njit(cache=True, nogil=True, inline='always')
def _position(state, gyro, acc, k, E1, h, fixed, tared_now, was_zupt, zupt, nwin, L1, d1,
              params):
    """The upper-arm sensor's position: fixed shoulder, from E1; else the trapezoid rule on its
    world acceleration (the velocity held at zero in a zupt, restarted from the window's
    acceleration when one ends; zero at the tare), or, while the shoulder is held, the arm
    turning about it (the module's doc)."""
    ax, ay, az = mat_vec(E1, acc[k, 0, 0] - state[S_ABIAS], acc[k, 0, 1] - state[S_ABIAS + 1],
                         acc[k, 0, 2] - state[S_ABIAS + 2])
    ax += state[S_ATILT]
    ay += state[S_ATILT + 1]
    az -= G
    if fixed:
        u0, u1, u2 = mat_vec(E1, L1[0], L1[1], L1[2])
        state[S_POS], state[S_POS + 1], state[S_POS + 2] = d1 * u0, d1 * u1, d1 * u2
    elif tared_now:
        for j in range(3):
            state[S_POS + j] = 0.0
            state[S_VEL + j] = 0.0
            state[S_PINT + j] = 0.0
            state[S_VINT + j] = 0.0
            state[S_VSH + j] = 0.0
            state[S_VSH2 + j] = 0.0
            state[S_ARMV + j] = 0.0
        state[S_SHELD] = 0.0
        state[S_SHT] = 0.0
    else:
        hh = 0.5 * h
        shacc = params[P_SHACC]
        held_now = False   # this sample's position is the arm turning about the shoulder
        va0 = va1 = va2 = r0 = r1 = r2 = 0.0
        if shacc > 0.0:
            # the arm (m) and its turning velocity d1 E1 (w x L1), and what the shoulder gathers
            l0, l1_, l2 = d1 * L1[0], d1 * L1[1], d1 * L1[2]
            c0, c1, c2 = cross(gyro[k, 0, 0] - state[S_BIAS], gyro[k, 0, 1] - state[S_BIAS + 1],
                               gyro[k, 0, 2] - state[S_BIAS + 2], l0, l1_, l2)
            va0, va1, va2 = mat_vec(E1, c0, c1, c2)
            r0, r1, r2 = mat_vec(E1, l0, l1_, l2)
            dec, dec2 = params[P_SHDECAY], params[P_SHDECAY + 1]
            q = 0.0
            for j, (a, va) in enumerate(((ax, va0), (ay, va1), (az, va2))):
                da = h * a - (va - state[S_ARMV + j])
                vs = dec * state[S_VSH + j] + da
                state[S_VSH + j] = vs
                state[S_VSH2 + j] = dec2 * state[S_VSH2 + j] + da
                state[S_ARMV + j] = va
                q += vs * vs
            moving = q >= (shacc * params[P_SHTAU]) ** 2
            state[S_SHT] = 0.0 if zupt else state[S_SHT] + h
            if state[S_SHELD] != 0.0 and not zupt:
                if moving:   # integrated from here on
                    state[S_SHELD] = 0.0
                    if state[S_SHT] > SHOULDER_TRUST_S:   # from where the shoulder got to
                        for j, (r, va) in enumerate(((r0, va0), (r1, va1), (r2, va2))):
                            state[S_PINT + j] = state[S_SHREF + j] + r
                            state[S_VINT + j] = va + state[S_VSH2 + j]
                else:
                    held_now = True
        # the double integral (in the background while the shoulder is held)
        if was_zupt and not zupt:
            # leaving a still: the motion may have begun within the window
            rb = S_RING + RING_STRIDE * ((int(state[S_RI]) + nwin - 1) % nwin) + 12
            for j in range(3):
                state[S_VINT + j] = h * (state[S_RSUM + 12 + j] - state[rb + j])
        for j, a in enumerate((ax, ay, az)):
            v0 = state[S_VINT + j]
            v1 = 0.0 if zupt else v0 + hh * (state[S_ACC + j] + a)
            state[S_PINT + j] += hh * (v0 + v1)
            state[S_VINT + j] = v1
        if shacc > 0.0 and zupt and not was_zupt and state[S_SHELD] != 0.0:
            for j, r in enumerate((r0, r1, r2)):   # the held motion ends held
                state[S_PINT + j] = state[S_SHREF + j] + r
        for j, (r, va) in enumerate(((r0, va0), (r1, va1), (r2, va2))):
            if held_now:
                state[S_POS + j] = state[S_SHREF + j] + r
                state[S_VEL + j] = va
            else:
                state[S_POS + j] = state[S_PINT + j]
                state[S_VEL + j] = state[S_VINT + j]
        if shacc > 0.0 and zupt:   # the shoulder where the arm rests
            state[S_SHELD] = 1.0
            for j, r in enumerate((r0, r1, r2)):
                state[S_SHREF + j] = state[S_POS + j] - r
    state[S_ACC] = ax
    state[S_ACC + 1] = ay
    state[S_ACC + 2] = az


@njit(cache=True, nogil=True, _nrt=False)
def _joints(out, k, j, p, u, f, l1, l2, d1):
    """Component j of pose row k's positions: the sensor p, shoulder, elbow, wrist (u, f the
    links' unit vectors' component j)."""
    out[k, C_SENSOR1 + j] = p
    sh = p - d1 * u
    out[k, C_SHOULDER + j] = sh
    out[k, C_ELBOW_POS + j] = sh + l1 * u
    out[k, C_WRIST + j] = sh + l1 * u + l2 * f


@njit(cache=True, nogil=True, inline='always')
def _write_pose(out, k, E1, E2, E12, L1, L2, e1, state, l1, l2, d1, arm, invalid):
    """Orientations (nan if ``invalid``), frame matrices and, with ``arm``, the link vectors,
    positions and elbow angle of pose row k of out (else nan). E12 (2, 3, 3): E1, E2 (the
    columns q1, q2 and E1, E2 are adjacent)."""
    for s in range(2):
        q = C_Q1 + 4 * s
        if invalid:
            for c in range(4):
                out[k, q + c] = np.nan
        else:
            out[k, q], out[k, q + 1], out[k, q + 2], out[k, q + 3] = quaternion(E12[s])
        for i in range(3):
            for j in range(3):
                out[k, C_E1 + 9 * s + 3 * i + j] = E12[s, i, j]
    if not arm:
        for c in C_ARM:
            out[k, c] = np.nan
        return
    u0, u1, u2 = mat_vec(E1, L1[0], L1[1], L1[2])
    f0, f1, f2 = mat_vec(E2, L2[0], L2[1], L2[2])
    x0, x1, x2 = mat_vec(E1, e1[0], e1[1], e1[2])
    c0, c1, c2 = cross(u0, u1, u2, f0, f1, f2)
    ang = math.degrees(math.atan2(math.sqrt(dot(c0, c1, c2, c0, c1, c2)),
                                  dot(u0, u1, u2, f0, f1, f2)))
    out[k, C_ELBOW] = ang if dot(c0, c1, c2, x0, x1, x2) >= 0.0 else -ang
    if l1 != l1:   # links unknown (nan lengths): L1, L2 are only the elbow's reference
        u0 = u1 = u2 = f0 = f1 = f2 = np.nan
    out[k, C_UPPER], out[k, C_UPPER + 1], out[k, C_UPPER + 2] = u0, u1, u2
    out[k, C_FORE], out[k, C_FORE + 1], out[k, C_FORE + 2] = f0, f1, f2
    for j, (u, f) in enumerate(((u0, f0), (u1, f1), (u2, f2))):
        _joints(out, k, j, state[S_POS + j], u, f, l1, l2, d1)


@njit(cache=True, nogil=True, _nrt=False)
def integrate(t, dseq, gyro, acc, part_flags, params, state, out):
    """Run the estimator over one block, in place on ``state``, writing ``out``.

    t (n,) s; dseq (n,) int64 samples since the previous one (1; k after k-1 missing); gyro (n, 2, 3)
    rad/s and acc (n, 2, 3) m/s^2 in each sensor's frame; part_flags (n, 2) uint16 (armcapd.flags);
    params, state as documented above; out (n, pose.WIDTH) float64 pose rows (nan before the tare),
    written in place (nothing is returned: see the module's note on reference counting).
    A sample with a non-finite value is skipped like a missing one (INVALID; its period joins the
    next step) and restarts the still detection.
    """
    n = t.shape[0]
    rate = params[P_RATE]
    gthr2 = params[P_GYRO] * params[P_GYRO]
    athr = params[P_ACC]
    nwin = int(params[P_NWIN])
    half = nwin // 2
    nmin = params[P_NMIN]
    nzupt = params[P_NZUPT]
    nhold = params[P_NHOLD]
    ntare = params[P_NTARE]
    retare_on = params[P_RETARE] != 0.0
    l1, l2, d1 = params[P_LEN1], params[P_LEN2], params[P_D1]
    e1 = params[P_E1:P_E1 + 3]
    L1 = params[P_L1:P_L1 + 3]
    L2 = params[P_L2:P_L2 + 3]
    arm = params[P_ARM] != 0.0
    fixed = params[P_ARM] == ARM_FIXED_SHOULDER
    aided = params[P_AIDED] != 0.0
    ap = params[P_ATT:P_ATT + _att.P_SIZE]
    A1 = state[S_ATT1:S_ATT1 + _att.S_SIZE]
    A2 = state[S_ATT2:S_ATT2 + _att.S_SIZE]
    hgp = params[P_HINGE:P_HINGE + _hg.HP_SIZE]
    hgs = state[S_HINGE:S_HINGE + _hg.HS_SIZE]
    held = hgp[_hg.HP_ON] != 0.0
    F1 = state[S_E1:S_E1 + 9]
    F2 = state[S_E2:S_E2 + 9]
    E1 = F1.reshape((3, 3))
    E2 = F2.reshape((3, 3))
    F12 = state[S_E1:S_E1 + 18].reshape((2, 9))   # both frames (E2 follows E1)
    E12 = F12.reshape((2, 3, 3))
    A12 = state[S_ATT1:S_ATT1 + 2 * _att.S_SIZE].reshape((2, _att.S_SIZE))   # ATT2 follows ATT1
    M = state[S_TMP:S_TMP + 9].reshape((3, 3))
    wv = state[S_TMP + 9:S_TMP + 12]
    fv = state[S_TMP + 12:S_TMP + 15]
    fm = state[S_TMP + 24:S_TMP + 27]
    f1 = state[S_TMP + 27:S_TMP + 30]
    f2 = state[S_TMP + 30:S_TMP + 33]
    rv = state[S_TMP + 33:S_TMP + 39]   # both sensors' rotation vectors of this step, rad (hinge.hold zeroes them)
    h1 = 1.0 / rate          # the nominal step and what the integrator derives from it
    terms1 = magnus_terms(h1)
    ih1 = 1.0 / h1
    iden1 = 1.0 / (h1 + h1)
    for k in range(n):
        fl = _sample_flags(part_flags, dseq, k)
        ds = dseq[k]
        state[S_NSAMP] += 1.0
        finite = _finite(gyro, acc, k)
        tare = int(state[S_TARE])
        still = False
        tared_now = False
        was_zupt = zupt = False
        pend = ds + state[S_PEND]
        h = h1 if pend == 1.0 else pend / rate
        if not finite:
            fl |= INVALID
            _skip(state, ds)
            if tare == TARE_RUNNING:
                tare = TARE_NONE
        else:
            state[S_PEND] = 0.0
            tared = tare == TARE_DONE
            _ring(state, gyro, acc, k, E1, tared, nwin, half)
            still = _still(state, gyro, k, tared, nwin, half, gthr2, athr)
            _orientation(state, gyro, acc, k, h, tared, aided, E12, F12, A12, ap, M, rv,
                         wv, fv, h1, terms1, ih1, iden1)
            was_zupt, zupt = _still_count(state, gyro, acc, k, still, nwin, nmin, ntare, nzupt, nhold)
            tare = _tare(state, gyro, acc, k, still, tare, nwin, gthr2, athr)
            if tare == TARE_RUNNING and state[S_TAREN] >= ntare:
                _tare_done(state, params, E1, E2, f1, f2, ap, A1, A2)
                tare = TARE_DONE
                tared_now = True
        state[S_TARE] = tare
        if tare == TARE_DONE and not still and not fixed:   # revised once the motion is corrected
            state[S_PERSIST] = float(int(state[S_PERSIST]) | PROVISIONAL)
        fl |= int(state[S_PERSIST])
        if still:
            fl |= STILL
        if tare == TARE_NONE:
            fl |= NO_TARE
        elif tare == TARE_RUNNING:
            fl |= IN_TARE
        if tare != TARE_DONE:
            for c in range(WIDTH):
                out[k, c] = np.nan
            out[k, C_T] = t[k]
            out[k, C_FLAGS] = fl
            continue
        out[k, C_T] = t[k]
        if finite:
            if still and retare_on and state[S_MOVED] != 0.0 and state[S_STILLN] >= nmin:
                _retare(state, params, E1, E2, M, fm, A1, A2)
                fl |= RETARE
            _position(state, gyro, acc, k, E1, h, fixed, tared_now, was_zupt, zupt, nwin, L1, d1,
                      params)
            _hg.hold(F1, F2, rv, gyro[k], acc[k], state[S_BIAS:S_BIAS + 6], h, hgp, hgs,
                     state[S_NTARES])
        _write_pose(out, k, E1, E2, E12, L1, L2, e1, state, l1, l2, d1, arm, fl & INVALID)
        if held:
            out[k, C_ELBOW] = _hg.elbow_deg(hgp, hgs)
        out[k, C_FLAGS] = fl


def warm():
    """Compile (or load from the on-disk cache) and run the kernel once on a tiny input."""
    params = make_params(1000.0, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6, 0.3,
                         6.0, 0.05, 0.002, 0.003, 0.003, True)
    n = 8
    acc = np.zeros((n, 2, 3))
    acc[:, :, 2] = G
    state = new_state(params)
    integrate(np.arange(n) / 1000.0, np.ones(n, np.int64), np.zeros((n, 2, 3)), acc,
              np.zeros((n, 2), np.uint16), params, state, np.empty((n, WIDTH)))
