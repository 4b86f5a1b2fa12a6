"""docs/view.png: the live view of the simulated throw, taken in headless Chromium.

The paper session (``armcapd simulate``), calibrated by ``armcapd calibrate``, replayed in real
time from the still before the first throw (``armcapd run --replay ... --calibration ...``) with
a trial started at the throw; ``armcapd view`` on it; the screenshot is taken once the page
shows ``--at`` s of the file's clock (mid-throw). Run: .venv/bin/python scripts/view_screenshot.py
"""

import argparse
import json
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from cdp import Browser  # noqa: E402

from armcapd import config  # noqa: E402
from armcapd.stream import control  # noqa: E402


def armcapd(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "armcapd", *map(str, args)],
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, text=True, **kw)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--at", type=float, default=27.45, help="file time of the shot, s")
    ap.add_argument("-o", "--out", default=str(ROOT / "docs" / "view.png"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out = tmp / "session"
        subprocess.run([sys.executable, "-m", "armcapd", "simulate", out, "--scenario", "paper"], check=True)
        subprocess.run([sys.executable, "-m", "armcapd", "calibrate", out / "dump.armcap", "-c",
                        out / "config.toml", "-o", out / "cal.json"], check=True, stdout=subprocess.DEVNULL)
        raw = config.load(out / "config.toml").raw
        pub, ctl = f"ipc://{tmp}/pub", f"ipc://{tmp}/ctl"
        raw["stream"] = {**raw["stream"], "pub": pub, "ctl": ctl}
        (tmp / "rig.toml").write_text(config.dumps(raw))
        view = armcapd("view", "--endpoint", pub, "--port", 0, stdout=subprocess.PIPE)
        url = None
        while url is None:
            select.select([view.stdout], [], [], 60)
            url = re.search(r"http://\S+/", view.stdout.readline()).group(0)
        run = armcapd("run", "-c", tmp / "rig.toml", "--calibration", out / "cal.json", "--replay",
                      out / "dump.armcap", "--start", 24, "--end", 31.19, "--wait-subscribers", 1)
        b = Browser(1280, 760)
        try:
            b.goto(url)
            b.wait_for("window.armcapdView && window.armcapdView.connected", timeout=120)
            started = False
            while True:
                v = json.loads(b.js("JSON.stringify(window.armcapdView)"))
                t = v.get("t") or 0
                if not started and t >= 26.0:   # the throw begins
                    control.request(ctl, "trial_start", label="throw 1")
                    started = True
                if t >= args.at:
                    time.sleep(0.1)   # a few frames drawn with this snapshot
                    b.screenshot(args.out)
                    print(f"{args.out}: t = {t:.3f} s, elbow {v['elbowText']}, {v['flags']}")
                    break
                time.sleep(0.02)
        finally:
            b.close()
            for p in (run, view):
                p.send_signal(signal.SIGINT)
                p.wait(timeout=30)


if __name__ == "__main__":
    main()
