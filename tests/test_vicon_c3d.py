"""The C3D reader, on the real files of ../shared/data/vicon (against ezc3d read directly and the
raw header) and on hand-made files (written byte by byte here, as c3d.org's spec lays them out)
for each case real files show."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from armcapd.errors import DataError
from armcapd.evaluate import c3d, takes

ezc3d = pytest.importorskip("ezc3d", reason="the optional peer library ezc3d is not installed")

VICON = Path(__file__).resolve().parents[2] / "shared" / "data" / "vicon"
REAL = sorted(VICON.glob("*.c3d")) if VICON.is_dir() else []
OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")


# --- a C3D writer (float data, Intel byte order) -------------------------------------------

def _content(value) -> bytes:
    """A parameter's type, dimensions and data: str, list of str, or a numpy scalar/array."""
    if isinstance(value, str):
        return struct.pack("<bB", -1, 1) + bytes([max(len(value), 1)]) + value.encode().ljust(1)
    if isinstance(value, list) and value and all(isinstance(s, str) for s in value):
        width = max(max(len(s) for s in value), 1)
        return (struct.pack("<bB", -1, 2) + bytes([width, len(value)])
                + b"".join(s.encode().ljust(width) for s in value))
    arr = np.asarray(value)
    typ, fmt = (4, "<f4") if arr.dtype.kind == "f" else (2, "<i2")
    return struct.pack("<bB", typ, arr.ndim) + bytes(arr.shape) + arr.astype(fmt).tobytes()


def write_c3d(path, labels, xyz, residual=None, *, rate=100.0, first_frame=1, point=None,
              analog=None, analog_per_frame=1, groups=None):
    """A float C3D: ``xyz`` (points, frames, 3) mm, ``residual`` (points, frames) (default 1;
    negative: not seen), ``labels`` POINT:LABELS as given (any length), ``point`` more POINT
    parameters, ``analog`` (channels, frames * analog_per_frame), ``groups`` more groups."""
    xyz = np.asarray(xyz, dtype=float)
    n, frames = xyz.shape[:2]
    residual = np.ones((n, frames)) if residual is None else np.asarray(residual, dtype=float)
    analog = np.zeros((0, frames * analog_per_frame)) if analog is None else np.asarray(analog, dtype=float)
    m = len(analog)
    params = {"POINT": {"USED": np.int16(n), "SCALE": np.float32(-1.0), "RATE": np.float32(rate),
                        "FRAMES": np.int16(frames), "UNITS": "mm", "LABELS": list(labels),
                        "DATA_START": np.int16(0), **(point or {})},
              "ANALOG": {"USED": np.int16(m), "RATE": np.float32(rate * analog_per_frame),
                         "GEN_SCALE": np.float32(1.0),
                         **({"LABELS": [f"A{i + 1}" for i in range(m)], "SCALE": np.ones(m, np.float32),
                             "OFFSET": np.zeros(m, np.int16)} if m else {})},
              **(groups or {})}

    def section(data_start):
        items = []
        for gid, (group, ps) in enumerate(params.items(), 1):
            items.append((group, -gid, b"\x00"))
            for name, value in ps.items():
                value = np.int16(data_start) if name == "DATA_START" else value
                value = np.zeros(0, np.int16) if isinstance(value, list) and not value else value
                items.append((name, gid, _content(value) + b"\x00"))
        out = b""
        for k, (name, gid, body) in enumerate(items):
            offset = 0 if k == len(items) - 1 else 2 + len(body)
            out += struct.pack("<bb", len(name), gid) + name.encode() + struct.pack("<h", offset) + body
        return out

    blocks = (4 + len(section(0))) // 512 + 1
    par = (bytes([1, 0x50, blocks, 84]) + section(2 + blocks)).ljust(blocks * 512, b"\x00")
    head = bytearray(512)
    head[0], head[1] = 2, 0x50
    struct.pack_into("<HHHHH", head, 2, n, m * analog_per_frame, first_frame, first_frame + frames - 1, 10)
    struct.pack_into("<fHHf", head, 12, -1.0, 2 + blocks, analog_per_frame, rate)
    data = np.zeros((frames, 4 * n + m * analog_per_frame), dtype="<f4")
    for j in range(n):
        data[:, 4 * j:4 * j + 3], data[:, 4 * j + 3] = xyz[j], residual[j]
    if m:
        data[:, 4 * n:] = analog.reshape(m, frames, analog_per_frame).transpose(1, 2, 0).reshape(frames, -1)
    Path(path).write_bytes(bytes(head) + par + data.tobytes())


