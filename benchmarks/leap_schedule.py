"""The lane engine's iteration schedule (``vbmsweep.leap.SCHEDULE``) side by side, in one run, on
shipped experiments; written to benchmarks/LEAP_SCHEDULE.md.

    python benchmarks/leap_schedule.py                  # the four schedules below, 3 repetitions
    python benchmarks/leap_schedule.py --reps 5 --schedules "14:8" "10:2,8:6"

A schedule is one lane iteration: for each ``top:periods`` pair, a greedy descent over the leap
levels top..0, then that many ordinary periods.  Besides the wall time, each schedule's lane
iterations per run are counted on a sample of each experiment (every run on a lane of its own, no
refill): the schedule's own work, free of the machine's drift, to set against the cost of one
iteration (its levels and periods).  Each schedule runs each experiment once to
compile, then ``--reps`` timed times, the schedules interleaved (order reversed every other
repetition: this machine's speed drifts between minutes).  Rows: how many runs' switch_count and
diverged differ from the first schedule's (the schedules round differently; each one agrees with
the per-period engine, tests/test_leap.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

DEFAULT_SCHEDULES = ("10:2,8:6", "10:4,8:4", "10:6,8:6", "10:4,8:4,6:4", "8:3,8:3,8:3", "14:8")
"""The default of 2026-12-22..23, today's default (the same levels and periods, the periods split
4 + 4), the same with 6 + 6 periods, three descents, three descents of 3 periods (measured
2026-12-24: faster at ts = 0.1 s, slower at ts = 0.01 s; benchmarks/RESULTS.md), and the single
15-level descent of 2026-12-16..22."""

ITERATION_RUNS = 256
"""Runs per experiment (a seeded sample) whose lane iterations are counted, one lane each."""

DEFAULT_EXPERIMENTS = ("grid-1e6", "paper-fig9", "uncertainty")


def parse_schedule(text: str) -> tuple[tuple[int, int], ...]:
    """``"10:2,8:6"`` -> ((10, 2), (8, 6)), checked by the engine (``leap.checked_schedule``)."""
    from vbmsweep.leap import checked_schedule

    try:
        return checked_schedule(tuple(int(x) for x in part.split(":")) for part in text.split(","))
    except ValueError as err:
        raise SystemExit(f"--schedules {text!r}: {err} (write TOP:PERIODS,...)") from None


def iterations_per_run(params, steps: int, schedule, n: int = ITERATION_RUNS, seed: int = 0) -> np.ndarray:
    """Lane iterations each of ``n`` runs (a seeded sample of ``params``) takes under ``schedule``,
    every run on a lane of its own (:meth:`vbmsweep.leap._Chunk._iteration`, float64, one device)."""

    import jax
    import jax.numpy as jnp
    from jax import lax

    from vbmsweep import integrate as ig
    from vbmsweep import leap
    from vbmsweep.disturbances import DisturbanceTerms
    from vbmsweep.params import RunParams

    m = len(params.K2)
    idx = np.sort(np.random.default_rng(seed).choice(m, min(n, m), replace=False))
    sub = RunParams(*(np.asarray(x)[idx] if np.ndim(x) > ig._RUN_RANK[i] else x for i, x in enumerate(params)))
    dev = ig.as_device_params(sub, "float64", ig.varying_leaves(sub))
    cfg = ig.SimConfig(n_periods=steps, terms=DisturbanceTerms.of(sub))
    axes = RunParams(*(0 if np.ndim(x) > ig._RUN_RANK[i] else None for i, x in enumerate(dev)))
    k = len(idx)
    chunk = leap._Chunk(cfg, axes, k, 1, True, False, leap.checked_schedule(schedule))

    def count(p):
        tabs = chunk.tables(p)
        ls = chunk.start(p, *tabs, jnp.array([k]), lanes=k).lanes

        def busy(ls):
            return (ls.k < 1) | ls.c.live_prev

        def body(carry):
            ls, its = carry
            its = its + busy(ls).astype(jnp.int32)
            return chunk._iteration(0, ls), its

        _, its = lax.while_loop(lambda c: jnp.any(busy(c[0])), body, (ls, jnp.zeros(ls.k.shape, jnp.int32)))
        return its

    return np.asarray(jax.jit(count)(dev))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--schedules", nargs="+", default=list(DEFAULT_SCHEDULES))
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--grid-sample", type=int, default=65536, help="runs of the 1e6 grid timed")
    ap.add_argument("--experiments", nargs="+", default=list(DEFAULT_EXPERIMENTS),
                    choices=["grid-1e6", "paper-fig9", "uncertainty", "quickstart"])
    ap.add_argument("--out", default=str(HERE / "LEAP_SCHEDULE.md"))
    args = ap.parse_args()
    schedules = [parse_schedule(s) for s in args.schedules]

    import vbmsweep

    vbmsweep.use_cpu_devices()
    from bench_engine import machine
    from bench_leap import experiment_params

    from vbmsweep import leap
    from vbmsweep.integrate import simulate

    cases = [(name, args.grid_sample if name == "grid-1e6" else None) for name in args.experiments]
    results = []
    for name, sample in cases:
        exp, params, steps = experiment_params(REPO / "experiments" / f"{name}.toml", sample, seed=3)

        def run(schedule):
            leap.SCHEDULE = schedule
            return simulate(params, n_periods=steps, chunk_size=exp.chunk_size)

        first = None
        rows = {}
        for s in schedules:
            out = run(s)  # compiles
            first = out if first is None else first
            rows[s] = tuple(int(np.sum(np.asarray(first[k]) != np.asarray(out[k]))) for k in ("switch_count", "diverged"))
        iterations = {s: iterations_per_run(params, steps, s) for s in schedules}
        times = {s: [] for s in schedules}
        for rep in range(args.reps):
            for s in (schedules if rep % 2 == 0 else schedules[::-1]):
                t0 = time.perf_counter()
                run(s)
                times[s].append(time.perf_counter() - t0)
        for s in schedules:
            r = dict(experiment=name, runs=len(params.K2), schedule=s, seconds=times[s],
                     median_s=float(np.median(times[s])), switch_count_differs=rows[s][0], diverged_differs=rows[s][1],
                     iterations_mean=float(np.mean(iterations[s])), iterations_max=int(np.max(iterations[s])),
                     levels=sum(t + 1 for t, _ in s), periods=sum(q for _, q in s))
            print(r, flush=True)
            results.append(r)
    write(results, machine(), args)


def write(results, mach, args) -> None:
    lines = ["# The lane engine's iteration schedule", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_schedule.py"
             + (f" --reps {args.reps}" if args.reps != 3 else "")
             + (f" --experiments {' '.join(args.experiments)}" if list(args.experiments) != list(DEFAULT_EXPERIMENTS) else "")
             + (f" --schedules {' '.join(args.schedules)}" if list(args.schedules) != list(DEFAULT_SCHEDULES) else "")
             + "`.", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in mach.items()), "",
             "Wall seconds of `simulate` on the experiment (the 1e6 grid: a random sample), compile "
             "excluded, float64, the schedules interleaved; the median of the repetitions and each one. "
             "Rows: runs whose switch_count / diverged differ from the first schedule's. Iterations: lane "
             f"iterations per run (mean and largest) of {ITERATION_RUNS} runs of the experiment (a seeded sample), "
             "each on a lane of its own; one iteration costs its levels and periods (on uncertainty's runs "
             "at 128 lanes, one core, about 1.4 us a level and 3.9 us a period, besides a fixed ~9 us; "
             "benchmarks/RESULTS.md).", "",
             "| experiment | runs | schedule (top:periods, ...) | levels | periods | iterations per run (mean, max) | median s | relative to the first | each s | switch_count differs | diverged differs |",
             "|---|---:|---|---:|---:|---|---:|---:|---|---:|---:|"]
    base = {}
    for r in results:
        base.setdefault(r["experiment"], r["median_s"])
        sched = ", ".join(f"{t}:{p}" for t, p in r["schedule"])
        each = ", ".join(f"{x:.2f}" for x in r["seconds"])
        lines.append(f"| {r['experiment']} | {r['runs']} | {sched} | {r['levels']} | {r['periods']} | "
                     f"{r['iterations_mean']:.1f}, {r['iterations_max']} | {r['median_s']:.2f} | "
                     f"{r['median_s'] / base[r['experiment']]:.2f} | {each} | {r['switch_count_differs']} | "
                     f"{r['diverged_differs']} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
