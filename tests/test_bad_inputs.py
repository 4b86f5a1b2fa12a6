"""Every subcommand over a table of bad inputs, each in a real ``python -m armcapd`` process:
exit 2, exactly one line on stderr, never a traceback (issue 14 items 7 and 9)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
from armcapd import config, dumps

N = 200   # samples in the small dumps


def _files(d: Path) -> None:
    """The inputs the table refers to, each small, written into ``d``."""
    cfg = config.load_default()
    text = config.default_path().read_text(encoding="utf-8")
    counts = np.full((N, cfg.raw["adc"]["channels"]), 32768, dtype=np.uint16)
    header = dumps.make_header(cfg, "sim")
    dumps.write(d / "ok.armcap", header, 0, counts)
    dumps.write(d / "ok.csv", header, 0, counts)
    (d / "cfg.toml").write_text(text, encoding="utf-8")
    for name, key, value in (("rate500", "rate_hz", "500.0"), ("ratenan", "rate_hz", "nan"),
                             ("rateinf", "rate_hz", "inf"), ("rate1e300", "rate_hz", "1e300"),
                             ("rate1e-300", "rate_hz", "1e-300")):
        lines = [f"{key} = {value}" if ln.split("=")[0].strip() == key else ln
                 for ln in text.splitlines()]
        assert lines != text.splitlines(), key
        (d / f"{name}.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    (d / "hwm.toml").write_text(f"{text}\n[stream]\nhwm = {2**63 - 1}\n", encoding="utf-8")
    (d / "absurd.toml").write_text(text.replace("link_length_m = 0.60", "link_length_m = 1e308", 1),
                                   encoding="utf-8")
    (d / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (d / "deep.toml").write_text("a = " + "[" * 50_000 + "]" * 50_000 + "\n", encoding="utf-8")
    (d / "binary.json").write_bytes(bytes(range(256)) * 4)
    cal = {"E12": np.eye(3).tolist(), "e1": [1, 0, 0], "e2": [1, 0, 0], "L1": [0, 0, -1],
           "L2": [0, 0, -1],
           "corrections": {"units": {}, **{s: {"acc_gain": np.eye(3).tolist(), "acc_bias": [0, 0, 0],
                                               "gyro_gain": np.zeros((3, 3)).tolist(),
                                               "gyro_bias": [0, 0, 0]}
                                           for s in ("upper_arm", "forearm")}}}
    (d / "zerogain.json").write_text(json.dumps(cal), encoding="utf-8")
    (d / "rows0.csv").write_text("t," + ",".join(f"ch{i}" for i in range(32)) + "\n", encoding="utf-8")
    for name, change in (("ch0", {"channels": 0}), ("chm1", {"channels": -1}),
                         ("t0str", {"t0": "0"}), ("bitsstr", {"bits": "16"}),
                         ("ratestr", {"rate_hz": "1000"}), ("cfgint", {"config": 7}),
                         ("noorigin", {"origin_seq": 0})):
        (d / f"{name}.armcap").write_bytes(msgpack.packb({**header, **change}))
    lines = (d / "ok.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    j = json.loads(lines[0].split(":", 1)[1])
    (d / "ch0.csv").write_text(lines[0].split(":", 1)[0] + ": " + json.dumps({**j, "channels": 0})
                               + "\n" + "".join(lines[1:]), encoding="utf-8")
    vicon = ["Trajectories", "{rate}", ",,Arm:SHO,,", "Frame,Sub Frame,X,Y,Z", ",,mm,mm,mm",
             "1,0,1,2,3", "{second},0,1,2,3", ""]
    for name, rate, second in (("vinf", "1e999", 2), ("vjump", "100", 10**12)):
        (d / f"{name}.csv").write_text("\n".join(vicon).format(rate=rate, second=second), encoding="utf-8")
    (d / "ro").mkdir()
    (d / "ro").chmod(0o500)
    (d / "pose.csv").write_text("t\n", encoding="utf-8")


#: (subcommand and arguments, a word the one line must hold); paths are inside the test's folder
CASES = [
    ("config check binary.toml", "binary.toml"),
    ("config check deep.toml", "nested"),
    ("config check nope.toml", "nope.toml"),
    ("devices --bogus", "bogus"),
    ("simulate out --seed -1", "--seed"),
    (f"simulate out --seed {2**70}", "--seed"),
    ("simulate ok.csv", "ok.csv"),
    ("simulate missing/out", "missing"),
    ("evaluate pose.csv --vicon vinf.csv -o ev --search 1e9", "--search"),
    ("evaluate pose.csv --vicon vinf.csv -o missing/ev", "missing"),
    ("evaluate pose.csv --vicon vinf.csv -o pose.csv", "pose.csv"),
    ("vicon info vinf.csv", "rate"),
    ("vicon info vjump.csv", "jump"),
    ("view --port 99999", "port"),
    ("record -c ratenan.toml --duration 1 r.armcap", "rate_hz"),
    ("record -c rateinf.toml --duration 1 r.armcap", "rate_hz"),
    ("record -c rate1e300.toml --duration 1 r.armcap", "rate_hz"),
    ("record -c rate1e-300.toml --duration 1 r.armcap", "rate_hz"),
    ("record --duration nan r.armcap", "--duration"),
    ("record --duration 0 r.armcap", "--duration"),
    ("record --duration -1 r.armcap", "--duration"),
    ("record --duration 1 ok.armcap", "exists"),
    ("record --duration 1 missing/r.armcap", "missing"),
    ("record -c binary.toml r.armcap", "binary.toml"),
    ("convert ch0.armcap x.csv", "channels"),
    ("convert chm1.armcap x.csv", "channels"),
    ("convert t0str.armcap x.csv", "t0"),
    ("convert bitsstr.armcap x.csv", "bits"),
    ("convert ratestr.armcap x.csv", "rate_hz"),
    ("convert cfgint.armcap x.csv", "config"),
    ("convert noorigin.armcap x.csv", "origin_t"),
    ("convert ch0.csv x.armcap", "channels"),
    ("convert rows0.csv x.armcap", "rows0.csv"),
    ("convert ok.armcap ok.csv", "exists"),
    ("calibrate ok.armcap -o ok.armcap", "input"),
    ("calibrate ok.armcap -c cfg.toml -o cfg.toml", "input"),
    ("calibrate ok.armcap -o ok.csv", "--force"),
    ("calibrate ok.armcap -o missing/cal.json", "missing"),
    ("calibrate ok.armcap -o ro/cal.json", "ro"),
    ("calibrate ok.armcap -c rate500.toml -o cal.json", "rate_hz"),
    ("calibrate rows0.csv -c cfg.toml -o cal.json", "rows0.csv"),
    ("calibrate --live --timeout -1 -o cal.json", "--timeout"),
    ("calibrate --live --endpoint foo://bar -o cal.json", "--endpoint"),
    ("process ok.armcap --calibration zerogain.json -o ok.armcap", "input"),
    ("process ok.armcap --calibration zerogain.json -o zerogain.json", "input"),
    ("process ok.armcap --calibration zerogain.json -o ro/pose.csv", "ro"),
    ("process ok.armcap --calibration zerogain.json -o missing/pose.csv", "missing"),
    ("process ok.armcap --calibration zerogain.json --final-position nan 0 0 -o p.csv", "final"),
    ("process ok.armcap --calibration zerogain.json --final-position inf 0 0 -o p.csv", "final"),
    ("process ok.armcap -c rate500.toml --calibration zerogain.json -o p.csv", "rate_hz"),
    ("process ok.armcap --calibration zerogain.json -o p.csv", "gyro_gain"),
    ("process ok.armcap --calibration binary.json -o p.csv", "binary.json"),
    ("run -c hwm.toml", "hwm"),
    ("run -c rateinf.toml", "rate_hz"),
    ("run --wait-subscribers -1", "--wait-subscribers"),
    ("run --record missing/r.armcap", "missing"),
    ("run --pub foo://bar", "--pub"),
    ("run --ctl tcp://127.0.0.1:99999", "port"),
    ("config check absurd.toml", "link_length_m"),
    ("tail --endpoint foo://bar", "--endpoint"),
    ("tail --endpoint tcp://127.0.0.1:99999", "port"),
    ("ctl --endpoint foo://bar status", "--endpoint"),
    ("ctl --timeout -1 status", "--timeout"),
    ("ctl --timeout nan status", "--timeout"),
    ("keys generate ok.armcap", "ok.armcap"),
    ("warm -c absurd.toml", "link_length_m"),
]


def _run(d: Path, argv: str):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    p = subprocess.run([sys.executable, "-m", "armcapd", *argv.split()], cwd=d, env=env,
                       capture_output=True, text=True, timeout=120)
    return argv, p


def test_every_subcommand_refuses_bad_input_in_one_line(tmp_path):
    _files(tmp_path)
    listed = subprocess.run([sys.executable, "-m", "armcapd", "--help"], capture_output=True,
                            text=True, check=True).stdout
    commands = set(re.findall(r"^    ([a-z]+)  ", listed, re.M))
    assert {"run", "tail", "ctl", "record", "convert", "simulate", "calibrate", "process",
            "evaluate", "keys", "config", "devices", "vicon"} <= commands, listed
    missing = commands - {argv.split()[0] for argv, _ in CASES}
    assert not missing, f"no bad-input case for {missing}"
    # root writes into a read-only folder: those cases only where the folder's mode holds
    cases = [c for c in CASES if os.geteuid() != 0 or " ro/" not in c[0]]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda c: _run(tmp_path, c[0]), cases))
    bad = []
    for (argv, p), (_, word) in zip(results, cases):
        lines = p.stderr.splitlines()
        if (p.returncode != 2 or len(lines) != 1 or "Traceback" in p.stderr
                or word.lower() not in p.stderr.lower()):
            bad.append(f"armcapd {argv}: exit {p.returncode}, stderr {p.stderr[-600:]!r}")
    assert not bad, "\n".join(bad)
