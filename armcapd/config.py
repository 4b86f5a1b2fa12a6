"""The TOML config: load, validate against a schema, and expose typed sections.

Every problem in a file is collected and reported at once, each with its key path
(``sensors.forearm.gyro_low.channels``); unknown keys are named as they were written.
Units: volts, g (accelerometers), deg/s (gyroscopes), metres, seconds, hertz.

``[input]`` says what the recordings hold: ``format = "counts"`` (the default) the ADC dump of
``[adc]`` and the sensors' parts; ``"imu-csv"`` a CSV already in physical units, mapped by
column names (:data:`INPUT_SCHEMA`), with the sensors' geometry only.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from . import endpoints
from .drivers import base as drivers
from .errors import ConfigError
from .pose import AXES, SENSORS
from .units import DEG, G

PARTS = ("acc_low", "acc_high", "gyro_low", "gyro_high")
PART_UNIT = {"acc": "g", "gyro": "deg/s"}


# --- schema --------------------------------------------------------------------------

class Field:
    """One key: ``check(value, path, problems)`` returns the normalised value."""

    def __init__(self, default=None, required=False, doc=""):
        self.default = default
        self.required = required
        self.doc = doc

    def check(self, value, path, problems):  # pragma: no cover - overridden
        raise NotImplementedError


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _not_finite(v) -> bool:
    return isinstance(v, float) and not math.isfinite(v)


class Num(Field):
    def __init__(self, *, integer=False, positive=False, minimum=None, maximum=None, **kw):
        super().__init__(**kw)
        self.integer, self.positive, self.minimum, self.maximum = integer, positive, minimum, maximum

    def check(self, value, path, problems):
        kind = "an integer" if self.integer else "a number"
        if not _is_num(value) or (self.integer and not isinstance(value, int)):
            problems.append(f"{path}: expected {kind}, got {_show(value)}")
            return None
        if _not_finite(value):
            problems.append(f"{path}: must be a finite number, got {value}")
            return None
        if self.positive and value <= 0:
            problems.append(f"{path}: must be positive, got {value}")
            return None
        if self.minimum is not None and value < self.minimum:
            problems.append(f"{path}: must be >= {self.minimum}, got {value}")
            return None
        if self.maximum is not None and value > self.maximum:
            problems.append(f"{path}: must be <= {self.maximum}, got {value}")
            return None
        return int(value) if self.integer else float(value)


class Vec3(Field):
    """A number for all three axes, or one per axis ``[x, y, z]``."""

    def __init__(self, *, positive=False, **kw):
        super().__init__(**kw)
        self.positive = positive

    def check(self, value, path, problems):
        vals = value if isinstance(value, list) else [value] * 3
        if isinstance(value, list) and len(value) != 3:
            problems.append(f"{path}: expected a number or 3 numbers [x, y, z], got {len(value)}")
            return None
        if not all(_is_num(v) for v in vals):
            problems.append(f"{path}: expected a number or 3 numbers [x, y, z], got {_show(value)}")
            return None
        if any(_not_finite(v) for v in vals):
            problems.append(f"{path}: must be finite numbers, got {_show(value)}")
            return None
        if self.positive:
            bad = [f"{AXES[i]}={v}" for i, v in enumerate(vals) if v <= 0]
            if bad:
                problems.append(f"{path}: must be positive, got {', '.join(bad)}")
                return None
        return [float(v) for v in vals]


class Channels(Field):
    """The ADC channels of the x, y and z axes."""

    def check(self, value, path, problems):
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            problems.append(f"{path}: expected a list of 3 channel numbers [x, y, z], got {_show(value)}")
            return None
        if len(value) != 3:
            missing = ", ".join(AXES[len(value):]) if len(value) < 3 else None
            what = f"missing axis {missing}" if missing else f"{len(value)} channels given"
            problems.append(f"{path}: expected 3 channels [x, y, z] ({what})")
            return None
        if any(v < 0 for v in value):
            problems.append(f"{path}: channel numbers must be >= 0, got {value}")
            return None
        return list(value)


class Pair(Field):
    def check(self, value, path, problems):
        if not isinstance(value, list) or len(value) != 2 or not all(_is_num(v) for v in value):
            problems.append(f"{path}: expected 2 numbers [low, high], got {_show(value)}")
            return None
        if any(_not_finite(v) for v in value):
            problems.append(f"{path}: must be finite numbers, got {value}")
            return None
        if not value[0] < value[1]:
            problems.append(f"{path}: low must be below high, got {value}")
            return None
        return [float(v) for v in value]


class Str(Field):
    def __init__(self, *, choices=None, pattern=None, **kw):
        super().__init__(**kw)
        self.choices, self.pattern = choices, pattern

    def check(self, value, path, problems):
        if not isinstance(value, str):
            problems.append(f"{path}: expected a string, got {_show(value)}")
            return None
        if self.choices and value not in self.choices:
            problems.append(f"{path}: expected one of {', '.join(self.choices)}, got {value!r}")
            return None
        if self.pattern and not re.fullmatch(self.pattern, value):
            problems.append(f"{path}: {value!r} is not of the form {self.pattern}")
            return None
        return value


class Endpoint(Field):
    """A ZeroMQ endpoint to bind (:func:`armcapd.endpoints.problem`)."""

    def check(self, value, path, problems):
        if not isinstance(value, str):
            problems.append(f"{path}: expected a string, got {_show(value)}")
            return None
        why = endpoints.problem(value)
        if why:
            problems.append(f"{path}: {why}")
            return None
        return value


class Bool(Field):
    def check(self, value, path, problems):
        if not isinstance(value, bool):
            problems.append(f"{path}: expected true or false, got {_show(value)}")
            return None
        return value


class Columns(Field):
    """The CSV column names of the x, y and z axes."""

    def check(self, value, path, problems):
        if not (isinstance(value, list) and len(value) == 3
                and all(isinstance(v, str) and v.strip() for v in value)):
            problems.append(f"{path}: expected 3 column names [x, y, z], got {_show(value)}")
            return None
        return [v.strip() for v in value]


class FreeTable(Field):
    """A table whose keys belong to someone else (a driver's options); checked there."""

    def check(self, value, path, problems):
        if not isinstance(value, dict):
            problems.append(f"{path}: expected a table, got {_show(value)}")
            return None
        return dict(value)


def _show(v):
    name = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "a list", dict: "a table"}.get(type(v), type(v).__name__)
    return f"{name} ({v!r})" if not isinstance(v, dict) else name


MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1e6   # a sample rate an IMU recording can have, Hz
MAX_LINK_M = 3.0                      # longer than any arm segment (or bench rig), m
MAX_HWM = 10_000_000                  # messages; libzmq holds the high-water mark in an int

PART_SCHEMA = {
    "channels": Channels(required=True, doc="ADC channel of the x, y, z axis"),
    "zero_v": Vec3(required=True, doc="output at zero input, V"),
    "v_per_unit": Vec3(required=True, positive=True, doc="sensitivity, V per g or per deg/s"),
    "range": Num(required=True, positive=True, maximum=1e6,
                 doc="the part saturates beyond +-range (g or deg/s)"),
}

SENSOR_SCHEMA = {
    "link_length_m": Num(required=True, positive=True, maximum=MAX_LINK_M,
                         doc="the segment's length (upper arm: shoulder to elbow), m"),
    "sensor_distance_m": Num(required=True, minimum=0.0,
                             doc="the sensor's distance from the segment's proximal joint, m "
                                 "(at most the link's length)"),
    **{p: dict(PART_SCHEMA) for p in PARTS},
}

SCHEMA: dict[str, Any] = {
    "adc": {
        "channels": Num(required=True, integer=True, positive=True, maximum=1024,
                        doc="the converter's channels (each sample carries all of them)"),
        "bits": Num(required=True, integer=True, minimum=8, maximum=24,
                    doc="counts per sample are 0 .. 2^bits - 1"),
        "volts": Pair(required=True, doc="input range [low, high], V, mapped to counts 0 .. 2^bits - 1"),
        "rate_hz": Num(required=True, positive=True, minimum=MIN_RATE_HZ, maximum=MAX_RATE_HZ,
                       doc="samples per second per channel, Hz"),
    },
    "sensors": {s: SENSOR_SCHEMA for s in SENSORS},
    "driver": {
        "name": Str(default="sim", doc="a built-in driver or one from the armcapd.drivers entry points"),
        "options": FreeTable(default={}, doc="keyword options of the driver"),
    },
    "fusion": {
        "margin": Num(default=0.85, positive=True, maximum=1.0,
                      doc="the low part is trusted up to margin*range"),
        "blend": Num(default=0.10, positive=True, maximum=0.5,
                     doc="width of the low-to-high blend, as a fraction of the low part's range"),
        "match": Bool(default=True, doc="match the high parts' offset and gain to the low parts"),
        "saturation": Num(default=0.95, positive=True, maximum=1.0,
                          doc="a high-range axis past this fraction of its range is saturated "
                              "(its clip level moves with its scale and bias error)"),
        "reconstruct": Bool(default=True, doc="reconstruct a fused axis while its high-range "
                            "part is saturated (flag RECONSTRUCTED), from the rate's smoothness "
                            "across the clip; false: those samples stay INVALID"),
        "track_s": Num(default=1.0, minimum=0.0, doc="each high part's offset follows its low "
                       "partner over this time constant while the low part reads below a "
                       "quarter of its range, s (0: off)"),
    },
    "still": {
        "gyro_dps": Num(default=6.0, positive=True, doc="|w| below this is still, deg/s"),
        "acc_g": Num(default=0.05, positive=True, doc="||a| - 1 g| below this is still, g"),
        "window_s": Num(default=0.1, positive=True, doc="averaging window of the still test, s"),
        "min_s": Num(default=1.0, positive=True, doc="a still this long after motion re-tares, s"),
        "tare_s": Num(default=0.5, positive=True, doc="the tare averages this long, s"),
        "retare": Bool(default=True, doc="re-tare tilt and zero velocity in stills after motion"),
    },
    "estimator": {   # the models behind the pose
        "attitude": Str(default="aided", choices=("aided", "strapdown"),
                        doc="aided: strapdown plus gyro bias at rest and a gravity-aided tilt "
                            "correction, held from a still into the motion after it and in fast "
                            "motion; strapdown: gyro integration from the tare, tilt and gyro "
                            "biases re-tared in stills"),
        "shoulder": Str(default="free", choices=("free", "fixed"),
                        doc="free: the upper-arm sensor's position double-integrated; fixed: the "
                            "shoulder held at the world origin, positions from the orientations"),
        "hinge": Str(default="hold", choices=("hold", "off"),
                     doc="hold: the forearm's orientation kept on the elbow's hinge, elbow_deg "
                         "the angle about it (no drift); off: each sensor on its own, elbow_deg "
                         "between the links"),
    },
    "guided": {
        "hang_s": Num(default=3.0, positive=True, doc="calibrate --live: the hanging still lasts this, s"),
        "still_s": Num(default=1.5, positive=True, doc="calibrate --live: each still between motions, s"),
        "rotation_s": Num(default=5.0, positive=True,
                          doc="calibrate --live: the elbow-locked shoulder rotation at least, s"),
        "flexion_s": Num(default=3.0, positive=True, doc="calibrate --live: the elbow flexion at least, s"),
        "excursion_deg": Num(default=30.0, positive=True,
                             doc="calibrate --live: the elbow flexes through this at least, deg"),
    },
    "stream": {
        "pub": Endpoint(default=endpoints.DEFAULT_PUB, doc="the pose stream's endpoint (XPUB bind)"),
        "ctl": Endpoint(default=endpoints.DEFAULT_CTL, doc="the control endpoint (ROUTER bind)"),
        "hwm": Num(default=10000, integer=True, positive=True, maximum=MAX_HWM,
                   doc="messages queued per subscriber"),
        "curve": Str(default="auto", choices=("auto", "always"),
                     doc="CURVE on the sockets bound to a non-loopback address (auto) or on all"),
        "keys_dir": Str(default="", doc="CURVE keys from `armcapd keys generate DIR` (relative: to "
                                        "the config file's directory); needed for a non-loopback bind"),
        "require_client_keys": Bool(default=True, doc="only clients whose public key is in "
                                                      "clients_dir may connect (false: any that "
                                                      "knows the server's public key)"),
        "clients_dir": Str(default="", doc="the allowed clients' public keys, *.key (default: "
                                           "KEYS_DIR/clients)"),
    },
    "daemon": {
        "realtime_priority": Num(default=0, integer=True, minimum=0, maximum=99,
                                 doc="SCHED_FIFO priority of the acquisition thread and ZeroMQ's I/O "
                                     "thread (0: ordinary scheduling); needs CAP_SYS_NICE or an "
                                     "RLIMIT_RTPRIO this high (systemd: LimitRTPRIO=)"),
    },
    "lsl": {   # the Lab Streaming Layer outlets (armcapd.lab.lsl; the optional extra `lsl`)
        "enabled": Bool(default=False, doc="publish the poses and the markers over LSL "
                                           "(also `armcapd run --lsl`)"),
        "name": Str(default="armcapd", pattern=r"\S.*",
                    doc="the pose stream's name; the markers' is NAME-markers"),
        "source_id": Str(default="", doc="the streams' LSL source_id (default: made from this "
                                         "config's rig, the same across restarts of the rig)"),
    },
    "record": {
        "rotate_mb": Num(default=0.0, minimum=0.0, doc="start a new file past this size, MB (0: never)"),
        "rotate_s": Num(default=0.0, minimum=0.0, doc="start a new file past this duration, s (0: never)"),
    },
}