def cloud(n, frames=20, seed=0):
    return np.random.default_rng(seed).uniform(-900.0, 900.0, (n, frames, 3))


def info(path, *extra):
    return subprocess.run([sys.executable, "-m", "armcapd", "vicon", "info", str(path), *extra],
                          capture_output=True, text=True)


def one_clear_line(r):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


# --- the real files --------------------------------------------------------------------------

def _strings(group, name):
    out, k = [], 1
    while (name if k == 1 else f"{name}{k}") in group:
        out += [s.strip() for s in group[name if k == 1 else f"{name}{k}"]["value"]]
        k += 1
    return out


def independent(path):
    """The markers as ezc3d reads them (labels in order, (frames, 3) m), the rate and the header's
    first frame (read from the raw bytes: word 4, byte order from the processor type)."""
    c = ezc3d.c3d(str(path))
    point = c["parameters"]["POINT"]
    pts = c["data"]["points"]
    n = pts.shape[1]
    labels = _strings(point, "LABELS")[:n]
    outputs = {s for g in OUTPUT_GROUPS for s in _strings(point, g)}
    res = c["data"]["meta_points"]["residuals"][0]
    markers = []
    for j in range(n):
        if labels[j] in outputs:
            continue
        p = pts[:3, j].T / 1000.0
        p[(res[j] < 0) | (pts[:3, j] == 0).all(axis=0) | np.isnan(p).any(axis=1)] = np.nan
        markers.append((labels[j], p))
    raw = path.read_bytes()[:2048]
    order = ">" if raw[(raw[0] - 1) * 512 + 3] == 86 else "<"
    return markers, float(point["RATE"]["value"][0]), struct.unpack_from(order + "H", raw, 6)[0], n


@pytest.mark.skipif(not REAL, reason="../shared/data/vicon is not here")
@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_real_c3d_equals_ezc3d_read_directly(path):
    take = takes.read(path)
    markers, rate, first, used = independent(path)
    assert take.format == "c3d" and take.rate_hz == rate and take.first_frame == first
    assert [take.labels[k] for k in take.markers] == [lab for lab, _ in markers]
    assert len(set(take.markers)) == len(markers) <= used
    for name, (_, p) in zip(take.markers, markers):
        np.testing.assert_allclose(take.markers[name], p, rtol=0, atol=1e-12)
        assert take.visible(name) == np.isfinite(p).all(axis=1).mean()
    assert take.sections[0] == "POINT"


