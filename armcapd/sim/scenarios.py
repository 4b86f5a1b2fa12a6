"""The scenarios: sensor mounts, the calibration protocol and the throws, as smooth motions.

Every session follows the protocol, then throws (times for the ``paper`` pace; each phase's
exact bounds are in ``Session.info["windows"]`` and ``["phases"]``):

1. still, hanging: arm straight down, elbow extended (4 s; the estimator tares here, at t = 0);
2. shoulder rotation with the elbow locked (10 s of three incommensurate oscillations of the
   shoulder about z, y and x, peaks ~120-170 deg/s per axis: every axis of both sensors excited);
   in ``arbitrary`` the elbow first flexes to 30 deg, is held there during the rotation, then
   extends back (the ramps lie outside the ``locked_elbow`` window);
3. still (2 s);
4. elbow flexion and extension, shoulder still: four cycles 0 -> ~100 deg -> 0, 2 s each
   (the first movement away from the extended pose is flexion);
5. still (2 s);
6. three throws, 2 s still between them: pull the arm back (toward -x) and up while the elbow
   flexes, swing it forward over the top (the hand moving +x) while the elbow extends, follow
   through down in front back to hanging; the shoulder lunges forward and sideways and dips
   meanwhile (several axes of every position move >= 10 cm), ending displaced (the last throw
   also ends turned 10 deg about the vertical);
7. final still (4 s).

``long`` puts between 5. and 6. ``free_s`` seconds of continuous arbitrary motion (phase
``free``), no stills: each shoulder angle a sum of two sinusoids of incommensurate frequencies
(0.1-0.45 Hz, 10-40 deg), the elbow flexed to ~60 deg and swinging 0-120 deg the same way
(never hyperextended), the shoulder's position wandering by a few cm; all faded in and out over
2 s. Each term is one closed-form sinusoid over the whole phase, so a long session costs no more
per sample to synthesize than a short one.

Paces (peaks at the forearm sensor over seeds): ``paper``, a few hundred deg/s (forearm
~650-710 deg/s and ~4.3-5 g, upper arm ~340-390 deg/s); ``fast``, pitching-like (forearm
~3000-3300 deg/s and ~80-95 g, upper arm ~1450-1650 deg/s and ~20-26 g), far past the
low-range parts but within the high-range ones (< 3100 deg/s and < 80 g on any axis);
``pitch``, the ``fast`` throw with a sharper elbow extension and the upper arm twisting about
its link (humeral rotation: 160 deg +-4 % outward in the wind-up, back in 50 ms centred 85 % into
the forward swing, the elbow extended by then): both sensors ~7050-7250 deg/s (the twist
shows ~6600-6800 deg/s on the sensors' x axes, beyond the high-range gyroscopes' converter
rails near 5000 deg/s for ~15 ms per throw), forearm ~88-90 g (~65 g on an axis), upper arm
~25 g.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arm import MOUNT0, Arm, mount_about_normal, random_rotation
from .motion import Bump, Osc, Step

D = np.pi / 180.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    mounts: str = "paper"        # "paper": both turned mount_deg about their normal; "arbitrary"
    mount_deg: float = 20.0
    locked_deg: float = 0.0      # the elbow angle held during the shoulder rotation
    pace: str = "paper"          # of the throws: "paper" | "fast"
    error_factor: float = 1.0    # multiplies every part error and the noise
    throws: int = 3
    free_s: float = 0.0          # continuous arbitrary arm motion after the protocol, s


CATALOG = {s.name: s for s in [
    Scenario("paper", "the paper's rig: both sensors turned 20 deg about their normal, "
             "throws at the paper's pace (a few hundred deg/s)"),
    Scenario("arbitrary", "arbitrary 3D mounts of both sensors, the elbow locked at 30 deg "
             "during the shoulder rotation, the paper's pace", mounts="arbitrary", locked_deg=30.0),
    Scenario("fast", "the paper's mounts, pitching-speed throws (forearm ~3000 deg/s, "
             "~90 g): far past the low-range parts", pace="fast"),
    Scenario("rough", "the paper's rig and pace with noisier parts: every error and the "
             "noise doubled", error_factor=2.0),
    Scenario("long", "the paper's rig: the protocol, then 10 minutes of continuous arbitrary "
             "arm motion (shoulder, elbow and shoulder position all moving, no stills), one "
             "throw", throws=1, free_s=600.0),
    Scenario("pitch", "the paper's mounts, pitches: the fast throws with the upper arm twisting "
             "(humeral rotation, elbow nearly extended) to ~7000 deg/s near release, past the "
             "high-range gyroscopes' rails; forearm ~60-100 g", pace="pitch"),
]}

#: scenario name -> one-line description (for --help).
SCENARIOS = {name: s.description for name, s in CATALOG.items()}


@dataclass(frozen=True)
class Pace:
    """A throw's timing (s) and amplitudes (deg); ``_add_throw`` says how they combine."""

    wind: float        # pull back and up
    hold: float        # pause at the top of the wind-up
    forward: float     # the forward swing over the top
    follow: float      # follow-through down to hanging (overlaps the swing's end)
    q2_top: float      # shoulder angle about y at the wind-up's top (+ = arm back)
    q2_release: float  # ... at the end of the main forward swing
    elbow_flex: float  # elbow flexion during the wind-up
    ext_start: float   # elbow extension starts this fraction into the forward swing
    ext_time: float    # ... and lasts this long
    twist: float = 0.0       # humeral rotation: external in the wind-up, back internally near release
    twist_at: float = 0.0    # the internal rotation's middle, this fraction into the forward swing
    twist_time: float = 0.0  # ... and its duration, s


