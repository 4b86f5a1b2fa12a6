"""armcapd against real recordings with optical ground truth (../shared/data, not in the repo).

BROAD (one IMU, 285.714 Hz, optical orientation, IMU frame -> ENU): per trial, the gyro bias is the
mean rate over the initial rest (``movement == 0`` before the movement phase); the initial attitude
is the rest's mean specific force for the tilt and heading 0 (the optical reference is NOT used
to start: a constant heading offset is removed in the metric anyway); then the whole trial is
integrated with armcapd's estimator step (:func:`armcapd.estimate.kernels.integrate_frames`), with
the first-order exponential map (:func:`first_order`, the rate of one sample held over its
period; a baseline here only), with vqf (6D and 9D, its own bias estimation, raw gyro) and with
imufusion (Ahrs, no magnetometer, raw gyro). Errors over the movement phase against the reference
moved by the lag at which its finite-difference body rate best matches the gyro (found per trial:
-1 sample on all five, i.e. the CSV's reference LEADS by one sample, not lags by 2 as the data's
README says; ``--lag`` forces one), dropouts left out: total orientation error RMS after removing
a constant heading offset (``tot``), the same after also removing a constant IMU-to-marker
misalignment (``tot+m``, BROAD's strict figure), and the inclination error (angle between the
estimated and the reference vertical, no offset removed).

hinge (two IMUs, 50 Hz, optical orientation of both): the hinge axis in each IMU frame, three ways.
``imu-only``: :func:`fit_hinge_constraint`, the two gyros alone (|w1 x j1| = |w2 x j2|); model
check atan(rms residual / rms |w2|); joint angle the integral of j2 . w2 - j1 . w1 (bias from the
initial rest); the optics give only the relative sign of j1, j2 (R12 at sample 0) and the axes'
sign convention for the comparison. ``gyro``: :func:`armcapd.estimate.fit.fit_elbow_axis` (the
principal axis of the relative rate w2 - R21 w1, model check its spread: atan of the second over
the first singular value) with R21(t) from the two gyros integrated with ``integrate_frames``
(bias from the initial rest) started from the optical R1(0), R2(0) (the reference used once);
joint angle about the fitted axis from that relative orientation. ``optical``: the same with
R21(t) from the optics at every sample (axis only). Truth: the principal axis of the rotation
vectors of R12(0)^T R12(t), R12 = R1^T R2 from the optics (its own spread in the ``truth`` row).

The summary table (``--summary`` prints it alone): per BROAD trial, each method's quaternions
(armcapd aided and strapdown: q1 of ``armcapd process`` through the physical-units input, the
estimator kernel with ``[estimator] attitude`` set, tared at its first still; the batch driver
:func:`armcapd.estimate.attitude.orientations` aided from a 0.5 s tare at the trial's start, for
reference; vqf 6D; imufusion), the total-error RMS over the movement phase after one
constant heading offset, the reference's time offset searched over +-3 samples per method (the
best kept); the mean and median over the trials. Required: aided no worse than vqf 6D on both.

Run: ``.venv/bin/python scripts/bench_real_data.py [--data DIR] [--summary]``.
"""

from __future__ import annotations

import argparse
import io
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armcapd.errors import DataError
from armcapd.estimate import attitude
from armcapd.estimate.fit import fit_elbow_axis
from armcapd.estimate.rotation import integrate_frames
from armcapd.sim.arm import expm_so3

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SKIPPED = 77   # the exit status of a benchmark whose data are absent (`make bench` goes on)
MAX_LAG = 6  # samples searched either way for the reference's time offset


# --- loading ---------------------------------------------------------------------------------

@dataclass
class Trial:
    """One CSV: ``cols`` name -> column (n,), ``rate`` Hz."""

    path: Path
    rate: float
    cols: dict

    @property
    def name(self):
        return self.path.stem

    def stack(self, *names):
        """The named columns side by side (n, len(names)); DataError naming a missing one."""
        missing = [n for n in names if n not in self.cols]
        if missing:
            raise DataError(f"{self.path}: no column {', '.join(missing)} in the header row")
        return np.ascontiguousarray(np.column_stack([self.cols[n] for n in names]))


