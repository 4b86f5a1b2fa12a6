"""A simulated Vicon take: the session's true markers seen from a lab frame, as a lab would record them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from armcapd.evaluate import nexus_csv
from armcapd.evaluate.align import rot_z
from armcapd.evaluate.take import DEFAULT_MARKERS


def synthesize(truth: dict, truth_rate_hz: float, *, rate_hz=120.0, seed=0, yaw_deg=30.0,
               shift_m=(1.2, -0.4, 1.0), offset_s=0.0237, noise_m=0.0005, occlusions=3,
               names=None) -> tuple[dict[str, np.ndarray], dict]:
    """A Vicon take of the ground truth's markers.

    truth: ``shoulder``, ``elbow``, ``wrist``, ``sensor1`` (n, 3) m in armcapd's world frame,
    sampled at ``truth_rate_hz`` from t = 0. The lab frame is ``p_lab = Rz(yaw_deg) p + shift_m``;
    frame k is the truth at ``offset_s + k / rate_hz`` (held before 0), up to the truth's end;
    Gaussian noise of ``noise_m`` per coordinate; ``occlusions``: that many gaps of 20-400 ms on
    random markers, or a list of ``(marker, start_s, duration_s)`` (start in take time).
    Returns (marker name (``names``: key -> name, default DEFAULT_MARKERS) -> (frames, 3) m,
    a JSON-able dict of the take's truth: these parameters and the occlusions made).
    """
    names = names or DEFAULT_MARKERS
    rng = np.random.default_rng(seed)
    n_truth = len(truth["shoulder"])
    t_truth = np.arange(n_truth) / truth_rate_hz
    t = offset_s + np.arange(int(np.floor((t_truth[-1] - offset_s) * rate_hz)) + 1) / rate_hz
    R = rot_z(yaw_deg)
    out = {}
    for key, name in names.items():
        p = np.stack([np.interp(t, t_truth, truth[key][:, i]) for i in range(3)], axis=1)
        out[name] = p @ R.T + np.asarray(shift_m) + rng.normal(0.0, noise_m, p.shape)
    if isinstance(occlusions, int):
        gaps = [(rng.choice(list(out)), rng.uniform(0.1, 0.9) * t[-1], rng.uniform(0.02, 0.4))
                for _ in range(occlusions)]
    else:
        gaps = occlusions
    for name, start, duration in gaps:
        k0 = int(round(start * rate_hz))
        out[name][k0:k0 + max(1, int(round(duration * rate_hz)))] = np.nan
    info = {"rate_hz": float(rate_hz), "yaw_deg": float(yaw_deg), "shift_m": [float(v) for v in shift_m],
            "offset_s": float(offset_s), "noise_m": float(noise_m), "markers": dict(names),
            "occlusions": [[str(n), float(a), float(d)] for n, a, d in gaps],
            "frames": "p_lab = Rz(yaw_deg) p_world + shift_m; frame k at offset_s + k / rate_hz on "
                      "the dump's clock; occlusions: marker, start (s, take time), duration (s)"}
    return out, info


def write_simulated(session, outdir, args=None) -> dict:
    """``armcapd simulate``'s extra output: ``vicon.csv``, a take of the session's truth from a lab
    frame (see :func:`synthesize`, defaults), and ``vicon.json``, that take's truth."""
    seed = session.info["seed"]
    markers, info = synthesize(session.truth, session.rate_hz, seed=seed)
    paths = {"vicon": Path(outdir) / "vicon.csv", "vicon_truth": Path(outdir) / "vicon.json"}
    nexus_csv.write(paths["vicon"], markers, info["rate_hz"])
    paths["vicon_truth"].write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")
    return paths
