"""The sensor model: each analog part (bias, scale, misalignment, noise, bias drift, saturation)
and the 16-bit converter.

A part measures the physical input ``x`` (in the sensor's frame, the low-range gyroscope's axes;
in g for accelerometers, deg/s for gyroscopes) along its own three axes, the rows ``a_j`` of its
``misalignment`` matrix ``A`` (unit vectors, slightly rotated and non-orthogonal relative to the
sensor frame). Its output, in its unit as read with the NOMINAL sensitivity, is

    u_j = clip(b_j + d_j(t) + (1 + s_j) a_j.x + n_j(t),  b_j - (1 + s_j) R,  b_j + (1 + s_j) R)

b the bias, s the scale error, d a random-walk bias drift (0 at t = 0), n white noise, R the
part's range times its headroom (the output pins at its rails where the input along an axis is
beyond them: +-range for every part but the high-range gyroscope, whose output stays linear
past its nominal +-4000 deg/s up to beyond the converter's rails, which it meets near
+-5000 deg/s on the shipped wiring: there the converter clips it). The
converter sees ``volts = zero_v + v_per_unit * u`` (nominal zero_v and v_per_unit), which is the
same as the part's TRUE zero ``zero_v + b v_per_unit`` and TRUE sensitivity ``v_per_unit (1 + s)``
applied to the input; volts are clipped to ``adc.volts`` and quantised to ``adc.bits``:
``counts = round((V - v0) / (v1 - v0) * (2^bits - 1))``.

Magnitudes (one draw per part and axis; ``|value|`` uniform in [lo, hi] with a random sign;
the ``rough`` scenario multiplies every error and the noise by 2):

| part | bias | scale | axes off (reference) | non-orth. | noise (rms/sample) | drift (RW) |
| --- | --- | --- | --- | --- | --- | --- |
| acc_low (ADXL320, +-5 g) | 10-20 mg | 1-2 % | 0.8-1.2 deg (gyro_low) | 0.2 deg | 7 mg | 0.05 mg/sqrt(s) |
| acc_high (ADXL193, +-120 g) | 0.15-0.4 g | 1-2 % | 1-2 deg (acc_low) | 0.3 deg | 0.10 g | 2 mg/sqrt(s) |
| gyro_low (ENC-03M, +-300 deg/s) | 2-5 deg/s | 1-2 % | 0 (defines the frame) | 0 | 0.3 deg/s | 0.01 deg/s/sqrt(s) |
| gyro_high (MG3-01Ab, +-4000 deg/s) | 5-15 deg/s | 1-2 % | 1-2 deg (gyro_low) | 0.3 deg | 2 deg/s | 0.1 deg/s/sqrt(s) |

Sources and reasoning:

- acc_low noise: the ADXL320 datasheet's noise floor, 250 ug/sqrt(Hz), over a ~500 Hz
  single-pole output filter (noise bandwidth ~800 Hz) at 1 kHz sampling: ~7 mg rms. Its zero-g
  bias: 10-20 mg after a bench zeroing (the raw datasheet tolerance is wider); sensitivity
  1-2 % (ratiometric part on a 3 V supply, the config's 0.174 V/g being nominal).
- acc_high: a +-120 g crash-range part has a noise density of a few mg/sqrt(Hz) (assumed
  ~4 mg/sqrt(Hz) over its ~400 Hz two-pole filter: ~0.1 g rms, ~10 converter counts); its zero-g
  offset is large in g (0.15-0.4 g; fusion matches it to the low part in stills).
- gyro_low: ENC-03M-like vibrating gyroscope at 0.67 mV/(deg/s): ~0.2 mV rms of output noise is
  0.3 deg/s; zero-rate offset a few deg/s after zeroing; bias instability ~0.01 deg/s/sqrt(s).
- gyro_high: at 0.5 mV/(deg/s), ~1 mV rms of noise is 2 deg/s; offset 5-15 deg/s.
- Axes: the sensor frame IS the low gyroscope's axes (identity, orthonormal); the accelerometer
  die sits ~1 deg off the gyroscope's on a hand-made board, each high part 1-2 deg off its low
  partner (a separate package); each axis then tilts by up to the non-orthogonality on its own.
- Drift: random walk, zero at t = 0 (the tare), so ``bias`` is the value at the session's start.
- Not modelled (documented simplifications): the parts' bandwidth (no low-pass), nonlinearity,
  temperature, the accelerometers' few-mm offset from the gyroscope, converter noise.

The converter's quantum (5 V over 65535 counts = 76 uV) is 0.44 mg, 9.5 mg, 0.11 deg/s and
0.15 deg/s for the four parts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcapd.config import PARTS, SENSORS
from armcapd.fusion import QUANTITIES, SI, Corrections, Matching

from .arm import random_rotation


@dataclass(frozen=True)
class Magnitude:
    bias: tuple          # |bias| range, part unit
    scale: tuple         # |scale error| range, fraction
    misalign_deg: tuple  # rotation of the axes off the reference part's, deg
    reference: str | None
    nonorth_deg: float   # each axis tilted on its own by up to this, deg
    noise: float         # white noise, rms per sample, part unit
    drift: float         # bias random walk, part unit per sqrt(s)
    headroom: float = 1.0   # the output is linear up to headroom * range (then the part's rails)


#: the table above, per part name.
MAGNITUDES = {
    "acc_low": Magnitude((0.010, 0.020), (0.01, 0.02), (0.8, 1.2), "gyro_low", 0.2, 0.007, 5e-5),
    "acc_high": Magnitude((0.15, 0.40), (0.01, 0.02), (1.0, 2.0), "acc_low", 0.3, 0.10, 2e-3),
    "gyro_low": Magnitude((2.0, 5.0), (0.01, 0.02), (0.0, 0.0), None, 0.0, 0.3, 0.01),
    "gyro_high": Magnitude((5.0, 15.0), (0.01, 0.02), (1.0, 2.0), "gyro_low", 0.3, 2.0, 0.1, 1.3),
}
_ORDER = ("gyro_low", "gyro_high", "acc_low", "acc_high")   # references before the parts using them


@dataclass
class PartModel:
    """One part as simulated (its true characteristics), in its unit (g or deg/s)."""

    sensor: str
    name: str
    kind: str               # "acc" | "gyro"
    unit: str
    range: float            # nominal (the config's)
    A: np.ndarray           # (3, 3) rows: the part's axes in the sensor frame
    bias: np.ndarray        # (3,) at t = 0
    scale: np.ndarray       # (3,) true sensitivity = nominal * (1 + scale)
    noise: np.ndarray       # (3,) rms per sample
    drift: np.ndarray       # (3,) random walk, per sqrt(s)
    zero_v_nominal: np.ndarray
    v_per_unit_nominal: np.ndarray
    headroom: float = 1.0
    drift_path: np.ndarray | None = None   # (n, 3) the realised drift (set by measure)

    @property
    def zero_v(self):
        """The true zero (V): the nominal one shifted by the bias."""
        return self.zero_v_nominal + self.bias * self.v_per_unit_nominal

    @property
    def v_per_unit(self):
        """The true sensitivity (V per unit)."""
        return self.v_per_unit_nominal * (1.0 + self.scale)

    def output(self, x, noise, drift):
        """The part's output in its unit (nominal sensitivity), saturated: x (n, 3) the input
        in the sensor frame, noise and drift (n, 3)."""
        u = self.bias + drift + (1.0 + self.scale) * (x @ self.A.T) + noise
        rail = (1.0 + self.scale) * self.range * self.headroom
        return np.clip(u, self.bias - rail, self.bias + rail)

    def volts(self, x, noise, drift):
        return self.zero_v_nominal + self.v_per_unit_nominal * self.output(x, noise, drift)

    def along_axes(self, volts):
        """Invert the true model: the input along each of the part's axes (n, 3), drift and
        noise included (divided by 1 + scale)."""
        return (np.asarray(volts) - self.zero_v) / self.v_per_unit

    def physical(self, volts):
        """Invert the true model back to the input in the sensor frame (n, 3)."""
        return self.along_axes(volts) @ np.linalg.inv(self.A).T

    def info(self) -> dict:
        cosines = np.clip(np.sum(self.A * np.eye(3), axis=1), -1.0, 1.0)
        return {
            "unit": self.unit, "range": self.range,
            "bias": self.bias.tolist(), "scale": self.scale.tolist(),
            "misalignment": self.A.tolist(),
            "misalignment_deg": np.degrees(np.arccos(cosines)).tolist(),
            "noise": self.noise.tolist(), "drift_per_sqrt_s": self.drift.tolist(),
            "zero_v": self.zero_v.tolist(), "v_per_unit": self.v_per_unit.tolist(),
        }


def _signed(rng, lo, hi, size=3):
    return rng.uniform(lo, hi, size) * rng.choice([-1.0, 1.0], size)


def make_parts(config, rng, factor=1.0) -> dict:
    """Draw every part's true characteristics: {sensor: {part: PartModel}}."""
    out = {}
    for s in SENSORS:
        sensor = config.sensors[s]
        axes = {}
        models = {}
        for p in _ORDER:
            m = MAGNITUDES[p]
            nominal = sensor.parts[p]
            if m.reference is None:
                A = np.eye(3)
            else:
                ang = rng.uniform(*m.misalign_deg) * factor
                A = axes[m.reference] @ random_rotation(rng, ang).T
                tilt = [random_rotation(rng, rng.uniform(0.0, m.nonorth_deg * factor)) for _ in range(3)]
                A = np.stack([tilt[j] @ A[j] for j in range(3)])
            axes[p] = A
            models[p] = PartModel(
                sensor=s, name=p, kind=nominal.kind, unit=nominal.unit, range=float(nominal.range),
                A=A, bias=_signed(rng, *m.bias) * factor, scale=_signed(rng, *m.scale) * factor,
                noise=np.full(3, m.noise * factor), drift=np.full(3, m.drift * factor),
                headroom=m.headroom,
                zero_v_nominal=np.asarray(nominal.zero_v, float),
                v_per_unit_nominal=np.asarray(nominal.v_per_unit, float))
        out[s] = {p: models[p] for p in PARTS}
    return out


