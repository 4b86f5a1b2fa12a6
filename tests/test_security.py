"""CURVE security on real ZeroMQ sockets and a real daemon process: loopback without keys, any
other bind refused without them, keys from `armcapd keys generate`, and clients with the right,
wrong or no keys (loopback with CURVE forced on by the config)."""

import os
import socket
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from armcapd import config
from armcapd import endpoints
from armcapd import dumps as dump
from armcapd import flags
from armcapd.estimate.calibration import Calibration
from armcapd.stream import control, security
from armcapd.stream.client import Subscriber
from armcapd.stream.control import ControlError, ControlServer
from armcapd.stream.publish import Publisher
from armcapd.stream.security import ClientKeys, SecurityError

from test_daemon import check_truth, still_counts

PY = sys.executable
META = {"v": 1, "marker": "meta-curve"}
UNTARED = flags.NO_TARE | flags.IN_TARE


@pytest.fixture
def ctx():
    c = zmq.Context()
    yield c
    c.destroy(linger=0)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """Two independent key sets: ``a`` (the daemon's) and ``b`` (someone else's)."""
    root = tmp_path_factory.mktemp("keys")
    for name in ("a", "b"):
        security.generate(root / name)
    return root / "a", root / "b"


def stream(pub="tcp://127.0.0.1:*", ctl="tcp://127.0.0.1:*", **kw):
    return {**config.load_default().section("stream"), "pub": pub, "ctl": ctl, **kw}


