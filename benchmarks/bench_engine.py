"""Simulated steps per second of the batched engine, beside a NumPy vectorised loop of the same
model in the same run (ratios), written to benchmarks/RESULTS.md.

    python benchmarks/bench_engine.py            # N = 1e3, 1e4, 1e5 runs x 1 h at ts = 0.1 s
    python benchmarks/bench_engine.py --quick    # N = 1e3 only, 60 s simulated

The NumPy baseline runs the same sampled VSC with the same exact per-period step and the same
metric accumulators, vectorised over runs; it is timed on a shorter horizon (its cost per step
does not depend on the horizon) and reported as steps/s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg

HERE = Path(__file__).resolve().parent


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        flags = open("/proc/cpuinfo").read()
        avx512 = "avx512f" in flags
    except OSError:
        avx512 = False
    import jax

    return {"cpu": cpu, "cores": os.cpu_count(), "avx512": avx512, "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__, "platform": platform.platform()}


def numpy_loop(n: int, steps: int, seed: int = 0) -> float:
    """Steps/s of a NumPy vectorised loop: VSC + exact step + metrics, n runs, one step per period."""
    rng = np.random.default_rng(seed)
    usw = rng.uniform(4.0, 14.8, n)
    a = rng.uniform(0.2, 1.0, n)
    b = rng.uniform(0.01, 0.07, n)
    zr = rng.uniform(5.0, 95.0, n)
    e0 = rng.uniform(-3.0, 3.0, n)
    K1, A, K2, kz, T2, psi, rg, ts = 4.44e-4, 7.7e-3, 7.9355e3, 3.31e-2, 36.3, 3.4e-7, 9810.0, 0.1
    k = K2 / (T2 * rg)
    kf = rg * K1 * A

    def disc(released):
        m = np.zeros((4, 4))
        m[0, 1] = 1.0
        m[1, 0], m[1, 1], m[1, 2] = k * psi * rg, -1 / T2, -k
        if released:
            m[2, 0], m[2, 3] = -kf * kz, kf
        e = scipy.linalg.expm(m * ts)
        return e[:3, :3], e[:3, 3]

    (p1, g1), (p0, _) = disc(True), disc(False)
    z = zr - e0
    v = np.zeros(n)
    f = psi * rg * z
    up = np.zeros(n)
    s2 = np.zeros(n); mx = np.abs(e0); on = np.zeros(n); vs = np.zeros(n)
    sw = np.zeros(n); br = np.zeros(n); alpha = np.full((n, 8), np.nan); na = np.zeros(n, int)
    rows = np.arange(n)
    t0 = time.perf_counter()
    for _ in range(steps):
        e = zr - z
        fn = f - psi * rg * z
        u = np.where((e > a) & (fn >= -b), -usw, np.where((e < -a) & (fn <= b), usw, 0.0))
        rel = u != 0
        zn1 = p1[0, 0] * z + p1[0, 1] * v + p1[0, 2] * f + g1[0] * u
        vn1 = p1[1, 0] * z + p1[1, 1] * v + p1[1, 2] * f + g1[1] * u
        fn1 = p1[2, 0] * z + p1[2, 1] * v + p1[2, 2] * f + g1[2] * u
        zn0 = p0[0, 0] * z + p0[0, 1] * v + p0[0, 2] * f
        vn0 = p0[1, 0] * z + p0[1, 1] * v + p0[1, 2] * f
        z, v, f = np.where(rel, zn1, zn0), np.where(rel, vn1, vn0), np.where(rel, fn1, f)
        en = zr - z
        s2 += en * en
        np.maximum(mx, np.abs(en), out=mx)
        on += rel * ts
        vs += np.abs(u) * ts
        sw += up != u
        br += (up == 0) & rel
        ev = (up != 0) & ~rel & (np.abs(e) > a) & (na < 8)
        alpha[rows[ev], na[ev]] = np.abs(e[ev])
        na += ev
        up = u
    return n * steps / (time.perf_counter() - t0)


def engine(n: int, steps: int, dtype: str, method: str = "exact") -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "vbmsweep.cli", "bench", "--runs", str(n), "--horizon-s", str(steps * 0.1),
         "--ts-s", "0.1", "--dtype", dtype, "--method", method, "--json"],
        check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "RESULTS.md"))
    args = ap.parse_args()
    sizes = [1000] if args.quick else [1000, 10_000, 100_000]
    steps = 600 if args.quick else 36_000
    np_steps = 600 if args.quick else 3_600
    rows = []
    for n in sizes:
        res = {"n": n}
        for dtype in ("float64", "float32"):
            r = engine(n, steps, dtype)
            res[dtype] = r
        res["rk4_float64"] = engine(n, steps, "float64", "rk4")
        res["numpy"] = numpy_loop(n, np_steps if n <= 10_000 else np_steps // 4)
        rows.append(res)
        print(json.dumps({"n": n, "f64": res["float64"]["steps_per_s"], "f32": res["float32"]["steps_per_s"],
                          "rk4": res["rk4_float64"]["steps_per_s"], "numpy": res["numpy"]}), flush=True)
    m = machine()
    lines = [
        "# Engine throughput", "",
        f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/bench_engine.py{' --quick' if args.quick else ''}`.",
        "", "Machine: " + ", ".join(f"{k} {v}" for k, v in m.items()), "",
        f"Each engine figure is `vbmsweep bench --runs N --horizon-s {steps * 0.1:g} --ts-s 0.1` (a fresh process, "
        "sharded over all cores, compile excluded); the NumPy loop is the same model, controller and metrics "
        "vectorised over runs in one process on one core (timed over a shorter horizon).",
        f"Peak resident memory of the largest engine process: {peak_rss_mb():.0f} MB.", "",
        "| runs N | engine exact f64 steps/s | exact f32 steps/s | RK4 f64 steps/s | NumPy loop f64 steps/s | "
        "engine f64 / NumPy | compile s (f64) |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        f64 = r["float64"]["steps_per_s"]
        lines.append(f"| {r['n']:,} | {f64:.3g} | {r['float32']['steps_per_s']:.3g} | "
                     f"{r['rk4_float64']['steps_per_s']:.3g} | {r['numpy']:.3g} | {f64 / r['numpy']:.1f}x | "
                     f"{r['float64']['compile_s']:.2f} |")
    lines += ["", "Reading: the issue-2 target is >= 1e8 simulated steps/s in float64 at N = 1e4 on this 2-core machine "
              "(exact per-period step, the default method). The engine shards the batch over one JAX CPU device per "
              "core; the NumPy loop uses one core, so part of the ratio is the second core. Issue 7 measured "
              "Numba/C prototypes of the same model several times faster: the engine is not at the machine's limit yet "
              "(the 8-slot alpha-point recorder alone costs ~30 % of the loop)."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
