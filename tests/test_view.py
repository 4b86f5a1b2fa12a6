"""The live view end to end: ``armcapd run --replay`` of the synthetic rig's elbow flexion,
``armcapd view`` subscribed to it, and the page in headless Chromium (Debian's, installed by
``make test``; tests/cdp.py drives it over a pipe, reaching nothing but loopback). What the page
shows is checked against what the daemon published, read by a subscriber of this test."""

import os
import re
import select
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from armcapd import config
from armcapd import dumps, flags, sim
from armcapd.estimate.calibration import Calibration
from armcapd.stream.client import Subscriber

from cdp import Browser

PY = sys.executable
START_S, END_S = 14.0, 24.0   # the paper session's still before the elbow flexion, and the flexion


@pytest.fixture(scope="module")
def flexion(tmp_path_factory):
    """(config raw, dump, CAL.json): 10 s of the paper session (a 2 s still, the tare's, then
    four elbow flexions 0 -> ~100 deg) and the rig's true calibration."""
    d = tmp_path_factory.mktemp("flexion")
    s = sim.synthesize(scenario="paper", seed=0)
    a, b = int(START_S * s.rate_hz), int(END_S * s.rate_hz)
    path = d / "flexion.armcap"
    dumps.write(path, dumps.make_header(s.config, "sim", t0=START_S), a, s.counts[a:b])
    truth = s.info["calibration"]
    cal = d / "cal.json"
    Calibration.from_dict({k: np.asarray(truth[k]).tolist() for k in ("E12", "e1", "e2", "L1", "L2")},
                          "true").save(cal)
    return s.config.raw, path, cal


def start(args, cwd):
    return subprocess.Popen([PY, "-m", "armcapd", *args], cwd=cwd,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def daemon(tmp_path, flexion):
    raw, path, cal = flexion
    raw = {**raw, "stream": {**raw["stream"], "pub": f"ipc://{tmp_path}/pub", "ctl": f"ipc://{tmp_path}/ctl"}}
    cfg = tmp_path / "rig.toml"
    cfg.write_text(config.dumps(raw))
    return start(["run", "-c", str(cfg), "--calibration", str(cal), "--replay", str(path), "--loop"],
                 tmp_path)


def view(tmp_path, port=0):
    """``armcapd view`` on the test's daemon; (process, its URL)."""
    proc = start(["view", "--endpoint", f"ipc://{tmp_path}/pub", "--port", str(port)], tmp_path)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if select.select([proc.stdout], [], [], 0.5)[0]:
            m = re.search(r"http://127\.0\.0\.1:\d+/", proc.stdout.readline())
            if m:
                return proc, m.group(0)
    stop(proc)
    raise AssertionError(f"armcapd view did not start: {proc.stderr.read()}")


def stop(proc, sig=signal.SIGINT):
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def get(url):
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, r.headers["Content-Type"], r.read().decode()


def test_page_is_served_whole_and_a_taken_port_is_said(tmp_path):
    """GET / answers 200 text/html; the page and its script load nothing from elsewhere (the
    lab laptop may be offline); a second view on the same port exits 2 with one line saying so."""
    proc, url = view(tmp_path)
    try:
        status, ctype, html = get(url)
        assert status == 200 and ctype.startswith("text/html")
        js_status, js_type, js = get(url + "view.js")
        assert js_status == 200 and "javascript" in js_type
        for text in (html, js):
            assert "://" not in text and "@import" not in text
        assert re.findall(r'<script src="([^"]+)"', html) == ["view.js"]
        with pytest.raises(urllib.error.HTTPError) as e:
            get(url + "nothing-here")
        assert e.value.code == 404
        port = url.rsplit(":", 1)[1].strip("/")
        second = start(["view", "--endpoint", f"ipc://{tmp_path}/pub", "--port", port], tmp_path)
        out, err = second.communicate(timeout=60)
        assert second.returncode == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and f"port {port}" in lines[0] and "already in use" in lines[0], err
    finally:
        assert stop(proc) == 0


def page_state(b):
    return b.js("JSON.stringify({v: window.armcapdView, elbow: document.getElementById('elbow').textContent,"
                " banner: document.getElementById('banner').textContent,"
                " rate: document.getElementById('rate').textContent})")


def test_the_page_follows_the_daemon_and_its_return(tmp_path, flexion):
    """In Chromium the page connects, and the elbow angle it shows is the one the daemon
    published for the sample it shows, through four flexions; the tare state shown is the
    sample's; the status figures arrive. When the daemon stops, the page says so; when it is
    back, the page follows it again."""
    import json

    sub = Subscriber(f"ipc://{tmp_path}/pub", topics=("pose",))
    proc = daemon(tmp_path, flexion)
    vproc, url = view(tmp_path)
    b = Browser()
    published = {}                       # seq -> (elbow_deg, flags), this run of the daemon

    def drain():
        for _, p in sub.messages("pose", timeout=0.0):
            published[p["seq"]] = (p["elbow_deg"], p["flags"])

    def swing(seen):
        angles = [e for _, e, *_ in seen if not np.isnan(e)]
        return max(angles) - min(angles) if angles else 0.0

    def follow(enough, timeout=120.0):
        """(shown elbow text, the daemon's elbow and flags, the chips, the rate shown) per look
        at the page, until ``enough(seen)`` (or the timeout: a slow machine only waits longer)."""
        seen = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not enough(seen):
            drain()
            s = json.loads(page_state(b))
            v = s["v"]
            if v["connected"] and v["seq"] in published:
                seen.append((s["elbow"], *published[v["seq"]], v["flags"], s["rate"]))
            time.sleep(0.15)
        return seen

    try:
        b.goto(url)
        b.wait_for("window.armcapdView && window.armcapdView.connected", timeout=90)
        seen = follow(lambda seen: len(seen) >= 30 and swing(seen) > 50)
        assert len(seen) >= 30, seen
        for shown, elbow, fl, chips, rate in seen:
            assert shown == ("—" if np.isnan(elbow) else f"{elbow:.1f}°")
            assert ("no tare: hold the arm still" in chips) == bool(fl & flags.NO_TARE)
            if rate.endswith("Hz of 1000"):          # the calibration chip comes with a status
                assert "calibrated" in chips
        assert any("calibrated" in chips for *_, chips, _ in seen)
        assert swing(seen) > 50                                    # it follows the flexions
        assert len({shown for shown, *_ in seen}) >= 10
        assert any(r.endswith("Hz of 1000") for *_, r in seen)

        assert stop(proc) == 0                                     # the daemon goes away
        gone = b.wait_for("!window.armcapdView.connected && document.getElementById('banner')"
                          ".textContent", timeout=30)
        assert "not answering" in gone

        published.clear()
        proc = daemon(tmp_path, flexion)                           # ... and comes back
        b.wait_for("window.armcapdView.connected", timeout=90)
        again = follow(lambda seen: len(seen) >= 10)
        assert len(again) >= 10
        for shown, elbow, *_ in again:
            assert shown == ("—" if np.isnan(elbow) else f"{elbow:.1f}°")
        assert "restarted" in json.loads(page_state(b))["banner"]
    finally:
        b.close()
        stop(proc)
        assert stop(vproc) == 0
        sub.close()