def load(path) -> Trial:
    """A CSV of ../shared/data: ``#`` comment lines (with ``rate_hz = ...``), a header row, empty
    cells read as nan. DataError (naming the file) when it cannot be read so."""
    path = Path(path)
    lines = path.read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    m = re.search(r"rate_hz\s*=\s*([0-9.]+)", "\n".join(head))
    if m is None:
        raise DataError(f"{path}: no 'rate_hz = ...' comment line")
    names = body[0].split(",")
    text = "\n".join(body[1:])
    text = re.sub(r"(?<=,)(?=,|$)", "nan", text, flags=re.M)
    try:
        arr = np.loadtxt(io.StringIO(text), delimiter=",", ndmin=2)
    except ValueError as e:  # numpy names the line, counted from the first data row
        raise DataError(f"{path}: {e} (line {len(head) + 1} is the header row)") from None
    if arr.shape[1] != len(names):
        raise DataError(f"{path}: {arr.shape[1]} columns, the header row names {len(names)}")
    return Trial(path, float(m.group(1)), {n: arr[:, i] for i, n in enumerate(names)})


# --- rotations -------------------------------------------------------------------------------

def quat_to_matrix(q):
    """R (n, 3, 3) from Hamilton quaternions (n, 4) w, x, y, z (normalised here; nan stays nan)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def first_order(w, dt):
    """The baseline integrator: R[k] (n, 3, 3) relative to sample 0, each sample's rate w (n, 3)
    rad/s held over its period dt s (the exact map of that constant rate)."""
    steps = expm_so3(np.asarray(w, float) * dt)
    R = np.empty_like(steps)
    C = np.eye(3)
    for k in range(len(steps)):
        R[k] = C
        C = C @ steps[k]
    return R


def rot_angle(R):
    """Rotation angle (n,) rad of each R (n, 3, 3)."""
    return np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))


def rot_vec(R):
    """Rotation vectors (n, 3) rad of R (n, 3, 3) (angles below pi)."""
    ang = rot_angle(R)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.where(ang > 1e-9, ang / (2 * np.sin(np.maximum(ang, 1e-9))), 0.5)
    return v * s[:, None]


def project_so3(M):
    u, _, vt = np.linalg.svd(M)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_frame(f):
    """E (3, 3) with heading 0 whose vertical is the mean specific force f (sensor frame)."""
    z = f / np.linalg.norm(f)
    x = np.array([1.0, 0, 0]) - z[0] * z
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


# --- BROAD: orientation ------------------------------------------------------------------------

def broad_errors(E, R_ref, misalign=False, iters=20):
    """Errors (deg) of the estimates E (n, 3, 3) against R_ref (n, 3, 3), both sensor -> world,
    rows compared one to one: total-error RMS after the best constant heading offset (a rotation
    about world z on the left; with ``misalign`` also a constant rotation on the right, fitted by
    alternating chordal least squares) and the inclination-error RMS (no offset removed)."""
    M = np.eye(3)
    for _ in range(iters if misalign else 1):
        A = np.einsum("kij,klj->il", R_ref, E @ M)         # sum R_ref (E M)^T
        H = rz(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1]))
        if misalign:
            M = project_so3(np.einsum("kji,kjl->il", H @ E, R_ref))  # sum (H E)^T R_ref
    err = rot_angle(np.einsum("ji,kjl->kil", H, R_ref) @ np.transpose(E @ M, (0, 2, 1)))
    up_e, up_r = E[:, 2, :], R_ref[:, 2, :]                 # world z in the sensor frame
    inc = np.arccos(np.clip(np.sum(up_e * up_r, axis=1), -1, 1))
    return tuple(float(np.degrees(np.sqrt(np.mean(x ** 2)))) for x in (err, inc))


def shift(x, lag):
    """x (n, ...) moved so that row k holds x[k + lag]; rows from outside are nan."""
    y = np.full_like(x, np.nan)
    if lag >= 0:
        y[:len(x) - lag] = x[lag:]
    else:
        y[-lag:] = x[:lag]
    return y


def reference_lag(gyro, R, dt):
    """The sample offset (int) of the optical reference R (n, 3, 3) against the gyro (n, 3):
    the lag whose optical body rate (log R[k]^T R[k+1] / dt, over dropouts nan) best matches the
    gyro's (mean of samples k, k+1) in the mean square, within +-MAX_LAG. No estimate is used."""
    wo = rot_vec(np.einsum("kji,kjl->kil", R[:-1], R[1:])) / dt
    wg = 0.5 * (gyro[:-1] + gyro[1:])
    cost = []
    for lag in range(-MAX_LAG, MAX_LAG + 1):
        d = np.sum((shift(wo, lag) - wg) ** 2, axis=1)
        cost.append(np.mean(d[np.isfinite(d)]))
    return int(np.argmin(cost)) - MAX_LAG


