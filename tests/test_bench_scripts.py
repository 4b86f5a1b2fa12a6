"""`make bench` on a clone without ../shared: the benchmarks of the real recordings say they are
skipped and exit 77, which the Makefile names as skipped while the rest go on (issue 14 item 11)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("script", ["bench_real_data.py", "bench_hinge.py"])
def test_a_benchmark_without_its_data_says_skipped_and_exits_77(tmp_path, script):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / script), "--data", str(tmp_path / "none")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 77, r.stderr
    assert r.stderr.startswith("skipped: ") and str(tmp_path / "none") in r.stderr
    assert "Traceback" not in r.stderr


def test_make_bench_goes_on_past_a_skipped_benchmark(tmp_path):
    """The bench target's loop, run by make over stand-in scripts: 77 is listed as skipped,
    the next script still runs, a failure fails the target."""
    recipe = (ROOT / "Makefile").read_text().split("\nbench: setup\n", 1)[1].split("\n\n", 1)[0]
    loop = "\n".join(ln for ln in recipe.splitlines() if "pip install" not in ln)
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    for name, code in (("bench_a.py", 77), ("bench_b.py", 0)):
        (scripts / name).write_text(f"import sys; print('ran {name}'); sys.exit({code})\n")
    (tmp_path / "Makefile").write_text(f"BIN := {Path(sys.executable).parent}\nbench:\n{loop}\n")
    r = subprocess.run(["make", "-s", "bench"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ran bench_b.py" in r.stdout and "skipped (their data are absent): scripts/bench_a.py" in r.stdout
    (scripts / "bench_c.py").write_text("import sys; sys.exit(1)\n")
    r = subprocess.run(["make", "-s", "bench"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "FAILED: scripts/bench_c.py" in r.stdout