# --- [input]: what the recordings hold --------------------------------------------------

INPUT_FORMATS = ("counts", "imu-csv")
ACC_UNITS = {"m/s^2": 1.0, "g": G}          # SI (m/s^2) per unit
GYRO_UNITS = {"rad/s": 1.0, "deg/s": DEG}   # SI (rad/s) per unit

INPUT_SENSOR_SCHEMA = {
    "acc": Columns(required=True, doc="columns of the specific force (+1 g up at rest), x, y, z"),
    "gyro": Columns(required=True, doc="columns of the angular rate, x, y, z"),
    "acc_unit": Str(required=True, choices=tuple(ACC_UNITS), doc=" or ".join(ACC_UNITS)),
    "gyro_unit": Str(required=True, choices=tuple(GYRO_UNITS), doc=" or ".join(GYRO_UNITS)),
}

INPUT_SCHEMA = {
    "format": Str(default="counts", choices=INPUT_FORMATS,
                  doc="counts: the ADC dump of [adc]; imu-csv: a CSV in physical units"),
    "rate_hz": Num(required=True, positive=True, minimum=MIN_RATE_HZ, maximum=MAX_RATE_HZ,
                   doc="rows are consecutive samples at this rate, Hz"),
    "time": Str(default="", doc="the time column, s (optional; checked against rate_hz)"),
    **{s: INPUT_SENSOR_SCHEMA for s in SENSORS},
}