@pytest.mark.skipif(not REAL, reason="../shared/data/vicon is not here")
@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_real_c3d_info_json(path):
    r = info(path, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    markers, rate, first, _ = independent(path)
    assert set(s) == {"format", "rate_hz", "frames", "first_frame", "units", "sections", "markers"}
    assert s["format"] == "c3d" and s["rate_hz"] == rate and s["first_frame"] == first and s["units"] == "m"
    assert s["frames"] == len(markers[0][1])
    assert [m["visible"] for m in s["markers"]] == [float(np.isfinite(p).all(axis=1).mean()) for _, p in markers]
    assert len({m["name"] for m in s["markers"]}) == len(markers)


@pytest.mark.skipif(not (VICON / "btkdata__Gait.c3d").is_file(), reason="../shared/data/vicon is not here")
def test_real_repeated_labels_listed_apart_and_bare_lookup_refused():
    take = takes.read(VICON / "btkdata__Gait.c3d")
    knees = [k for k in take.markers if take.labels[k] == "RKNE"]
    assert len(knees) == 2
    with pytest.raises(DataError) as e:
        take.marker("RKNE")
    msg = str(e.value)
    assert "ambiguous" in msg and all(k in msg for k in knees)
    assert all(take.descriptions[k] in msg for k in knees) and "R.Knee.Medial" in msg
    a, b = (take.marker(k) for k in knees)
    assert not np.array_equal(a, b, equal_nan=True)


@pytest.mark.skipif(not (VICON / "btkdata__Eb015pr.c3d").is_file(), reason="../shared/data/vicon is not here")
def test_real_spare_labels_left_out():
    take = takes.read(VICON / "btkdata__Eb015pr.c3d")
    c = ezc3d.c3d(str(VICON / "btkdata__Eb015pr.c3d"))
    used = int(c["parameters"]["POINT"]["USED"]["value"][0])
    assert len(c["parameters"]["POINT"]["LABELS"]["value"]) > used == len(take.markers)
    assert "" not in take.labels.values()


# --- hand-made files: each case ------------------------------------------------------------

def test_spare_labels_and_missing_labels(tmp_path):
    xyz = cloud(3)
    write_c3d(tmp_path / "spare.c3d", ["A", "B", "C", "", "", "junk"], xyz)
    take = takes.read(tmp_path / "spare.c3d")
    assert list(take.markers) == ["A", "B", "C"]
    np.testing.assert_allclose(take.marker("C"), xyz[2] / 1000, atol=1e-7)   # float32 in the file
    write_c3d(tmp_path / "few.c3d", ["A"], xyz)
    assert list(takes.read(tmp_path / "few.c3d").markers) == ["A", "uname*2", "uname*3"]


def test_labels_past_255_in_labels2_and_labels3(tmp_path):
    n = 600
    labels = [f"Arm:M{i}" for i in range(n)]
    xyz = cloud(n, frames=4)
    write_c3d(tmp_path / "many.c3d", labels[:255], xyz,
              point={"LABELS2": labels[255:510], "LABELS3": labels[510:],
                     "DESCRIPTIONS": ["d"] * 255, "DESCRIPTIONS2": [f"desc {i}" for i in range(255, 510)]})
    take = takes.read(tmp_path / "many.c3d")
    assert list(take.markers) == labels
    for i in (0, 254, 255, 509, 510, 599):
        np.testing.assert_allclose(take.marker(f"M{i}"), xyz[i] / 1000, atol=1e-7)
    assert take.descriptions["Arm:M300"] == "desc 300" and take.descriptions["Arm:M599"] == ""


def test_repeated_labels_unique_names_ambiguous_bare_lookup(tmp_path):
    xyz = cloud(4)
    write_c3d(tmp_path / "rep.c3d", ["RKNE", "RANK", "RKNE", "RKNE#2"], xyz,
              point={"DESCRIPTIONS": ["R.Knee", "R.Ankle", "R.Knee.Medial", "odd"]})
    take = takes.read(tmp_path / "rep.c3d")
    assert len(take.markers) == 4 and len(set(take.markers)) == 4
    with pytest.raises(DataError) as e:
        take.marker("RKNE")
    msg = str(e.value)
    assert str(tmp_path / "rep.c3d") in msg and "ambiguous" in msg and "R.Knee.Medial" in msg and "(R.Knee)" in msg
    first, second = [k for k in take.markers if take.labels[k] == "RKNE"]
    np.testing.assert_allclose(take.marker(first), xyz[0] / 1000, atol=1e-7)
    np.testing.assert_allclose(take.marker(second), xyz[2] / 1000, atol=1e-7)
    np.testing.assert_allclose(take.marker("RKNE#2"), xyz[3] / 1000, atol=1e-7)   # the label in the file
    np.testing.assert_allclose(take.marker("RANK"), xyz[1] / 1000, atol=1e-7)


def test_bare_names_across_subjects(tmp_path):
    xyz = cloud(4)
    write_c3d(tmp_path / "s.c3d", ["Arm:SHO", "Arm:ELB", "John Doe:ELB", "Arm:WRI"], xyz)
    take = takes.read(tmp_path / "s.c3d")
    np.testing.assert_allclose(take.marker("SHO"), xyz[0] / 1000, atol=1e-7)
    np.testing.assert_allclose(take.marker("John Doe:ELB"), xyz[2] / 1000, atol=1e-7)
    with pytest.raises(DataError, match="'ELB' is ambiguous.*Arm:ELB.*John Doe:ELB"):
        take.marker("ELB")
    with pytest.raises(DataError, match="no marker 'KNE'"):
        take.marker("KNE")


def test_model_outputs_left_out(tmp_path):
    labels = ["S:LSHO", "S:LShoulderAngles", "S:LElbowForce", "S:LElbowMoment", "S:LElbowPower",
              "S:Speed", "S:GRF", "S:LELB"]
    groups = {"ANGLES": ["S:LShoulderAngles"], "FORCES": ["S:LElbowForce"], "MOMENTS": ["S:LElbowMoment"],
              "POWERS": ["S:LElbowPower"], "SCALARS": ["S:Speed"], "REACTIONS": ["S:GRF"]}
    xyz = cloud(len(labels))
    write_c3d(tmp_path / "m.c3d", labels, xyz, point=groups)
    take = takes.read(tmp_path / "m.c3d")
    assert list(take.markers) == ["S:LSHO", "S:LELB"]
    np.testing.assert_allclose(take.marker("LELB"), xyz[7] / 1000, atol=1e-7)
    assert len(take.outputs) == 6
    with pytest.raises(DataError, match="model output"):
        take.marker("LShoulderAngles")
    r = info(tmp_path / "m.c3d", "--json")
    assert [m["name"] for m in json.loads(r.stdout)["markers"]] == ["S:LSHO", "S:LELB"]
    write_c3d(tmp_path / "only.c3d", labels[1:3], xyz[1:3], point={"ANGLES": labels[1:2], "FORCES": labels[2:3]})
    assert "model outputs" in one_clear_line(info(tmp_path / "only.c3d"))


def test_zero_points_and_negative_residuals_not_seen(tmp_path):
    xyz = cloud(2, frames=10)
    xyz[0, 3] = 0.0                 # Vicon's gap
    xyz[1, 5, 0] = 0.0              # one coordinate 0 is a position
    res = np.ones((2, 10))
    res[1, 7:9] = -1.0
    write_c3d(tmp_path / "z.c3d", ["A", "B"], xyz, res)
    take = takes.read(tmp_path / "z.c3d")
    a, b = take.marker("A"), take.marker("B")
    assert np.isnan(a[3]).all() and np.isfinite(np.delete(a, 3, axis=0)).all()
    assert np.isnan(b[7:9]).all() and np.isfinite(b[5]).all() and b[5, 0] == 0.0
    assert take.visible("A") == 0.9 and take.visible("B") == 0.8


def test_marker_never_seen_listed_with_zero(tmp_path):
    xyz = cloud(2, frames=10)
    xyz[1] = 0.0
    write_c3d(tmp_path / "never.c3d", ["A", "*7"], xyz)
    s = json.loads(info(tmp_path / "never.c3d", "--json").stdout)
    assert s["markers"] == [{"name": "A", "visible": 1.0}, {"name": "*7", "visible": 0.0}]


def test_first_frame_and_sections(tmp_path):
    write_c3d(tmp_path / "f.c3d", ["A"], cloud(1, frames=30), rate=250.0, first_frame=1234,
              analog=np.zeros((2, 120)), analog_per_frame=4,
              groups={"FORCE_PLATFORM": {"USED": np.int16(1)}})
    r = info(tmp_path / "f.c3d", "--json")
    s = json.loads(r.stdout)
    assert s["first_frame"] == 1234 and s["frames"] == 30 and s["rate_hz"] == 250.0
    assert s["sections"] == ["POINT", "ANALOG", "FORCE_PLATFORM"]
    text = info(tmp_path / "f.c3d")
    assert text.returncode == 0 and "from frame 1234" in text.stdout and "A" in text.stdout


def test_rate_zero_refused(tmp_path):
    write_c3d(tmp_path / "r0.c3d", ["A"], cloud(1), rate=0.0)
    with pytest.raises(DataError, match="rate"):
        c3d.read(tmp_path / "r0.c3d")
    line = one_clear_line(info(tmp_path / "r0.c3d"))
    assert "r0.c3d" in line and "RATE" in line


def test_no_points_names_what_it_holds(tmp_path):
    write_c3d(tmp_path / "analog.c3d", [], np.zeros((0, 10, 3)), analog=np.zeros((3, 10)))
    line = one_clear_line(info(tmp_path / "analog.c3d", "--json"))
    assert "analog.c3d" in line and "no 3D points" in line and "ANALOG" in line


@pytest.mark.parametrize("content", [b"", b"not a c3d file at all" * 40, None])
def test_bad_c3d_one_line(tmp_path, content):
    path = tmp_path / "bad.c3d"
    if content is not None:
        path.write_bytes(content)
    assert "bad.c3d" in one_clear_line(info(path))


def test_truncated_c3d_one_line(tmp_path):
    write_c3d(tmp_path / "t.c3d", ["A", "B"], cloud(2, frames=50))
    raw = (tmp_path / "t.c3d").read_bytes()
    (tmp_path / "t.c3d").write_bytes(raw[:1100])
    assert "t.c3d" in one_clear_line(info(tmp_path / "t.c3d"))


def test_without_ezc3d_the_extra_is_named(tmp_path):
    write_c3d(tmp_path / "t.c3d", ["A"], cloud(1))
    code = ("import sys; sys.modules['ezc3d'] = None\nfrom armcapd.cli import main\n"
            f"sys.exit(main(['vicon', 'info', {str(tmp_path / 't.c3d')!r}]))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    line = one_clear_line(r)
    assert "ezc3d" in line and "armcapd[c3d]" in line
