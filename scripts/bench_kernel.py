"""Estimator kernel throughput, per-call overhead and readiness, against baselines in the same run.

Data: the simulator's ``paper`` session (tare, protocol, throws; 1000 Hz) tiled to ``--seconds``,
its exact rates and specific forces in SI. Measured, best of ``--repeat``:

- the kernel (``kernels.integrate``) over the whole array, a pose row (orientation, tare, stills,
  re-tares, position, shoulder/elbow/wrist) written per sample; rows/s and samples/s per sensor
  (each row is one sample of each of the two sensors);
- ``Fusion.convert`` + the kernel together on the session's raw counts (the live path);
- the per-call cost of 1- and 10-sample blocks through ``Estimator.update`` (the daemon's call);
- a plain numpy per-sample loop doing the same orientation and position update (baseline);
- vqf's ``VQF.updateBatch`` (the full 6D filter, C++) and imufusion's ``Ahrs`` (C, one Python
  call per sample), one sensor per call, on the same data, where installed;
- a fresh process with a warm numba cache: ``python -c "from armcapd.estimate import kernels;
  kernels.warm()"``, wall time.

With ``--compare FILE`` (another version of ``armcapd/estimate/kernels.py``, e.g. ``git show
cbe2a03:armcapd/estimate/kernels.py | sed 's/armcapd.estimate import pose/armcapd import pose/'
> /tmp/kernels_base.py``; it imports this tree's helpers) that kernel runs interleaved with this
one on the same data, and their ratio is printed.

Run: ``.venv/bin/python scripts/bench_kernel.py [--seconds S] [--repeat R] [--compare FILE]``. The
kernel, fusion and vqf runs are interleaved and their medians reported (with the load average: the
machine may be shared), in rows per second of wall time and per second of this process' CPU time
(on a loaded machine the wall time includes the waits for a core).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import subprocess
import sys
import time

import numpy as np

from armcapd.estimate import kernels
from armcapd.estimate.calibration import Calibration
from armcapd.estimate.estimator import Estimator
from armcapd.pose import WIDTH
from armcapd.sim import synthesize


def interleaved(fns, repeat, cpu=None):
    """{name: wall times (s), in turn order} of each callable, run in turns ``repeat`` times (on
    a shared machine every contender sees the same load); ``cpu``: a dict to get the same of
    this process' CPU times (what a run costs, without the time it waited for a core)."""
    times = {name: [] for name in fns}
    for name in fns:
        if cpu is not None:
            cpu[name] = []
    for _ in range(repeat):
        for name, fn in fns.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
            if cpu is not None:
                cpu[name].append(time.process_time() - c0)
    return times


def best_of(fn, repeat):
    return min(interleaved({"": fn}, repeat)[""])