@dataclass
class Broad:
    """A BROAD trial ready to integrate: gyro, acc, mag (n, 3) SI/uT, dt s, rest and movement
    masks (n,), the reference (n, 3, 3) moved by ``lag`` samples (row k the optics' k + lag; nan
    rows: dropouts)."""

    name: str
    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    dt: float
    rest: np.ndarray
    move: np.ndarray
    R_ref: np.ndarray
    lag: int


def broad_trial(path, lag=None) -> Broad:
    """A BROAD CSV; ``lag`` (samples) of the reference, by default :func:`reference_lag`'s."""
    tr = load(path)
    mv = tr.cols["movement"] > 0.5
    rest = np.arange(len(mv)) < np.argmax(mv)
    R = quat_to_matrix(tr.stack("q_w", "q_x", "q_y", "q_z"))
    gyro = tr.stack("gyr_x", "gyr_y", "gyr_z")
    if lag is None:
        lag = reference_lag(gyro, R, 1.0 / tr.rate)
    return Broad(tr.name, gyro, tr.stack("acc_x", "acc_y", "acc_z"),
                 tr.stack("mag_x", "mag_y", "mag_z"), 1.0 / tr.rate, rest, mv, shift(R, lag), lag)


def broad_estimates(b: Broad, with_filters=True):
    """name -> E (n, 3, 3): armcapd (bias from rest), armcapd without the bias, first-order,
    and vqf 6D/9D and imufusion where installed."""
    bias = b.gyro[b.rest].mean(axis=0)
    E0 = tilt_frame(b.acc[b.rest].mean(axis=0))
    w = np.ascontiguousarray(b.gyro - bias)
    out = {"armcapd": integrate_frames(E0, w, b.dt),
           "first-order": E0 @ first_order(w, b.dt),
           "armcapd, no bias": integrate_frames(E0, b.gyro, b.dt)}
    if not with_filters:
        return out
    try:
        from vqf import VQF
        r = VQF(b.dt).updateBatch(b.gyro, b.acc, np.ascontiguousarray(b.mag))
        out["vqf 6D"] = quat_to_matrix(r["quat6D"])
        out["vqf 9D"] = quat_to_matrix(r["quat9D"])
    except ImportError:
        pass
    try:
        import imufusion
        ahrs = imufusion.Ahrs()
        ahrs.set_sample_period(b.dt)
        gd, ag = np.degrees(b.gyro), b.acc / 9.80665
        q = np.empty((len(gd), 4))
        for k in range(len(gd)):
            ahrs.update_no_magnetometer(gd[k], ag[k])
            q[k] = ahrs.get_quaternion()
        out["imufusion"] = quat_to_matrix(q)
    except ImportError:
        pass
    return out


def broad_table(b: Broad, estimates):
    """name -> (tot, tot+m, inclination) deg over the movement phase, dropouts left out."""
    use = b.move & np.isfinite(b.R_ref[:, 0, 0])
    return {k: (*broad_errors(E[use], b.R_ref[use])[:1], *broad_errors(E[use], b.R_ref[use], True))
            for k, E in estimates.items()}


SUMMARY_LAG = 3  # samples searched either way per method in the summary table
SUMMARY = ("armcapd aided", "armcapd strapdown", "batch driver aided", "vqf 6D", "imufusion")
ROOT = Path(__file__).resolve().parents[1]


