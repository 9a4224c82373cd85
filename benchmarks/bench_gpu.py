"""Simulated steps per second of the unchanged engine on a GPU (or whatever JAX's default backend
is), for N runs x 1 h at ts = 0.1 s, float64 and float32; written to benchmarks/GPU.md.

On a GPU machine only the JAX install changes:

    pip install -e . && pip install -U "jax[cuda12]"      # or jax[cuda13], per the JAX docs
    python benchmarks/bench_gpu.py                         # N = 1e4, 1e5, 1e6
    python benchmarks/bench_gpu.py --runs 10000 --horizon-s 600

Prints one JSON line per (N, dtype) and the device, and writes the table to ``--out``.  The project
never depends on a GPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, nargs="*", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--horizon-s", type=float, default=3600.0)
    ap.add_argument("--chunk-size", type=int, default=1 << 20)
    ap.add_argument("--out", default=str(HERE / "GPU.md"))
    args = ap.parse_args()
    import jax
    from bench_engine import command, machine

    from vbmsweep.engine.integrate import simulate
    from vbmsweep.engine.params import make_params, n_periods

    dev = jax.devices()[0]
    device = {"backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
              "devices": jax.device_count(), "jax": jax.__version__}
    print(json.dumps(device))
    steps = n_periods(args.horizon_s, 0.1)
    rows = []
    for n in args.runs:
        rng = np.random.default_rng(0)
        p, _ = make_params(u_switch_v=rng.uniform(4, 14.8, n), a_m=rng.uniform(0.2, 1.0, n),
                           b_n=rng.uniform(0.01, 0.07, n), z_ref_m=rng.uniform(5, 95, n),
                           e0_m=rng.uniform(-3, 3, n), horizon_s=args.horizon_s)
        for dtype in ("float64", "float32"):
            kw = dict(n_periods=steps, dtype=dtype, chunk_size=min(args.chunk_size, n))
            t0 = time.perf_counter()
            simulate(p, **kw)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = simulate(p, **kw)
            sec = time.perf_counter() - t0
            rows.append({"runs": n, "dtype": dtype, "steps": n * steps, "seconds": sec,
                         "steps_per_s": n * steps / sec, "first_call_s": first,
                         "diverged_fraction": float(np.mean(out["diverged"]))})
            print(json.dumps(rows[-1]), flush=True)
    lines = ["# The engine on JAX's default backend", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `{command()}`.", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()), "",
             "Device: " + ", ".join(f"{k} {v}" for k, v in device.items()), "",
             f"`simulate` on N random runs x {args.horizon_s:g} s at ts = 0.1 s ({steps:,} periods per run), the "
             "default engine; seconds of the second call (compile excluded), the first call's beside it.", "",
             "| runs N | dtype | steps/s | seconds | first call, s | diverged fraction |",
             "|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['runs']:,} | {r['dtype']} | {r['steps_per_s']:.3g} | {r['seconds']:.3f} | "
                     f"{r['first_call_s']:.2f} | {r['diverged_fraction']:.4f} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
