"""The leap and the per-period engine on JAX's default backend (a GPU where one is installed),
in one command: control periods per second, runs per second, the lane counts tried, and the rows
compared with the CPU's.  Writes benchmarks/GPU.md (``--out``).

On a GPU machine only the JAX install changes:

    pip install -e . && pip install -U "jax[cuda12]"      # or jax[cuda13], per the JAX docs
    python benchmarks/bench_gpu.py                         # 100 000 one-hour runs, lanes 256..8192
    python benchmarks/bench_gpu.py --runs 20000 --lanes 512 2048 --compare-runs 500

Both engines run the same random VSC design (the leap's: piecewise-constant disturbances) in
float64; each figure is the second call of ``simulate`` (the first compiles), on one device.  The
per-period engine runs ``--per-period-runs`` of them (it costs ~30x the leap per run).  The rows
are compared on ``--compare-runs`` of the runs against the same runs simulated on the CPU (a
subprocess with ``JAX_PLATFORMS=cpu``): diverged flags and integer counts must be identical, and
the table gives the largest relative difference of each float metric.  Without an accelerator the
script runs on the CPU and says so; the project never depends on a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

COUNTS = ("brake_releases", "switch_count")


def design(n: int, horizon_s: float):
    from vbmsweep.engine.params import make_params

    rng = np.random.default_rng(0)
    return make_params(u_switch_v=rng.uniform(4, 14.8, n), a_m=rng.uniform(0.2, 1.0, n),
                       b_n=rng.uniform(0.01, 0.07, n), z_ref_m=rng.uniform(5, 95, n),
                       e0_m=rng.uniform(-3, 3, n), horizon_s=horizon_s)[0]


def timed(p, **kw):
    from vbmsweep.engine.integrate import simulate

    t0 = time.perf_counter()
    simulate(p, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = simulate(p, **kw)
    return out, time.perf_counter() - t0, first


def cpu_rows(n: int, horizon_s: float, engine: str) -> dict:
    """The first ``n`` runs of the design on the CPU, in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cpu.npz"
        code = (f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
                "import numpy as np, vbmsweep\n"
                "from bench_gpu import design\n"
                "from vbmsweep.engine.integrate import simulate\n"
                "from vbmsweep.engine.params import n_periods\n"
                f"p = design({n}, {horizon_s})\n"
                f"m = simulate(p, n_periods=n_periods({horizon_s}, 0.1), engine={engine!r})\n"
                f"np.savez({str(out)!r}, **{{k: np.asarray(v) for k, v in m.items()}})\n")
        subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
        return dict(np.load(out))