def process_quaternions(path, n, attitude_mode, work):
    """q1 (n, 4) of ``armcapd process`` on the BROAD CSV ``path`` (n samples) through the
    physical-units input (docs/imu-csv.md's config, one IMU as both sensors, no calibration)
    with ``[estimator] attitude = attitude_mode``; nan before the first row written."""
    toml = re.search(r"```toml\n(.*?)```", (ROOT / "docs" / "imu-csv.md").read_text(), re.S)
    cfg = Path(work) / f"broad-{attitude_mode}.toml"
    cfg.write_text(toml.group(1) + f'\n[estimator]\nattitude = "{attitude_mode}"\n')
    out = Path(work) / f"pose-{attitude_mode}.csv"
    r = subprocess.run([sys.executable, "-m", "armcapd", "process", str(path), "-c", str(cfg),
                        "-o", str(out)], capture_output=True, text=True)
    if r.returncode != 0:
        raise DataError(f"armcapd process {path}: {r.stderr.strip()}")
    names = out.read_text().splitlines()[0].split(",")
    rows = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
    q = np.full((n, 4), np.nan)
    cols = [names.index(c) for c in ("q1_w", "q1_x", "q1_y", "q1_z")]
    q[n - len(rows):] = rows[:, cols]
    return q


def summary_quaternions(b: Broad, path):
    """name -> quaternions (n, 4), sensor -> world, for the summary's methods (vqf and
    imufusion only where installed): armcapd's through ``armcapd process`` (its tare at the first
    still), and attitude.py's batch driver from a tare over the trial's first 0.5 s."""
    rate = 1.0 / b.dt
    with tempfile.TemporaryDirectory() as work:
        out = {f"armcapd {m}": process_quaternions(path, len(b.gyro), m, work)
               for m in ("aided", "strapdown")}
    out["batch driver aided"] = attitude.orientations(rate, b.gyro, b.acc, attitude.make_params())
    try:
        from vqf import VQF
        out["vqf 6D"] = VQF(b.dt).updateBatch(b.gyro, b.acc)["quat6D"]
    except ImportError:
        pass
    try:
        import imufusion
        ahrs = imufusion.Ahrs()
        ahrs.set_sample_period(b.dt)
        gd, ag = np.degrees(b.gyro), b.acc / 9.80665
        q = np.empty((len(gd), 4))
        for k in range(len(gd)):
            ahrs.update_no_magnetometer(gd[k], ag[k])
            q[k] = ahrs.get_quaternion()
        out["imufusion"] = q
    except ImportError:
        pass
    return out


def summary_error(b: Broad, q, max_lag=SUMMARY_LAG):
    """The total-error RMS (deg) over the movement phase after one constant heading offset of
    the quaternions q (n, 4) against b's reference (taken as unshifted: ``broad_trial(path,
    0)``), the smallest over the reference's offsets -max_lag..max_lag samples; and that lag."""
    E = quat_to_matrix(np.asarray(q, dtype=float))
    best = (np.inf, 0)
    for lag in range(-max_lag, max_lag + 1):
        R = shift(b.R_ref, lag)
        use = b.move & np.isfinite(R[:, 0, 0]) & np.isfinite(E[:, 0, 0])
        best = min(best, (broad_errors(E[use], R[use])[0], lag))
    return best


def summary_table(paths):
    """{trial: {method: (error deg, lag)}} for the BROAD CSVs ``paths``."""
    rows = {}
    for path in paths:
        b = broad_trial(path, 0)
        rows[b.name] = {k: summary_error(b, q) for k, q in summary_quaternions(b, path).items()}
    return rows


def print_summary(rows):
    methods = [m for m in SUMMARY if all(m in r for r in rows.values())]
    print(f"BROAD: total orientation error RMS (deg) over the movement phase, one constant heading "
          f"offset removed, the reference's offset searched over +-{SUMMARY_LAG} samples per "
          f"method (best lag in brackets)")
    print(f"  {'trial':36s}" + "".join(f" {m:>18s}" for m in methods))
    for name, r in rows.items():
        print(f"  {name:36s}" + "".join(f" {r[m][0]:12.3f} ({r[m][1]:+d})" for m in methods))
    for stat in (np.mean, np.median):
        print(f"  {stat.__name__:36s}" + "".join(
            f" {stat([r[m][0] for r in rows.values()]):17.3f} " for m in methods))
    if "vqf 6D" in methods:
        ok = all(stat([r["armcapd aided"][0] for r in rows.values()])
                 <= stat([r["vqf 6D"][0] for r in rows.values()]) for stat in (np.mean, np.median))
        print(f"  armcapd aided no worse than vqf 6D on the mean and the median: "
              f"{'yes' if ok else 'NO'}")


#: the relative rate error (scale factor and axis misalignment) assumed for a calibrated MEMS gyro
KAPPA = 1e-3
#: the initial tilt's error (deg) allowed for from a ~0.05 m/s^2 accelerometer bias
TILT0_DEG = 0.5


