"""Both float64 engines against a long-double reference of the same discrete system, over 600 s
(issue 12's 1e-9 target: which engine's rounding is it?).

    python benchmarks/leap_xref.py [--runs 2000] [--seed 5] [--out benchmarks/LEAP_XREF.md]

The reference is leap_helpers.simulate_ref (a copy of tests/xref_longdouble.py), an independent numpy
port of the per-period recurrence written by the review, run in long double stepping with its
long-double Phi - I (X).  The same port run in float64 with the engine's own matrices must reproduce
the per-period engine (A) first: that validates the port.  Then the per-period engine (A) and the
leap (B) are each measured against X on final_error_m, the metric where they differ most.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "LEAP_XREF.md"))
    args = ap.parse_args()

    from bench_engine import machine
    from leap_helpers import (
        COUNTS,
        count_differs,
        engine_step_matrices,
        random_runs,
        relative,
        simulate_ref,
    )

    from vbmsweep.engine import integrate

    t0 = time.perf_counter()
    p, steps = random_runs(args.runs, seed=args.seed, horizon_s=600.0)
    a = integrate.simulate(p, n_periods=steps, engine="per-period")
    b = integrate.simulate(p, n_periods=steps, engine="auto")
    port = simulate_ref(p, np.float64, engine_step_matrices(p), displacement=True)
    x = simulate_ref(p)
    counts = ("switch_count", "brake_releases", "diverged")

    port_vs_a = sum(int(np.sum(np.asarray(port[k]) != np.asarray(a[k]))) for k in counts)
    port_fe = relative(a["final_error_m"], port["final_error_m"]).max()
    lines = ["# Both engines against a long-double reference over 600 s", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_xref.py --runs {args.runs} "
             f"--seed {args.seed}` ({time.perf_counter() - t0:.0f} s).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()), "",
             f"{args.runs} random 600 s runs (benchmarks/leap_helpers.py::random_runs). X: the independent port "
             "`leap_helpers.simulate_ref` (a copy of tests/xref_longdouble.py) in long double, stepping with its "
             "long-double Phi - I. Validation: the same port in "
             f"float64 with the engine's matrices differs from the per-period engine in **{port_vs_a}** counts "
             f"({', '.join(counts)}) and by at most {port_fe:.2g} in final_error_m.", "",
             "final_error_m, relative difference from X (|x - y| / max(1, |x|)) over the runs whose counts "
             "(switch_count, brake_releases, diverged) equal X's:", "",
             "| engine | runs whose counts differ from X | runs > 1e-9 | runs > 1e-10 | worst | median |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, y in (("per-period (A)", a), ("leap (B)", b)):
        cd = count_differs(x, y, counts)
        d = relative(x["final_error_m"], y["final_error_m"])[~cd]
        lines.append(f"| {name} | {int(cd.sum())} | {int((d > 1e-9).sum())} | {int((d > 1e-10).sum())} | "
                     f"{d.max():.2g} | {np.median(d):.2g} |")
    same = ~count_differs(x, a, counts) & ~count_differs(x, b, counts)
    ea = relative(x["final_error_m"], a["final_error_m"])[same]
    eb = relative(x["final_error_m"], b["final_error_m"])[same]
    ab = relative(a["final_error_m"], b["final_error_m"])
    lines += ["", f"Run by run (the {int(same.sum())} runs where both engines' counts equal X's): the leap is the "
              f"closer one in {np.mean(eb < ea):.0%} of them, the per-period engine in {np.mean(ea < eb):.0%}. "
              f"The two engines differ from each other by more than 1e-9 in {int((ab > 1e-9).sum())} runs "
              f"(worst {ab.max():.2g}); counts ({', '.join(COUNTS)}) of the two engines differ in "
              f"{int(count_differs(a, b, COUNTS).sum())} runs."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