def counts_from_volts(volts, adc) -> np.ndarray:
    """The converter: volts clipped to adc.volts, quantised to 0 .. 2^bits - 1."""
    v0, v1 = adc["volts"]
    cmax = (1 << adc["bits"]) - 1
    c = np.rint((np.clip(volts, v0, v1) - v0) / (v1 - v0) * cmax)
    return np.clip(c, 0, cmax).astype(np.uint16 if adc["bits"] <= 16 else np.uint32)


def volts_from_counts(counts, adc) -> np.ndarray:
    v0, v1 = adc["volts"]
    return v0 + np.asarray(counts, float) * ((v1 - v0) / ((1 << adc["bits"]) - 1))


def measure(config, parts, inputs, rng) -> np.ndarray:
    """Counts (n, adc.channels) of the parts measuring ``inputs``: {sensor: {"acc": (n, 3) g,
    "gyro": (n, 3) deg/s}} in each sensor's frame. Unused channels sit at mid-scale. Sets each
    part's ``drift_path``."""
    adc = config.adc
    n = len(next(iter(inputs.values()))["acc"])
    dt = 1.0 / config.rate_hz
    counts = np.full((n, adc["channels"]), 1 << (adc["bits"] - 1),
                     dtype=np.uint16 if adc["bits"] <= 16 else np.uint32)
    for s in SENSORS:
        for p in PARTS:
            m = parts[s][p]
            noise = rng.standard_normal((n, 3)) * m.noise
            steps = rng.standard_normal((n, 3)) * (m.drift * np.sqrt(dt))
            steps[0] = 0.0
            drift = np.cumsum(steps, axis=0)
            m.drift_path = drift
            v = m.volts(inputs[s][m.kind], noise, drift)
            counts[:, config.sensors[s].parts[p].channels] = counts_from_volts(v, adc)
    return counts