#: imu-csv: the sensors are geometry only
GEOMETRY_SCHEMA = {k: SENSOR_SCHEMA[k] for k in ("link_length_m", "sensor_distance_m")}
IMU_CSV = 'input.format = "imu-csv"'


def _input_format(data) -> str:
    """The format the file asks for (an invalid one is reported by the schema)."""
    sec = data.get("input") if isinstance(data, dict) else None
    fmt = sec.get("format", "counts") if isinstance(sec, dict) else "counts"
    return fmt if fmt in INPUT_FORMATS else "counts"


def _split_input(data, problems):
    """``data`` without what ``[input]`` rules out, the schema to check it against, and the
    normalised ``[input]`` section (None for a counts config without one)."""
    fmt = _input_format(data)
    sec = data.get("input")
    if fmt == "counts":
        if sec is None:
            return data, SCHEMA, None
        if not isinstance(sec, dict):
            problems.append(f"input: expected a table, got {_show(sec)}")
            sec = {}
        else:
            for k in sec:
                if k != "format":
                    problems.append(f"input.{k}: only with {IMU_CSV} (counts are mapped by [adc] "
                                    f"and the sensors' parts)")
        rest = {k: v for k, v in data.items() if k != "input"}
        only = {k: v for k, v in sec.items() if k == "format"}
        return rest, SCHEMA, _validate({"format": INPUT_SCHEMA["format"]}, only, "input", problems)
    rest = {k: v for k, v in data.items() if k not in ("input", "adc")}
    if "adc" in data:
        problems.append(f"adc: not with {IMU_CSV} (the CSV is in physical units; remove [adc])")
    sensors = data.get("sensors")
    if isinstance(sensors, dict):
        rest["sensors"] = {}
        for s, sv in sensors.items():
            if isinstance(sv, dict):
                for p in PARTS:
                    if p in sv:
                        problems.append(f"sensors.{s}.{p}: not with {IMU_CSV} (the sensors are "
                                        f"geometry only: link_length_m, sensor_distance_m)")
                sv = {k: v for k, v in sv.items() if k not in PARTS}
            rest["sensors"][s] = sv
    schema = {k: v for k, v in SCHEMA.items() if k != "adc"}
    schema["sensors"] = {s: GEOMETRY_SCHEMA for s in SENSORS}
    inp = _validate(INPUT_SCHEMA, sec, "input", problems)
    _check_columns(inp, problems)
    return rest, schema, inp


