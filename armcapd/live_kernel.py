"""The compiled block step: a driver block's raw counts to its packed pose messages in one
call (:class:`armcapd.pipeline.Pipeline` chooses it, or the checked step, per block).

It runs, in order and on the same arrays, what :meth:`armcapd.fusion.Fusion.step`,
:meth:`armcapd.estimate.estimator.Estimator.update_into` and
:meth:`armcapd.stream.packing.PoseBuffer.fill` run one call each, so the live poses are the
offline ones (``armcapd process``) by construction. One call instead of a dozen Python steps
matters because a block finds the core cold (it idled since the previous one, ~5 ms): each
Python step then costs several times its warm cost, and that time is the stream's latency.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
from numba import njit

from armcapd import flags, pose
from armcapd.config import load_default
from armcapd.estimate import kernels
from armcapd.estimate.kernels import integrate
from armcapd.fusion import Fusion
from armcapd.fusion_kernels import fuse
from armcapd.reconstruct import reconstruct
from armcapd.stream.packing import POSE_PACKER, fill_poses, pack_poses

SATURATED = flags.ACC_LOW_SAT | flags.ACC_HIGH_SAT | flags.GYRO_LOW_SAT | flags.GYRO_HIGH_SAT


@njit(cache=True, nogil=True)
def live_block(counts, fz, clock, seq0, dseq0, t_mono_ns, params, state, work, packer):
    """One block of n samples, in place; returns (samples with a part saturated, the last
    pose's flags).

    counts (n, ch) raw ADC counts (the fusion's count dtype); fz the fusion's (ints, par, lo_frac, hi_frac, sat_frac,
    cmax, rpar, rstate, track: its kernel_args, the reconstruction's and the tracking's state updated); clock (t0 s, seq_origin, rate Hz, linear): when linear (> 0), t[k] = t0 + (seq0 + k -
    seq_origin) / rate, else work's t holds the samples' times already; seq0 the first sample's
    published seq, dseq0 the samples since the previous one (>= 1); t_mono_ns its arrival (host
    CLOCK_MONOTONIC, ns); params, state the estimator's; work, each of n rows: t (s), dseq
    (dseq[1:] == 1), acc (m/s^2), gyro (rad/s), part flags, pose rows (pose.WIDTH) and the
    packed pose maps (uint8, the template's length), the last two written; packer the pose
    template's (bytes, float offsets, columns, int offsets). The clock is the block's
    (:class:`armcapd.drivers.base.Clock`), its types fixed: (float, int, float, float).
    """
    t, dseq, acc, gyro, pflags, rows, buf = work
    n = counts.shape[0]
    t0, origin, rate, linear = clock
    if linear > 0.0:
        for k in range(n):
            t[k] = t0 + (seq0 + k - origin) / rate
    dseq[0] = dseq0
    fuse(counts, fz[0], fz[1], fz[2], fz[3], fz[4], fz[5], fz[8], acc, gyro, pflags)
    reconstruct(counts, fz[0], fz[1], fz[4], fz[5], acc, gyro, pflags, fz[6], fz[7])
    integrate(t, dseq, gyro, acc, pflags, params, state, rows)
    fill_poses(packer[0], packer[1], packer[2], packer[3], rows, t, seq0, t_mono_ns, buf)
    saturated = 0
    for k in range(n):
        if (pflags[k, 0] | pflags[k, 1]) & SATURATED:
            saturated += 1
    return saturated, int(rows[n - 1, pose.FLAGS])


def warm(config=None, parts_in_child: bool = False):
    """Compile (or load from the on-disk cache) live_block and the kernels it calls, with the
    argument types the daemon passes for ``config`` (default: the shipped one; what matters is
    its converter's count dtype), and run it once on a tiny block; returns that count dtype.

    ``parts_in_child``: meanwhile a child process (:func:`warm_parts`) compiles the pose packer,
    the fusion kernel and the reconstruction into the cache, which this process then loads
    instead of compiling them after the estimator's kernel: on an empty cache the
    reconstruction's own ~25 s of CPU (of live_block's ~33 s; the estimator's kernel ~40 s)
    come off the critical path where a second core is free. Nothing waits for the child.
    """
    child = None
    if parts_in_child:
        try:
            child = subprocess.Popen(WARM_PARTS_CHILD, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError:
            child = None   # compiled here instead
    kernels.warm()
    cfg, fusion = warm_parts(config)
    params = kernels.make_params(1000.0, (0, -1, 0), (0, -1, 0), (0, 0, -1), (0, 0, -1), 0.6, 0.6,
                                 0.3, 6.0, 0.05, 0.002, 0.003, 0.003, True)
    n = 4
    work = (np.empty(n), np.ones(n, np.int64), np.empty((n, 2, 3)), np.empty((n, 2, 3)),
            np.empty((n, 2), np.uint16), np.empty((n, pose.WIDTH)),
            np.empty((n, len(POSE_PACKER[0])), np.uint8))
    live_block(np.full((n, cfg.n_channels), fusion.cmax // 2, fusion.count_dtype),
               fusion.kernel_args, (0.0, 0, 1000.0, 1.0), 0, 1, 0, params,
               kernels.new_state(params), work, POSE_PACKER)
    if child is not None:   # reaped whenever it ends
        threading.Thread(target=child.wait, name="armcapd-warm-reaper", daemon=True).start()
    return fusion.count_dtype


#: what the child of ``warm(parts_in_child=True)`` runs
WARM_PARTS_CODE = "from armcapd.live_kernel import warm_parts; warm_parts()"
#: that child, at the lowest priority: it only takes a core nobody else wants, never the daemon's
WARM_PARTS_CHILD = [sys.executable, "-c", "import os; os.nice(19); " + WARM_PARTS_CODE]


def warm_parts(config=None):
    """Compile (or load) the pose packer, the fusion kernel and the reconstruction for
    ``config`` (default: the shipped one); returns (the config, its Fusion)."""
    pack_poses(0, np.zeros(1), 0, np.zeros((1, pose.WIDTH)))
    cfg = config or load_default()
    fusion = Fusion(cfg)
    counts = np.full((1, cfg.n_channels), fusion.cmax // 2, fusion.count_dtype)
    fusion.convert(counts)
    fz = fusion.kernel_args   # this Fusion's own reconstruction state, thrown away with it
    reconstruct(counts, fz[0], fz[1], fz[4], fz[5], np.zeros((1, 2, 3)), np.zeros((1, 2, 3)),
                np.zeros((1, 2), np.uint16), fz[6], fz[7])
    return cfg, fusion
