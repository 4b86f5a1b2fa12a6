"""The recorder: rotation, gaps, markers; a real ``armcapd record`` killed with SIGKILL or
stopped with SIGTERM. Ground truth: the blocks the test feeds, the replayed source file, or
what the synthetic rig produces for the recovered sequence numbers."""

import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from armcapd import config, dumps
from armcapd.drivers.base import Block
from armcapd.errors import ArmcapError
from armcapd.record import Recorder, part_path

CFG = config.load_default()
NCH = CFG.n_channels
RATE = CFG.rate_hz


def _blocks(n_samples, block=10, seed=0, hole_at=None, hole=0):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 65536, (n_samples, NCH), dtype=np.uint16)
    seq = np.arange(n_samples, dtype=np.int64) + 40
    if hole_at is not None:
        seq[hole_at:] += hole
    out = [Block(int(seq[a]), 1_000_000 * a, counts[a:a + block]) for a in range(0, n_samples, block)]
    return out, seq, counts


def test_rotation_by_duration_names_and_contents(tmp_path):
    blocks, seq, counts = _blocks(2000)
    path = tmp_path / "run.armcap"
    clock = type("Clock", (), {"t0": 7.0, "seq_origin": 30})   # the stream began at seq 30
    with Recorder(path, CFG, "test", rotate_s=0.5, clock=clock) as rec:
        rec.marker(45, "before the first block")
        for b in blocks:
            rec.write(b)
    names = [p.name for p in rec.files]
    assert names == ["run.armcap", "run-001.armcap", "run-002.armcap", "run-003.armcap"]
    parts = [dumps.read(p) for p in rec.files]
    assert all(len(d) == 500 and d.warnings == [] for d in parts)
    np.testing.assert_array_equal(np.concatenate([d.seq for d in parts]), seq)
    np.testing.assert_array_equal(np.concatenate([d.counts for d in parts]), counts)
    np.testing.assert_array_equal(np.concatenate([d.t for d in parts]), 7.0 + (seq - 30) / RATE)
    assert [d.header["part"] for d in parts] == [0, 1, 2, 3]
    assert parts[0].markers == [(45, "before the first block")]
    assert rec.samples == 2000 and rec.gaps == 0


def test_rotation_by_size_and_gap_count(tmp_path):
    blocks, seq, counts = _blocks(3000, hole_at=1200, hole=25)
    path = tmp_path / "big.armcap"
    with Recorder(path, CFG, "test", rotate_mb=0.05) as rec:
        for b in blocks:
            rec.write(b)
    assert len(rec.files) > 2
    assert all(p.stat().st_size < 0.05e6 + 2000 for p in rec.files)
    assert rec.files[1] == part_path(path, 1) == tmp_path / "big-001.armcap"
    parts = [dumps.read(p) for p in rec.files]
    np.testing.assert_array_equal(np.concatenate([d.seq for d in parts]), seq)
    np.testing.assert_array_equal(np.concatenate([d.counts for d in parts]), counts)
    assert rec.gaps == 1 and rec.lost == 25
    assert "1 gap(s) (25 samples lost)" in rec.summary()


def test_recorder_refuses_to_overwrite_and_wrong_suffix(tmp_path):
    p = tmp_path / "a.armcap"
    p.write_bytes(b"")
    with pytest.raises(ArmcapError, match="exists"):
        Recorder(p, CFG, "test")
    with pytest.raises(ArmcapError, match=r"must end in \.armcap"):
        Recorder(tmp_path / "a.csv", CFG, "test")


def _record_ends(data):
    unp = msgpack.Unpacker(raw=False)
    unp.feed(data)
    ends = []
    try:
        while True:
            unp.unpack()
            ends.append(unp.tell())
    except msgpack.OutOfData:
        return ends


@pytest.fixture
def replay_config(tmp_path):
    """A config whose driver replays a 20 s file in real time; returns (config path, source dump)."""
    rng = np.random.default_rng(5)
    src = tmp_path / "source.armcap"
    dumps.write(src, dumps.make_header(CFG, "test"), 0,
               rng.integers(0, 65536, (20_000, NCH), dtype=np.uint16))
    raw = dict(CFG.raw, driver={"name": "sim", "options": {"source": str(src), "speed": 1.0}})
    cfg = tmp_path / "replay.toml"
    cfg.write_text(config.dumps(raw))
    return cfg, dumps.read(src)


def _truth_synthetic():
    from armcapd import sim
    s = sim.synthesize(scenario=CFG.section("driver")["options"].get("scenario", "paper"), seed=0)
    return lambda seq: s.counts[seq % len(s.counts)]


