"""armcapd evaluate: Vicon import, resampling, time sync, frame alignment, metrics, figures, CLI.

Ground truth: an analytic two-link arm (shoulder moving, upper arm swinging in elevation and
heading, elbow flexing); the pose file is that truth with known perturbations, the take the
truth seen from a lab frame turned and shifted, late by a known offset, with marker noise.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from armcapd import flags as F
from armcapd import pose
from armcapd.errors import DataError
from armcapd.evaluate import align, evaluation, metrics, nexus_csv, posefile, report, resample, takes
from armcapd.evaluate.take import Take
from armcapd.sim import vicon as sim_vicon

RATE = 1000.0
VICON_RATE = 120.0


def rodrigues(v, k, ang):
    k = k / np.linalg.norm(k, axis=-1, keepdims=True)
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    return v * c + np.cross(k, v) * s + k * np.einsum("ij,ij->i", k, v)[:, None] * (1 - c)


def arm(T=8.0, l1=0.6, l2=0.6, d1=0.3):
    """Truth: times (s) and the markers, directions (world frame, z up) and elbow angle (deg)."""
    t = np.arange(int(T * RATE)) / RATE

    def w(f, ph=0.0):
        return np.sin(2 * np.pi * f * t + ph)

    a = 0.5 + 0.3 * w(0.4) + 0.15 * w(1.1, 0.5)         # upper arm's polar angle from straight down
    b = 0.5 * w(0.3) + 0.2 * w(0.9, 1.0)                # its heading
    phi = 1.6 + 0.4 * w(0.7, 1.0)                       # elbow flexion: the forearm never vertical
    u = np.stack([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), -np.cos(a)], 1)
    axis = np.stack([-np.sin(b), np.cos(b), 0 * b], 1)  # horizontal, normal to u
    f = rodrigues(u, axis, phi)
    S = np.stack([0.05 * w(0.5), 0.03 * w(0.35, 2), 0.6 + 0.02 * w(0.6, 1)], 1)
    truth = dict(shoulder=S, elbow=S + l1 * u, wrist=S + l1 * u + l2 * f, sensor1=S + d1 * u,
                 upper=u, fore=f, elbow_deg=np.degrees(phi))
    return t, truth


def write_pose(path, t, est, flags=None):
    rows = np.zeros((len(t), len(pose.CSV_COLUMNS)))
    rows[:, 0], rows[:, 1] = t, est["elbow_deg"]
    for k, v in enumerate(posefile.VECTORS):
        rows[:, 2 + 3 * k:5 + 3 * k] = est[v]
    rows[:, pose.CSV_COLUMNS.index("flags")] = 0 if flags is None else flags
    with open(path, "w") as f:
        pose.write_csv(f, rows)


def turned(truth, yaw_deg, shift=(0.0, 0.0, 0.0)):
    """The truth seen in a world frame whose heading differs by yaw_deg."""
    R = align.rot_z(yaw_deg)
    out = {k: (v @ R.T + (shift if k in evaluation.KEYS else 0.0)) for k, v in truth.items() if k != "elbow_deg"}
    out["elbow_deg"] = truth["elbow_deg"].copy()
    return out


def evaluate_files(tmp_path, t, est, take, **kw):
    write_pose(tmp_path / "pose.csv", t, est)
    nexus_csv.write(tmp_path / "vicon.csv", take, VICON_RATE)
    return evaluation.evaluate(posefile.read(tmp_path / "pose.csv"), takes.read(tmp_path / "vicon.csv"), **kw)


# --- Vicon files -----------------------------------------------------------------------

NEXUS = """Devices
1000
,,Force Plate
Frame,Sub Frame,Fx
,,N
1,0,0.5

Trajectories
100
,,Arm:SHO,,,Arm:ELB,,
Frame,Sub Frame,X,Y,Z,X,Y,Z
,,mm,mm,mm,mm,mm,mm
100,0,1.5,2.5,1000,10,20,400
101,0,1.6,2.6,1001,,,
103,0,1.8,2.8,1003,12,22,402

