"""Config validation: every problem reported with file and key path; the contract form accepted."""

import subprocess
import sys
import tomllib

import pytest

from armcapd import config
from armcapd.errors import ConfigError

CONTRACT = """
[adc]
channels = 32
bits = 16
volts = [0.0, 5.0]
rate_hz = 1000

[sensors.upper_arm]
link_length_m = 0.60
sensor_distance_m = 0.30

[sensors.upper_arm.acc_low]
channels = [0, 1, 2]
zero_v = 1.50
v_per_unit = 0.174
range = 5.0

[sensors.upper_arm.acc_high]
channels = [3, 4, 5]
zero_v = 2.50
v_per_unit = 0.008
range = 120.0

[sensors.upper_arm.gyro_low]
channels = [6, 7, 8]
zero_v = 1.35
v_per_unit = 0.00067
range = 300.0

[sensors.upper_arm.gyro_high]
channels = [9, 10, 11]
zero_v = 2.50
v_per_unit = 0.0005
range = 4000.0

[sensors.forearm]
link_length_m = 0.60
sensor_distance_m = 0.30

[sensors.forearm.acc_low]
channels = [12, 13, 14]
zero_v = [1.50, 1.51, 1.49]
v_per_unit = [0.174, 0.175, 0.173]
range = 5.0

[sensors.forearm.acc_high]
channels = [15, 16, 17]
zero_v = 2.50
v_per_unit = 0.008
range = 120.0

[sensors.forearm.gyro_low]
channels = [18, 19, 20]
zero_v = 1.35
v_per_unit = 0.00067
range = 300.0

[sensors.forearm.gyro_high]
channels = [21, 22, 23]
zero_v = 2.50
v_per_unit = 0.0005
range = 4000.0
"""


def problems_of(text, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    assert info.value.path == str(path)
    return info.value.problems


def test_contract_form_is_accepted_as_it_stands():
    cfg = config.loads(CONTRACT, "contract.toml")
    fa = cfg.sensors["forearm"].parts["acc_low"]
    assert list(fa.channels) == [12, 13, 14]
    assert list(fa.zero_v) == [1.50, 1.51, 1.49]      # one per axis
    ug = cfg.sensors["upper_arm"].parts["gyro_low"]
    assert list(ug.zero_v) == [1.35] * 3               # a number for all axes
    assert ug.unit == "deg/s" and fa.unit == "g"
    assert cfg.rate_hz == 1000 and cfg.n_channels == 32
    # defaults filled in for sections the contract leaves out
    assert cfg.section("driver")["name"] == "sim"
    assert cfg.section("stream")["pub"] == "tcp://127.0.0.1:5555"


def test_shipped_config_is_valid_and_installed_as_package_data():
    cfg = config.load_default()
    assert config.default_path().name == "default.toml"
    used = sorted(int(c) for s in cfg.sensors.values() for p in s.parts.values() for c in p.channels)
    assert used == list(range(24))


def test_every_problem_is_reported_with_its_key_path(tmp_path):
    text = (CONTRACT
            .replace("channels = [6, 7, 8]", "channels = [6, 7, 2]")            # 2 used twice
            .replace("channels = [21, 22, 23]", "channels = [21, 22, 40]")      # beyond the card
            .replace("channels = [18, 19, 20]", "channels = [18, 19]")          # missing axis z
            .replace("v_per_unit = 0.008\nrange = 120.0\n\n[sensors.upper_arm.gyro_low]",
                     "v_per_unit = -0.008\nrange = 120.0\n\n[sensors.upper_arm.gyro_low]")
            .replace("rate_hz = 1000", "rate_hz = \"fast\"\nrate_hx = 1000"))   # wrong type + misspelt
    probs = problems_of(text, tmp_path)
    joined = "\n".join(probs)
    assert "sensors.upper_arm.gyro_low.channels: channel 2 (z) is already used by sensors.upper_arm.acc_low.channels (z)" in joined
    assert "sensors.forearm.gyro_high.channels: channel 40 (z) is beyond the card's 32 channels" in joined
    assert "sensors.forearm.gyro_low.channels: expected 3 channels [x, y, z] (missing axis z)" in joined
    assert "sensors.upper_arm.acc_high.v_per_unit: must be positive" in joined
    assert "adc.rate_hz: expected a number, got a string ('fast')" in joined
    assert any(p.startswith("adc.rate_hx: unknown key") for p in probs)   # named as itself
    assert len(probs) == 6


def test_missing_tables_and_keys(tmp_path):
    text = CONTRACT.split("[sensors.forearm]")[0].replace("range = 300.0\n", "")
    probs = problems_of(text, tmp_path)
    assert "sensors.forearm: missing table" in probs
    assert "sensors.upper_arm.gyro_low.range: missing key" in probs


def test_unknown_key_deep_inside_a_part(tmp_path):
    probs = problems_of(CONTRACT.replace("range = 5.0\n", "range = 5.0\nrnage = 5.0\n", 1), tmp_path)
    assert len(probs) == 1 and probs[0].startswith("sensors.upper_arm.acc_low.rnage: unknown key")


def test_not_toml_names_the_line(tmp_path):
    probs = problems_of("[adc]\nchannels = = 3\n", tmp_path)
    assert len(probs) == 1 and "line 2" in probs[0]


def test_dumps_round_trips():
    raw = config.loads(CONTRACT).raw
    again = config.from_dict(tomllib.loads(config.dumps(raw)))
    assert again.raw == raw


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "armcapd", *args], capture_output=True, text=True, timeout=60)


