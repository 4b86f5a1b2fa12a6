"""The Nexus CSV reader, on the real exports of ../shared/data/vicon (against the csv module, and
against the same trials' C3D files) and on hand-made files for each case real exports show."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from armcapd.errors import DataError
from armcapd.evaluate import nexus_csv, takes

VICON = Path(__file__).resolve().parents[2] / "shared" / "data" / "vicon"
REAL = sorted(VICON.glob("*.csv")) if VICON.is_dir() else []
needs_shared = pytest.mark.skipif(not REAL, reason="../shared/data/vicon is not here")


def info(path, *extra):
    return subprocess.run([sys.executable, "-m", "armcapd", "vicon", "info", str(path), *extra],
                          capture_output=True, text=True)


def one_clear_line(r):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def independent(path):
    """The Trajectories section through the csv module, whole file in memory: rate, first frame,
    {name: (frames, 3) m} of every named column triple (model outputs included), units row or not."""
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = list(csv.reader(f))
    i = next(i for i, r in enumerate(rows) if r and r[0].strip().lower() == "trajectories")
    units = not rows[i + 4][0].strip()
    start = i + 5 if units else i + 4
    end = next((k for k in range(start, len(rows)) if not any(c.strip() for c in rows[k])), len(rows))
    data = rows[start:end]
    frames = [int(r[0]) for r in data]
    assert frames == list(range(frames[0], frames[0] + len(frames)))
    out = {}
    for col, name in enumerate(rows[i + 2]):
        if name.strip():
            cells = [[r[col + a] if col + a < len(r) else "" for a in range(3)] for r in data]
            p = np.array([[float(c) if all(x.strip() for x in row) else np.nan for c in row] for row in cells])
            out[name.strip()] = p / 1000.0
    return float(rows[i + 1][0]), frames[0], out, units


@needs_shared
@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_real_csv_equals_the_csv_module(path):
    take = takes.read(path)
    rate, first, cols, units = independent(path)
    assert take.format == "nexus-csv" and take.rate_hz == rate and take.first_frame == first
    assert set(take.markers) | set(take.outputs) == set(cols) and len(take.markers) > 0
    assert list(take.markers) == [n for n in cols if n in take.markers]
    for name, p in take.markers.items():
        np.testing.assert_allclose(p, cols[name], rtol=0, atol=1e-12)
        assert take.visible(name) == np.isfinite(cols[name]).all(axis=1).mean()
    assert ("no units row: values taken as mm" in take.notes) == (not units)


SAME_TRIAL = [("pyomeca__markers.csv", "pyomeca__markers_analogs.c3d"),
              ("pycgm__Sample_Static.csv", "pycgm__Sample_Static.c3d")]   # ../shared/data/vicon/README.md


@needs_shared
@pytest.mark.parametrize("csv_name, c3d_name", SAME_TRIAL)
def test_real_csv_agrees_with_the_same_trials_c3d(csv_name, c3d_name):
    pytest.importorskip("ezc3d", reason="the optional peer library ezc3d is not installed")
    a, b = takes.read(VICON / csv_name), takes.read(VICON / c3d_name)
    assert list(a.markers) == list(b.markers) and sorted(a.outputs) == sorted(b.outputs)
    assert (a.rate_hz, a.first_frame, a.n_frames) == (b.rate_hz, b.first_frame, b.n_frames)
    for name in a.markers:
        p, q = a.markers[name], b.markers[name]
        assert np.array_equal(np.isnan(p), np.isnan(q)), name
        # the CSV's rounding: 6 significant digits at worst (half a unit: 5e-6 relative), C3D float32
        np.testing.assert_allclose(p, q, rtol=6e-6, atol=1e-9, equal_nan=True)


@needs_shared
def test_real_info_json_and_warnings():
    old = next((p for p in REAL if "Static" in p.name), None)
    for path in REAL:
        r = info(path, "--json")
        assert r.returncode == 0, r.stderr
        s = json.loads(r.stdout)
        rate, first, cols, units = independent(path)
        assert set(s) == {"format", "rate_hz", "frames", "first_frame", "units", "sections", "markers"}
        assert (s["format"], s["rate_hz"], s["first_frame"], s["units"]) == ("nexus-csv", rate, first, "m")
        assert s["frames"] == len(next(iter(cols.values())))
        assert s["sections"] and s["sections"][0].lower() == "trajectories"
        assert ("mm" in r.stderr) == (not units)
    if old is not None:
        assert "model outputs" in info(old).stderr


# --- hand-made files -------------------------------------------------------------------------

NEXUS2 = """Devices
1000
,,Force Plate 1 - Force,,,
Frame,Sub Frame,Fx,Fy,Fz
,,N,N,N
7,0,0.5,0.1,2
7,1,0.6,0.2,3
{commas}
TRAJECTORIES
100
,,Arm:SHO,,,John Doe:ELB,,,Arm:GONE,,
Frame,Sub Frame,X,Y,Z,X,Y,Z,X,Y,Z
,,mm,mm,mm,mm,mm,mm,mm,mm,mm
7,0,1.5,2.5,1000,10,20,400,,,
8,0,1.6,2.6,1001,,,,,,
9,0,1.8,2.8,1003,12,,402,,,
10,0,1.9,2.9,1004,13,23,403,,,
{after}"""


def write(tmp_path, text, name="take.csv"):
    path = tmp_path / name
    path.write_text(text, newline="")
    return path


@pytest.mark.parametrize("commas, after, sections", [
    ("", "\nModel Outputs\n100\n,,Arm:LElbowAngles\n", ["Devices", "TRAJECTORIES", "Model Outputs"]),
    (",,,,", "", ["Devices", "TRAJECTORIES"]),
    (",,,,", "Model Outputs\n100\n,,Arm:LElbowAngles\n", ["Devices", "TRAJECTORIES", "Model Outputs"]),
])
def test_devices_first_commas_between_and_any_case(tmp_path, commas, after, sections):
    text = NEXUS2.format(commas=commas, after=after)
    take = takes.read(write(tmp_path, text.replace("\n", "\r\n")))
    assert take.sections == sections and take.rate_hz == 100.0 and take.first_frame == 7 and take.n_frames == 4
    np.testing.assert_allclose(take.marker("SHO"), [[1.5e-3, 2.5e-3, 1.0], [1.6e-3, 2.6e-3, 1.001],
                                                    [1.8e-3, 2.8e-3, 1.003], [1.9e-3, 2.9e-3, 1.004]])
    elb = take.marker("ELB")
    assert np.isnan(elb[1:3]).all() and np.isfinite(elb[[0, 3]]).all()   # one cell empty: not seen
    assert take.visible("Arm:GONE") == 0.0 and np.isnan(take.marker("GONE")).all()
    assert take.notes == []


def test_section_names_in_any_case(tmp_path):
    for title in ("Trajectories", "TRAJECTORIES", "trajectories"):
        take = takes.read(write(tmp_path, f"{title}\n50\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,m,m,m\n1,0,1,2,3\n"))
        assert take.sections == [title] and take.rate_hz == 50.0
        np.testing.assert_allclose(take.marker("M"), [[1.0, 2.0, 3.0]])


def test_older_layout_field_header_no_units_row(tmp_path):
    text = ("Title\nDate:\nTime:\nType:\nDescription:,\"\"\nNotes:,\"\"\n\nTRAJECTORIES\n120,Hz\n"
            ",LSHO,,,*12,,,LElbowAngles,,,RKneeMoment,,,LELB,,\nField #,X,Y,Z,X,Y,Z,X,Y,Z,X,Y,Z,X,Y,Z\n"
            "31,1,2,3,,,,10,20,30,1,1,1,4,5,6\n32,1.5,2.5,3.5,7,8,9,11,21,31,1,1,1,,,\n")
    path = write(tmp_path, text)
    take = takes.read(path)
    assert list(take.markers) == ["LSHO", "*12", "LELB"] and take.outputs == ["LElbowAngles", "RKneeMoment"]
    assert take.rate_hz == 120.0 and take.first_frame == 31 and take.sections == ["TRAJECTORIES"]
    np.testing.assert_allclose(take.marker("LSHO"), [[1e-3, 2e-3, 3e-3], [1.5e-3, 2.5e-3, 3.5e-3]])
    assert take.visible("*12") == 0.5 and take.visible("LELB") == 0.5
    r = info(path)
    assert r.returncode == 0 and "taken as mm" in r.stderr and "model outputs" in r.stderr
    assert "taken as mm" not in r.stdout and "*12" in r.stdout
    r = info(path, "--json")
    assert json.loads(r.stdout) == {            # stdout holds the JSON alone, the notes go to stderr
        "format": "nexus-csv", "rate_hz": 120.0, "frames": 2, "first_frame": 31, "units": "m",
        "sections": ["TRAJECTORIES"], "markers": [{"name": "LSHO", "visible": 1.0}, {"name": "*12", "visible": 0.5},
                                                  {"name": "LELB", "visible": 0.5}]}
    assert "taken as mm" in r.stderr


def test_frames_numbered_with_a_gap_and_latin1_names(tmp_path):
    text = "Trajectories\n100\n,,Daphnée:STER,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n5,0,1,2,3\n7,0,4,5,6\n"
    path = tmp_path / "latin.csv"
    path.write_bytes(text.encode("cp1252"))
    take = takes.read(path)
    assert list(take.markers) == ["Daphnée:STER"] and take.n_frames == 3 and take.first_frame == 5
    assert np.isnan(take.marker("STER")[1]).all() and take.visible("Daphnée:STER") == pytest.approx(2 / 3)
    s = json.loads(info(path, "--json").stdout)
    assert s["markers"] == [{"name": "Daphnée:STER", "visible": 2 / 3}]


def test_repeated_names_in_a_csv(tmp_path):
    text = "Trajectories\n100\n,,S:A,,,S:A,,\nFrame,Sub Frame,X,Y,Z,X,Y,Z\n,,mm,mm,mm,mm,mm,mm\n1,0,1,2,3,4,5,6\n"
    take = takes.read(write(tmp_path, text))
    assert list(take.markers) == ["S:A#1", "S:A#2"]
    np.testing.assert_allclose(take.marker("S:A#2"), [[4e-3, 5e-3, 6e-3]])
    with pytest.raises(DataError, match="ambiguous"):
        take.marker("A")


def test_writer_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    m = {"SHO": rng.normal(size=(50, 3)), "ELB": rng.normal(size=(50, 3))}
    m["ELB"][10:14] = np.nan
    nexus_csv.write(tmp_path / "v.csv", m, 120.0, subject="Arm", first_frame=200)
    take = takes.read(tmp_path / "v.csv")
    assert take.first_frame == 200 and list(take.markers) == ["Arm:SHO", "Arm:ELB"]
    np.testing.assert_allclose(take.marker("ELB"), m["ELB"], atol=1e-6)


@pytest.mark.parametrize("text, words", [
    ("Devices\n1000\n,,FP\nFrame,Sub Frame,Fx\n,,N\n1,0,2\n", ["no Trajectories section", "it holds: Devices"]),
    ("Model Outputs\n100\n,,Arm:LElbowAngles,,\nFrame,Sub Frame,X,Y,Z\n,,deg,deg,deg\n1,0,1,2,3\n",
     ["no Trajectories section", "Model Outputs"]),
    ("", ["no Trajectories section", "not a Vicon Nexus CSV export"]),
    ("Trajectories\n0\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,3\n", ["line 2", "rate", "positive"]),
    ("Trajectories\n100\n", ["line 2", "ends inside its header"]),
    ("Trajectories\n100\n,,M,,\nTime,X,Y,Z\n1,0,1,2,3\n", ["line 4", "Frame,Sub Frame"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y\n,,mm,mm\n", ["line 4", "'M'", "X, Y, Z"]),
    ("Trajectories\n100\n,,,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,3\n", ["line 3", "no markers"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,in,in,in\n1,0,1,2,3\n", ["line 5", "unit", "'in'"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n\n", ["no frames"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,3\n2,0,1,x,3\n", ["line 7", "'M'", "'x'"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n2,0,1,2,3\n2,0,1,2,3\n", ["line 7", "frame 2"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1.5,0,1,2,3\n", ["line 6", "frame number"]),
    ("Trajectories\n100\n,,M,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,\x003\n", ["line 6", "NUL"]),
    ("Model Outputs\n100\n,,Arm:LElbowAngles,,\n", ["no Trajectories section", "Model Outputs"]),
])
def test_bad_csv_one_clear_line(tmp_path, text, words):
    path = write(tmp_path, text, "bad.csv")
    with pytest.raises(DataError) as e:
        takes.read(path)
    for w in [str(path), *words]:
        assert w in str(e.value)
    line = one_clear_line(info(path, "--json"))
    assert str(path) in line and words[0] in line


def test_missing_file_and_folder_one_line(tmp_path):
    assert "nothere.csv" in one_clear_line(info(tmp_path / "nothere.csv"))
    (tmp_path / "dir.csv").mkdir()
    assert "dir.csv" in one_clear_line(info(tmp_path / "dir.csv"))
    (tmp_path / "bin.csv").write_bytes(bytes(range(256)) * 50)
    assert "bin.csv" in one_clear_line(info(tmp_path / "bin.csv"))


def test_semicolons_and_decimal_commas(tmp_path):
    """An export made under European locale settings: ';' between cells, ',' as the decimal mark."""
    text = ("Trajectories;;;;\n119,88;;;;\n;;Arm:SHO;;\nFrame;Sub Frame;X;Y;Z\n;;mm;mm;mm\n"
            "1;0;-391,888;-6180,01;1734,43\n2;0;;;\n")
    take = takes.read(write(tmp_path, text))
    assert take.rate_hz == 119.88 and take.sections == ["Trajectories"]
    np.testing.assert_allclose(take.marker("SHO")[0], [-0.391888, -6.18001, 1.73443])
    assert np.isnan(take.marker("SHO")[1]).all()
    take = takes.read(write(tmp_path, text.replace(",", "."), "dots.csv"))
    np.testing.assert_allclose(take.marker("SHO")[0], [-0.391888, -6.18001, 1.73443])