def _check_columns(inp, problems):
    """Within one sensor a column stands for one axis; the time column for none. Both sensors
    may map the same columns (one IMU as both)."""
    time = inp.get("time")
    for s in SENSORS:
        seen: dict[str, str] = {}
        for kind in ("acc", "gyro"):
            for axis, col in zip(AXES, inp.get(s, {}).get(kind) or ()):
                key = f"input.{s}.{kind} ({axis})"
                if time and col == time:
                    problems.append(f"{key}: column {col!r} is the time column (input.time)")
                elif col in seen:
                    problems.append(f"{key}: column {col!r} is already {seen[col]}")
                else:
                    seen[col] = key


def _validate(schema, data, prefix, problems):
    out = {}
    if not isinstance(data, dict):
        problems.append(f"{prefix or 'top level'}: expected a table, got {_show(data)}")
        return out
    for key in data:
        if key not in schema:
            where = f"{prefix}.{key}" if prefix else key
            known = ", ".join(schema)
            problems.append(f"{where}: unknown key (known here: {known})")
    for key, spec in schema.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(spec, dict):
            if key in data:
                out[key] = _validate(spec, data[key], path, problems)
            elif any(isinstance(s, dict) or s.required for s in spec.values()):
                problems.append(f"{path}: missing table")
                out[key] = _validate(spec, {}, path, [])
            else:
                out[key] = _validate(spec, {}, path, problems)
        elif key in data:
            out[key] = spec.check(data[key], path, problems)
        elif spec.required:
            problems.append(f"{path}: missing key")
            out[key] = None
        else:
            out[key] = spec.default
    return out