def test_cli_check_ok_and_errors(tmp_path):
    ok = run_cli("config", "check", str(config.default_path()))
    assert ok.returncode == 0, ok.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text(CONTRACT.replace("rate_hz = 1000", "rate_hz = 0"))
    res = run_cli("config", "check", str(bad))
    assert res.returncode == 2
    assert f"{bad}: adc.rate_hz: must be positive, got 0" in res.stderr
    assert "Traceback" not in res.stderr


SERIAL_OPTIONS = """
[driver]
name = "serial"
[driver.options]
port = "/dev/ttyACM0"
baudrate = "fast"
parity = "even"
backoff_s = -1.0
"""


def test_cli_check_names_each_bad_driver_option_on_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(CONTRACT + SERIAL_OPTIONS)
    res = run_cli("config", "check", str(bad))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.splitlines()
    assert lines[0] == f"armcapd: error: {bad}: 3 problems in the config"
    assert lines[1:] == [
        f"  {bad}: driver.options.parity: unknown option (known: port, baudrate, backoff_s, backoff_max_s)",
        f"  {bad}: driver.options.baudrate: expected a positive integer, got a string ('fast')",
        f"  {bad}: driver.options.backoff_s: expected a positive number, got -1.0"]


@pytest.mark.parametrize("options,problem", [
    ({"speed": 0}, "driver.options.speed: expected a positive number or 'max', got 0"),
    ({"speed": "fast"}, "driver.options.speed: expected a positive number or 'max', got a string ('fast')"),
    ({"loop": 1}, "driver.options.loop: expected true or false, got an integer (1)"),
    ({"seed": -1}, "driver.options.seed: expected an integer >= 0, got -1"),
    ({"block": 2.5}, "driver.options.block: expected a positive integer, got a number (2.5)"),
    ({"source": 3}, "driver.options.source: expected a string, got an integer (3)"),
])
def test_sim_options_are_checked_with_their_key_path(tmp_path, options, problem):
    body = "\n".join(f"{k} = {config._toml_value(v)}" for k, v in options.items())
    assert problems_of(CONTRACT + f'[driver]\nname = "sim"\n[driver.options]\n{body}\n', tmp_path) == [problem]


def test_good_driver_options_pass_and_stay_as_written(tmp_path):
    text = CONTRACT + '[driver]\nname = "usb"\n[driver.options]\nvid = "1209"\nendpoint = 0x82\n'
    cfg = config.loads(text)
    assert cfg.section("driver")["options"] == {"vid": "1209", "endpoint": 0x82}   # a dump's header keeps them


