"""Exact period skipping (``vbmsweep.engine.leap``) beside the per-period engine and the Numba per-period
loop, in one run, on the shipped experiments; written to benchmarks/LEAP.md.

    python benchmarks/bench_leap.py            # quickstart, paper-fig9, the 1e6 grid (a sample), uncertainty
    python benchmarks/bench_leap.py --quick    # quickstart and uncertainty only

Figures are simulated control periods per second (runs x periods per run / wall time) and runs per
second, compile excluded (each engine runs once on the same runs before it is timed; each figure
is the best of three timed runs, a single one varied by 10-25 %).  The
per-period engine costs the same for every run of an experiment (every run takes all its periods),
so it is timed on a random sample of ``--sample`` runs; the leap's cost varies from run to run, so
it runs the whole experiment except for the 1e6 grid (a random sample of ``--grid-sample`` runs; its
end-to-end figure through ``vbmsweep run`` is measured by grid_verdicts.py, GRID_VERDICTS.md).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))


def experiment_params(path: Path, sample: int | None, seed: int = 0):
    from vbmsweep.engine.params import make_params
    from vbmsweep.sweep.config import load

    exp = load(path, output="/tmp/unused")
    n = len(exp)
    idx = np.arange(n) if sample is None or sample >= n else np.sort(np.random.default_rng(seed).choice(n, sample, replace=False))
    rows = {k: np.asarray(v)[idx] for k, v in exp.design.rows(0, n).items()}
    m = len(idx)
    values = {k: rows.get(k, v) for k, v in exp.design.base.items()}
    params, _ = make_params({k: np.broadcast_to(np.asarray(v, float), (m,)) for k, v in values.items()})
    steps = int(np.max(np.round(np.asarray(params.horizon_s) / np.asarray(params.ts_s))))
    return exp, params, steps


def timed(params, steps, leap: bool, dtype: str, chunk_size: int, repeat: int = 1, yardstick=None):
    """``repeat`` timed runs after one that compiles: ``(seconds of each, yardstick values)``, with
    ``yardstick()`` (the Numba loop's periods/s) measured just before each timed run, so that each
    ratio compares two measurements of the same minute."""
    from vbmsweep.engine.integrate import simulate

    simulate(params, n_periods=steps, engine="auto" if leap else "per-period", dtype=dtype, chunk_size=chunk_size)  # compile
    times, ys = [], []
    for _ in range(repeat):
        if yardstick is not None:
            ys.append(yardstick())
        t0 = time.perf_counter()
        simulate(params, n_periods=steps, engine="auto" if leap else "per-period", dtype=dtype, chunk_size=chunk_size)
        times.append(time.perf_counter() - t0)
    return times, ys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sample", type=int, default=8192, help="runs the per-period engine is timed on")
    ap.add_argument("--grid-sample", type=int, default=65536, help="runs of the 1e6 grid the leap is timed on")
    ap.add_argument("--out", default=str(HERE / "LEAP.md"))
    args = ap.parse_args()

    import vbmsweep

    vbmsweep.use_cpu_devices()
    from bench_engine import command, machine, numba_loop

    # (label, experiment, leap sample, chunk size: None = the experiment's)
    cases = [("quickstart", "quickstart", None, None),
             # its former chunk size: the leap pays its slowest runs' tail once per chunk
             ("quickstart, 4 096-run chunks", "quickstart", None, 4096),
             ("uncertainty", "uncertainty", None, None)]
    if not args.quick:
        cases[2:2] = [("paper-fig9", "paper-fig9", None, None),
                      # its former chunk size: the leap pays its slowest runs' tail once per chunk
                      ("paper-fig9, 8 192-run chunks", "paper-fig9", None, 8192),
                      ("grid-1e6", "grid-1e6", args.grid_sample, None)]
    rows = []
    for name, file, leap_sample, chunk in cases:
        # the Numba yardstick is timed just before each timed leap run: this machine's speed drifts
        # between minutes (1.95e8 and 3.0e8 periods/s within one afternoon; 2.1e8 to 4.1e8 on
        # 2026-12-21), so each ratio pairs two measurements of the same minute
        yard = (lambda: numba_loop(10_000, 3000, repeat=3)) if importlib.util.find_spec("numba") else None
        path = REPO / "experiments" / f"{file}.toml"
        exp, p_leap, steps = experiment_params(path, leap_sample)
        exp, p_pp, _ = experiment_params(path, args.sample)
        chunk = chunk or exp.chunk_size
        n_l, n_p = len(p_leap.K2), len(p_pp.K2)
        periods_l = float(np.sum(np.round(np.asarray(p_leap.horizon_s) / np.asarray(p_leap.ts_s))))
        periods_p = float(np.sum(np.round(np.asarray(p_pp.horizon_s) / np.asarray(p_pp.ts_s))))
        for dtype in ("float64", "float32"):
            times_l, nbs = timed(p_leap, steps, True, dtype, chunk, repeat=3, yardstick=yard)  # one run varies 10-25 %
            t_l, t_p = min(times_l), min(timed(p_pp, steps, False, dtype, chunk, repeat=3)[0])
            nb = max(nbs) if nbs else None
            r = {"experiment": name, "chunk_size": chunk, "dtype": dtype, "runs_in_design": len(exp), "leap_runs": n_l, "leap_s": t_l,
                 "leap_runs_per_s": n_l / t_l, "leap_periods_per_s": periods_l / t_l,
                 "per_period_runs": n_p, "per_period_s": t_p, "per_period_runs_per_s": n_p / t_p,
                 "per_period_periods_per_s": periods_p / t_p, "numba_periods_per_s": nb,
                 "numba_each": nbs, "leap_each_s": times_l}
            r["speedup_runs"] = r["leap_runs_per_s"] / r["per_period_runs_per_s"]
            # the median of the paired ratios (each timed leap run against the yardstick just before it)
            r["vs_numba"] = float(np.median([periods_l / t / y for t, y in zip(times_l, nbs)])) if nbs else None
            r["vs_numba_best"] = (periods_l / t_l) / nb if nb else None
            print(json.dumps(r), flush=True)
            rows.append(r)
    write(rows, machine(), args.out, command())


def write(rows, mach, out: str, cmd: str = "python benchmarks/bench_leap.py") -> None:
    lines = [
        "# Exact period skipping: benchmark", "",
        f"Measured {time.strftime('%Y-%m-%d')} with `{cmd}`.", "",
        "Machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()), "",
        "Control periods per second = runs x periods per run / wall time (compile excluded; best of 3 "
        "timed runs for both engines); both "
        "engines shard over all cores. Per-period figures from a random sample of the design (its cost "
        "per run is the same for every run); leap figures from the whole design (the 1e6 grid: a "
        "random sample). Numba: the per-period loop of `bench_engine.py` (float64, both cores, best of 5; "
        "not the experiment's runs but 10 000 random runs x 3 000 periods of one shared plant, and it "
        "carries 4 accumulators, not the 25 metrics: a machine-speed yardstick, best of 3, timed just "
        "before each of the leap's 3 timed runs, since this machine's speed drifts between minutes; "
        "leap / Numba is the median of the three paired ratios, best / best the leap's best time "
        "against the fastest yardstick; "
        "the leap's periods/s count the periods it skips). Chunk: runs per `simulate` batch (the "
        "experiment's chunk_size; the lane engine finishes every chunk's slowest runs on its own).", "",
        "| experiment | chunk | dtype | leap runs/s | per-period runs/s | leap / per-period | leap periods/s | "
        "per-period periods/s | Numba periods/s (each) | leap / Numba (paired, median) | best / best |",
        "|---|---:|---|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in rows:
        vs = "—" if r["vs_numba"] is None else f"{r['vs_numba']:.2f}x"
        best = "—" if r.get("vs_numba_best") is None else f"{r['vs_numba_best']:.2f}x"
        each = ", ".join(f"{y:.2g}" for y in r.get("numba_each") or []) or "—"
        lines.append(
            f"| {r['experiment']} | {r['chunk_size']:,} | {r['dtype']} | {r['leap_runs_per_s']:,.0f} | {r['per_period_runs_per_s']:,.0f} | "
            f"{r['speedup_runs']:.1f}x | {r['leap_periods_per_s']:.3g} | {r['per_period_periods_per_s']:.3g} | "
            f"{each} | {vs} | {best} |")
    Path(out).write_text("\n".join(lines) + "\n")
    print(f"written {out}")


if __name__ == "__main__":
    main()
