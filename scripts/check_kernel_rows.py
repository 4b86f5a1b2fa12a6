"""The estimator kernel's pose rows against a saved set: a refactor of the kernel must not move them.

Runs ``kernels.integrate`` on the simulated scenarios' fused data (``Fusion.convert`` of the
session's counts: flags, saturations and all), with non-finite samples and gaps injected, for
strapdown and aided, calibrated (free and fixed shoulder) and orientation-only params, over
the whole array and cut into random blocks; ``--save FILE`` writes the rows and final states
(run it on the tree before the change), ``--against FILE`` compares with them: bit-identical
(nan where nan), except the quaternion columns q1, q2 within ``Q_TOL`` (see there), else the
largest difference per case (the state's scratch block ``TMP`` left out: no meaning between
calls).

Run: ``.venv/bin/python scripts/check_kernel_rows.py --save /tmp/rows_main.npz`` on the old tree,
``.venv/bin/python scripts/check_kernel_rows.py --against /tmp/rows_main.npz`` on the new one.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from armcapd.estimate import kernels
from armcapd.estimate.calibration import Calibration
from armcapd.fusion import Fusion
from armcapd import pose
from armcapd.pose import WIDTH
from armcapd.sim import synthesize

SCENARIOS = ("paper", "arbitrary", "fast", "rough", "seated", "pitch")


#: the pose rows' quaternion columns and how far they may move (unit quaternions: absolute is
#: relative): the kernel normalises them with one square root and one division since this
#: round (was two and seven), which moves their last bits (measured <= 3.4e-16); nothing else
#: reads them, so every other column and the state stay bit-identical
Q = np.r_[pose.Q1, pose.Q2]
Q_TOL = 1e-14


def _q_only(a, b):
    """Rows a, b identical (nan where nan) but for the q columns, which are within Q_TOL."""
    rest = np.ones(a.shape[1], bool)
    rest[Q] = False
    return (np.array_equal(a[:, rest], b[:, rest], equal_nan=True)
            and np.array_equal(np.isnan(a[:, Q]), np.isnan(b[:, Q]))
            and np.nanmax(np.abs(a[:, Q] - b[:, Q]), initial=0.0) <= Q_TOL)


def inputs(name):
    """(t, dseq, gyro, acc, flags, session) of a scenario's fused data, samples dropped (gaps)
    and values made nan at fixed places."""
    s = synthesize(name, 0)
    f = Fusion(s.config).convert(s.counts)
    n = len(f.gyro)
    rng = np.random.default_rng(1)
    gyro, acc, fl = f.gyro.copy(), f.acc.copy(), f.flags.copy()
    for k in rng.integers(n // 4, n, 5):
        gyro[k, rng.integers(2), rng.integers(3)] = np.nan
    keep = np.ones(n, bool)
    for k in rng.integers(n // 4, n, 5):
        keep[k:k + int(rng.integers(1, 4))] = False
    seq = np.flatnonzero(keep)
    dseq = np.diff(seq, prepend=-1).astype(np.int64)
    t = seq / s.rate_hz
    return t, dseq, gyro[keep], acc[keep], fl[keep], s


def params_of(s, attitude, mode):
    c = s.info["calibration"]
    cal = Calibration(c["E12"], c["e1"], c["e2"], c["L1"], c["L2"])
    st = s.config.section("still")
    still = (st["gyro_dps"], st["acc_g"], st["window_s"], st["min_s"], st["tare_s"], st["retare"])
    if mode == "orientation":
        return kernels.orientation_params(s.config.rate_hz, *still, attitude=attitude)
    up, fore = s.config.sensors["upper_arm"], s.config.sensors["forearm"]
    return kernels.make_params(s.config.rate_hz, cal.e1, cal.e2, cal.L1, cal.L2, up.link_length_m,
                         fore.link_length_m, up.sensor_distance_m, *still, attitude=attitude,
                         fixed_shoulder=mode == "fixed")


def run(t, dseq, gyro, acc, fl, params, blocks):
    state = kernels.new_state(params)
    out = np.empty((len(t), WIDTH))
    a = 0
    for b in blocks:
        kernels.integrate(t[a:b], dseq[a:b], gyro[a:b], acc[a:b], fl[a:b], params, state, out[a:b])
        a = b
    return out, state


def cases():
    for name in SCENARIOS:
        t, dseq, gyro, acc, fl, s = inputs(name)
        n = len(t)
        cuts = np.cumsum(np.random.default_rng(2).integers(1, 60, n))
        cuts = np.append(cuts[cuts < n], n)
        for attitude in ("strapdown", "aided"):
            for mode in ("arm", "fixed", "orientation"):
                p = params_of(s, attitude, mode)
                whole, state = run(t, dseq, gyro, acc, fl, p, [n])
                yield f"{name}/{attitude}/{mode}/whole", whole, state
                if mode == "arm":
                    blocked, state = run(t, dseq, gyro, acc, fl, p, cuts)
                    yield f"{name}/{attitude}/{mode}/blocks", blocked, state


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="FILE")
    g.add_argument("--against", metavar="FILE")
    args = ap.parse_args(argv)
    if args.save:
        rows = {}
        for key, out, state in cases():
            rows[key + ":rows"] = out
            rows[key + ":state"] = state
            print(key, out.shape)
        np.savez_compressed(args.save, **rows)
        return 0
    ref = np.load(args.against)
    bad = q_moved = 0
    for key, out, state in cases():
        for what, a in (("rows", out), ("state", state)):
            b = ref[f"{key}:{what}"]
            if what == "state" and "TMP" in kernels.STATE.offsets:
                o = kernels.STATE.offsets["TMP"]   # scratch: no meaning between calls
                m = {r[0]: r[1] for r in kernels.STATE.rows}["TMP"]
                if len(b) == len(a):               # saved with its scratch
                    b = np.concatenate([b[:o], b[o + m:]])
                a = np.concatenate([a[:o], a[o + m:]])
            if a.shape != b.shape:
                print(f"{key} {what}: shape {a.shape} != {b.shape}")
                bad += 1
            elif np.array_equal(a, b, equal_nan=True):
                print(f"{key} {what}: identical")
            elif what == "rows" and _q_only(a, b):
                d = np.nanmax(np.abs(a[:, Q] - b[:, Q]))
                print(f"{key} {what}: identical but q1, q2 (max |diff| {d:.1e} <= {Q_TOL:g})")
                q_moved += 1
            else:
                same_nan = np.array_equal(np.isnan(a), np.isnan(b))
                d = np.nanmax(np.abs(a - b))
                print(f"{key} {what}: max |diff| {d:.3e}, nan where nan: {same_nan}")
                bad += 1
    if bad:
        print(f"{bad} differ")
    elif q_moved:
        print(f"all identical but q1, q2 on {q_moved} cases, within {Q_TOL:g}")
    else:
        print("all identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