Model Outputs
"""


def test_nexus_csv_section_frames_units_and_occlusions(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(NEXUS)
    take = takes.read(path)
    assert take.rate_hz == 100.0 and take.n_frames == 4          # frames 100..103, 102 missing
    sho, elb = take.marker("SHO"), take.marker("Arm:ELB")
    np.testing.assert_allclose(sho[0], [0.0015, 0.0025, 1.0])
    np.testing.assert_allclose(sho[3], [0.0018, 0.0028, 1.003])
    assert np.isnan(sho[2]).all() and np.isnan(elb[1]).all() and np.isnan(elb[2]).all()
    np.testing.assert_allclose(elb[3], [0.012, 0.022, 0.402])


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace(",,mm,mm,mm,mm,mm,mm", ",,mm,mm,mm,in,in,in"), ["line 12", "unit", "in"]),
    (lambda s: s.replace("103,0,1.8", "103,0,x1.8"), ["line 15", "SHO"]),
    (lambda s: s.replace("103,0", "101,0"), ["line 15", "frame 101"]),
    (lambda s: s.replace("Trajectories", "Nothing"), ["no Trajectories section", "it holds: Devices, Nothing"]),
])
def test_nexus_csv_errors_name_file_and_line(tmp_path, edit, words):
    path = tmp_path / "bad.csv"
    path.write_text(edit(NEXUS))
    with pytest.raises(DataError) as e:
        takes.read(path)
    assert str(path) in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_csv_writer_round_trip_and_marker_names(tmp_path):
    rng = np.random.default_rng(3)
    m = {"SHO": rng.normal(size=(50, 3)), "ELB": rng.normal(size=(50, 3))}
    m["ELB"][10:14] = np.nan
    nexus_csv.write(tmp_path / "v.csv", m, 120.0, subject="Arm")
    take = takes.read(tmp_path / "v.csv")
    assert take.rate_hz == 120.0 and set(take.markers) == {"Arm:SHO", "Arm:ELB"}
    np.testing.assert_allclose(take.marker("ELB"), m["ELB"], atol=1e-6)   # 1 um: the file's 0.001 mm
    np.testing.assert_allclose(take.marker("Arm:SHO"), m["SHO"], atol=1e-6)
    with pytest.raises(DataError, match="no marker 'WRI'.*Arm:SHO"):
        take.marker("WRI")
    both = Take("x.csv", 120.0, {"A:SHO": m["SHO"], "B:SHO": m["SHO"]})
    with pytest.raises(DataError, match="ambiguous"):
        both.marker("SHO")


def test_c3d_points_with_occlusions(tmp_path):
    ezc3d = pytest.importorskip("ezc3d", reason="the optional peer library ezc3d is not installed")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [120.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("Arm:SHO", "Arm:ELB")
    xyz = np.random.default_rng(1).normal(0, 500.0, (3, 2, 30))   # mm
    pts = np.ones((4, 2, 30))
    pts[:3] = xyz
    pts[:3, 1, 5:9] = np.nan
    c["data"]["points"] = pts
    c.write(str(tmp_path / "t.c3d"))
    take = takes.read(tmp_path / "t.c3d")
    assert take.rate_hz == 120.0
    np.testing.assert_allclose(take.marker("SHO"), xyz[:, 0].T / 1000, atol=1e-7)
    elb = take.marker("ELB")
    assert np.isnan(elb[5:9]).all() and np.isfinite(np.delete(elb, range(5, 9), axis=0)).all()


# --- resampling ------------------------------------------------------------------------

def test_resampling_is_cubic_and_leaves_long_gaps_out():
    f, h = 1.3, 1 / VICON_RATE
    k = np.arange(240)
    p = np.sin(2 * np.pi * f * k * h)[:, None]
    p[50:55] = np.nan           # 5 frames: 50 ms between the valid frames either side: bridged
    p[100:120] = np.nan         # 175 ms: left out
    t = np.arange(-0.1, 2.1, 0.001)
    q = resample.at_times(p, VICON_RATE, t, max_gap_s=0.05)[:, 0]
    true = np.sin(2 * np.pi * f * t)
    long_gap = (t > 99 * h) & (t < 120 * h)
    outside = (t < 0) | (t > 239 * h)
    assert np.isnan(q[long_gap | outside]).all()
    assert np.isfinite(q[~(long_gap | outside)]).all()
    short = (t > 49 * h) & (t < 55 * h)
    err = np.abs(q - true)
    wh = 2 * np.pi * f * h
    assert err[~short & np.isfinite(q)].max() < 2 * wh ** 3      # cubic: error ~ (w h)^3
    assert err[short].max() < (2 * np.pi * f * 0.05) ** 2 / 8   # the bridging line's sagitta


# --- sync, alignment, metrics ------------------------------------------------------------

@pytest.mark.parametrize("offset_s, start_s, span", [(0.0237, 0.0, None), (-0.3512, 1.0, (1.5, 7.0)),
                                                     (0.6104, 2.0, (2.5, 6.5))])
def test_sync_recovers_the_offset_to_sub_millisecond(tmp_path, offset_s, start_s, span):
    """The take covers the whole session; the pose file may be only part of it."""
    t, truth = arm()
    take, _ = sim_vicon.synthesize(truth, RATE, offset_s=start_s + offset_s, noise_m=0.0005, occlusions=3, seed=2)
    if span:
        keep = (t >= span[0]) & (t < span[1])
        t, truth = t[keep], {k: v[keep] for k, v in truth.items()}
    ev = evaluate_files(tmp_path, t, truth, take, vicon_start_s=start_s)
    assert abs(ev.metrics["offset_s"] - offset_s) < 0.5e-3
    assert abs(ev.metrics["yaw_deg"] - 30.0) < 0.05


def test_recovers_heading_angle_errors_and_position_noise(tmp_path):
    t, truth = arm()
    yaw_est, yaw_lab, tilt, sigma = -50.0, 30.0, 3.0, 0.005
    rng = np.random.default_rng(5)
    est = turned(truth, yaw_est, shift=(0.1, -0.2, 0.0))
    # the forearm tilted by `tilt` deg in its own vertical plane: inclination error only
    horiz = np.cross(est["fore"], [0.0, 0.0, 1.0])
    est["fore"] = rodrigues(est["fore"], horiz, np.full(len(t), np.radians(tilt)))
    est["sensor1"] = est["sensor1"] + rng.normal(0, sigma, est["sensor1"].shape)
    elbow_err = 2.0 + 1.5 * np.sin(2 * np.pi * 0.25 * t)
    est["elbow_deg"] = truth["elbow_deg"] + elbow_err
    take, _ = sim_vicon.synthesize(truth, RATE, yaw_deg=yaw_lab, offset_s=0.0411, noise_m=1e-4, occlusions=0)
    m = evaluate_files(tmp_path, t, est, take).metrics

    assert abs(m["yaw_deg"] - (yaw_lab - yaw_est)) < 0.05
    assert abs(m["offset_s"] - 0.0411) < 0.5e-3
    assert abs(m["fore_rms_deg"] - tilt) < 0.05
    assert abs(m["fore_incl_rms_deg"] - tilt) < 0.05 and m["fore_head_rms_deg"] < 0.1
    assert m["upper_rms_deg"] < 0.05
    assert abs(m["pos_rms_m"] - sigma * np.sqrt(3)) < 0.05 * sigma * np.sqrt(3)
    sd = turned(truth, yaw_est)["sensor1"].std(axis=0)
    np.testing.assert_allclose(m["pos_r"], sd / np.sqrt(sd ** 2 + sigma ** 2), atol=2e-3)
    assert abs(m["elbow_rms_deg"] - np.sqrt(np.mean(elbow_err ** 2))) < 0.02
    assert abs(m["elbow_r"] - np.corrcoef(truth["elbow_deg"] + elbow_err, truth["elbow_deg"])[0, 1]) < 1e-4


def test_error_split_into_inclination_and_heading():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    polar = np.arccos(v[:, 2])
    d = np.radians(4.0)
    about_z = rodrigues(v, np.tile([0.0, 0.0, 1.0], (200, 1)), np.full(200, d))
    incl, head = metrics.split_deg(about_z, v)
    np.testing.assert_allclose(incl, 0.0, atol=1e-9)
    np.testing.assert_allclose(head, np.degrees(2 * np.arcsin(np.sin(polar) * np.sin(d / 2))), rtol=1e-6)
    np.testing.assert_allclose(metrics.split_deg(v, about_z)[1], -head)
    tilted = rodrigues(v, np.cross(v, [0.0, 0.0, 1.0]), np.full(200, d))   # towards +z
    incl, head = metrics.split_deg(tilted, v)
    keep = (polar > 2 * d) & (polar < np.pi - 2 * d)
    np.testing.assert_allclose(incl[keep], -4.0, atol=1e-9)
    np.testing.assert_allclose(head[keep], 0.0, atol=1e-5)
    w = rng.normal(size=(200, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    incl, head = metrics.split_deg(w, v)           # any pair: the polar difference never exceeds the angle
    assert np.all(np.abs(incl) <= metrics.angle_deg(w, v) + 1e-9)


def test_occlusions_left_out_short_ones_bridged(tmp_path):
    t, truth = arm()
    est = {k: v.copy() for k, v in truth.items()}
    bad = (t >= 3.0) & (t < 3.6)
    est["fore"][bad] = rodrigues(est["fore"][bad], np.cross(est["fore"][bad], [0.0, 0.0, 1.0]),
                                 np.full(bad.sum(), np.radians(40.0)))
    offset = 0.0173
    gaps = [("WRI", 2.95 - offset, 0.7), ("ELB", 5.0, 0.03)]     # take time; 0.03 s < 50 ms
    take, _ = sim_vicon.synthesize(truth, RATE, offset_s=offset, noise_m=1e-4, occlusions=gaps)
    m = evaluate_files(tmp_path, t, est, take).metrics
    assert m["fore_rms_deg"] < 0.1                              # the wrong rows had no wrist marker
    wrist_gone = (t > 2.95 - 1 / VICON_RATE) & (t < 3.65 + 1 / VICON_RATE)
    assert abs(m["n_fore"] - (len(t) - wrist_gone.sum())) <= 2 * RATE / VICON_RATE
    in_take = (t >= offset) & (t <= offset + (len(take["SHO"]) - 1) / VICON_RATE)
    assert m["n_upper"] == in_take.sum()                        # the elbow's short gap was bridged
    assert m["upper_rms_deg"] < 0.05


def test_rows_without_a_pose_are_left_out(tmp_path):
    t, truth = arm(T=6.0)
    est = {k: v.copy() for k, v in truth.items()}
    flags = np.zeros(len(t), dtype=np.int64)
    flags[:1500] = F.NO_TARE
    flags[1500:2000] = F.IN_TARE
    for k in posefile.VECTORS:
        est[k][:1500] = np.nan
        est[k][1500:2000] += 0.3                                # rubbish while taring
    take, _ = sim_vicon.synthesize(truth, RATE, offset_s=0.0, noise_m=1e-4, occlusions=0)
    write_pose(tmp_path / "pose.csv", t, est, flags)
    nexus_csv.write(tmp_path / "vicon.csv", take, VICON_RATE)
    m = evaluation.evaluate(posefile.read(tmp_path / "pose.csv"), takes.read(tmp_path / "vicon.csv")).metrics
    assert m["n_pose_rows"] == len(t) - 2000
    assert m["upper_rms_deg"] < 0.05 and m["pos_rms_m"] < 1e-3


# --- the command -----------------------------------------------------------------------

def cli(*args):
    return subprocess.run([sys.executable, "-m", "armcapd", *map(str, args)], capture_output=True, text=True)


def test_cli_writes_metrics_figures_and_report(tmp_path):
    t, truth = arm()
    est = turned(truth, 20.0)
    write_pose(tmp_path / "pose.csv", t, est)
    names = {"shoulder": "Sh", "elbow": "El", "wrist": "Wr", "sensor1": "Sens"}
    take, _ = sim_vicon.synthesize(truth, RATE, yaw_deg=-35.0, offset_s=0.0829, names=names, seed=4)
    nexus_csv.write(tmp_path / "take.csv", take, VICON_RATE, subject="Rig")
    r = cli("evaluate", tmp_path / "pose.csv", "--vicon", tmp_path / "take.csv", "-o", tmp_path / "out",
            "--markers", "shoulder=Sh,elbow=Rig:El,wrist=Wr,sensor1=Sens", "--vicon-start", 0)
    assert r.returncode == 0, r.stderr
    assert "paper, mean" in r.stdout and "this take" in r.stdout
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    for key in ("elbow_rms_deg", "elbow_r", "upper_rms_deg", "fore_rms_deg", "pos_r", "pos_rms_m",
                "yaw_deg", "offset_s"):
        assert key in m
    assert abs(m["yaw_deg"] - (-35.0 - 20.0)) < 0.05 and abs(m["offset_s"] - 0.0829) < 0.5e-3
    assert len(m["pos_r"]) == 3 and min(m["pos_r"]) > 0.99 and m["elbow_r"] > 0.999
    page = (tmp_path / "out" / "report.md").read_text()
    for png in ("trajectory_3d.png", "sensor1_xyz.png", "angles.png"):
        img = imread(tmp_path / "out" / png)
        assert img.shape[0] >= 500 and img.shape[1] >= 800 and img.std() > 0.05
        assert f"({png})" in page


def test_errors_are_clear(tmp_path, capsys):
    """In-process through armcapd.cli.main: exit 2, the message names the file or the flag."""
    from armcapd.cli import main

    t, truth = arm(T=3.0)
    write_pose(tmp_path / "pose.csv", t, truth)
    nexus_csv.write(tmp_path / "take.csv", sim_vicon.synthesize(truth, RATE, occlusions=0)[0], VICON_RATE)
    base = ["evaluate", str(tmp_path / "pose.csv"), "--vicon", str(tmp_path / "take.csv"), "-o", str(tmp_path / "o")]
    assert main(base + ["--markers", "wrist=HAND"]) == 2
    err = capsys.readouterr().err
    assert "take.csv" in err and "'HAND'" in err and "Arm:WRI" in err
    assert main(base + ["--markers", "knee=K"]) == 2
    assert "knee" in capsys.readouterr().err
    assert main(base + ["--vicon-start", "100"]) == 2
    assert "does not overlap" in capsys.readouterr().err
    (tmp_path / "short.csv").write_text(",".join(c for c in pose.CSV_COLUMNS if c != "flags") + "\n")
    assert main(["evaluate", str(tmp_path / "short.csv")] + base[2:]) == 2
    err = capsys.readouterr().err
    assert "short.csv" in err and "flags" in err


def test_simulated_paper_session(tmp_path):
    """The simulator's truth (the paper's protocol and throws) through a perturbed estimate and a lab take."""
    from armcapd.sim import synthesize

    s = synthesize("paper", seed=0)
    t, truth = s.t, s.truth
    tare_end = s.info["windows"]["static_hanging"][1]
    flags = np.where(t < tare_end - 0.5, F.NO_TARE, np.where(t < tare_end, F.IN_TARE, 0))
    est = turned({k: truth[k] for k in (*posefile.VECTORS, "elbow_deg")}, -20.0)
    tilt = np.radians(2.0)     # the upper arm turned about the world's x axis: a calibration error
    est["upper"] = rodrigues(est["upper"], np.tile([1.0, 0.0, 0.0], (len(t), 1)), np.full(len(t), tilt))
    upper_err = np.degrees(2 * np.arcsin(np.sqrt(1 - est["upper"][:, 0] ** 2) * np.sin(tilt / 2)))
    drift = np.outer((t / t[-1]) ** 2, [0.03, -0.02, 0.01])          # m, as double integration drifts
    for k in evaluation.KEYS:
        est[k] = est[k] + drift
    take, _ = sim_vicon.synthesize(truth, s.rate_hz, yaw_deg=12.5, offset_s=0.0371, noise_m=2e-4, occlusions=4, seed=7)
    write_pose(tmp_path / "pose.csv", t, est, flags)
    nexus_csv.write(tmp_path / "vicon.csv", take, VICON_RATE)
    ev = evaluation.evaluate(posefile.read(tmp_path / "pose.csv"), takes.read(tmp_path / "vicon.csv"))
    m = ev.metrics
    assert abs(m["yaw_deg"] - 32.5) < 0.05 and abs(m["offset_s"] - 0.0371) < 0.5e-3
    seen = np.isfinite(ev.ref["upper"]).all(axis=1) & (flags == 0)
    assert abs(m["upper_rms_deg"] - np.sqrt(np.mean(upper_err[seen] ** 2))) < 0.05
    assert m["fore_rms_deg"] < 0.1 and m["elbow_rms_deg"] < 0.1 and m["elbow_r"] > 0.9999
    used = np.isfinite(ev.ref["sensor1"]).all(axis=1) & (flags == 0)
    d = drift[used] - drift[used].mean(axis=0)
    assert abs(m["pos_rms_m"] - np.sqrt(np.mean(np.sum(d ** 2, axis=1)))) < 0.5e-3
    world = turned(truth, -20.0)["sensor1"][used]
    expect_r = [np.corrcoef(world[:, i] + drift[used, i], world[:, i])[0, 1] for i in range(3)]
    np.testing.assert_allclose(m["pos_r"], expect_r, atol=2e-3)


def test_simulate_writes_a_lab_take_of_its_truth(tmp_path):
    from armcapd.cli import main

    assert main(["simulate", str(tmp_path / "s"), "--scenario", "paper", "--seed", "3"]) == 0
    z = np.load(tmp_path / "s" / "truth.npz")
    info = json.loads((tmp_path / "s" / "vicon.json").read_text())
    take = takes.read(tmp_path / "s" / "vicon.csv")
    assert take.rate_hz == info["rate_hz"] == VICON_RATE
    tk = info["offset_s"] + np.arange(take.n_frames) / take.rate_hz
    assert tk[0] >= 0 and tk[-1] <= z["t"][-1] + 1 / take.rate_hz
    R = align.rot_z(info["yaw_deg"])
    for key, name in info["markers"].items():
        expect = np.stack([np.interp(tk, z["t"], z[key][:, i]) for i in range(3)], 1) @ R.T + info["shift_m"]
        got = take.marker(name)
        seen = np.isfinite(got).all(axis=1)
        assert np.abs(got[seen] - expect[seen]).max() < 6 * info["noise_m"]
    hidden = sum(int((~np.isfinite(take.marker(n)).all(axis=1)).sum()) for n in info["markers"].values())
    assert info["occlusions"] and hidden == sum(max(1, round(d * VICON_RATE)) for _, _, d in info["occlusions"])
    # the truth as a pose file, evaluated against the take: the take's yaw and offset come back
    rows = (z["t"] > 5.0)
    write_pose(tmp_path / "pose.csv", z["t"][rows], {k: z[k][rows] for k in (*posefile.VECTORS, "elbow_deg")})
    assert main(["evaluate", str(tmp_path / "pose.csv"), "--vicon", str(tmp_path / "s" / "vicon.csv"),
                 "-c", str(tmp_path / "s" / "config.toml"), "-o", str(tmp_path / "ev")]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert abs(m["yaw_deg"] - info["yaw_deg"]) < 0.05 and abs(m["offset_s"] - info["offset_s"]) < 0.5e-3


def test_c3d_without_ezc3d_says_what_to_install(tmp_path):
    """A Python where ezc3d cannot be imported (None in sys.modules makes the import fail)."""
    code = ("import sys; sys.modules['ezc3d'] = None\n"
            "from armcapd.cli import main\n"
            f"sys.exit(main(['evaluate', {str(tmp_path / 'p.csv')!r}, '--vicon', {str(tmp_path / 't.c3d')!r},"
            f" '-o', {str(tmp_path / 'o')!r}]))\n")
    t, truth = arm(T=2.0)
    write_pose(tmp_path / "p.csv", t, truth)
    (tmp_path / "t.c3d").write_bytes(b"")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2 and "ezc3d" in r.stderr and "armcapd[c3d]" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_pose_without_positions_still_gets_its_angles(tmp_path):
    t, truth = arm(T=5.0)
    est = turned(truth, 10.0)
    for k in evaluation.KEYS:
        est[k] = np.full_like(est[k], np.nan)
    take, _ = sim_vicon.synthesize(truth, RATE, yaw_deg=-5.0, offset_s=0.031, noise_m=1e-4, occlusions=0)
    ev = evaluate_files(tmp_path, t, est, take)
    m = ev.metrics
    assert abs(m["yaw_deg"] - (-15.0)) < 0.05 and abs(m["offset_s"] - 0.031) < 0.5e-3
    assert m["upper_rms_deg"] < 0.05 and m["fore_rms_deg"] < 0.05 and m["elbow_rms_deg"] < 0.05
    assert m["n_pos"] == 0 and np.isnan(m["pos_rms_m"]) and all(np.isnan(m["pos_r"]))
    paths = report.write(ev, tmp_path / "out")
    j = json.loads(paths["metrics"].read_text())
    assert j["pos_rms_m"] is None and j["pos_r"] == [None, None, None]
    assert "n/a" in paths["report"].read_text() and imread(paths["sensor"]).shape[0] >= 500


# --- what went wrong, said --------------------------------------------------------------------

def take_files(tmp_path, T=6.0, **kw):
    """A pose file of the truth and a take of it (0.5 mm noise, no occlusions, 21.3 ms late)."""
    t, truth = arm(T=T)
    write_pose(tmp_path / "pose.csv", t, truth)
    take, _ = sim_vicon.synthesize(truth, RATE, **{"offset_s": 0.0213, "noise_m": 5e-4, "occlusions": 0, **kw})
    return t, truth, take


def evaluate_cli(tmp_path, take, *extra):
    nexus_csv.write(tmp_path / "take.csv", take, VICON_RATE)
    return cli("evaluate", tmp_path / "pose.csv", "--vicon", tmp_path / "take.csv", "-o", tmp_path / "out", *extra)


def test_a_marker_never_seen_has_its_own_message(tmp_path, capsys):
    from armcapd.cli import main

    _, _, take = take_files(tmp_path)
    take["WRI"][:] = np.nan
    nexus_csv.write(tmp_path / "take.csv", take, VICON_RATE)
    assert main(["evaluate", str(tmp_path / "pose.csv"), "--vicon", str(tmp_path / "take.csv"),
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "take.csv" in err and "'Arm:WRI'" in err and "never seen" in err


def test_too_little_overlap_is_not_no_overlap(tmp_path, capsys):
    from armcapd.cli import main

    t, truth, take = take_files(tmp_path, T=8.0)
    short = {k: v[:int(1.5 * VICON_RATE)] for k, v in take.items()}         # 1.5 s of the 8 s
    nexus_csv.write(tmp_path / "take.csv", short, VICON_RATE)
    base = ["evaluate", str(tmp_path / "pose.csv"), "--vicon", str(tmp_path / "take.csv"), "-o", str(tmp_path / "o")]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "covers at most 19 %" in err and "50 %" in err and "does not overlap" not in err
    assert main(base + ["--vicon-start", "100"]) == 2
    assert "does not overlap" in capsys.readouterr().err


def test_a_take_shorter_than_the_smoothing_window(tmp_path, capsys):
    from armcapd.cli import main
    from armcapd.evaluate import sync

    _, _, take = take_files(tmp_path, T=2.0)
    window = sync.window_frames(VICON_RATE)
    assert window == 9                          # 3 sigma of 10 ms each side at 120 Hz, and the centre
    nexus_csv.write(tmp_path / "take.csv", {k: v[:window - 1] for k, v in take.items()}, VICON_RATE)
    assert main(["evaluate", str(tmp_path / "pose.csv"), "--vicon", str(tmp_path / "take.csv"),
                 "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "8 frames" in err and "smoothing window (9 frames" in err
    assert "Traceback" not in err


def test_a_sync_at_the_edge_of_the_search_is_warned_everywhere(tmp_path):
    _, _, take = take_files(tmp_path, offset_s=0.8)
    r = evaluate_cli(tmp_path, take, "--search", "0.5")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert abs(m["offset_s"]) > 0.49 and "edge of the search" in m["sync_warning"]
    assert isinstance(m["sync_r"], float)
    assert "edge of the search" in r.stderr and "edge of the search" not in r.stdout
    assert "edge of the search" in (tmp_path / "out" / "report.md").read_text()


def test_a_good_sync_has_no_warning(tmp_path):
    _, _, take = take_files(tmp_path)
    r = evaluate_cli(tmp_path, take)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["sync_warning"] is None and m["sync_r"] > 0.9 and abs(m["offset_s"] - 0.0213) < 0.5e-3
    assert "WARNING" not in r.stderr and "Warning" not in (tmp_path / "out" / "report.md").read_text()


def test_a_poor_sync_is_warned(tmp_path):
    t, truth, _ = take_files(tmp_path)
    warped = t + 0.8 * np.sin(2 * np.pi * 0.15 * t)          # the same arm, its timing warped by up to 0.8 s
    other = {k: np.stack([np.interp(warped, t, v[:, i]) for i in range(3)], 1) for k, v in truth.items()
             if k in evaluation.KEYS}
    take, _ = sim_vicon.synthesize(other, RATE, offset_s=0.0, noise_m=5e-4, occlusions=0)
    r = evaluate_cli(tmp_path, take)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert r.returncode == 0 and m["sync_r"] < 0.5 and "poor" in m["sync_warning"] and "poor" in r.stderr


def test_markers_the_wrong_way_round_are_warned(tmp_path):
    _, _, take = take_files(tmp_path)
    r = evaluate_cli(tmp_path, take, "--markers", "shoulder=WRI,wrist=SHO")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["upper_rms_deg"] > 45 and "wrong way round" in m["segment_warning"]
    assert "wrong way round" in r.stderr and "Arm:WRI -> Arm:ELB" in r.stderr
    assert "wrong way round" in (tmp_path / "out" / "report.md").read_text()
