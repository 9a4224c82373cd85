"""The lane engine's iteration schedule (``vbmsweep.leap.SCHEDULE``) side by side, in one run, on
shipped experiments; written to benchmarks/LEAP_SCHEDULE.md.

    python benchmarks/leap_schedule.py                  # the four schedules below, 3 repetitions
    python benchmarks/leap_schedule.py --reps 5 --schedules "14:8" "10:2,8:6"

A schedule is one lane iteration: for each ``top:periods`` pair, a greedy descent over the leap
levels top..0, then that many ordinary periods.  Each schedule runs each experiment once to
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

DEFAULT_SCHEDULES = ("14:8", "14:2,9:6", "10:6", "10:2,8:6")
"""The single 15-level descent of 2026-12-16..22, the two-descent variant measured on 2026-12-22,
a shorter single descent, and today's default."""

DEFAULT_EXPERIMENTS = ("grid-1e6", "paper-fig9", "uncertainty")


def parse_schedule(text: str) -> tuple[tuple[int, int], ...]:
    """``"10:2,8:6"`` -> ((10, 2), (8, 6)), checked by the engine (``leap.checked_schedule``)."""
    from vbmsweep.leap import checked_schedule

    try:
        return checked_schedule(tuple(int(x) for x in part.split(":")) for part in text.split(","))
    except ValueError as err:
        raise SystemExit(f"--schedules {text!r}: {err} (write TOP:PERIODS,...)") from None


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
        times = {s: [] for s in schedules}
        for rep in range(args.reps):
            for s in (schedules if rep % 2 == 0 else schedules[::-1]):
                t0 = time.perf_counter()
                run(s)
                times[s].append(time.perf_counter() - t0)
        for s in schedules:
            r = dict(experiment=name, runs=len(params.K2), schedule=s, seconds=times[s],
                     median_s=float(np.median(times[s])), switch_count_differs=rows[s][0], diverged_differs=rows[s][1])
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
             "Rows: runs whose switch_count / diverged differ from the first schedule's.", "",
             "| experiment | runs | schedule (top:periods, ...) | median s | relative to the first | each s | switch_count differs | diverged differs |",
             "|---|---:|---|---:|---:|---|---:|---:|"]
    base = {}
    for r in results:
        base.setdefault(r["experiment"], r["median_s"])
        sched = ", ".join(f"{t}:{p}" for t, p in r["schedule"])
        each = ", ".join(f"{x:.2f}" for x in r["seconds"])
        lines.append(f"| {r['experiment']} | {r['runs']} | {sched} | {r['median_s']:.2f} | "
                     f"{r['median_s'] / base[r['experiment']]:.2f} | {each} | {r['switch_count_differs']} | "
                     f"{r['diverged_differs']} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