def _start(tmp_path, args):
    out = tmp_path / "rec.armcap"
    proc = subprocess.Popen([sys.executable, "-m", "armcapd", "record", str(out), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180     # imports and warm-up, on a busy machine
    while not out.exists():
        assert proc.poll() is None, proc.communicate()
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no file after 180 s: {proc.communicate()}")
        time.sleep(0.01)
    return proc, out


@pytest.mark.parametrize("source", ["replay", "synthetic"])
def test_sigkill_mid_run_replays_to_the_last_complete_block(tmp_path, request, source):
    if source == "replay":
        cfg, src = request.getfixturevalue("replay_config")
        args, truth = ["-c", str(cfg)], (lambda seq: src.counts[seq])
    else:
        args, truth = [], _truth_synthetic()
    proc, out = _start(tmp_path, args)
    time.sleep(2.6)
    proc.send_signal(signal.SIGKILL)
    killed_ns = time.monotonic_ns()
    proc.wait()
    d = dumps.read(out)
    data = out.read_bytes()
    ends = _record_ends(data)
    assert d.dropped_tail_bytes == len(data) - ends[-1]
    if d.dropped_tail_bytes:
        assert any("truncated tail" in w for w in d.warnings)
    else:
        assert d.warnings == []
    elapsed = (killed_ns - d.header["start_mono_ns"]) / 1e9
    got = len(d) / RATE
    assert elapsed - 1.0 <= got <= elapsed + 0.05, (got, elapsed)
    np.testing.assert_array_equal(d.seq, d.seq[0] + np.arange(len(d)))
    np.testing.assert_array_equal(d.counts, truth(d.seq))


def test_sigterm_stops_cleanly_with_a_summary(tmp_path, replay_config):
    cfg, src = replay_config
    proc, out = _start(tmp_path, ["-c", str(cfg)])
    time.sleep(0.8)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    d = dumps.read(out)
    assert d.warnings == [] and d.dropped_tail_bytes == 0
    assert f"{len(d)} samples" in stdout and "0 gap(s)" in stdout and "1 file(s)" in stdout
    np.testing.assert_array_equal(d.counts, src.counts[d.seq])


def test_duration_and_rotation_flags(tmp_path, replay_config):
    cfg, src = replay_config
    out = tmp_path / "d.armcap"
    r = subprocess.run([sys.executable, "-m", "armcapd", "record", str(out), "-c", str(cfg),
                        "--duration", "0.6", "--rotate-s", "0.25"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    files = [out, tmp_path / "d-001.armcap", tmp_path / "d-002.armcap"]
    assert all(os.path.exists(f) for f in files) and "3 file(s)" in r.stdout
    parts = [dumps.read(f) for f in files]
    seq = np.concatenate([p.seq for p in parts])
    assert len(seq) == 600
    np.testing.assert_array_equal(seq, np.arange(600))
    np.testing.assert_array_equal(np.concatenate([p.counts for p in parts]), src.counts[:600])


def test_blocks_reach_the_file_within_100_ms_of_poll(tmp_path):
    blocks, seq, counts = _blocks(200)
    path = tmp_path / "live.armcap"
    with Recorder(path, CFG, "test") as rec:
        for b in blocks[:5]:
            rec.write(b)
        time.sleep(0.11)
        rec.poll()
        d = dumps.read(path)                       # what another process would see now
        np.testing.assert_array_equal(d.counts, counts[:50])
        assert d.warnings == []
        rec.marker(60, "m")
        for b in blocks[5:]:
            rec.write(b)
    d = dumps.read(path)
    np.testing.assert_array_equal(d.counts, counts)
    assert d.markers == [(60, "m")]


# --- a 24-bit converter, end to end through a real entry-point plug-in -------------------

WIDE_PLUGIN = '''
import numpy as np
from armcapd.drivers.base import Block, Driver, DriverState, EndOfStream, now_ns
from armcapd.drivers.options import Option


class WideDriver(Driver):
    """A 24-bit converter: sample k, channel c reads (base + 1000 k + 7 c) mod 2**24."""

    name = "wide24"
    OPTIONS = {"samples": Option(int, 3000, "samples", "how many before the end", minimum=1),
               "base": Option(int, 70000, "counts", "channel 0 of sample 0", minimum=0)}

    def _open(self):
        self._k = 0

    def _recv_internal(self, timeout):
        total = self.options["samples"]
        if self._k >= total:
            self.stats.state = DriverState.ENDED
            raise EndOfStream(self.name)
        k = self._k + np.arange(min(10, total - self._k))[:, None]
        self._k += len(k)
        c = (self.options["base"] + 1000 * k + 7 * np.arange(self.n_channels)) % (1 << 24)
        return Block(int(k[0, 0]), now_ns(), c.astype(np.uint32))
'''


def _wide_truth(n, base=70000):
    k = np.arange(n)[:, None]
    return (base + 1000 * k + 7 * np.arange(NCH)) % (1 << 24)


@pytest.fixture
def wide_rig(tmp_path):
    """The plug-in installed as a real distribution (dist-info, entry point) on a private path,
    and a 24-bit config that names it, streaming on ipc:// endpoints in tmp_path."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "armcap_wide.py").write_text(WIDE_PLUGIN)
    dist = site / "armcap_wide-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: armcap-wide\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[armcapd.drivers]\nwide24 = armcap_wide:WideDriver\n")
    raw = config.load_default().raw
    raw = {**raw, "adc": {**raw["adc"], "bits": 24},
           "driver": {"name": "wide24", "options": {"samples": 3000}},
           "stream": {**raw["stream"], "pub": f"ipc://{tmp_path}/pub", "ctl": f"ipc://{tmp_path}/ctl"}}
    cfg_path = tmp_path / "wide.toml"
    cfg_path.write_text(config.dumps(raw))
    env = {**os.environ, "PYTHONPATH": str(site)}

    def cli(*args, timeout=300):
        return subprocess.run([sys.executable, "-m", "armcapd", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=timeout)
    return cfg_path, cli


def test_a_24_bit_plugin_driver_end_to_end(tmp_path, wide_rig):
    """config check -> record -> convert to CSV and back -> run --driver -o with --record ->
    run --replay with --record: every count exact (70000 stays 70000), stored as <u4."""
    cfg_path, cli = wide_rig
    truth = _wide_truth(3000)
    assert truth.max() > 65535 and truth[0, 0] == 70000
    r = cli("config", "check", str(cfg_path))
    assert r.returncode == 0, r.stderr
    r = cli("record", "rec.armcap", "-c", str(cfg_path))
    assert r.returncode == 0, r.stderr
    rec = dumps.read(tmp_path / "rec.armcap")
    assert rec.header["count_dtype"] == "<u4" and rec.header["driver"] == "wide24"
    assert rec.counts.dtype == np.uint32 and rec.warnings == []
    np.testing.assert_array_equal(rec.counts, truth)
    for a, b in (("rec.armcap", "rec.csv"), ("rec.csv", "back.armcap")):
        r = cli("convert", a, b)
        assert r.returncode == 0, r.stderr
    assert (tmp_path / "rec.csv").read_text().splitlines()[2].split(",")[1] == "70000"
    np.testing.assert_array_equal(dumps.read(tmp_path / "back.armcap").counts, truth)
    # the live daemon, the plug-in chosen and set on the command line
    r = cli("run", "-c", str(cfg_path), "--driver", "wide24", "-o", "samples=1500", "-o", "base=0x20000",
            "--uncalibrated", "--record", "live.armcap")
    assert r.returncode == 0, r.stderr
    live = dumps.read(tmp_path / "live.armcap")
    assert live.header["count_dtype"] == "<u4"
    np.testing.assert_array_equal(live.counts, _wide_truth(1500, base=0x20000))
    # the recording replayed through the daemon, recorded again
    r = cli("run", "--replay", "back.armcap", "--speed", "max", "--uncalibrated", "-o", "block=64",
            "--record", "replayed.armcap")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(dumps.read(tmp_path / "replayed.armcap").counts, truth)


def test_a_plugin_declares_its_options_like_a_builtin(tmp_path, wide_rig):
    cfg_path, cli = wide_rig
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg_path.read_text().replace("samples = 3000", 'samples = "many"\nrate = 2'))
    r = cli("config", "check", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{bad}: driver.options.rate: unknown option (known: samples, base)" in r.stderr
    assert f"{bad}: driver.options.samples: expected a positive integer, got a string ('many')" in r.stderr
    r = cli("run", "-c", str(cfg_path), "-o", "samples=0")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("armcapd: error: driver 'wide24': -o samples=0: option samples: "
                                "expected a positive integer, got 0")
    r = cli("devices", "--options")
    assert "wide24: 2 option(s)" in r.stdout and "  samples: int [samples], default 3000" in r.stdout
