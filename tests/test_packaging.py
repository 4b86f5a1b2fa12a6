"""Packaging and the driver registry: a plain (non-editable) install works anywhere, ships its
configs, puts no bare ``drivers`` module into site-packages, and plug-in drivers fail alone."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from armcapd.drivers import base

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(ROOT)], check=True, capture_output=True, timeout=300)
    return next(out.glob("armcapd-*.whl"))


def test_wheel_maps_drivers_and_configs_under_armcapd(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert "drivers" not in tops and "config" not in tops
    assert "armcapd/drivers/base.py" in names
    assert "armcapd/configs/default.toml" in names
    assert {"armcapd/view/static/index.html", "armcapd/view/static/view.js"} <= set(names)   # the page, offline


def test_plain_install_runs_without_a_checkout(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                    str(wheel)], check=True, capture_output=True, timeout=300)
    assert not (target / "drivers").exists()
    env = {**os.environ, "PYTHONPATH": str(target)}
    # -I would drop PYTHONPATH; run from an empty folder so the checkout cannot be imported
    res = subprocess.run([sys.executable, "-c",
                          "import armcapd, sys; from armcapd.cli import main; "
                          "assert 'site' in armcapd.__file__, armcapd.__file__; "
                          "sys.exit(main(['config', 'check', str(__import__('armcapd.config').config.default_path())]))"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "ok (2 sensors, 24 channels of 32" in res.stdout


def test_unknown_driver_is_its_own_error():
    with pytest.raises(base.UnknownDriverError) as info:
        base.get_driver_class("nosuchdriver")
    assert "nosuchdriver" in str(info.value) and "sim" in str(info.value)


def _plugin(tmp_path, body):
    """A real installed distribution (dist-info with an entry point) on a private path."""
    (tmp_path / "armcap_plugin_demo.py").write_text(body)
    dist = tmp_path / "armcap_plugin_demo-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: armcap-plugin-demo\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[armcapd.drivers]\ndemo = armcap_plugin_demo:DemoDriver\n")
    return {**os.environ, "PYTHONPATH": str(tmp_path)}


def _probe(env, code):
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_entry_point_driver_is_found_and_imported_lazily(tmp_path):
    env = _plugin(tmp_path, "from armcapd.drivers.base import Driver\n"
                            "class DemoDriver(Driver):\n    name = 'demo'\n")
    res = _probe(env, "import sys; from armcapd.drivers import base\n"
                      "assert 'demo' in base.known_drivers()\n"
                      "assert 'armcap_plugin_demo' not in sys.modules\n"
                      "print(base.get_driver_class('demo').name)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "demo"


def test_driver_with_a_missing_dependency_fails_alone_and_names_it(tmp_path):
    env = _plugin(tmp_path, "import libusb_that_is_not_here\n")
    res = _probe(env, "from armcapd.drivers import base\n"
                      "try:\n    base.get_driver_class('demo')\n"
                      "except base.DriverImportError as e:\n    print('missing=' + e.missing)\n"
                      "print(base.get_driver_class('sim').__name__)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["missing=libusb_that_is_not_here", "SimDriver"]
