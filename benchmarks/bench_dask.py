"""Dask against the local runner on the same cores (issue 13): one 20 000-run sweep, end to end.

    python benchmarks/bench_dask.py [--runs 20000] [--chunk-size 1250] [--workers 2] [--repeat 2]
                                    [--out benchmarks/DASK.md]

Each measurement is one ``vbmsweep run EXP --out D --no-figure --no-progress`` in a fresh process
(import, compile, simulate, write Parquet): the local runner (every core as a JAX device) against
``--workers N`` (a local Dask cluster of N single-threaded worker processes, one JAX device each;
cluster start included).  Both engines.  The sweep: U_switch x Z_ref x E0 with Monte Carlo plants
(K1, K2, T2, psi at 10 %), 1 h, ts = 0.1 s, so every run has its own plant tables.  The rows of the
two runners are compared (identical, row for row) and the Dask run's own overhead is split off:
the time its workers spent in tasks against the wall time.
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

EXPERIMENT = """name = "dask-bench"
seed = 7
horizon_s = 3600.0
ts_s = 0.1
method = "exact"
chunk_size = {chunk_size}

[base]
a_m = 0.5
b_n = 0.035

[design.axes]
u_switch_v = {{ linspace = [2.0, 14.8, 25] }}
z_ref_m = [20.0, 50.0, 95.0, 120.0]
e0_m = {{ linspace = [-5.0, 5.0, {n_e0}] }}

[monte_carlo]
replicates = {replicates}
relative_std = {{ K1 = 0.1, K2 = 0.1, T2_s = 0.1, psi = 0.1 }}
"""


def experiment_text(runs: int, chunk_size: int) -> str:
    replicates = 20
    n_e0 = max(1, round(runs / (25 * 4 * replicates)))
    return EXPERIMENT.format(chunk_size=chunk_size, n_e0=n_e0, replicates=replicates)


def timed_run(exp: Path, out: Path, extra: list[str]) -> float:
    cmd = [sys.executable, "-m", "vbmsweep.cli", "run", str(exp), "--out", str(out), "--no-figure",
           "--no-progress", *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore",
                                                                      "VBMSWEEP_COMPILE_CACHE": "off"})
    dt = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    return dt


def rows(path: Path):
    import vbmsweep

    df = vbmsweep.load(path).sort_values("run_id").reset_index(drop=True)
    return df.drop(columns=[c for c in df.columns if df[c].dtype == object])


def scheduling_overhead(text: str, out: Path, engine: str, n_workers: int) -> tuple[float, float]:
    """From one in-process Dask run: (scheduling overhead, shared compile).  The overhead is
    1 - (seconds inside tasks) / (the seconds each worker spent from the start of its first task
    to the end of its last), i.e. the gaps Dask leaves between a worker's tasks.  The shared
    compile is how long the chunks waited while the workers compiled their programs, each its
    share (:mod:`vbmsweep.sweep.distributed`), from the first submission."""
    import dataclasses

    from vbmsweep.sweep.config import parse
    from vbmsweep.sweep.distributed import DaskExecutor
    from vbmsweep.sweep.runner import run_experiment

    exp = parse(text, output=out)
    exp = dataclasses.replace(exp, leap=engine == "leap")
    ex = DaskExecutor(n_workers=n_workers)
    run_experiment(exp, progress=False, executor=ex)
    spans: dict[str, list[float]] = {}
    for task in ex.tasks:
        s = spans.setdefault(task["worker"], [np.inf, -np.inf])
        s[0], s[1] = min(s[0], task["started"]), max(s[1], task["ended"])
    busy = sum(task["seconds"] for task in ex.tasks)
    return 1.0 - busy / sum(e - s for s, e in spans.values()), ex.compile_seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20_000)
    ap.add_argument("--chunk-size", type=int, default=1250)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="measurements of each (runner, engine); the best is kept")
    ap.add_argument("--out", default=str(HERE / "DASK.md"))
    args = ap.parse_args()
    # no compile cache kept between measurements (VBMSWEEP_COMPILE_CACHE=off in timed_run), else
    # every repeat after the first is warm; a local cluster then shares its compile through a
    # temporary folder, as it does for a user who turns the cache off
    if os.environ.pop("JAX_COMPILATION_CACHE_DIR", None):
        print("JAX_COMPILATION_CACHE_DIR is ignored here: each measurement compiles", file=sys.stderr)
    from bench_engine import machine

    text = experiment_text(args.runs, args.chunk_size)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        exp = Path(tmp) / "dask-bench.toml"
        exp.write_text(text)
        for engine, flag in (("leap", []), ("per-period", ["--no-leap"])):
            times = {}
            for runner, extra in (("local", []), (f"dask x{args.workers}", ["--workers", str(args.workers)])):
                best = np.inf
                for r in range(args.repeat):
                    out = Path(tmp) / f"{engine}-{runner.replace(' ', '')}-{r}"
                    best = min(best, timed_run(exp, out, flag + extra))
                times[runner] = (best, out)
                print(engine, runner, f"{best:.2f} s", flush=True)
            (t_local, d_local), (t_dask, d_dask) = times.values()
            a, b = rows(d_local), rows(d_dask)
            identical = a.shape == b.shape and all(a[c].equals(b[c]) for c in a.columns)
            n = len(a)
            overhead, wait = scheduling_overhead(text, Path(tmp) / f"{engine}-overhead", engine, args.workers)
            results.append((engine, n, t_local, t_dask, identical, overhead, wait))
        workers = json.loads((d_dask / "manifest.json").read_text()).get("workers", [])
    lines = ["# Dask against the local runner", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/bench_dask.py --runs {args.runs} "
             f"--chunk-size {args.chunk_size} --workers {args.workers} --repeat {args.repeat}` "
             "(best of the repeats, each a fresh `vbmsweep run` process: import, compile, simulate, write).", "",
             f"Machine: {machine()}", "",
             "| engine | runs | local [s] | Dask, " + f"{args.workers} workers [s] | Dask / local | rows identical | "
             "scheduling overhead | shared compile [s] |",
             "|---|---:|---:|---:|---:|---|---:|---:|"]
    for engine, n, tl, td, same, ov, wait in results:
        lines.append(f"| {engine} | {n} | {tl:.2f} | {td:.2f} | {td / tl:.2f}x | {'yes' if same else 'NO'} | "
                     f"{100 * ov:.1f} % | {wait:.1f} |")
    lines += ["", "Scheduling overhead: 1 - (time inside tasks) / (time each worker spent from the start of its "
              "first task to the end of its last), from one more in-process run per engine. Shared compile: how "
              "long, from the first submission, the chunks waited while each worker compiled its share of "
              "their programs into the compilation cache every worker then loads.", "",
              "Workers (from the Dask dataset's manifest):", ""] + [f"- {w}" for w in workers]
    lines += ["", "Experiment:", "", "```toml", text.strip(), "```"]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:12]))
    if not all(r[4] for r in results):
        sys.exit(1)


if __name__ == "__main__":
    main()
