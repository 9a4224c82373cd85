"""Leap against per-period over 600 s, next to the per-period engine's own sensitivity to rounding
(issue 12's 1e-9 target).

    python benchmarks/leap_600s.py [--runs 20000] [--seed 1] [--out benchmarks/LEAP_600S.md]

Four simulations of the same random runs (leap_helpers.random_runs, 600 s): the
per-period engine (A), the leap (B), the per-period engine with every entry of both modes' step
matrices Phi moved up by Phi_ij * 2^-52 (D: one or two units in the last place of a float64 Phi,
about the error the engine made when it stepped with Phi rather than its displacement Phi - I;
leap_helpers.phi_one_ulp_up), and the per-period engine with E0 moved by one unit in the last
place of Z_ref (C).  For each metric it reports the largest relative difference
|x - y| / max(1, |x|) and how many runs exceed 1e-9, for B, D and C against A, and how many runs
differ in a count (switch_count, brake_releases, on_time_s, volt_seconds, diverged).  D and C
probe how sensitive the per-period engine's own answer is to its matrices and to its input.  Which
engine's rounding a 1e-9 miss is is measured against a long-double reference in leap_xref.py.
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
    ap.add_argument("--runs", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "LEAP_600S.md"))
    args = ap.parse_args()

    from bench_engine import machine
    from leap_helpers import COUNTS, count_differs, phi_one_ulp_up, random_runs, relative

    from vbmsweep.engine import integrate
    from vbmsweep.engine import metrics as mx

    t0 = time.perf_counter()
    p, steps = random_runs(args.runs, seed=args.seed, horizon_s=600.0)
    one_ulp = p._replace(e0_m=np.asarray(p.e0_m) + np.spacing(np.maximum(np.abs(np.asarray(p.z_ref_m)), 1.0)))
    a = integrate.simulate(p, n_periods=steps, engine="per-period")
    b = integrate.simulate(p, n_periods=steps, engine="auto")
    c = integrate.simulate(one_ulp, n_periods=steps, engine="per-period")
    with phi_one_ulp_up():
        d = integrate.simulate(p, n_periods=steps, engine="per-period")
    leap_counts, ulp_counts, phi_counts = (count_differs(a, x, COUNTS) for x in (b, c, d))
    lines = ["# Leap against per-period over 600 s, next to one rounding of Phi and of the input", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_600s.py --runs {args.runs} "
             f"--seed {args.seed}` ({time.perf_counter() - t0:.0f} s).", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in machine().items()), "",
             f"{args.runs} random 600 s runs (benchmarks/leap_helpers.py::random_runs, a copy of "
             "tests/test_leap.py's), each simulated four times: the "
             "per-period engine (A); the leap (B); the per-period engine with every entry of both modes' step "
             "matrices Phi moved up by Phi_ij 2^-52, one or two units in the last place of a float64 Phi (D, a "
             "probe of the engine's sensitivity to its matrices: about the error of stepping with Phi "
             "rather than its displacement Phi - I); the per-period engine with E0 "
             "moved by one ulp of Z_ref (C).", "",
             f"Runs differing from A in a count ({', '.join(COUNTS)}): leap **{int(leap_counts.sum())}**; "
             f"Phi one ulp up **{int(phi_counts.sum())}**; E0 one ulp **{int(ulp_counts.sum())}**.", "",
             "Relative difference from A, |x - y| / max(1, |x|): worst run and runs above 1e-9 (the D and C "
             "columns over the runs whose counts did not change):", "",
             "| metric | leap: worst | leap: runs > 1e-9 | Phi one ulp: worst | Phi one ulp: runs > 1e-9 "
             "| E0 one ulp: worst | E0 one ulp: runs > 1e-9 |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    above = {}  # run -> the metrics in which the leap is off by more than 1e-9
    for k in mx.METRIC_NAMES:
        if k in COUNTS:
            continue
        dl, dd, dc = relative(a[k], b[k]), relative(a[k], d[k])[~phi_counts], relative(a[k], c[k])[~ulp_counts]
        lines.append(f"| {k} | {dl.max():.2g} | {int((dl > 1e-9).sum())} | {dd.max():.2g} | {int((dd > 1e-9).sum())} "
                     f"| {dc.max():.2g} | {int((dc > 1e-9).sum())} |")
        for r in np.flatnonzero(dl > 1e-9):
            above.setdefault(int(r), []).append(k)
    if above:
        lines += ["", "Runs where the leap is off by more than 1e-9 (run index in random_runs, seed "
                  f"{args.seed}: metrics): " + "; ".join(f"{r}: {', '.join(v)}" for r, v in sorted(above.items())) + "."]
    # run by run, where the leap is off by more than 1e-9: how far does one ulp of Phi move A there?
    k = "final_error_m"
    dl, dd = relative(a[k], b[k]), relative(a[k], d[k])
    off = (dl > 1e-9) & ~phi_counts
    if off.any():
        ratio = dl[off] / np.maximum(dd[off], 1e-300)
        lines += ["", f"On the {int(off.sum())} runs where the leap's {k} is off by more than 1e-9 (and D changed "
                  f"no count): leap's difference / D's difference, median {np.median(ratio):.2g}, "
                  f"10th-90th percentile {np.percentile(ratio, 10):.2g}-{np.percentile(ratio, 90):.2g}; "
                  f"D's difference itself: median {np.median(dd[off]):.2g}, worst {dd[off].max():.2g}."]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