def free_port():
    """A tcp port free now (a plain socket: its close is immediate, unlike ZeroMQ's)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pump(pub, subs, seconds, until=None, wait=60.0):
    """Serve the publisher and read the subscribers for ``seconds``, and then, on a busy
    machine, on until ``until()`` (at most ``wait`` s in all)."""
    t0 = time.monotonic()
    while (time.monotonic() < t0 + seconds
           or until is not None and not until() and time.monotonic() < t0 + wait):
        pub.poll()
        for s in subs:
            s.recv(timeout=0.005)


@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.3.2.1:5555", True), ("tcp://[::1]:5555", True),
    ("tcp://localhost:5555", True), ("tcp://lo:5555", True), ("ipc:///tmp/armcapd.pub", True),
    ("inproc://armcapd", True), ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False),
    ("tcp://[::]:5555", False), ("tcp://192.168.1.20:5555", False), ("tcp://eth0:5555", False),
    ("tcp://lab-laptop:5555", False), ("tcp://*:*", False),
    ("tcp://[::ffff:127.0.0.1]:5555", True), ("tcp://127.255.255.254:5555", True),
    ("tcp://[::ffff:10.0.0.1]:5555", False), ("tcp://128.0.0.1:5555", False),
])
def test_is_local(endpoint, local):
    assert endpoints.is_local(endpoint) is local


def test_generate_writes_valid_keypairs_safely(tmp_path):
    d = tmp_path / "new" / "keys"
    files = security.generate(d)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for name in ("server", "client"):
        public, secret = zmq.auth.load_certificate(d / f"{name}.key_secret")
        assert zmq.curve_public(secret) == public                    # a real keypair
        assert zmq.auth.load_certificate(d / f"{name}.key") == (public, None)
        assert stat.S_IMODE((d / f"{name}.key_secret").stat().st_mode) == 0o600
    assert set(zmq.auth.load_certificates(d / "clients")) == {zmq.auth.load_certificate(d / "client.key")[0]}
    server = zmq.auth.load_certificate(d / "server.key")[0]
    with pytest.raises(SecurityError, match="already there"):
        security.generate(d)
    assert zmq.auth.load_certificate(files["server_public"])[0] == server   # untouched
    security.generate(d, force=True)
    assert zmq.auth.load_certificate(d / "server.key")[0] != server


def test_cli_keys_generate(tmp_path):
    run = [PY, "-m", "armcapd", "keys", "generate", "k"]
    out = subprocess.run(run, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "k" / "server.key_secret").is_file() and "keys_dir" in out.stdout
    ClientKeys.load(tmp_path / "k")
    again = subprocess.run(run, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "already there" in again.stderr
    assert "Traceback" not in again.stderr


@pytest.mark.parametrize("host", ["0.0.0.0", "*", "[::]"])
def test_non_loopback_bind_refused_without_keys(ctx, host):
    """Refused before anything binds: the port stays free."""
    port = free_port()
    endpoint = f"tcp://{host}:{port}"
    with pytest.raises(SecurityError, match=r"stream socket's tcp://.*:%d is not a loopback" % port):
        Publisher(endpoint, context=ctx)
    with pytest.raises(SecurityError, match=r"control socket's tcp://.*:%d is not a loopback" % port):
        ControlServer(endpoint, lambda cmd, **a: {}, context=ctx)
    with socket.socket() as probe:
        probe.bind(("0.0.0.0", port))                           # nothing holds the port


def test_server_curve_names_endpoint_and_missing_file(tmp_path, keys):
    a, _ = keys
    assert security.server_curve(stream()) is None               # loopback: no CURVE
    public = "tcp://0.0.0.0:5555"
    with pytest.raises(SecurityError, match=r"stream.pub = tcp://0.0.0.0:5555 .*keys_dir is not set"):
        security.server_curve(stream(pub=public))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SecurityError, match=r"stream.ctl = tcp://\*:5556 .*%s is missing"
                       % (empty / "server.key_secret")):
        security.server_curve(stream(ctl="tcp://*:5556", keys_dir=str(empty)))
    with pytest.raises(SecurityError, match=r"curve = \"always\".*server.key_secret is missing"):
        security.server_curve(stream(curve="always", keys_dir=str(empty)))
    (tmp_path / "none").mkdir()
    with pytest.raises(SecurityError, match=r"require_client_keys .*%s holds no client" % (tmp_path / "none")):
        security.server_curve(stream(pub=public, keys_dir=str(a), clients_dir=str(tmp_path / "none")))
    cfg = tmp_path / "rig.toml"                                   # relative to the config's dir
    cfg.write_text("")
    os.symlink(a, tmp_path / "rel")
    cs = security.server_curve(stream(pub=public, keys_dir="rel"), cfg)
    assert cs.public == zmq.auth.load_certificate(a / "server.key")[0] and not cs.always


def test_config_keys_validated():
    raw = config.load_default().raw
    with pytest.raises(config.ConfigError, match=r"stream.curve: expected one of auto, always"):
        config.from_dict({**raw, "stream": {**raw["stream"], "curve": "never"}})
    with pytest.raises(config.ConfigError, match=r"stream.require_client_keys: expected true or false"):
        config.from_dict({**raw, "stream": {**raw["stream"], "require_client_keys": "yes"}})


def test_curve_stream_and_control_right_wrong_and_no_keys(ctx, keys):
    """CURVE forced on, loopback: the right client gets meta and poses and control replies; a
    client with the wrong server key, an unlisted keypair, or no keys gets nothing."""
    a, b = keys
    cs = security.server_curve(stream(curve="always", keys_dir=str(a)), context=ctx)
    pub = Publisher("tcp://127.0.0.1:*", meta=META, context=ctx, curve=cs)
    ctl = ControlServer("tcp://127.0.0.1:*", lambda cmd, **args: {"cmd": cmd}, context=ctx, curve=cs)
    right = ClientKeys.load(a)
    other = ClientKeys.load(b)
    unlisted = ClientKeys(right.server_public, other.public, other.secret)
    ep = pub.last_endpoint
    good = Subscriber(ep, keys=a, context=ctx)
    bad = [Subscriber(ep, keys=other, context=ctx), Subscriber(ep, keys=unlisted, context=ctx),
           Subscriber(ep, context=ctx)]
    try:
        pump(pub, [good, *bad], 1.0, until=lambda: good.meta is not None)
        assert good.meta == META
        body = b"\x81\xa3seq\x07"   # {"seq": 7}
        for _ in range(5):
            pub.send(b"pose", body)
        pump(pub, [good, *bad], 0.5, until=lambda: good.received == 5)
        assert good.received == 5 and good.last_seq == 7
        assert all(s.meta is None and s.received == 0 for s in bad)
        cep = ctl.last_endpoint
        done = {}

        def ask(name, **kw):   # the right keys' reply: waited for; the others': none comes
            try:
                done[name] = control.request(cep, "status", timeout=60.0 if name == "right" else 1.0,
                                             context=ctx, **kw)
            except ControlError as e:
                done[name] = e

        askers = [threading.Thread(target=ask, args=(n,), kwargs=kw) for n, kw in
                  (("right", {"keys": a}), ("wrong", {"keys": other}), ("unlisted", {"keys": unlisted}),
                   ("none", {}))]
        for t in askers:
            t.start()
        deadline = time.monotonic() + 90
        while any(t.is_alive() for t in askers) and time.monotonic() < deadline:
            ctl.poll()
            time.sleep(0.005)
        for t in askers:
            t.join(timeout=30)
        assert done["right"] == {"ok": True, "cmd": "status"}
        assert isinstance(done["wrong"], ControlError) and "keys match" in str(done["wrong"])
        assert isinstance(done["unlisted"], ControlError)
        assert isinstance(done["none"], ControlError) and "CURVE" in str(done["none"])
    finally:
        for s in (good, *bad):
            s.close()
        ctl.close()
        pub.close()
    assert cs._auth is None          # the last socket closed stopped the authenticator


def test_any_client_when_client_keys_not_required(ctx, keys):
    a, b = keys
    cs = security.server_curve(stream(curve="always", keys_dir=str(a), require_client_keys=False),
                               context=ctx)
    pub = Publisher("tcp://127.0.0.1:*", meta=META, context=ctx, curve=cs)
    right, other = ClientKeys.load(a), ClientKeys.load(b)
    anyone = Subscriber(pub.last_endpoint, keys=ClientKeys(right.server_public, other.public,
                                                           other.secret), context=ctx)
    wrong = Subscriber(pub.last_endpoint, keys=other, context=ctx)
    try:
        pump(pub, [anyone, wrong], 1.0, until=lambda: anyone.meta is not None)
        assert anyone.meta == META and wrong.meta is None
    finally:
        anyone.close()
        wrong.close()
        pub.close()


def test_auto_curve_only_on_the_non_loopback_socket(ctx, keys):
    """curve = "auto" with a public stream: the loopback control socket stays plain."""
    a, _ = keys
    cs = security.server_curve(stream(pub="tcp://0.0.0.0:5555", keys_dir=str(a)), context=ctx)
    ctl = ControlServer("tcp://127.0.0.1:*", lambda cmd, **args: {"cmd": cmd}, context=ctx, curve=cs)
    done = {}
    t = threading.Thread(target=lambda: done.update(
        control.request(ctl.last_endpoint, "status", timeout=60.0, context=ctx)))
    t.start()
    while t.is_alive():
        ctl.poll()
        time.sleep(0.005)
    ctl.close()
    assert done == {"ok": True, "cmd": "status"} and cs._auth is None


# --- the daemon process --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """(config raw dict, dump, CAL.json) of 3 s of the still, straight, hanging arm."""
    d = tmp_path_factory.mktemp("rig")
    cfg = config.load_default()
    path = d / "still.armcap"
    dump.write(path, dump.make_header(cfg, "sim", t0=0.0), 0, still_counts(cfg, 3000))
    cal = Calibration(E12=np.eye(3), e1=[0, 1, 0], e2=[0, 1, 0], L1=[0, 0, -1], L2=[0, 0, -1])
    cal.save(d / "cal.json")
    return cfg.raw, path, d / "cal.json"


def write_config(tmp_path, raw, **stream_keys):
    path = tmp_path / "rig.toml"
    path.write_text(config.dumps({**raw, "stream": {**raw["stream"], **stream_keys}}))
    return path


def armcapd(tmp_path, *args, **kw):
    return subprocess.Popen([PY, "-m", "armcapd", *map(str, args)], cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_daemon_refuses_a_public_control_socket_without_keys(tmp_path, rig):
    raw, path, cal = rig
    port = free_port()
    cfg = write_config(tmp_path, raw, pub=f"ipc://{tmp_path}/pub", ctl=f"tcp://0.0.0.0:{port}",
                       keys_dir="keys")
    proc = armcapd(tmp_path, "run", "-c", cfg, "--calibration", cal, "--replay", path)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert f"stream.ctl = tcp://0.0.0.0:{port}" in err and str(tmp_path / "keys" / "server.key_secret") in err
    assert "Traceback" not in err
    assert not (tmp_path / "pub").exists()                       # nothing was bound


def test_daemon_with_curve_serves_only_clients_with_keys(tmp_path, rig, keys):
    """A daemon process with CURVE on (loopback, keys_dir relative to its config): `armcapd
    tail --keys` and a keyed client get meta and the true poses, `armcapd ctl --keys` gets
    replies and shuts it down; clients with wrong or no keys get nothing."""
    raw, path, cal = rig
    a, b = keys
    os.symlink(a, tmp_path / "keys")
    pub, ctl = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path, raw, pub=pub, ctl=ctl, curve="always", keys_dir="keys")
    ctx = zmq.Context()
    good = Subscriber(pub, keys=a, context=ctx)
    wrong = Subscriber(pub, keys=b, context=ctx)
    plain = Subscriber(pub, context=ctx)
    proc = armcapd(tmp_path, "run", "-c", cfg, "--calibration", cal, "--replay", path, "--loop")
    tail = None
    try:
        assert good.wait_meta(timeout=180.0) is not None, proc.stderr.read() if proc.poll() is not None else "no meta"
        tail = armcapd(tmp_path, "tail", "--endpoint", pub, "--keys", a, "--count", "3", "--format", "json")
        tared = None
        for m in good.poses(timeout=60.0):
            if not m["flags"] & UNTARED:
                tared = m
                break
        assert tared is not None
        check_truth(tared)
        out, err = tail.communicate(timeout=120)
        assert tail.returncode == 0 and len(out.splitlines()) == 3, err
        for s in (wrong, plain):
            assert s.recv(timeout=0.3) is None and s.meta is None and s.received == 0
        ok = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--keys", str(a),
                             "--timeout", "60", "status"], capture_output=True, text=True, timeout=120)
        assert ok.returncode == 0 and "samples:" in ok.stdout, ok.stderr
        refused = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--keys", str(b),
                                  "--timeout", "1", "shutdown"], capture_output=True, text=True, timeout=120)
        assert refused.returncode == 2 and "no reply" in refused.stderr
        assert proc.poll() is None                                # the wrong keys did not stop it
        control.request(ctl, "shutdown", keys=a, context=ctx)
        assert proc.wait(timeout=60) == 0
    finally:
        for p in (proc, tail):
            if p is not None and p.poll() is None:
                p.kill()
        for s in (good, wrong, plain):
            s.close()
        ctx.destroy(linger=0)


def test_run_pub_and_ctl_flags_bind_over_the_config(tmp_path, rig, ctx):
    """`run --pub E --ctl E`: a second rig on other endpoints without copying the config; the
    config's own endpoints stay unbound, and the flags are held to the config's rules."""
    raw, path, cal = rig
    cfg_pub, cfg_ctl = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path, raw, pub=cfg_pub, ctl=cfg_ctl)
    pub, ctl = f"tcp://127.0.0.1:{free_port()}", f"ipc://{tmp_path}/ctl"
    refused = subprocess.run([PY, "-m", "armcapd", "run", "-c", str(cfg), "--calibration", str(cal),
                              "--replay", str(path), "--pub", f"tcp://0.0.0.0:{free_port()}"],
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "stream.pub" in refused.stderr and "loopback" in refused.stderr
    assert len(refused.stderr.splitlines()) == 1 and "Traceback" not in refused.stderr
    sub = Subscriber(pub, context=ctx)
    other = Subscriber(cfg_pub, context=ctx)
    proc = armcapd(tmp_path, "run", "-c", cfg, "--calibration", cal, "--replay", path, "--loop",
                   "--pub", pub, "--ctl", ctl)
    try:
        assert sub.wait_meta(timeout=180.0) is not None, proc.stderr.read() if proc.poll() is not None else "no meta"
        ok = subprocess.run([PY, "-m", "armcapd", "ctl", "--endpoint", ctl, "--timeout", "60", "status"],
                            capture_output=True, text=True, timeout=120)
        assert ok.returncode == 0 and "samples:" in ok.stdout, ok.stderr
        assert other.recv(timeout=0.5) is None and other.meta is None   # the config's pub is not bound
        control.request(ctl, "shutdown", context=ctx)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        other.close()
