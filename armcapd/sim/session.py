"""A synthetic session: the arm's motion through the sensor model into counts, with its truth."""

from __future__ import annotations

import copy
import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armcapd import config as _config
from armcapd import dumps as _dump
from armcapd.errors import ArmcapError
from armcapd.units import G

from . import scenarios as _scn
from .arm import Arm, mount_angle_deg
from .sensors import make_parts, measure, true_tables

TRUTH_KEYS = ("E1", "E2", "upper", "fore", "elbow_deg", "sensor1", "sensor2", "shoulder", "elbow",
              "wrist", "gyro", "acc")


class UnknownScenario(ArmcapError, ValueError):
    def __init__(self, name):
        super().__init__(f"unknown scenario {name!r} (known: {', '.join(_scn.SCENARIOS)})")


@dataclass
class Session:
    """One synthetic session (see :func:`synthesize`).

    config / config_raw: the config describing the dump (the parts' NOMINAL characteristics);
    rate_hz; t (n,) s, sample k at k / rate_hz; counts (n, adc.channels) uint16;
    truth: world-frame ground truth (``TRUTH_KEYS``) at the sample times; info: JSON-able
    description (scenario, seed, windows, calibration, parts, peaks);
    arm: the continuous-time kinematics (``arm.evaluate(t)`` gives the truth at any times);
    parts: {sensor: {part: sensors.PartModel}}, the realised parts (drift paths included).
    """

    config: _config.Config
    config_raw: dict
    rate_hz: float
    t: np.ndarray
    counts: np.ndarray
    truth: dict
    info: dict
    arm: Arm
    parts: dict

    @property
    def duration(self) -> float:
        return len(self.t) / self.rate_hz


def _rngs(scenario: str, seed: int):
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    ss = np.random.SeedSequence([zlib.crc32(scenario.encode()), int(seed)])
    return [np.random.default_rng(s) for s in ss.spawn(3)]   # motion, parts, noise


def synthesize(scenario: str = "paper", seed: int = 0, config=None, mounts=None) -> Session:
    """A session of ``scenario`` (see ``SCENARIOS``), deterministic for (scenario, seed).

    ``config``: a :class:`armcapd.config.Config` (or a path) giving the channel map, nominal
    parts, link lengths, sensor distances and rate; default the shipped config.
    ``mounts``: the two sensors' mounts (3x3 rotations, columns = the sensor's axes in its
    segment frame, see :mod:`armcapd.sim.arm`) instead of the scenario's.
    """
    if scenario not in _scn.CATALOG:
        raise UnknownScenario(scenario)
    scn = _scn.CATALOG[scenario]
    if config is None:
        config = _config.load_default()
    elif not isinstance(config, _config.Config):
        config = _config.load(config)
    raw = copy.deepcopy(config.raw)
    raw["driver"] = {"name": "sim", "options": {"scenario": scenario, "seed": int(seed)}}
    cfg = _config.from_dict(raw, config.path)

    r_motion, r_parts, r_noise = _rngs(scenario, seed)
    arm, phases, locked = _scn.build(scn, cfg, r_motion, mounts)
    phases = [(k, round(a, 9), round(b, 9)) for k, a, b in phases]
    rate = cfg.rate_hz
    duration = phases[-1][2]
    n = int(round(duration * rate))
    t = np.arange(n) / rate
    full = arm.evaluate(t)
    truth = {k: full[k] for k in TRUTH_KEYS}

    parts = make_parts(cfg, r_parts, scn.error_factor)
    inputs = {s: {"acc": full["acc"][:, i] / G, "gyro": np.degrees(full["gyro"][:, i])}
              for i, s in enumerate(("upper_arm", "forearm"))}
    counts = measure(cfg, parts, inputs, r_noise)

    cal = arm.calibration(locked)
    matching, corrections = true_tables(parts)
    info = {
        "scenario": scenario, "seed": int(seed), "description": scn.description,
        "rate_hz": float(rate), "samples": n, "duration_s": n / rate,
        "windows": _windows(phases),
        "phases": [[k, a, b] for k, a, b in phases],
        "calibration": {**{k: np.asarray(v).tolist() for k, v in cal.items()},
                        "locked_elbow_deg": round(float(np.degrees(locked)), 9),
                        "mount_angle_deg": [mount_angle_deg(arm.mount1), mount_angle_deg(arm.mount2)],
                        "matching": matching, "corrections": corrections},
        "parts": {s: {p: m.info() for p, m in ps.items()} for s, ps in parts.items()},
        "peaks": _peaks(full, phases),
        "frames": ("world: z up, x where the hand moves when the elbow flexes from the tare "
                   "pose, origin the upper-arm sensor at the tare; sensor frame: its low-range "
                   "gyroscope's axes; mount: columns = sensor axes in the segment frame (the "
                   "upper arm's is the world at the tare: link -z, elbow axis -y)"),
    }
    return Session(cfg, cfg.raw, float(rate), t, counts, truth, info, arm, parts)


