"""Simulated steps per second of the batched engine beside other implementations of the same
model in the same run (ratios), written to benchmarks/ENGINE.md.

    python benchmarks/bench_engine.py            # N = 1e2 ... 1e6 runs x 1 h at ts = 0.1 s
    python benchmarks/bench_engine.py --quick    # N = 1e3 only, 60 s simulated
    python benchmarks/bench_engine.py --sizes 100,10000   # chosen N only

The engine here is the per-period one (``vbmsweep bench --no-leap``): the leap engine, the default
for VSC runs, has its own benchmark (bench_leap.py), in control periods per second.

Baselines: a NumPy loop vectorised over runs; a Numba loop with the batch as the inner SIMD axis
and ``prange`` over blocks of runs (optional: skipped without numba); scipy ``solve_ivp`` per run
and per control period (the researcher's usual tool, small N).  Each runs the same sampled VSC and
the same exact per-period step (NumPy, Numba) with the main metric accumulators.  Baselines are
timed on shorter horizons (their cost per step does not depend on the horizon).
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


def command() -> str:
    """This process's command line as a results file quotes it: ``python benchmarks/NAME.py ARGS``."""
    import shlex

    return "python " + shlex.join([f"benchmarks/{Path(sys.argv[0]).name}", *sys.argv[1:]])


def numpy_loop(n: int, steps: int, seed: int = 0) -> float:
    """Steps/s of a NumPy vectorised loop: VSC + exact step + metrics, n runs, one step per period."""
    rng = np.random.default_rng(seed)
    usw = rng.uniform(4.0, 14.8, n)
    a = rng.uniform(0.2, 1.0, n)
    b = rng.uniform(0.01, 0.07, n)
    zr = rng.uniform(5.0, 95.0, n)
    e0 = rng.uniform(-3.0, 3.0, n)
    psi, rg, ts = 3.4e-7, 9810.0, 0.1
    (p1, g1), (p0, _) = _disc(True), _disc(False)
    z = zr - e0
    v = np.zeros(n)
    f = psi * rg * z
    up = np.zeros(n)
    s2, mx, on, vs = np.zeros(n), np.abs(e0), np.zeros(n), np.zeros(n)
    sw, br, alpha, na = np.zeros(n), np.zeros(n), np.full((n, 8), np.nan), np.zeros(n, int)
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


def _disc(released):
    K1, A, K2, kz, T2, psi, rg, ts = 4.44e-4, 7.7e-3, 7.9355e3, 3.31e-2, 36.3, 3.4e-7, 9810.0, 0.1
    k = K2 / (T2 * rg)
    kf = rg * K1 * A
    m = np.zeros((4, 4))
    m[0, 1] = 1.0
    m[1, 0], m[1, 1], m[1, 2] = k * psi * rg, -1 / T2, -k
    if released:
        m[2, 0], m[2, 3] = -kf * kz, kf
    e = scipy.linalg.expm(m * ts)
    return e[:3, :3], e[:3, 3]


def numba_loop(n: int, steps: int, seed: int = 0, repeat: int = 5) -> float | None:
    """Steps/s of a Numba loop: the batch as the inner (SIMD) axis, prange over blocks of runs; the
    best of ``repeat`` timed runs (a single 0.1 s run measured anywhere from 2.4e8 to 3.5e8 here)."""
    try:
        import numba
    except ImportError:
        return None
    rng = np.random.default_rng(seed)
    usw, a, b = rng.uniform(4.0, 14.8, n), rng.uniform(0.2, 1.0, n), rng.uniform(0.01, 0.07, n)
    zr, e0 = rng.uniform(5.0, 95.0, n), rng.uniform(-3.0, 3.0, n)
    (p1, g1), (p0, _) = _disc(True), _disc(False)
    prg = 3.4e-7 * 9810.0

    @numba.njit(parallel=True, cache=False)
    def run(usw, a, b, zr, e0, p1, g1, p0, steps, out):
        n = usw.shape[0]
        block = 1024
        nb = (n + block - 1) // block
        for bi in numba.prange(nb):
            lo, hi = bi * block, min(n, (bi + 1) * block)
            m = hi - lo
            z = zr[lo:hi] - e0[lo:hi]
            v = np.zeros(m)
            f = prg * z
            up = np.zeros(m)
            s2 = np.zeros(m)
            mx = np.abs(e0[lo:hi])
            on = np.zeros(m)
            sw = np.zeros(m)
            for _ in range(steps):
                for j in range(m):  # inner loop over runs: vectorised by LLVM
                    i = lo + j
                    e = zr[i] - z[j]
                    fn = f[j] - prg * z[j]
                    u = -usw[i] if (e > a[i] and fn >= -b[i]) else (usw[i] if (e < -a[i] and fn <= b[i]) else 0.0)
                    if u != 0.0:
                        zn = p1[0, 0] * z[j] + p1[0, 1] * v[j] + p1[0, 2] * f[j] + g1[0] * u
                        vn = p1[1, 0] * z[j] + p1[1, 1] * v[j] + p1[1, 2] * f[j] + g1[1] * u
                        f[j] = p1[2, 0] * z[j] + p1[2, 1] * v[j] + p1[2, 2] * f[j] + g1[2] * u
                    else:
                        zn = p0[0, 0] * z[j] + p0[0, 1] * v[j] + p0[0, 2] * f[j]
                        vn = p0[1, 0] * z[j] + p0[1, 1] * v[j] + p0[1, 2] * f[j]
                    z[j], v[j] = zn, vn
                    en = zr[i] - zn
                    s2[j] += en * en
                    mx[j] = max(mx[j], abs(en))
                    on[j] += 0.1 if u != 0.0 else 0.0
                    sw[j] += 1.0 if u != up[j] else 0.0
                    up[j] = u
            out[lo:hi] = s2 + mx + on + sw

    out = np.zeros(n)
    run(usw[:64], a[:64], b[:64], zr[:64], e0[:64], p1, g1, p0, 2, out[:64])  # compile
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        run(usw, a, b, zr, e0, p1, g1, p0, steps, out)
        best = min(best, time.perf_counter() - t0)
    return n * steps / best


