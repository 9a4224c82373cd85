"""Leap against per-period over 600 s, next to the per-period engine's own sensitivity to rounding
(issue 12's 1e-9 target).

    python benchmarks/leap_600s.py [--runs 20000] [--seed 1] [--out benchmarks/LEAP_600S.md]

Three simulations of the same random runs (tests/test_leap.py::random_runs, 600 s): the
per-period engine (A), the leap (B), and the per-period engine again with E0 moved by one unit in
the last place of Z_ref (C).  For each metric it reports the largest relative difference
|x - y| / max(1, |x|) and how many runs exceed 1e-9, for B against A and for C against A, and how
many runs differ in a count (switch_count, brake_releases, on_time_s, volt_seconds, diverged).
C says how far a difference of one rounding in the input alone moves the answer over 600 s;
the leap rounds differently at every leap, not only once at the start.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))


def relative(x, y) -> np.ndarray:
    """Per run: the largest |x - y| / max(1, |x|) over a metric's entries (NaN pairs count 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    d = np.where(np.isnan(x) | np.isnan(y), 0.0, np.abs(x - y) / np.maximum(1.0, np.abs(x)))
    return d.reshape(len(d), -1).max(axis=1)


def count_differs(a: dict, b: dict, names) -> np.ndarray:
    """Per run: whether any of the count metrics ``names`` differs between ``a`` and ``b`` (NaN = NaN)."""
    out = np.zeros(len(np.asarray(a[names[0]])), bool)
    for k in names:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        out |= ~((x == y) | (np.isnan(x) & np.isnan(y)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(HERE / "LEAP_600S.md"))
    args = ap.parse_args()

    from test_leap import COUNTS, random_runs
    from vbmsweep import integrate
    from vbmsweep import metrics as mx

    t0 = time.perf_counter()
    p, steps = random_runs(args.runs, seed=args.seed, horizon_s=600.0)
    one_ulp = p._replace(e0_m=np.asarray(p.e0_m) + np.spacing(np.maximum(np.abs(np.asarray(p.z_ref_m)), 1.0)))
    a = integrate.simulate(p, n_periods=steps, leap=False)
    b = integrate.simulate(p, n_periods=steps, leap=True)
    c = integrate.simulate(one_ulp, n_periods=steps, leap=False)
    leap_counts, ulp_counts = count_differs(a, b, COUNTS), count_differs(a, c, COUNTS)
    lines = ["# Leap against per-period over 600 s, next to one rounding of the input", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_600s.py --runs {args.runs} "
             f"--seed {args.seed}` ({time.perf_counter() - t0:.0f} s).", "",
             f"{args.runs} random 600 s runs (tests/test_leap.py::random_runs). Runs differing in a count "
             f"({', '.join(COUNTS)}): leap against per-period **{int(leap_counts.sum())}**; per-period with E0 "
             f"moved by one ulp of Z_ref against per-period **{int(ulp_counts.sum())}**.", "",
             "Relative difference |x - y| / max(1, |x|), worst run and runs above 1e-9 (the one-ulp column "
             "over the runs whose counts did not change):", "",
             "| metric | leap: worst | leap: runs > 1e-9 | one ulp of E0: worst | one ulp: runs > 1e-9 |",
             "|---|---:|---:|---:|---:|"]
    same = ~ulp_counts
    for k in mx.METRIC_NAMES:
        if k in COUNTS:
            continue
        dl, dc = relative(a[k], b[k]), relative(a[k], c[k])[same]
        lines.append(f"| {k} | {dl.max():.2g} | {int((dl > 1e-9).sum())} | {dc.max():.2g} | {int((dc > 1e-9).sum())} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
