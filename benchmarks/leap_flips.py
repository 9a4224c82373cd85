"""Where the leap and the per-period engine decide differently over one hour, and why (issue 12).

    python benchmarks/leap_flips.py [--runs 1000] [--seed 11] [--out benchmarks/LEAP_FLIPS.md]

The two engines round differently (Phi^(2^i) against 2^i products of Phi) and the sampled closed
loop amplifies rounding, so over an hour a late Table 1 decision may move by a sample.  For every
random 1 h run (tests/test_leap.py::random_runs: the parameter table's ranges, ts 0.01-2 s, Monte
Carlo plants, load steps, diverging runs) whose counts differ between the engines, this finds the
first sample k whose decision differs and checks that the flip is a near-tie:

* the leap's state is read at every candidate sample by running copies of the run with
  horizon_s = h ts (``leap.simulate_batch(..., final_state=True)``), against the per-period
  trajectory; the first h whose states differ by more than ``--rel`` (1e-6 relative) is the first
  sample after the flip, so the decision at k = h - 1 differs;
* at k, the per-period run's margin to the threshold that flipped (| |E| - a | for the E test,
  |F_net -+ b| for the F_net test; Table 1, MODEL.md) must be at most ``C`` = 4 times the
  difference of that quantity between the two engines at k.  A leap that skipped a decision it
  should have taken would show equal states at k and a large margin there.

Writes a table of every differing run (k, the margin, the difference, which test flipped) and the
counts to ``--out``; exits non-zero if a flip is not explained.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

COPIES = 256
C_EXPLAINED = 4.0


def _copies(p, i: int, horizons: np.ndarray):
    from vbmsweep.params import RunParams

    h = np.asarray(horizons)
    leaves = [np.repeat(np.asarray(x)[i:i + 1], len(h), axis=0) for x in p]
    out = RunParams(*leaves)
    return out._replace(horizon_s=h * np.asarray(p.ts_s)[i])


def leap_states(p, i: int, horizons: np.ndarray, n_periods: int):
    """The leap engine's state (z, v, f) at sample h of run i, for each h in ``horizons``."""
    from vbmsweep import integrate as ig
    from vbmsweep import leap

    h = np.concatenate([horizons, np.full(COPIES - len(horizons), horizons[-1])])
    cp = _copies(p, i, h)
    cfg = ig.SimConfig(n_periods=n_periods, terms=ig.DisturbanceTerms.of(cp))
    varying = type(cp)(*(True for _ in cp))
    out = leap.simulate_batch(ig.as_device_params(cp, "float64", varying), cfg, COPIES, final_state=True)
    k = len(horizons)
    return tuple(np.asarray(out[f])[:k] for f in ("final_z_m", "final_v_mps", "final_f_vbm_n"))


def first_flip(p, i: int, n_i: int, n_periods: int, traj, rel: float):
    """First sample h whose leap state differs from the per-period trajectory by more than rel."""
    def differs(hs):
        z, v, f = leap_states(p, i, hs, n_periods)
        d = np.maximum.reduce([np.abs(z - traj.z_m[hs]) / np.maximum(1.0, np.abs(traj.z_m[hs])),
                               np.abs(v - traj.v_mps[hs]) / np.maximum(1e-3, np.abs(traj.v_mps[hs])),
                               np.abs(f - traj.f_vbm_n[hs]) / np.maximum(1.0, np.abs(traj.f_vbm_n[hs]))])
        return d > rel, (z, v, f)

    lo, hi = 0, n_i  # states agree at lo, differ at hi (at the horizon the counts differ)
    while hi - lo > 1:
        hs = np.unique(np.linspace(lo + 1, hi, min(COPIES, hi - lo)).round().astype(int))
        bad, _ = differs(hs)
        if not bad.any():
            return None
        j = int(np.argmax(bad))
        hi = int(hs[j])
        lo = int(hs[j - 1]) if j > 0 else lo
    _, (z, v, f) = differs(np.array([hi - 1]))  # the leap's state at k = hi - 1
    return hi - 1, (float(z[0]), float(v[0]), float(f[0]))