def scipy_per_run(n: int = 4, horizon_s: float = 120.0) -> float:
    """Equivalent steps/s of scipy solve_ivp (RK45 defaults) integrating each control period."""
    from scipy.integrate import solve_ivp

    rg, k1a, k2, t2, kz, psi = 9810.0, 4.44e-4 * 7.7e-3, 7.9355e3, 36.3, 3.31e-2, 3.4e-7

    def rhs(t, x, u):
        z, v, f = x
        return [v, -v / t2 - k2 / (t2 * rg) * (f - psi * rg * z), rg * k1a * (u - kz * z) if u else 0.0]

    steps = int(round(horizon_s / 0.1))
    t0 = time.perf_counter()
    for i in range(n):
        zr, e0 = 50.0, 1.0 + i
        x = np.array([zr - e0, 0.0, psi * rg * (zr - e0)])
        for k in range(steps):
            e = zr - x[0]
            fn = x[2] - psi * rg * x[0]
            u = -14.0 if (e > 0.5 and fn >= -0.035) else (14.0 if (e < -0.5 and fn <= 0.035) else 0.0)
            x = solve_ivp(rhs, (k * 0.1, (k + 1) * 0.1), x, args=(u,)).y[:, -1]
    return n * steps / (time.perf_counter() - t0)