def test_cli_check_names_an_unknown_driver(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(CONTRACT + '[driver]\nname = "nosuch"\n[driver.options]\nx = 1\n')
    res = run_cli("config", "check", str(bad))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.splitlines() == [
        f"armcapd: error: {bad}: driver.name: unknown driver 'nosuch' (known: serial, sim, usb)"]


#: (what to append or replace in the contract config, the key path the one problem names)
ABSURD = [
    (("rate_hz = 1000", "rate_hz = 1e300"), "adc.rate_hz"),
    (("rate_hz = 1000", "rate_hz = 1e-300"), "adc.rate_hz"),
    (("rate_hz = 1000", "rate_hz = nan"), "adc.rate_hz"),
    (("range = 5.0", "range = inf"), "sensors.upper_arm.acc_low.range"),
    (("link_length_m = 0.60", "link_length_m = 1e308"), "sensors.upper_arm.link_length_m"),
    (("sensor_distance_m = 0.30", "sensor_distance_m = 5.0"), "sensors.upper_arm.sensor_distance_m"),
    (("zero_v = 1.50", "zero_v = nan"), "sensors.upper_arm.acc_low.zero_v"),
    (("volts = [0.0, 5.0]", "volts = [0.0, inf]"), "adc.volts"),
    ("[stream]\nhwm = 9223372036854775807\n", "stream.hwm"),
    ("[fusion]\nmargin = nan\n", "fusion.margin"),
    ('[stream]\npub = "tcp://127.0.0.1:99999"\n', "stream.pub"),
    ('[stream]\nctl = "tcp://127.0.0.1:0"\n', "stream.ctl"),
    ('[stream]\npub = "udp://127.0.0.1:5555"\n', "stream.pub"),
    ('[stream]\npub = "tcp://0.0.0.0:5555"\n', "stream.pub"),
    ('[stream]\nctl = "tcp://[::]:5556"\n', "stream.ctl"),
    ('[stream]\ncurve = "always"\n', "stream.pub"),
    ('[driver]\nname = "sim"\n[driver.options]\nscenario = "nosuch"\n', "driver.options.scenario"),
    ('[driver]\nname = "sim"\n[driver.options]\nspeed = -1.0\n', "driver.options.speed"),
]


@pytest.mark.parametrize("change, key", ABSURD, ids=[k for _, k in ABSURD])
def test_check_refuses_what_run_would_refuse(change, key):
    """Every absurd number, port, bind and driver value: `config check` names its key."""
    if isinstance(change, tuple):
        assert change[0] in CONTRACT, change
        text = CONTRACT.replace(change[0], change[1], 1)
    else:
        text = CONTRACT + change
    with pytest.raises(ConfigError) as info:
        config.loads(text)
    assert any(p.startswith(key + ":") for p in info.value.problems), info.value.problems


@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:5555", "tcp://127.8.9.10:5555",
                                      "tcp://[::1]:5555", "tcp://[::ffff:127.0.0.1]:5555",
                                      "tcp://localhost:5555", "ipc:///tmp/a.pub", "tcp://127.0.0.1:*"])
def test_loopback_binds_need_no_keys(endpoint):
    cfg = config.loads(CONTRACT + f'[stream]\npub = "{endpoint}"\n')
    assert cfg.section("stream")["pub"] == endpoint


def test_a_bind_beyond_loopback_with_keys_passes_the_check():
    cfg = config.loads(CONTRACT + '[stream]\npub = "tcp://0.0.0.0:5555"\nkeys_dir = "keys"\n')
    assert cfg.section("stream")["pub"] == "tcp://0.0.0.0:5555"


def test_show_prints_every_section_with_defaults_and_reads_back(tmp_path):
    """`config show` (shipped or FILE): every section of the schema, defaults filled in, each
    key's meaning as a comment; what it prints loads back to the same config."""
    res = run_cli("config", "show")
    assert res.returncode == 0, res.stderr
    shown = tomllib.loads(res.stdout)
    assert set(config.SCHEMA) <= set(shown)
    assert shown == config.load_default().raw
    assert "hwm = 10000   # messages queued per subscriber" in res.stdout.splitlines()
    path = tmp_path / "mine.toml"
    path.write_text(CONTRACT)
    res = run_cli("config", "show", str(path))
    assert res.returncode == 0 and config.loads(res.stdout).raw == config.loads(CONTRACT).raw
    assert res.stdout.splitlines()[0] == f"# {path}, every key (defaults filled in)"