def explain(p, i: int, k: int, leap_state, traj):
    """Margins and differences at the flipped decision k (Table 1)."""
    a, b, zref, psi, rho, g = (float(np.asarray(x)[i]) for x in (p.a_m, p.b_n, p.z_ref_m, p.psi, p.rho, p.g))
    psi_rg = psi * rho * g
    fd = float(traj.f_dist_n[k])
    e_pp, fn_pp = zref - traj.z_m[k], traj.f_net_n[k]
    z_l, _, f_l = leap_state
    e_l, fn_l = zref - z_l, f_l + fd - psi_rg * z_l
    e_flip = (abs(e_pp) > a) != (abs(e_l) > a)
    m_e, d_e = abs(abs(e_pp) - a), abs(e_pp - e_l)
    m_f = min(abs(fn_pp - b), abs(fn_pp + b))
    d_f = abs(fn_pp - fn_l)
    ok = (m_e <= C_EXPLAINED * d_e) if e_flip else (m_f <= C_EXPLAINED * d_f)
    return dict(k=k, test="E" if e_flip else "F_net", margin=m_e if e_flip else m_f,
                difference=d_e if e_flip else d_f, explained=bool(ok))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--rel", type=float, default=1e-6)
    ap.add_argument("--out", default=str(HERE / "LEAP_FLIPS.md"))
    args = ap.parse_args()

    from test_leap import COUNTS, random_runs
    from vbmsweep import integrate
    from vbmsweep.params import RunParams

    t0 = time.perf_counter()
    p, steps = random_runs(args.runs, seed=args.seed, horizon_s=3600.0)
    a = integrate.simulate(p, n_periods=steps, leap=False)
    b = integrate.simulate(p, n_periods=steps, leap=True)
    differ = np.zeros(args.runs, bool)
    for kname in COUNTS:
        x, y = np.asarray(a[kname], float), np.asarray(b[kname], float)
        differ |= ~((x == y) | (np.isnan(x) & np.isnan(y)))
    n_run = np.round(np.asarray(p.horizon_s) / np.asarray(p.ts_s)).astype(int)
    rows = []
    for i in np.flatnonzero(differ):
        one = RunParams(*(np.asarray(x)[i] for x in p))
        _, traj = integrate.simulate_trajectory(one, n_periods=steps)
        got = first_flip(p, int(i), int(n_run[i]), steps, traj, args.rel)
        if got is None:
            rows.append(dict(run=int(i), k=None, test="—", margin=np.nan, difference=np.nan, explained=False))
            continue
        k, st = got
        rows.append(dict(run=int(i), ts_s=float(np.asarray(p.ts_s)[i]),
                         switches=(int(a["switch_count"][i]), int(b["switch_count"][i])), **explain(p, int(i), k, st, traj)))
        print(rows[-1], flush=True)
    bad = [r for r in rows if not r["explained"]]
    lines = ["# Leap against per-period over one hour: where decisions differ", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_flips.py --runs {args.runs} "
             f"--seed {args.seed}` ({time.perf_counter() - t0:.0f} s).", "",
             f"{args.runs} random 1 h runs (tests/test_leap.py::random_runs); {int(differ.sum())} differ in a count "
             f"({', '.join(COUNTS)}); {len(bad)} flips not explained by a near-tie "
             f"(margin > {C_EXPLAINED:g} x difference).", "",
             "| run | ts [s] | first differing decision k | test | per-period margin | engines' difference | "
             "switches (per-period, leap) | explained |",
             "|---:|---:|---:|---|---:|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r.get('ts_s', float('nan')):.3g} | {r['k']} | {r['test']} | {r['margin']:.3g} | "
                     f"{r['difference']:.3g} | {r.get('switches', '')} | {'yes' if r['explained'] else 'NO'} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:6]))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