def flops_per_step() -> float:
    """XLA's cost analysis of one control period of one run (all elementwise ops counted)."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from vbmsweep.engine import period
    from vbmsweep.engine.params import RunParams, make_params

    p, _ = make_params()
    dp = RunParams(*(jnp.asarray(np.asarray(x), dtype="float64") for x in p))
    cfg = period.SimConfig(n_periods=10)
    setup = period.step_matrices(dp, cfg)
    f = jax.jit(lambda c, k: period.period_step(c, k, dp, setup, cfg)[0])
    ca = f.lower(period.init_carry(dp, cfg), jnp.int32(3)).compile().cost_analysis()
    ca = ca if isinstance(ca, dict) else ca[0]
    return float(ca["flops"])


def engine(n: int, steps: int, dtype: str, method: str = "exact", repeat: int = 3) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "vbmsweep.cli", "bench", "--runs", str(n), "--horizon-s", str(steps * 0.1),
         "--ts-s", "0.1", "--dtype", dtype, "--method", method, "--repeat", str(repeat), "--json", "--no-leap"],
        check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


MAX_SIZE = 4_000_000
"""The largest --sizes entry: an experiment's largest chunk (vbmsweep.sweep.config)."""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "ENGINE.md"))
    ap.add_argument("--sizes", help="comma-separated run counts (default 100 ... 1e6; --quick: 1000)")
    args = ap.parse_args()
    sizes = [1000] if args.quick else [100, 1000, 10_000, 100_000, 1_000_000]
    if args.sizes:
        try:
            sizes = [int(x) for x in args.sizes.split(",")]
        except ValueError:
            ap.error(f"--sizes: comma-separated whole run counts from 1 to {MAX_SIZE:,}, got {args.sizes!r}")
        if not all(1 <= n <= MAX_SIZE for n in sizes):
            ap.error(f"--sizes: each run count must be from 1 to {MAX_SIZE:,}, got {args.sizes!r}")
    steps = 600 if args.quick else 36_000
    np_steps = 600 if args.quick else 3_600
    rows = []
    for n in sizes:
        res = {"n": n}
        rep = 3 if n <= 10_000 else 1
        for dtype in ("float64", "float32"):
            res[dtype] = engine(n, steps, dtype, repeat=rep)
        res["rk4_float64"] = engine(n, steps, "float64", "rk4", repeat=rep) if n <= 100_000 else None
        res["numpy"] = numpy_loop(n, np_steps if n <= 10_000 else max(60, np_steps * 1000 // n)) if n <= 100_000 else None
        res["numba"] = numba_loop(n, np_steps if n <= 100_000 else np_steps // 4)
        rows.append(res)
        print(json.dumps({"n": n, "f64": res["float64"]["steps_per_s"], "f32": res["float32"]["steps_per_s"],
                          "rk4": res["rk4_float64"] and res["rk4_float64"]["steps_per_s"], "numpy": res["numpy"],
                          "numba": res["numba"]}), flush=True)
    sc = scipy_per_run(2 if args.quick else 4, 60.0 if args.quick else 120.0)
    fl = flops_per_step()
    m = machine()
    lines = [
        "# Engine throughput", "",
        f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/bench_engine.py{' --quick' if args.quick else ''}"
        f"{' --sizes ' + args.sizes if args.sizes else ''}`.",
        "", "Machine: " + ", ".join(f"{k} {v}" for k, v in m.items()), "",
        f"Each engine figure is `vbmsweep bench --runs N --horizon-s {steps * 0.1:g} --ts-s 0.1 --no-leap` (the per-period "
        "engine; a fresh process, "
        "sharded over all cores, compile excluded); the NumPy loop is the same model, controller and metrics "
        "vectorised over runs in one process on one core (timed over a shorter horizon).",
        f"Peak resident memory of the largest engine process: {peak_rss_mb():.0f} MB.", "",
        "| runs N | engine exact f64 steps/s | exact f32 | RK4 f64 | NumPy loop f64 | Numba loop f64 | "
        "engine / NumPy | engine / Numba | compile s (f64) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def g(x):
        return "—" if x is None else f"{x:.3g}"

    for r in rows:
        f64 = r["float64"]["steps_per_s"]
        rk = r["rk4_float64"] and r["rk4_float64"]["steps_per_s"]
        lines.append(f"| {r['n']:,} | {f64:.3g} | {r['float32']['steps_per_s']:.3g} | {g(rk)} | {g(r['numpy'])} | "
                     f"{g(r['numba'])} | {'—' if not r['numpy'] else f'{f64 / r[chr(110) + chr(117) + chr(109) + chr(112) + chr(121)]:.1f}x'} | "
                     f"{'—' if not r['numba'] else f'{f64 / r[chr(110) + chr(117) + chr(109) + chr(98) + chr(97)]:.2f}x'} | "
                     f"{r['float64']['compile_s']:.2f} |")
    best = max(r["float64"]["steps_per_s"] for r in rows)
    notes = []
    if any(n > 10_000 for n in sizes):
        notes.append("N = " + ", ".join(f"{n:,}" for n in sizes if n > 10_000) + ": single timed runs")
    if 1_000_000 in sizes:
        notes.append("RK4 and NumPy are skipped at 1e6 (minutes each)")
    timing_note = "; ".join(notes) + "." if notes else ""
    lanes = 8 if m["avx512"] else 4  # float64 lanes of a 512-bit or a 256-bit (AVX2) vector
    peak = (os.cpu_count() or 1) * 2.6e9 * lanes * 2 * 2
    lines += ["", f"scipy `solve_ivp` (RK45 defaults) per run and per control period: {sc:.3g} equivalent steps/s, "
              f"i.e. the engine at N = 1e4 is {rows[[r['n'] for r in rows].index(10_000)]['float64']['steps_per_s'] / sc:,.0f}x "
              "faster" if 10_000 in [r["n"] for r in rows] else f"scipy: {sc:.3g} steps/s",
              "", f"One simulated step of one run is {fl:.0f} flops by XLA's cost analysis (every elementwise op, compares and "
              f"selects included). At the best float64 rate ({best:.3g} steps/s) that is {fl * best / 1e9:.1f} GFLOP/s, "
              f"{100 * fl * best / peak:.0f} % of an assumed peak of {peak / 1e9:.0f} GFLOP/s "
              f"(cores x 2.6 GHz x {lanes} float64 lanes x 2 FMA units x 2 flops; the cloud CPU's FMA unit count is not reported).",
              timing_note]
    lines += ["", "Reading: the target of issue 2 is >= 1e8 simulated steps/s in float64 at N = 1e4 on this 2-core "
              "machine (exact per-period step, the default method). The engine shards the batch over one JAX CPU device "
              "per core and accumulates 14 metrics per run (alpha points and energy included). The NumPy loop uses one "
              "core; the Numba loop uses both cores (prange) but carries only 4 accumulators, so it is an upper "
              "reference rather than a like-for-like one. Small N is dominated by the per-step overhead of the XLA "
              "while loop; N = 1e5 and beyond leave the caches."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