PACES = {
    "paper": Pace(wind=1.2, hold=0.15, forward=0.9, follow=1.3, q2_top=140.0, q2_release=280.0,
                  elbow_flex=100.0, ext_start=0.35, ext_time=0.55),
    "fast": Pace(wind=1.0, hold=0.10, forward=0.2, follow=1.0, q2_top=150.0, q2_release=285.0,
                 elbow_flex=100.0, ext_start=0.45, ext_time=0.1),
    "pitch": Pace(wind=1.0, hold=0.10, forward=0.2, follow=1.0, q2_top=150.0, q2_release=285.0,
                  elbow_flex=100.0, ext_start=0.35, ext_time=0.07, twist=160.0, twist_at=0.85,
                  twist_time=0.05),
}


def mounts(scenario: Scenario, rng):
    """The two mounts (sensor -> segment rotations)."""
    if scenario.mounts == "paper":
        M = mount_about_normal(scenario.mount_deg)
        return M, M.copy()
    # arbitrary 3D: the aligned mount turned 50-140 deg about a random axis, per sensor
    return tuple(MOUNT0 @ random_rotation(rng, rng.uniform(50.0, 140.0)) for _ in range(2))


def _rotation(m, what):
    m = np.array(m, dtype=float)
    if m.shape != (3, 3) or np.abs(m.T @ m - np.eye(3)).max() > 1e-6 or np.linalg.det(m) < 0:
        raise ValueError(f"{what}: expected a 3x3 rotation matrix (sensor axes as columns)")
    u, _, vt = np.linalg.svd(m)
    return u @ vt


def build(scenario: Scenario, config, rng, mount_override=None):
    """The arm and its motion for ``scenario``: (Arm, phases, locked_rad); phases is a list of
    (kind, t_start, t_end) covering the session, in order. ``mount_override``: the two mounts
    (3x3 sensor -> segment rotations) instead of the scenario's."""
    up, fore = config.sensors["upper_arm"], config.sensors["forearm"]
    if mount_override is None:
        M1, M2 = mounts(scenario, rng)
    else:
        M1, M2 = (_rotation(m, f"mount {i + 1}") for i, m in enumerate(mount_override))
    arm = Arm(up.link_length_m, up.sensor_distance_m, fore.link_length_m, fore.sensor_distance_m,
              M1, M2)
    q1, q2, q3 = arm.shoulder_angles
    el = arm.elbow
    # origin: the upper-arm sensor at the tare (the shoulder above it)
    arm.shoulder_pos[2].value0 = up.sensor_distance_m
    phases = []
    locked = scenario.locked_deg * D

    def vary(x, rel=0.08):
        return x * rng.uniform(1.0 - rel, 1.0 + rel)

    t = 4.0
    phases.append(("static_hanging", 0.0, t))

    # -- shoulder rotation, elbow locked ----------------------------------------------------
    if locked:
        el.add(Step(t, t + 1.0, locked))
        phases.append(("elbow_to_lock", t, t + 1.5))
        t += 1.5
    T = 10.0
    for sig, amp, f in ((q1, 50.0, 0.27), (q2, 40.0, 0.37), (q3, 30.0, 0.49)):
        sig.add(Osc(t, t + T, vary(amp) * D, vary(f, 0.05), rng.uniform(0, 2 * np.pi), ramp=1.0))
    phases.append(("locked_elbow", t, t + T))
    t += T
    if locked:
        el.add(Step(t + 0.5, t + 1.5, -locked))
        phases.append(("elbow_from_lock", t, t + 1.5))
        t += 1.5
    phases.append(("still", t, t + 2.0))
    t += 2.0

    # -- elbow flexion and extension, shoulder still -------------------------------------------
    cycles = 4
    for _ in range(cycles):
        el.add(Bump(t, t + 2.0, vary(100.0, 0.1) * D))
        t += 2.0
    phases.append(("elbow_flexion", t - 2.0 * cycles, t))
    phases.append(("still", t, t + 2.0))
    t += 2.0

    # -- continuous arbitrary motion -----------------------------------------------------------
    if scenario.free_s:
        end = _add_free(arm, t, scenario.free_s, rng)
        phases.append(("free", t, end))
        phases.append(("still", end, end + 2.0))
        t = end + 2.0

    # -- throws ---------------------------------------------------------------------------------
    pace = PACES[scenario.pace]
    for k in range(scenario.throws):
        end = _add_throw(arm, t, pace, rng, last=(k == scenario.throws - 1))
        phases.append(("throw", t, end))
        t = end
        if k < scenario.throws - 1:
            phases.append(("still", t, t + 2.0))
            t += 2.0
    phases.append(("final_still", t, t + 4.0))
    return arm, phases, locked


