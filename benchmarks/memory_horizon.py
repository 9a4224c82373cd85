"""Memory against the horizon (issue 12: "memory independent of the horizon"), both engines, in one
run; written to benchmarks/MEMORY.md.

    python benchmarks/memory_horizon.py [--horizons 600 3600 36000] [--per-period-runs 512]

For each engine and horizon, a fresh process simulates the uncertainty experiment's runs (per-run
plants; the lane engine all 4 352 of them, the per-period engine its first ``--per-period-runs``,
every run taking all its periods) with the horizon replaced, and reports:

- XLA's accounting of the compiled programs (one device; argument, output and scratch bytes: the
  buffers a run allocates on the device), the same figures the test
  ``tests/test_engine.py::test_compiled_memory_is_the_same_for_a_minute_and_for_a_hundred_hours``
  compares;
- the process's peak resident memory (``ru_maxrss``) after simulating on every core, and its wall
  time (compile included).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

CHILD = r"""
import json, resource, sys, time
import numpy as np
import vbmsweep
vbmsweep.use_cpu_devices()
sys.path.insert(0, {here!r})
from bench_leap import experiment_params
from vbmsweep.engine.integrate import lower_programs, periods_needed, simulate
leap, horizon, n_runs = {leap!r}, {horizon!r}, {n_runs!r}
exp, p, _ = experiment_params({path!r}, None)
p = type(p)(*(np.asarray(x)[:n_runs] for x in p))
p = p._replace(horizon_s=np.full_like(np.asarray(p.horizon_s), horizon))
steps = periods_needed(p.horizon_s, p.ts_s)
t0 = time.perf_counter()
simulate(p, n_periods=steps, engine="auto" if leap else "per-period", chunk_size=exp.chunk_size)
wall = time.perf_counter() - t0
rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # before the one-device compiles below
programs = lower_programs(p, n_periods=steps, engine="auto" if leap else "per-period", chunk_size=exp.chunk_size, n_devices=1)
sizes = [prog.compile().memory_analysis() for prog in programs]
print(json.dumps({{"runs": int(len(p.K2)), "periods_per_run": steps, "wall_s": wall,
                  "peak_rss_mb": rss_mb,
                  "argument_b": sum(a.argument_size_in_bytes for a in sizes),
                  "output_b": sum(a.output_size_in_bytes for a in sizes),
                  "temp_b": sum(a.temp_size_in_bytes for a in sizes)}}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", type=float, nargs="+", default=[600.0, 3600.0, 36000.0])
    ap.add_argument("--per-period-runs", type=int, default=512)
    ap.add_argument("--out", default=str(HERE / "MEMORY.md"))
    args = ap.parse_args()
    if not all(0 < h < float("inf") for h in args.horizons):
        ap.error(f"--horizons: each a finite number of seconds > 0, got {args.horizons}")
    if args.per_period_runs < 1:
        ap.error(f"--per-period-runs: an integer >= 1, got {args.per_period_runs}")
    from bench_engine import command, machine

    path = str(REPO / "experiments" / "uncertainty.toml")
    rows = []
    t_all = time.perf_counter()
    for leap in (True, False):
        for horizon in args.horizons:
            code = CHILD.format(here=str(HERE), leap=leap, horizon=float(horizon), path=path,
                                n_runs=10**9 if leap else args.per_period_runs)
            res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            r = {"engine": "leap" if leap else "per-period", "horizon_s": horizon,
                 **json.loads(res.stdout.strip().splitlines()[-1])}
            print(json.dumps(r), flush=True)
            rows.append(r)
    write(rows, machine(), args.out, time.perf_counter() - t_all, command())


def write(rows, mach, out: str, seconds: float, cmd: str = "python benchmarks/memory_horizon.py") -> None:
    lines = ["# Memory against the horizon", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `{cmd}` ({seconds:.0f} s).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()), "",
             "Uncertainty's runs (per-run plants), the horizon replaced; one fresh process per row. Compiled: XLA's "
             "accounting of the programs the batch runs (one device; arguments, outputs, scratch). Peak RSS: the "
             "process's peak resident memory after simulating on every core (the interpreter, JAX and the "
             "compiler included). Wall: the simulation, compile included.", "",
             "| engine | horizon, s | runs | periods per run | compiled arguments, B | compiled outputs, B | "
             "compiled scratch, B | peak RSS, MB | wall, s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['engine']} | {r['horizon_s']:,.0f} | {r['runs']:,} | {r['periods_per_run']:,} | "
                     f"{r['argument_b']:,} | {r['output_b']:,} | {r['temp_b']:,} | {r['peak_rss_mb']:.0f} | "
                     f"{r['wall_s']:.1f} |")
    Path(out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