def drift_bound_deg(b: Broad):
    """An upper bound (deg) on the integrated orientation error at the movement's end: the error
    angle grows at most as fast as the rate error |dw| <= KAPPA |w| + |db|, so
    err <= TILT0_DEG + KAPPA * (angle turned) + (|bias change across the rest| + 3 sd / sqrt(N)) * T
    + 3 sd sqrt(T dt) (the white noise's random walk), T the time from sample 0 to the movement's
    end."""
    sd, db, _, _ = rest_noise(b)
    end = len(b.move) - int(np.argmax(b.move[::-1]))
    T = end * b.dt
    turned = float(np.sum(np.linalg.norm(b.gyro[:end], axis=1)) * b.dt)
    resid = db + 3 * sd / np.sqrt(b.rest.sum())
    return TILT0_DEG + float(np.degrees(KAPPA * turned + resid * T + 3 * sd * np.sqrt(T * b.dt)))


def rest_noise(b: Broad):
    """The rest's gyro figures: white-noise std (rad/s, per axis, rms over axes), the bias change
    between the rest's two halves (rad/s, norm), the rest and movement durations (s)."""
    g = b.gyro[b.rest]
    h = len(g) // 2
    sd = float(np.sqrt(np.mean(np.var(g, axis=0))))
    db = float(np.linalg.norm(g[:h].mean(axis=0) - g[h:].mean(axis=0)))
    return sd, db, len(g) * b.dt, float(b.move.sum() * b.dt)


# --- hinge: sensor-to-segment calibration -----------------------------------------------------

@dataclass
class Hinge:
    """A hinge trial: rates (n, 3) of each IMU in its frame, the optical R1, R2 (n, 3, 3)."""

    name: str
    w1: np.ndarray
    w2: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    rate: float


def hinge_trial(path) -> Hinge:
    tr = load(path)
    return Hinge(tr.name, tr.stack("gyr1_x", "gyr1_y", "gyr1_z"),
                 tr.stack("gyr2_x", "gyr2_y", "gyr2_z"),
                 quat_to_matrix(tr.stack("q1_w", "q1_x", "q1_y", "q1_z")),
                 quat_to_matrix(tr.stack("q2_w", "q2_x", "q2_y", "q2_z")), tr.rate)


def initial_rest(w, rate, thr=0.05, min_s=0.5):
    """The slice of the initial rest: samples from 0 while every |w| of each (n, 3) rate array
    stays below thr rad/s (at least min_s s, else the first min_s s)."""
    fast = np.zeros(len(w[0]), bool)
    for x in w:
        fast |= np.linalg.norm(x, axis=1) > thr
    n = int(np.argmax(fast)) if fast.any() else len(fast)
    return slice(0, max(n, int(min_s * rate)))


def hinge_truth(h: Hinge):
    """The optical hinge axis: j2 (frame 2) the principal axis of the rotation vectors of
    R12(0)^T R12(t), j1 = mean R12(t) j2 (frame 1); and the spread (deg) of that fit."""
    R12 = np.einsum("kji,kjl->kil", h.R1, h.R2)
    v = rot_vec(np.einsum("ji,kjl->kil", R12[0], R12))
    _, s, vt = np.linalg.svd(v, full_matrices=False)
    j2 = vt[0]
    j1 = (R12 @ j2).mean(axis=0)
    return j1 / np.linalg.norm(j1), j2, float(np.degrees(np.arctan2(s[1], s[0]))), R12


def signed_angle(R, j):
    """The angle (n,) rad of each R (n, 3, 3) about the unit axis j (its rotation vector on j)."""
    return rot_vec(R) @ j