def _add_free(arm: Arm, t0: float, T: float, rng) -> float:
    """Add ``T`` s of continuous arbitrary motion from t0 (hanging, still); returns when it has
    ended (hanging and still again)."""
    q1, q2, q3 = arm.shoulder_angles
    r = 2.0  # fade in / out, s

    def osc(sig, amp_deg, f):
        sig.add(Osc(t0, t0 + T, rng.uniform(0.8, 1.2) * amp_deg * D, f * rng.uniform(0.95, 1.05),
                    rng.uniform(0, 2 * np.pi), ramp=r))

    for sig, (a1, f1), (a2, f2) in ((q1, (40.0, 0.11), (20.0, 0.29)),
                                    (q2, (35.0, 0.13), (20.0, 0.37)),
                                    (q3, (25.0, 0.17), (10.0, 0.41))):
        osc(sig, a1, f1)
        osc(sig, a2, f2)
    el = arm.elbow
    el.add(Step(t0, t0 + r, 60.0 * D), Step(t0 + T - r, t0 + T, -60.0 * D))
    osc(el, 38.0, 0.21)   # 60 +- (38 + 10) * 1.2 deg at most: 2.4-117.6 deg
    osc(el, 10.0, 0.53)
    for sig, f in zip(arm.shoulder_pos, (0.07, 0.09, 0.05)):
        sig.add(Osc(t0, t0 + T, 0.04, f * rng.uniform(0.95, 1.05), rng.uniform(0, 2 * np.pi), ramp=r))
    return t0 + T


def _add_throw(arm: Arm, t0: float, p: Pace, rng, last=False) -> float:
    """Add one throw starting at t0 (from hanging, still) and return when it has ended (still
    again, hanging, the shoulder displaced)."""
    q1, q2, q3 = arm.shoulder_angles
    el = arm.elbow
    px, py, pz = arm.shoulder_pos

    def v(x, rel=0.04):
        return x * rng.uniform(1.0 - rel, 1.0 + rel)

    ta = t0 + p.wind + p.hold              # the forward swing starts
    tb = ta + p.forward                     # ... and its main part ends
    tf = ta + 0.6 * p.forward               # the follow-through starts (overlapping)
    te = tf + p.follow                      # everything at rest again
    top, rel = v(p.q2_top), v(p.q2_release)
    # shoulder about y: back and up (+), over the top, down in front: one full turn
    q2.add(Step(t0, t0 + p.wind, top * D), Step(ta, tb, (rel - top) * D),
           Step(tf, te, (360.0 - rel) * D))
    # elbow: flex in the wind-up, extend hard near the release
    flex = v(p.elbow_flex)
    ext0 = ta + p.ext_start * p.forward
    el.add(Step(t0 + 0.25 * p.wind, t0 + p.wind, flex * D), Step(ext0, ext0 + p.ext_time, -flex * D))
    if p.twist:
        # humeral rotation: out (external) in the wind-up, back hard near release
        tw, tm = v(p.twist), ta + p.twist_at * p.forward
        arm.humeral.add(Step(t0 + 0.25 * p.wind, t0 + p.wind, tw * D),
                        Step(tm - 0.5 * p.twist_time, tm + 0.5 * p.twist_time, -tw * D))
    # shoulder about z (turn back, then forward) and about x (sideways), back to 0 (the last
    # throw ends turned by 10 deg about the vertical)
    yaw_back, yaw_fwd = v(-25.0, 0.1), v(40.0, 0.1)
    yaw_end = 10.0 if last else 0.0
    q1.add(Step(t0, t0 + p.wind, yaw_back * D), Step(ta, tb, yaw_fwd * D),
           Step(tf, te, (yaw_end - yaw_back - yaw_fwd) * D))
    ab1, ab2 = v(18.0, 0.1), v(-30.0, 0.1)
    q3.add(Step(t0, t0 + p.wind, ab1 * D), Step(ta, tb, ab2 * D), Step(tf, te, -(ab1 + ab2) * D))
    # the shoulder: lunge forward and to the side, dip, recover part of it
    lx, ly = v(0.30, 0.1), v(0.12, 0.1)
    px.add(Step(ta - 0.4, tb + 0.3, lx), Step(tb + 0.3, te, -0.4 * lx))
    py.add(Step(t0, tb + 0.3, ly), Step(tb + 0.3, te, -0.3 * ly))
    pz.add(Bump(ta - 0.4, te, v(-0.10, 0.1)))
    return te