def played_again(s: Session):
    """The counts of ``s``'s session played again and again by the same parts (the synthetic
    rig's repeats): an iterator of (n, adc.channels) arrays, repeat 1, 2, ... The arm's motion
    is the session's (it starts as the last repeat ended, at rest, turned about the vertical,
    which the sensors cannot tell), the parts' bias drift walks on from where the last repeat
    left it (:func:`~.sensors.measure` with ``go_on``), the noise is new; deterministic for the
    session's scenario and seed. ``s`` itself is not changed."""
    parts = copy.deepcopy(s.parts)
    inputs = {sensor: {"acc": s.truth["acc"][:, i] / G, "gyro": np.degrees(s.truth["gyro"][:, i])}
              for i, sensor in enumerate(("upper_arm", "forearm"))}
    crc = zlib.crc32(s.info["scenario"].encode())
    repeat = 0
    while True:
        repeat += 1
        rng = np.random.default_rng(np.random.SeedSequence([crc, s.info["seed"], repeat]))
        yield measure(s.config, parts, inputs, rng, go_on=True)


def _windows(phases) -> dict:
    first = {}
    for kind, a, b in phases:
        first.setdefault(kind, [a, b])
    return {
        "static_hanging": first["static_hanging"],
        "locked_elbow": first["locked_elbow"],
        "elbow_flexion": first["elbow_flexion"],
        "stills": [[a, b] for k, a, b in phases if k in ("static_hanging", "still", "final_still")],
        "throws": [[a, b] for k, a, b in phases if k == "throw"],
        "reaches": [[a, b] for k, a, b in phases if k == "reach"],
        "free": [[a, b] for k, a, b in phases if k == "free"],
        "final_still": first["final_still"],
    }


def _peaks(full, phases) -> dict:
    """Peak |rate| (deg/s) and |specific force| (g) per sensor, overall and in the protocol."""
    t = full["t"]
    first_throw = next(a for k, a, b in phases if k in ("throw", "free", "reach"))
    proto = t < first_throw
    out = {}
    for i, s in enumerate(("upper_arm", "forearm")):
        w = np.degrees(np.linalg.norm(full["gyro"][:, i], axis=1))
        f = np.linalg.norm(full["acc"][:, i], axis=1) / G
        out[s] = {"gyro_dps": float(w.max()), "acc_g": float(f.max()),
                  "gyro_axis_dps": float(np.degrees(np.abs(full["gyro"][:, i])).max()),
                  "acc_axis_g": float((np.abs(full["acc"][:, i]) / G).max()),
                  "protocol_gyro_axis_dps": float(np.degrees(np.abs(full["gyro"][proto, i])).max()),
                  "protocol_acc_axis_g": float((np.abs(full["acc"][proto, i]) / G).max())}
    return out


FILES = {"dump": "dump.armcap", "config": "config.toml", "truth": "truth.npz", "info": "truth.json"}


def write_session(s: Session, outdir, overwrite=False) -> dict:
    """Write ``dump.armcap``, ``config.toml``, ``truth.npz`` and ``truth.json`` into ``outdir``
    (created if missing); returns {what: path}. Existing files are an error (nothing is
    written) unless ``overwrite``."""
    out = Path(outdir)
    paths = {what: out / name for what, name in FILES.items()}
    there = [p for p in paths.values() if p.exists()]
    if there and not overwrite:
        raise ArmcapError(f"{out}: already holds {', '.join(p.name for p in there)} "
                          f"(remove them, or pass --force / overwrite=True)")
    out.mkdir(parents=True, exist_ok=True)
    for p in there:
        p.unlink()
    header = _dump.make_header(s.config, "sim", t0=0.0, scenario=s.info["scenario"], seed=s.info["seed"])
    _dump.write(paths["dump"], header, 0, s.counts)
    paths["config"].write_text(_config.dumps(s.config_raw), encoding="utf-8")
    np.savez_compressed(paths["truth"], t=s.t, **s.truth)
    paths["info"].write_text(json.dumps(s.info, indent=1) + "\n", encoding="utf-8")
    return paths