def load_kernels(path):
    """The kernels module of the file ``path``, imported under its own name."""
    spec = importlib.util.spec_from_file_location("bench_kernels_compare", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod     # numba's cache finds the module by name
    spec.loader.exec_module(mod)
    return mod


def kernel_params(mod, config, cal, **kw):
    """``mod.make_params`` for this config and calibration, as the Estimator builds them (``kw``:
    its keyword options, e.g. ``attitude``)."""
    st = config.section("still")
    up, fore = config.sensors["upper_arm"], config.sensors["forearm"]
    return mod.make_params(config.rate_hz, cal.e1, cal.e2, cal.L1, cal.L2, up.link_length_m,
                           fore.link_length_m, up.sensor_distance_m, st["gyro_dps"], st["acc_g"],
                           st["window_s"], st["min_s"], st["tare_s"], st["retare"], **kw)


def numpy_loop(t, gyro, acc, E0):
    """Baseline: the per-sample update in plain numpy (first-order exponential map of the current
    rate per sensor, re-orthonormalised; the upper-arm sensor's position by the trapezoid rule)."""
    E = [E0.copy(), E0.copy()]
    v = np.zeros(3)
    p = np.zeros(3)
    a_prev = np.zeros(3)
    g = np.array([0.0, 0.0, kernels.G])
    out = np.empty((len(t), WIDTH))
    I3 = np.eye(3)
    for k in range(1, len(t)):
        h = t[k] - t[k - 1]
        for s in range(2):
            r = gyro[k, s] * h
            th = np.linalg.norm(r)
            Kx = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
            R = I3 + (np.sin(th) / th) * Kx + ((1 - np.cos(th)) / th ** 2) * (Kx @ Kx) if th > 0 else I3
            M = E[s] @ R
            E[s] = 1.5 * M - 0.5 * M @ M.T @ M
        a = E[0] @ acc[k, 0] - g
        v_new = v + 0.5 * h * (a_prev + a)
        p = p + 0.5 * h * (v + v_new)
        v, a_prev = v_new, a
        out[k, :3] = p
        out[k, 3:12] = E[0].ravel()
        out[k, 12:21] = E[1].ravel()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="data length, s (default 300)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--compare", metavar="FILE", help="another kernels.py to run beside this one")
    args = ap.parse_args(argv)

    s = synthesize("paper", 0)
    c = s.info["calibration"]
    cal = Calibration(c["E12"], c["e1"], c["e2"], c["L1"], c["L2"])
    reps = max(1, int(math.ceil(args.seconds / s.duration)))
    gyro = np.ascontiguousarray(np.tile(s.truth["gyro"], (reps, 1, 1)))
    acc = np.ascontiguousarray(np.tile(s.truth["acc"], (reps, 1, 1)))
    counts = np.ascontiguousarray(np.tile(s.counts, (reps, 1)))
    n = len(gyro)
    t = np.arange(n) / s.rate_hz
    dseq = np.ones(n, np.int64)
    pf = np.zeros((n, 2), np.uint16)
    print(f"data: the 'paper' session tiled to {n} samples ({n / s.rate_hz:.0f} s at "
          f"{s.rate_hz:g} Hz), 2 sensors")

    kernels.warm()
    out = np.empty((n, WIDTH))

    kparams = kernel_params(kernels, s.config, cal, attitude="aided")

    def kernel():
        kernels.integrate(t, dseq, gyro, acc, pf, kparams, kernels.new_state(kparams), out)

    from armcapd.fusion import Fusion
    fusion = Fusion(s.config)
    fusion.convert(counts[:10])

    def fused():
        f = fusion.convert(counts)
        kernels.integrate(t, dseq, f.gyro, f.acc, f.flags, kparams, kernels.new_state(kparams), out)

    sparams = kernel_params(kernels, s.config, cal, attitude="strapdown")
    out_s = np.empty((n, WIDTH))

    def strapdown():
        kernels.integrate(t, dseq, gyro, acc, pf, sparams, kernels.new_state(sparams), out_s)

    fns = {"kernel": kernel, "strapdown": strapdown, "fusion": lambda: fusion.convert(counts),
           "fused": fused}
    if args.compare:
        base = load_kernels(args.compare)
        base.warm()
        bparams = kernel_params(base, s.config, cal)
        out_b = np.empty((n, WIDTH))

        def compare():
            base.integrate(t, dseq, gyro, acc, pf, bparams, base.new_state(bparams), out_b)

        fns["compare"] = compare
    try:
        from vqf import VQF
        g0 = [np.ascontiguousarray(gyro[:, i]) for i in range(2)]
        a0 = [np.ascontiguousarray(acc[:, i]) for i in range(2)]

        def vqf_run():
            for i in range(2):
                VQF(1.0 / s.rate_hz).updateBatch(g0[i], a0[i])

        fns["vqf"] = vqf_run
    except ImportError:
        print("vqf not installed: skipped")
    cpu = {}
    times = interleaved(fns, args.repeat, cpu)
    med = {k: n / float(np.median(v)) for k, v in times.items()}      # rows/s, median run
    med_cpu = {k: n / float(np.median(v)) for k, v in cpu.items()}    # rows per CPU second
    best = {k: n / min(v) for k, v in times.items()}
    labels = {"kernel": "armcapd kernel, attitude = aided, whole array",
              "strapdown": "armcapd kernel, attitude = strapdown",
              "fusion": "Fusion.convert alone, whole array",
              "fused": "Fusion.convert + kernel, whole array",
              "vqf": "vqf VQF.updateBatch (full 6D filter, C++), both sensors",
              "compare": f"the --compare kernel ({args.compare})"}
    rows = [(labels[k], med[k], best[k], med_cpu[k]) for k in times]
    k_rate, fu_rate, vqf_rate = med["kernel"], med["fused"], med.get("vqf")

    m = 5000
    E0 = np.eye(3)
    dt = best_of(lambda: numpy_loop(t[:m], gyro[:m], acc[:m], E0), 1)
    np_rate = m / dt
    rows.append(("plain numpy per-sample loop (same update)", np_rate, np_rate, math.nan))

    try:
        import imufusion
        mi = 20000
        gd = np.degrees(gyro[:mi])
        ag = acc[:mi] / kernels.G

        def imu_run():
            for i in range(2):
                ahrs = imufusion.Ahrs()
                ahrs.set_sample_period(1.0 / s.rate_hz)
                for k in range(mi):
                    ahrs.update_no_magnetometer(gd[k, i], ag[k, i])

        dt = best_of(imu_run, 1)
        rows.append(("imufusion Ahrs (C, a Python call per sample), both sensors", mi / dt, mi / dt,
                     math.nan))
    except ImportError:
        print("imufusion not installed: skipped")

    print(f"\nload average {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores; "
          f"{args.repeat} interleaved runs. A row is one sample of each of the two sensors: "
          f"rows/s is samples/s per sensor (both sensors done), twice it the sensor-samples/s.")
    print(f"{'':62s} {'rows/s median':>14s} {'rows/s best':>12s} {'rows/CPU-s median':>18s}")
    for name, r, b, c in rows:
        print(f"{name:62s} {r:14.3e} {b:12.3e} {c:18.3e}")

    # per-call overhead, the daemon's way (Estimator.update on fresh small blocks)
    print()
    for b in (1, 10):
        e = Estimator(s.config, cal)
        calls = 20000 // b
        ts, ds_, gs, as_, ps_ = t[:b], dseq[:b], gyro[:b], acc[:b], pf[:b]
        e.update(ts, ds_, gs, as_, ps_)
        t0 = time.perf_counter()
        for _ in range(calls):
            e.update(ts, ds_, gs, as_, ps_)
        per = (time.perf_counter() - t0) / calls
        st = kernels.new_state(e.params)
        o = np.empty((b, WIDTH))
        t0 = time.perf_counter()
        for _ in range(calls):
            kernels.integrate(ts, ds_, gs, as_, ps_, e.params, st, o)
        raw = (time.perf_counter() - t0) / calls
        print(f"{b:2d}-sample blocks: Estimator.update {per * 1e6:7.2f} us/call, kernels.integrate "
              f"alone {raw * 1e6:7.2f} us/call ({b * 1e3 / s.rate_hz:g} ms of data per call)")

    # a fresh process with the on-disk cache warm
    cmd = [sys.executable, "-c", "from armcapd.estimate import kernels; kernels.warm()"]
    subprocess.run(cmd, check=True)
    walls = []
    for _ in range(5):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        walls.append(time.perf_counter() - t0)
    print(f"\nfresh process, warm cache, import + warm(): {np.median(walls):.3f} s median, "
          f"{min(walls):.3f} best, {max(walls):.3f} worst of {len(walls)} (python start and "
          f"numpy/numba imports included)")

    print("\nratios (medians; samples/s per sensor):")
    print(f"  kernel / numpy loop: {k_rate / np_rate:8.1f}x")
    if args.compare:
        same = np.array_equal(out_s, out_b, equal_nan=True)   # ratios per interleaved turn
        r = np.array(times["compare"]) / np.array(times["strapdown"])
        print(f"  strapdown kernel / --compare kernel: {med['strapdown'] / med['compare']:8.3f}x "
              f"(per turn: median {np.median(r):.3f}, min {r.min():.3f}, max {r.max():.3f}); "
              f"pose rows {'identical' if same else 'DIFFER'}")
        r = np.array(times["compare"]) / np.array(times["kernel"])
        print(f"  kernel / --compare kernel: {k_rate / med['compare']:8.3f}x (per turn: median "
              f"{np.median(r):.3f}, min {r.min():.3f}, max {r.max():.3f})")
    if vqf_rate:
        print(f"  kernel / vqf updateBatch: {k_rate / vqf_rate:8.1f}x (strapdown "
              f"{med['strapdown'] / vqf_rate:.1f}x; per CPU second {med_cpu['kernel'] / med_cpu['vqf']:.1f}x, "
              f"strapdown {med_cpu['strapdown'] / med_cpu['vqf']:.1f}x)")
        for name in ("kernel", "strapdown"):   # each turn's pair saw the same load
            r = np.array(times["vqf"]) / np.array(times[name])
            print(f"    {name} / vqf per turn: median {np.median(r):.2f}x, min {r.min():.2f}x, "
                  f"max {r.max():.2f}x")
        print(f"  fusion + kernel / vqf updateBatch: {fu_rate / vqf_rate:8.1f}x (required >= 2)")
    print(f"  kernel {k_rate / 1e6:.2f} M, fusion + kernel {fu_rate / 1e6:.2f} M samples/s per "
          f"sensor (both sensors; {2 * k_rate / 1e6:.2f} M and {2 * fu_rate / 1e6:.2f} M "
          f"sensor-samples/s); required >= 5 M")


if __name__ == "__main__":
    main()