def _cross_check(v, problems):
    nch = v["adc"].get("channels")
    volts = v["adc"].get("volts")
    used: dict[int, str] = {}
    for s in SENSORS:
        for p in PARTS:
            part = v["sensors"].get(s, {}).get(p, {})
            path = f"sensors.{s}.{p}"
            chans = part.get("channels")
            if chans:
                for axis, ch in zip(AXES, chans):
                    if nch and ch >= nch:
                        problems.append(f"{path}.channels: channel {ch} ({axis}) is beyond the card's "
                                        f"{nch} channels (0..{nch - 1})")
                    if ch in used:
                        problems.append(f"{path}.channels: channel {ch} ({axis}) is already used by {used[ch]}")
                    else:
                        used[ch] = f"{path}.channels ({axis})"
            zero = part.get("zero_v")
            if zero and volts and not all(volts[0] < z < volts[1] for z in zero):
                problems.append(f"{path}.zero_v: {zero} lies outside adc.volts {volts}")


def _check_geometry(v, problems):
    for s in SENSORS:
        sv = v.get("sensors", {}).get(s, {})
        link, dist = sv.get("link_length_m"), sv.get("sensor_distance_m")
        if link is not None and dist is not None and dist > link:
            problems.append(f"sensors.{s}.sensor_distance_m: {dist:g} m is beyond the link "
                            f"(link_length_m = {link:g} m)")


def _check_binds(stream, problems):
    """What ``run`` would refuse: a bind beyond loopback (or ``curve = "always"``) without keys."""
    if not stream or stream.get("keys_dir"):
        return
    for key in ("pub", "ctl"):
        ep = stream.get(key)
        if ep is None:
            continue
        if stream.get("curve") == "always":
            problems.append(f"stream.{key}: curve = \"always\" needs CURVE keys, and "
                            f"stream.keys_dir is not set (`armcapd keys generate DIR`)")
        elif not endpoints.is_local(ep):
            problems.append(f"stream.{key}: {ep} is not a loopback address: binding it needs CURVE "
                            f"keys, and stream.keys_dir is not set (`armcapd keys generate DIR`)")


def _check_driver_options(section, problems):
    """``[driver.options]`` against the options the driver declares (when it can be had: an
    unknown driver, or one whose dependency is missing, is the business of whoever opens it)."""
    if not isinstance(section.get("name"), str) or not isinstance(section.get("options"), dict):
        return
    try:
        problems.extend(drivers.option_problems(section["name"], section["options"], "driver.options."))
    except drivers.DriverError:
        pass


# --- typed view ----------------------------------------------------------------------

@dataclass(frozen=True)
class Part:
    """One analog part: counts -> volts -> unit (g or deg/s) by (V - zero_v) / v_per_unit."""

    name: str
    kind: str               # "acc" or "gyro"
    channels: np.ndarray    # (3,) int
    zero_v: np.ndarray      # (3,) V
    v_per_unit: np.ndarray  # (3,) V per g or per deg/s
    range: float            # g or deg/s

    @property
    def unit(self):
        return PART_UNIT[self.kind]


@dataclass(frozen=True)
class Sensor:
    name: str
    link_length_m: float
    sensor_distance_m: float
    parts: dict[str, Part]


@dataclass(frozen=True)
class Config:
    """A validated config; ``raw`` is the normalised dict (defaults filled) as written to dumps."""

    path: str
    raw: dict
    sensors: dict[str, Sensor] = field(repr=False)

    @property
    def adc(self):
        return self.raw["adc"]

    @property
    def input_format(self) -> str:
        """"counts" (ADC dumps, [adc]) or "imu-csv" (a CSV in physical units, [input])."""
        return self.raw.get("input", {}).get("format", "counts")

    @property
    def physical(self) -> bool:
        """True for an imu-csv config: the data come in SI, with no ADC, parts or fusion."""
        return self.input_format == "imu-csv"

    @property
    def rate_hz(self) -> float:
        return self.raw["input"]["rate_hz"] if self.physical else self.raw["adc"]["rate_hz"]

    @property
    def n_channels(self) -> int:
        """The converter's channels (0 for an imu-csv config: no converter)."""
        return 0 if self.physical else self.raw["adc"]["channels"]

    def section(self, name) -> dict:
        return self.raw[name]

    def with_section(self, name: str, values: dict) -> "Config":
        """This config with ``values`` over section ``name`` (``run --pub E``), validated again
        (ConfigError naming the key)."""
        raw = {**self.raw, name: {**self.raw.get(name, {}), **values}}
        return from_dict(raw, self.path, check_driver=False)