def compare(dev: dict, cpu: dict) -> dict:
    """Identical diverged flags and counts, and the largest relative difference per float metric."""
    from vbmsweep.engine.metrics import LIST_METRICS, METRIC_NAMES

    out = {"diverged_differ": int(np.sum(dev["diverged"] != cpu["diverged"])),
           "counts_differ": int(sum(np.sum(dev[k] != cpu[k]) for k in COUNTS))}
    worst, where = 0.0, ""
    for k in METRIC_NAMES:
        if k in ("diverged", *COUNTS) or k in LIST_METRICS:
            continue
        a, b = np.asarray(dev[k], float), np.asarray(cpu[k], float)
        both = np.isfinite(a) & np.isfinite(b)
        if np.any(np.isfinite(a) != np.isfinite(b)):
            out["nan_differ"] = out.get("nan_differ", 0) + int(np.sum(np.isfinite(a) != np.isfinite(b)))
        if both.any():
            rel = float(np.max(np.abs(a[both] - b[both]) / np.maximum(np.abs(b[both]), 1e-12)))
            if rel > worst:
                worst, where = rel, k
    out.update(worst_rel=worst, worst_metric=where)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100_000, help="runs of the leap engine (100 000)")
    ap.add_argument("--per-period-runs", type=int, default=10_000, help="runs of the per-period engine (10 000)")
    ap.add_argument("--horizon-s", type=float, default=3600.0)
    ap.add_argument("--lanes", type=int, nargs="*", default=None,
                    help="lane counts per device to try (default: 256..8192 on an accelerator, 64..256 on the CPU)")
    ap.add_argument("--compare-runs", type=int, default=2000, help="runs compared with the CPU's rows (2 000)")
    ap.add_argument("--out", default=str(HERE / "GPU.md"))
    args = ap.parse_args(argv)
    import jax
    from provenance import written_by

    import vbmsweep  # noqa: F401
    from vbmsweep.engine.leap import default_lanes
    from vbmsweep.engine.params import n_periods

    jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    backend = jax.default_backend()
    device = {"backend": backend, "device": getattr(dev, "device_kind", str(dev)), "devices": jax.device_count(),
              "jax": jax.__version__}
    print(json.dumps(device), flush=True)
    lanes = args.lanes or ([64, 128, 256] if backend == "cpu" else [256, 512, 1024, 2048, 4096, 8192])
    steps = n_periods(args.horizon_s, 0.1)
    rows = []
    p = design(args.runs, args.horizon_s)
    for k in lanes:
        _, sec, first = timed(p, n_periods=steps, engine="leap", lanes=k, chunk_size=args.runs, n_devices=1)
        rows.append({"engine": "leap", "lanes": k, "runs": args.runs, "seconds": sec, "first_call_s": first,
                     "runs_per_s": args.runs / sec, "periods_per_s": args.runs * steps / sec})
        print(json.dumps(rows[-1]), flush=True)
    best = max((r for r in rows), key=lambda r: r["runs_per_s"])
    q = design(args.per_period_runs, args.horizon_s)
    _, sec, first = timed(q, n_periods=steps, engine="per-period", chunk_size=args.per_period_runs, n_devices=1)
    rows.append({"engine": "per-period", "lanes": None, "runs": args.per_period_runs, "seconds": sec,
                 "first_call_s": first, "runs_per_s": args.per_period_runs / sec,
                 "periods_per_s": args.per_period_runs * steps / sec})
    print(json.dumps(rows[-1]), flush=True)
    checks = {}
    n_cmp = min(args.compare_runs, args.per_period_runs, args.runs)
    r = design(n_cmp, args.horizon_s)
    for engine, extra in (("leap", {"lanes": best["lanes"]}), ("per-period", {})):
        from vbmsweep.engine.integrate import simulate

        mine = simulate(r, n_periods=steps, engine=engine, chunk_size=n_cmp, n_devices=1, **extra)
        checks[engine] = compare(mine, cpu_rows(n_cmp, args.horizon_s, engine))
        print(json.dumps({"compared": engine, **checks[engine]}), flush=True)
    lines = ["# Both engines on JAX's default backend", "",
             written_by(f"python benchmarks/bench_gpu.py --runs {args.runs} --per-period-runs {args.per_period_runs} "
                        f"--horizon-s {args.horizon_s:g} --lanes {' '.join(map(str, lanes))} "
                        f"--compare-runs {args.compare_runs}") + ".", "",
             "Device: " + ", ".join(f"{k} {v}" for k, v in device.items())
             + ("" if backend != "cpu" else " (no accelerator: the CPU ran it)"), "",
             f"Random VSC runs of {args.horizon_s:g} s at ts = 0.1 s ({steps:,} periods each), float64, one device; "
             "seconds of the second call (the first compiles). The leap's periods/s count the periods it skips. "
             f"The library's default lanes here: {default_lanes()}.", "",
             "| engine | lanes per device | runs | seconds | runs/s | periods/s | first call [s] |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for x in rows:
        lines.append(f"| {x['engine']} | {x['lanes'] or '–'} | {x['runs']:,} | {x['seconds']:.2f} | {x['runs_per_s']:,.0f} | "
                     f"{x['periods_per_s']:.3g} | {x['first_call_s']:.1f} |")
    lines += ["", f"Rows against the CPU's, {n_cmp:,} runs (the leap at {best['lanes']} lanes):", "",
              "| engine | diverged flags that differ | counts that differ | worst relative difference | in |",
              "|---|---:|---:|---:|---|"]
    for engine, c in checks.items():
        lines.append(f"| {engine} | {c['diverged_differ']} | {c['counts_differ']} | {c['worst_rel']:.2g} | "
                     f"{c['worst_metric']} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
