"""How far past the rails the reconstruction through a clip holds: the pitch scenario's humeral
twist swept in peak rate, the error after each clip and over each throw, with and without it.

    .venv/bin/python scripts/bench_clip.py [--twists 110 130 160 200 240 280] [--seed 0]

Per twist (the internal rotation's amplitude, deg, over the pitch pace's 50 ms: peak rate
~ 2.19 x twist / 0.05 s; the ``pitch`` scenario's is 160 deg, ~7000 deg/s) the ``pitch`` session
of the seed is synthesized with that twist (the same parts, protocol and throws otherwise); the calibration is fitted once, from the protocol
(the session cut before its first throw: what the whole session's calibration does is
``bench_accuracy``'s). Figures per twist, worst over the three throws and both sensors:

- clip: the longest run of samples fusion flagged gyro-saturated (ms), the true peak rate on
  the fused axis that clipped (deg/s) and how far that is past the high-range part's rails
  (``depth``, deg/s past ~5000);
- after: the rotation integrated from the rates from just before the clip to its catch-up
  sample against the truth's (deg), with the reconstruction and without;
- pose: ``process`` over each throw's trial with the final position (elbow RMS, upper and
  forearm vectors' RMS after the yaw fit, position RMS; and the position RMS without it), with
  and without.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_accuracy as B  # noqa: E402

RAIL_DPS = 5000.0   # the high-range gyroscope meets the converter's rails near this (shipped wiring)


def rotation(gyro, dt):
    R = np.eye(3)
    for w in gyro:
        v = w * dt
        th = np.linalg.norm(v)
        if th > 0:
            K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
            R = R @ (np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K)
    return R


def angle(A, B_):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B_) - 1) / 2, -1.0, 1.0))))


def session(twist, seed):
    """The ``pitch`` session of ``seed`` (its parts, protocol and throws) with the twist's
    amplitude replaced (this process's copy of the pace table, restored after)."""
    from armcapd.sim import scenarios as scn
    from armcapd.sim import synthesize

    pace = scn.PACES["pitch"]
    scn.PACES["pitch"] = dataclasses.replace(pace, twist=float(twist))
    try:
        return synthesize("pitch", seed)
    finally:
        scn.PACES["pitch"] = pace


def calibrate(s):
    from armcapd.estimate import fit
    from armcapd.estimate.calibration import Calibration

    first = s.info["windows"]["throws"][0][0]
    r = fit.calibrate(s.config, s.counts[:int((first - 0.5) * s.rate_hz)])
    return Calibration(r.E12, r.e1, r.e2, r.L1, r.L2, r.quality, r.matching.to_dict(),
                       r.corrections.to_dict())


def measure(s, cal, work):
    from armcapd import config as _config
    from armcapd import dumps
    from armcapd import flags
    from armcapd import reconstruct
    from armcapd.daemon import make_fusion
    from armcapd import offline
    from armcapd.sim.session import write_session

    cfg_on = s.config
    cfg_off = _config.from_dict({**cfg_on.raw, "fusion": {**cfg_on.raw.get("fusion", {}),
                                                          "reconstruct": False}}, cfg_on.path)
    held = make_fusion(cfg_on, cal).convert(s.counts)
    got = make_fusion(cfg_on, cal).step(s.counts)
    true = s.truth["gyro"]
    dt = 1.0 / s.rate_hz
    out = {"clip_ms": 0.0, "peak_dps": 0.0, "after_on": 0.0, "after_off": 0.0, "unrecon": 0}
    for i in range(2):
        sat = (held.flags[:, i] & flags.GYRO_HIGH_SAT) != 0
        idx = np.flatnonzero(sat)
        out["unrecon"] += int(((got.flags[:, i] & flags.GYRO_HIGH_SAT) != 0).sum())
        for r in (np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []):
            out["clip_ms"] = max(out["clip_ms"], 1000.0 * len(r) * dt)
            out["peak_dps"] = max(out["peak_dps"], float(np.degrees(np.abs(true[r, i]).max())))
            span = slice(r[0] - 5, r[-1] + reconstruct.POST + 1)
            Rt = rotation(true[span, i], dt)
            out["after_on"] = max(out["after_on"], angle(rotation(got.gyro[span, i], dt), Rt))
            out["after_off"] = max(out["after_off"], angle(rotation(held.gyro[span, i], dt), Rt))
    paths = write_session(s, Path(work), overwrite=True)
    dump = dumps.read(paths["dump"], config=cfg_on)
    truth = {k: v for k, v in s.truth.items()}
    truth["t"] = s.t
    for lab, cfg in (("on", cfg_on), ("off", cfg_off)):
        worst = {"elbow": 0.0, "upper": 0.0, "fore": 0.0, "pos_final": 0.0, "pos_free": 0.0}
        for name, (a, b) in B.spans(s.info).items():
            if name == "session":
                continue
            free = B.compare(offline.process(dump, cfg, cal, a, b).rows, truth)
            fin = B.compare(offline.process(dump, cfg, cal, a, b, free["final_displacement"]).rows,
                            truth)
            for k, v in (("elbow", fin["elbow_rms_deg"]), ("upper", fin["upper_rms_deg"]),
                         ("fore", fin["fore_rms_deg"]), ("pos_final", fin["pos_rms_cm"]),
                         ("pos_free", free["pos_rms_cm"])):
                worst[k] = max(worst[k], v)
        out[lab] = worst
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--twists", nargs="+", type=float, default=[110, 130, 160, 200, 240, 280])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cal = None
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for tw in args.twists:
            s = session(tw, args.seed)
            if cal is None:   # the protocol is the same for every twist: one calibration
                cal = calibrate(s)
            m = measure(s, cal, work)
            rows.append((tw, m))
            print(f"twist {tw:g} deg: {m}", file=sys.stderr, flush=True)
    print("\n| twist (deg) | clip (ms) | peak (deg/s) | depth (deg/s past rails) | after, with (deg) "
          "| after, without (deg) | elbow with / without (deg) | upper with / without (deg) "
          "| fore with / without (deg) | pos final with / without (cm) | pos free with / without "
          "(cm) | samples left INVALID |")
    print("| --- |" + " --- |" * 11)
    for tw, m in rows:
        on, off = m["on"], m["off"]
        print(f"| {tw:g} | {m['clip_ms']:.0f} | {m['peak_dps']:.0f} | "
              f"{max(m['peak_dps'] - RAIL_DPS, 0):.0f} | {m['after_on']:.2f} | {m['after_off']:.2f} | "
              f"{on['elbow']:.2f} / {off['elbow']:.2f} | {on['upper']:.2f} / {off['upper']:.2f} | "
              f"{on['fore']:.2f} / {off['fore']:.2f} | {on['pos_final']:.2f} / {off['pos_final']:.2f} | "
              f"{on['pos_free']:.1f} / {off['pos_free']:.1f} | {m['unrecon']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