def hinge_fit(h: Hinge, source="gyro"):
    """fit_elbow_axis on w2 - R21(t) w1: e1, e2, its quality, and R12(t) (n, 3, 3) used.
    ``source`` 'gyro': R12(t) = R1(t)^T R2(t) from the gyros integrated with integrate_frames
    (bias: the initial rest's mean) started at the optical R1(0), R2(0); 'optical': the optics'."""
    if source == "optical":
        R12 = np.einsum("kji,kjl->kil", h.R1, h.R2)
    else:
        rest = initial_rest((h.w1, h.w2), h.rate)
        dt = 1.0 / h.rate
        E1 = integrate_frames(h.R1[0], np.ascontiguousarray(h.w1 - h.w1[rest].mean(axis=0)), dt)
        E2 = integrate_frames(h.R2[0], np.ascontiguousarray(h.w2 - h.w2[rest].mean(axis=0)), dt)
        R12 = np.einsum("kji,kjl->kil", E1, E2)
    w1_in2 = np.einsum("kji,kj->ki", R12, h.w1)          # R21 w1 = R12^T w1
    _, e2, q = fit_elbow_axis(w1_in2, h.w2, np.eye(3), h.rate)
    e1 = (R12 @ e2).mean(axis=0)
    return e1 / np.linalg.norm(e1), e2, q, R12


def _tangent(j):
    """Two unit vectors completing the unit j to an orthonormal basis."""
    u = np.cross(j, [1.0, 0, 0] if abs(j[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    return u, np.cross(j, u)


def _constraint(w1, w2, j1, j2):
    """|w1 x j1| - |w2 x j2| (n,) rad/s: zero for a hinge along j1 (frame 1) = j2 (frame 2)."""
    return np.linalg.norm(np.cross(w1, j1), axis=1) - np.linalg.norm(np.cross(w2, j2), axis=1)


def _constraint_grad(w, j):
    """d|w x j|/dj (n, 3) on the unit sphere (the tangent part)."""
    c = w @ j
    n = np.maximum(np.linalg.norm(np.cross(w, j), axis=1), 1e-9)
    return -(c / n)[:, None] * (w - c[:, None] * j)


def fit_hinge_constraint(w1, w2, starts=8, iters=50, min_rate=0.1):
    """The hinge axis in each IMU frame from the two gyros alone, no relative orientation: a
    hinge's rates satisfy |w1 x j1| = |w2 x j2| (the rate off the axis is common to both
    segments); j1, j2 (unit, each up to its sign) minimise its square sum (Levenberg-Marquardt on
    the two spheres, from ``starts`` seeded random starts) over samples where either |w| exceeds
    ``min_rate`` rad/s. Returns j1, j2 and the model check: atan(rms residual / rms |w2|), deg."""
    fast = (np.linalg.norm(w1, axis=1) > min_rate) | (np.linalg.norm(w2, axis=1) > min_rate)
    w1, w2 = w1[fast], w2[fast]
    rng = np.random.default_rng(0)
    best = None
    for _ in range(starts):
        j = [x / np.linalg.norm(x) for x in rng.normal(size=(2, 3))]
        r = _constraint(w1, w2, *j)
        cost, lam = r @ r, 1e-3
        for _ in range(iters):
            J = np.column_stack([sg * _constraint_grad(w, j[i]) @ t
                                 for i, (w, sg) in enumerate(((w1, 1.0), (w2, -1.0)))
                                 for t in _tangent(j[i])])
            A, g = J.T @ J, J.T @ r
            improved = False
            while lam < 1e8:
                d = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
                nj = []
                for i in range(2):
                    u, v = _tangent(j[i])
                    x = j[i] + d[2 * i] * u + d[2 * i + 1] * v
                    nj.append(x / np.linalg.norm(x))
                rn = _constraint(w1, w2, *nj)
                if rn @ rn < cost:
                    small = cost - rn @ rn < 1e-12 * cost
                    j, r, cost, lam, improved = nj, rn, rn @ rn, max(lam / 10, 1e-9), True
                    break
                lam *= 10
            if not improved or small:
                break
        if best is None or cost < best[0]:
            best = (cost, j)
    rms_w = np.sqrt(np.mean(np.sum(w2 ** 2, axis=1)))
    return best[1][0], best[1][1], float(np.degrees(np.arctan2(np.sqrt(best[0] / len(w1)), rms_w)))


def axis_error_deg(a, b):
    """Angle (deg) between two axes, sign ignored."""
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b))))))


