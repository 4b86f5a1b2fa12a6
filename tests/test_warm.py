"""``armcapd warm`` (run by ``make setup``) leaves numba's on-disk cache holding what ``armcapd
run`` compiles before it opens the device: a fresh process then loads every kernel, compiling
none (numba's own cache statistics say so)."""

import json
import os
import subprocess
import sys

RUN_KERNELS = """
import json
from armcapd import fusion_kernels, live_kernel, reconstruct
from armcapd.estimate import kernels
from armcapd.stream import packing
live_kernel.warm()          # what `armcapd run` calls before it opens the device
print(json.dumps({f.__name__: [sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values())]
                  for f in (kernels.integrate, live_kernel.live_block, fusion_kernels.fuse,
                            reconstruct.reconstruct, packing.fill_poses)}))
"""


def test_warm_leaves_every_kernel_of_run_in_the_cache():
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    warm = subprocess.run([sys.executable, "-m", "armcapd", "warm"], env=env, capture_output=True,
                          text=True, timeout=3600)
    assert warm.returncode == 0, warm.stderr
    assert "kernels warm in" in warm.stdout
    after = subprocess.run([sys.executable, "-c", RUN_KERNELS], env=env, capture_output=True,
                           text=True, timeout=3600)
    assert after.returncode == 0, after.stderr
    stats = json.loads(after.stdout.strip().splitlines()[-1])
    for name, (hits, misses) in stats.items():
        assert misses == 0, f"{name} compiled after `armcapd warm`"
        assert hits >= 1, f"{name} not loaded from the cache"