def true_tables(parts) -> tuple[dict, dict]:
    """The fusion tables that undo the parts' true errors at t = 0 (bias, scale, axes; not
    the drift or the noise): (matching, corrections) as a CAL.json holds them (SI,
    :class:`armcapd.fusion.Matching` and :class:`armcapd.fusion.Corrections`). With
    ``low = b_lo + D_lo A_lo x`` and ``high = b_hi + D_hi A_hi x`` (D = 1 + scale): matching
    ``M = D_lo A_lo (D_hi A_hi)^-1``, ``b = b_lo - M b_hi``; corrections ``gain = (D_lo
    A_lo)^-1``, ``bias = b_lo``."""
    M, b = np.empty((2, 2, 3, 3)), np.empty((2, 2, 3))
    gain, bias = np.empty((2, 2, 3, 3)), np.empty((2, 2, 3))
    for si, s in enumerate(SENSORS):
        for ki, k in enumerate(QUANTITIES):
            lo, hi = parts[s][f"{k}_low"], parts[s][f"{k}_high"]
            T_lo = np.diag(1.0 + lo.scale) @ lo.A
            T_hi = np.diag(1.0 + hi.scale) @ hi.A
            M[si, ki] = T_lo @ np.linalg.inv(T_hi)
            b[si, ki] = SI[k] * (lo.bias - M[si, ki] @ hi.bias)
            gain[si, ki] = np.linalg.inv(T_lo)
            bias[si, ki] = SI[k] * lo.bias
    return Matching(M, b).to_dict(), Corrections(gain, bias).to_dict()