def hinge_table(h: Hinge):
    """Per source: axis errors in frames 1 and 2 (deg), the fit's spread (deg), joint angle RMS
    (deg; gyro-integrated relative orientation about the fitted e2 vs the optical one about j2;
    nan for the 'optical' source, whose relative orientation is the reference's own)."""
    j1, j2, tspread, R12o = hinge_truth(h)
    th_ref = signed_angle(np.einsum("ji,kjl->kil", R12o[0], R12o), j2)
    rows = {"truth": (0.0, 0.0, tspread, 0.0)}
    # gyros only: the constraint fit; the joint angle the integral of j2 . w2 - j1 . w1 (bias from
    # the initial rest), the relative sign of j1, j2 from the optical R12 at sample 0
    e1, e2, check = fit_hinge_constraint(h.w1, h.w2)
    e2 = e2 if e2 @ j2 > 0 else -e2
    e1 = e1 if e1 @ (R12o[0] @ e2) > 0 else -e1
    rest = initial_rest((h.w1, h.w2), h.rate)
    rate = (h.w2 - h.w2[rest].mean(axis=0)) @ e2 - (h.w1 - h.w1[rest].mean(axis=0)) @ e1
    th = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]))]) / h.rate
    rows["imu-only"] = (axis_error_deg(e1, j1), axis_error_deg(e2, j2), check,
                        float(np.degrees(np.sqrt(np.mean((th - th_ref) ** 2)))))
    for src in ("gyro", "optical"):
        e1, e2, q, R12 = hinge_fit(h, src)
        s = 1.0 if e2 @ j2 > 0 else -1.0
        th = s * signed_angle(np.einsum("ji,kjl->kil", R12[0], R12), e2)
        rms = float(np.degrees(np.sqrt(np.mean((th - th_ref) ** 2))))
        rows[src] = (axis_error_deg(e1, j1), axis_error_deg(e2, j2), q["spread_deg"],
                     rms if src == "gyro" else float("nan"))
    return rows


# --- main --------------------------------------------------------------------------------------

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA, help=f"the data folder (default {DATA})")
    ap.add_argument("--lag", type=int, default=None,
                    help="BROAD reference offset, samples (row k compared with the optics' "
                         "k + LAG; "
                         "default: found from the rates)")
    ap.add_argument("--summary", action="store_true",
                    help="print the BROAD summary table (aided, strapdown, vqf 6D, imufusion) only")
    args = ap.parse_args(argv)
    for sub in ("broad", "hinge"):
        if not (args.data / sub).is_dir():   # a clone without ../shared: `make bench` goes on
            print(f"skipped: {args.data / sub}: no such folder (the real recordings are not in "
                  f"the repo)", file=sys.stderr)
            raise SystemExit(SKIPPED)
    print_summary(summary_table(sorted((args.data / "broad").glob("*.csv"))))
    if args.summary:
        return
    print()
    print("BROAD, movement phase (deg): tot = total-error RMS after a constant heading offset, "
          "tot+m = also a constant misalignment removed, inc = inclination-error RMS")
    for path in sorted((args.data / "broad").glob("*.csv")):
        b = broad_trial(path, args.lag)
        sd, db, trest, tmove = rest_noise(b)
        print(f"\n{b.name}: reference lag {b.lag:+d} samples, rest {trest:.0f} s, movement "
              f"{tmove:.0f} s, gyro noise "
              f"{np.degrees(sd):.3f} deg/s rms/axis, bias change across the rest "
              f"{np.degrees(db) * 3600:.1f} deg/h; drift bound {drift_bound_deg(b):.1f} deg")
        print(f"  {'':18s} {'tot':>7s} {'tot+m':>7s} {'inc':>7s}")
        for k, (t, tm, inc) in broad_table(b, broad_estimates(b)).items():
            print(f"  {k:18s} {t:7.2f} {tm:7.2f} {inc:7.2f}")
    print("\nhinge: axis errors (deg) in IMU 1 / IMU 2 frames, the hinge-model check (deg: "
          "imu-only "
          "atan(constraint residual / rate), the others the principal axis' spread), joint angle "
          "RMS (deg) vs the optics; truth row: the optical axis fit's own spread")
    print(f"  {'trial':12s} {'method':8s}" + "".join(f" {c:>7s}" for c in
                                                   ("e1 err", "e2 err", "check", "angle")))
    for path in sorted((args.data / "hinge").glob("*.csv")):
        h = hinge_trial(path)
        for src, (a1, a2, sp, ang) in hinge_table(h).items():
            print(f"  {h.name:12s} {src:8s} {a1:7.2f} {a2:7.2f} {sp:7.2f} {ang:7.2f}")


if __name__ == "__main__":
    main()