def from_dict(data: dict, path="<config>", check_driver=True) -> Config:
    """Validate a parsed TOML dict; raises ConfigError listing every problem. ``check_driver``:
    also check ``[driver.options]`` against the options the named driver declares."""
    problems: list[str] = []
    rest, schema, inp = _split_input(data, problems) if isinstance(data, dict) else (data, SCHEMA, None)
    v = _validate(schema, rest, "", problems)
    if inp is not None:
        v["input"] = inp
    if "adc" in schema:
        _cross_check(v, problems)
    _check_geometry(v, problems)
    _check_binds(v.get("stream"), problems)
    if check_driver and "driver" in v:
        _check_driver_options(v["driver"], problems)
    if problems:
        raise ConfigError(path, problems)
    sensors = {}
    for s in SENSORS:
        sv = v["sensors"][s]
        parts = {p: Part(p, p.split("_")[0], np.array(sv[p]["channels"], dtype=np.int64),
                         np.array(sv[p]["zero_v"]), np.array(sv[p]["v_per_unit"]), sv[p]["range"])
                 for p in PARTS if p in sv}
        sensors[s] = Sensor(s, sv["link_length_m"], sv["sensor_distance_m"], parts)
    return Config(str(path), v, sensors)


class UnreadableConfig(ConfigError):
    """A config file that is not TOML text at all (cannot be read, binary, nested past what a
    parser takes): one problem, said in one line."""

    def __init__(self, path, problem):
        super().__init__(path, [problem])
        self.args = (f"{path}: {problem}",)


def load(path) -> Config:
    """Read and validate a TOML config file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")   # past a byte-order mark
    except OSError as e:
        raise UnreadableConfig(path, f"cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise UnreadableConfig(path, f"not a TOML file (not UTF-8 text at byte {e.start})") from None
    return loads(text, path)


def loads(text: str, path="<config>") -> Config:
    try:
        data = tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, [f"not valid TOML: {e}"]) from None
    except RecursionError:
        raise UnreadableConfig(path, "not a config: nested too deeply") from None
    return from_dict(data, path)


def default_path() -> Path:
    """The shipped config of the synthetic rig (installed with the package)."""
    return Path(str(resources.files("armcapd.configs") / "default.toml"))


def load_default() -> Config:
    return load(default_path())


# --- writing -------------------------------------------------------------------------

def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(data: dict, _prefix="", schema=None) -> str:
    """Write a dict of tables, scalars and lists as TOML (what ``loads`` reads back); with a
    ``schema`` (a dict of :class:`Field` and sub-dicts), each key's doc as a ``#`` comment."""
    def doc(k):
        f = schema.get(k) if isinstance(schema, dict) else None
        return f"   # {f.doc}" if isinstance(f, Field) and f.doc else ""

    scalars = [f"{k} = {_toml_value(v)}{doc(k)}" for k, v in data.items() if not isinstance(v, dict)]
    tables = [(k, v) for k, v in data.items() if isinstance(v, dict)]
    out = []
    if _prefix and (scalars or not tables):
        out.append(f"[{_prefix}]")
    out.extend(scalars)
    if out:
        out.append("")
    for k, v in tables:
        sub = schema.get(k) if isinstance(schema, dict) else None
        out.append(dumps(v, f"{_prefix}.{k}" if _prefix else k, sub if isinstance(sub, dict) else None))
    return "\n".join(out)


def documented(cfg: Config) -> str:
    """The whole normalised config (every section, defaults filled) as TOML, each key's doc as
    a comment: what ``armcapd config show`` prints."""
    return dumps(cfg.raw, schema={**SCHEMA, "input": INPUT_SCHEMA})
