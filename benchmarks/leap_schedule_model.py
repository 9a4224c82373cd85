"""How many lane iterations a run of the 1e6 grid needs under a leap schedule, counted offline
from traced runs (no timing): a companion to leap_schedule.py, which times the schedules.

    python benchmarks/leap_schedule_model.py [--runs 200] [--seed 1]

Each traced run (the per-period engine's trajectory, ``simulate_trajectory``) gives, for every
sample k, how far a leap from iteration k could go: while the decision keeps U = 0 at every sample
from k on, U_{k-1} = U_{k-2} = 0, the band side sign(E) (|E| > a) and the sign of V stay those of
sample k-1, and the cycle window's first sample (0.75 h) is not crossed.  This is the leap's own
test (vbmsweep.leap.leap) read off the trajectory, without its rounding guards, so it is a model.
A schedule ``top:periods,...`` is then played on it: each descent moves min(reach, 2^(top+1) - 1)
periods, each ``periods`` moves that many.  Printed: iterations per run and descents' levels plus
periods per run, the work in units of one ordinary period for a level cost of ``--level-cost``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _next_true(mask: np.ndarray) -> np.ndarray:
    """For every i, the smallest j >= i with mask[j] (len(mask) if none)."""
    n = len(mask)
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return np.full(n + 1, n)
    pos = np.searchsorted(idx, np.arange(n + 1))
    return np.where(pos < idx.size, idx[np.minimum(pos, idx.size - 1)], n)


def reach(v: np.ndarray, u: np.ndarray, e: np.ndarray, a_m: float, end: int, window_k: int) -> np.ndarray:
    """reach[k]: how many periods a leap from iteration k could take (0: none)."""
    side = np.where(np.abs(e) > a_m, np.sign(e), 0.0)
    change = np.zeros(len(side), bool)
    change[1:] = side[1:] != side[:-1]
    turn = np.zeros(len(v), bool)
    turn[1:] = v[1:] * v[:-1] < 0
    first_bad = np.minimum(np.minimum(_next_true(u != 0), _next_true(change)), _next_true(turn))
    out = np.zeros(end + 1, np.int64)
    for k in range(2, end + 1):
        if u[k - 1] != 0 or u[k - 2] != 0 or u[k] != 0:
            continue
        last = end if k >= window_k else min(end, window_k - 1)
        out[k] = max(0, min(first_bad[k] - 1, last) - k)
    return out


def iterations(reaches, ends, schedule) -> float:
    """Mean lane iterations per run under ``schedule`` ((top, periods), ...)."""
    total = 0
    for r, end in zip(reaches, ends):
        k = it = 0
        while k < end:
            for top, periods in schedule:
                if k < len(r):
                    k += min(int(r[k]), 2 ** (top + 1) - 1)
                k += periods
            it += 1
        total += it
    return total / len(ends)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--level-cost", type=float, default=0.45,
                    help="one descent level's cost in ordinary periods (fitted from timings of 14:P for P = 4, "
                         "8, 16, 32 against this model's iteration counts on 200 runs; RESULTS.md)")
    ap.add_argument("--schedules", nargs="+", default=["14:8", "14:2,9:6", "10:6", "10:2,8:6", "10:2,8:6,8:2"])
    args = ap.parse_args()

    from bench_leap import experiment_params

    from vbmsweep.integrate import simulate_trajectory

    _, params, _ = experiment_params(HERE.parent / "experiments" / "grid-1e6.toml", args.runs, seed=args.seed)
    reaches, ends = [], []
    for i in range(len(params.K2)):
        p = type(params)(*(np.asarray(x)[i] for x in params))
        ts, horizon = float(p.ts_s), float(p.horizon_s)
        n = int(round(horizon / ts))
        m, tr = simulate_trajectory(p, n_periods=n)
        end = int(round(float(m["diverged_at_s"]) / ts)) if bool(m["diverged"]) else n
        reaches.append(reach(tr.v_mps, tr.u_v, tr.e_m, float(p.a_m), end, int(round(0.75 * horizon / ts))))
        ends.append(end)
    positive = np.concatenate([r[r > 0] for r in reaches])
    print(f"{len(ends)} traced grid runs (a random sample of experiments/grid-1e6.toml, seed {args.seed}); a leap's reach from the samples where one can start: median "
          f"{np.median(positive):.0f} periods, 90th percentile {np.percentile(positive, 90):.0f}, max {positive.max()}")
    base = None
    for text in args.schedules:
        sched = tuple(tuple(int(x) for x in part.split(":")) for part in text.split(","))
        it = iterations(reaches, ends, sched)
        work = it * sum((top + 1) * args.level_cost + periods for top, periods in sched)
        base = base or work
        print(f"{text:14s} iterations/run {it:7.1f}   work/run {work:7.0f} periods   relative {work / base:.2f}")


if __name__ == "__main__":
    main()
