"""systemd/60-armcapd.rules: udev's own check where udevadm has ``verify`` (systemd >= 254), and
everywhere a check of the rules' syntax (key, operator, quoted value) and of what they must say:
the drivers' VID/PID, the groups the service runs with, a stable symlink, the systemd tag."""

import os
import re
import shutil
import subprocess

import pytest

from armcapd.drivers import usbbulk

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RULES = os.path.join(ROOT, "systemd", "60-armcapd.rules")
SERVICE = os.path.join(ROOT, "systemd", "armcapd.service")

# udev(7): KEY, KEY{attr}, operator, "value"; pairs separated by commas
PAIR = re.compile(r'\s*([A-Z_]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER",
              "DRIVERS", "ATTR", "ATTRS", "ENV", "TAG", "TAGS"}
ASSIGN_KEYS = {"OWNER", "GROUP", "MODE", "SYMLINK", "TAG", "ENV", "NAME", "RUN", "IMPORT", "OPTIONS"}


def rules():
    """Each rule as a list of (key, attr, op, value)."""
    out = []
    with open(RULES) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            pairs, pos = [], 0
            while pos < len(line):
                m = PAIR.match(line, pos)
                assert m, f"{RULES}:{n}: cannot parse from column {pos + 1}: {line[pos:]!r}"
                pairs.append(m.groups()[:4])
                pos = m.end()
            out.append((n, pairs))
    return out


def matches(pairs):
    return {(k, a): v for k, a, op, v in pairs if op in ("==", "!=")}


def assigns(pairs):
    return [(k, a, op, v) for k, a, op, v in pairs if op not in ("==", "!=")]


def test_rules_parse_with_known_keys_and_operators():
    got = rules()
    assert len(got) == 3
    for n, pairs in got:
        for k, a, op, v in pairs:
            allowed = MATCH_KEYS if op in ("==", "!=") else ASSIGN_KEYS
            assert k in allowed, f"line {n}: {k} with {op}"
            assert (a is not None) == (k in ("ATTR", "ATTRS", "ENV", "IMPORT")), f"line {n}: {k}{{{a}}}"
        assert matches(pairs) and assigns(pairs), f"line {n}: a rule matches and assigns"


def test_rules_match_the_drivers_ids_and_give_access():
    service = open(SERVICE).read()
    groups = re.search(r"^SupplementaryGroups=(.*)$", service, re.M).group(1).split()
    vid, pid = f"{usbbulk.DEFAULT_VID:04x}", f"{usbbulk.DEFAULT_PID:04x}"   # sysfs: 4 lower-case hex
    by_subsystem = {}
    for n, pairs in rules():
        m, a = matches(pairs), assigns(pairs)
        sub = m[("SUBSYSTEM", None)]
        by_subsystem.setdefault(sub, []).append(n)
        ids = {k: v for k, v in m.items() if k[1] in ("idVendor", "idProduct")}
        if ids:
            assert set(ids.values()) == {vid, pid}, f"line {n}: {ids} is not the driver's {vid}:{pid}"
        else:
            assert m.get(("ATTRS", "product")) == "armcapd*", f"line {n}: matches no board of ours"
        if sub == "usb":
            assert m[("ENV", "DEVTYPE")] == "usb_device"
        names = {k: v for k, _, op, v in a if op == "="}
        assert names["GROUP"] in groups, f"line {n}: group {names['GROUP']} not in {groups}"
        assert names["MODE"] == "0660"
        tags = {v for k, _, op, v in a if k == "TAG" and op == "+="}
        assert "systemd" in tags, f"line {n}: no device unit without TAG+=\"systemd\""
        link = [v for k, _, op, v in a if k == "SYMLINK" and op == "+="]
        assert link == [f"armcapd-{'usb' if sub == 'usb' else 'serial'}"], f"line {n}: {link}"
    assert set(by_subsystem) == {"tty", "usb"}
    # the device classes the service allows are those the rules hand out
    assert "DeviceAllow=char-ttyACM rw" in service and "DeviceAllow=char-usb_device rw" in service


@pytest.mark.parametrize("link", ["armcapd-serial", "armcapd-usb"])
def test_documented_device_unit_names(link):
    if shutil.which("systemd-escape") is None:
        pytest.skip("systemd-escape is not installed (no systemd on this machine)")
    unit = subprocess.run(["systemd-escape", "--path", "--suffix=device", f"/dev/{link}"],
                          capture_output=True, text=True, check=True).stdout.strip()
    assert f"'{unit}'" in open(RULES).read()


def test_udevadm_verify():
    udevadm = shutil.which("udevadm") or next(
        (p for p in ("/usr/bin/udevadm", "/bin/udevadm", "/sbin/udevadm") if os.path.exists(p)), None)
    if udevadm is None:
        pytest.skip("udevadm is not installed (no udev on this machine)")
    help_text = subprocess.run([udevadm, "--help"], capture_output=True, text=True).stdout
    if "verify" not in help_text:
        pytest.skip(f"{udevadm} has no `verify` (systemd older than 254)")
    out = subprocess.run([udevadm, "verify", "--resolve-names=never", RULES],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
