"""Where the leap and the per-period engine decide differently over one hour, and why (issue 12).

    python benchmarks/leap_flips.py [--runs 1000] [--seed 11] [--out benchmarks/LEAP_FLIPS.md]

The two engines round differently (one leap x + (Phi^(2^i) - I) x against 2^i steps) and the sampled closed
loop amplifies rounding, so over an hour a late Table 1 decision may move by a sample.  For every
random 1 h run (tests/test_leap.py::random_runs: the parameter table's ranges, ts 0.01-2 s, Monte
Carlo plants, load steps, diverging runs) whose counts differ between the engines, this finds the
first sample k whose decision differs and checks that the flip is a near-tie:

* both engines run copies of the run stopped at candidate horizons h (horizon_s = h ts); the
  first h at which their on-time, volt-seconds, switch count or brake releases differ (equal bit
  for bit until then: the same held voltages summed and their changes counted in the same order,
  and a leap adds only U = 0 periods) gives the first differing decision, at sample k = h - 1; the leap's state there comes from
  ``leap.simulate_batch(..., final_state=True)``, the per-period one from its trajectory;
* at k, the per-period run's margin to the threshold that flipped (|E -+ a| for the E test, where
  the two states lie on different sides of the band (E > a, |E| <= a, E < -a), |F_net -+ b| for
  the F_net test; Table 1, MODEL.md) must be at most ``C`` = 4 times the
  difference of that quantity between the two engines at k.  A leap that skipped a decision it
  should have taken would show equal states at k and a large margin there.

The copies are one compiled program with every leaf per run; the batch that found the run's
difference is another, and the two round differently (a value computed by two programs can differ
in its last bit).  Where the copies' engines agree at every horizon, the run is listed as "not
reproduced" and counted apart: neither explained nor unexplained.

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
EXACT = ("on_time_s", "volt_seconds", "switch_count", "brake_releases", "diverged")
"""Sums of the held voltages, counts of their changes and the divergence verdict: equal bit for bit
in both engines until a decision differs.  They can miss one (a decision of -U_switch against
+U_switch at the same sample changes none of them until U changes next; a pulse one sample later at
both ends leaves them equal after it), so the k found is the first decision they show, and an
earlier flip between two searched horizons can have gone unseen."""


def _copies(p, i: int, horizons: np.ndarray):
    from vbmsweep.params import RunParams

    h = np.asarray(horizons)
    leaves = [np.repeat(np.asarray(x)[i:i + 1], len(h), axis=0) for x in p]
    out = RunParams(*leaves)
    return out._replace(horizon_s=h * np.asarray(p.ts_s)[i])


def at_horizons(p, i: int, horizons: np.ndarray, n_periods: int, leap_on: bool):
    """Copies of run i stopped at each horizon h (in periods): the engine's on-time and
    volt-seconds over periods 0..h-1, and (leap) its state at sample h."""
    from vbmsweep import integrate as ig
    from vbmsweep import leap

    h = np.concatenate([horizons, np.full(COPIES - len(horizons), horizons[-1])])
    cp = _copies(p, i, h)
    cfg = ig.SimConfig(n_periods=n_periods, terms=ig.DisturbanceTerms.of(cp))
    dev = ig.as_device_params(cp, "float64", type(cp)(*(True for _ in cp)))
    if leap_on:
        out = leap.simulate_batch(dev, cfg, COPIES, final_state=True)
    else:
        out, _ = ig.simulate_batch(dev, cfg, COPIES)
    k = len(horizons)
    return {f: np.asarray(out[f])[:k] for f in EXACT + ("final_z_m", "final_v_mps", "final_f_vbm_n") if f in out}


def first_flip(p, i: int, n_i: int, n_periods: int):
    """First sample k whose Table 1 decision shows in :data:`EXACT` between the engines, found as
    the first horizon h = k + 1 at which one of them differs (they sum the same held voltages, and
    count their changes, in the same order, and a leap adds only U = 0 periods, so they are equal bit
    for bit until a decision differs).  Returns (k, the leap's state at k), or None where the
    copies agree at every horizon: the copies are one compiled program with every leaf per run,
    the batch that found the difference another, and the two round differently."""
    def differs(hs):
        a = at_horizons(p, i, hs, n_periods, True)
        b = at_horizons(p, i, hs, n_periods, False)
        return np.any([a[f] != b[f] for f in EXACT], axis=0)

    lo, hi = 0, n_i  # equal at lo, different at hi (the counts differ at the horizon)
    while hi - lo > 1:
        hs = np.unique(np.linspace(lo + 1, hi, min(COPIES, hi - lo)).round().astype(int))
        bad = differs(hs)
        if not bad.any():
            return None
        j = int(np.argmax(bad))
        hi = int(hs[j])
        lo = int(hs[j - 1]) if j > 0 else lo
    st = at_horizons(p, i, np.array([hi - 1]), n_periods, True)
    return hi - 1, (float(st["final_z_m"][0]), float(st["final_v_mps"][0]), float(st["final_f_vbm_n"][0]))


def explain(p, i: int, k: int, leap_state, traj):
    """Margins and differences at the flipped decision k (Table 1).

    Table 1 is applied to both engines' states at k.  Where it gives one decision for both, the
    leap's recorded state does not support the decision it took: unexplained (what a leap that
    skipped a decision would show).  Otherwise the test that separates them: the E test where the
    states lie on different band sides (E > a, |E| <= a, E < -a), its margin the per-period state's
    distance to the nearer band edge; else the F_net test of their common side (-b on E > a, +b on
    E < -a), its margin |F_net -+ b|.  The margin is at most the difference wherever the two states
    straddle the threshold (the triangle inequality), so the criterion passes every real straddle;
    what it measures is the size of the difference (``difference``: in m for E, in N for F_net)."""
    from vbmsweep.controllers import Observation, vsc_voltage
    from vbmsweep.leap import _sigma
    from vbmsweep.params import RunParams

    one = RunParams(*(np.asarray(x)[i] for x in p))
    a, b, zref, psi, rho, g = (float(x) for x in (one.a_m, one.b_n, one.z_ref_m, one.psi, one.rho, one.g))
    psi_rg = psi * (rho * g)  # as model.net_force_n groups it
    fd = float(traj.f_dist_n[k])
    e_pp, fn_pp = zref - traj.z_m[k], traj.f_net_n[k]
    z_l, _, f_l = leap_state
    e_l, fn_l = zref - z_l, f_l + fd - psi_rg * z_l

    def side(e):  # Table 1's E test: E > a, |E| <= a, E < -a (the leap's band side)
        return float(_sigma(e, a))

    def decision(e, fn):  # the controller's own Table 1 (the state's other fields do not enter it)
        return float(vsc_voltage(Observation(0.0, zref - e, 0.0, 0.0, fn, e), one))

    same_decision = decision(e_pp, fn_pp) == decision(e_l, fn_l)
    e_flip = side(e_pp) != side(e_l)
    if e_flip:
        test, margin, diff = "E", min(abs(e_pp - a), abs(e_pp + a)), abs(e_pp - e_l)
    else:
        test, diff = "F_net", abs(fn_pp - fn_l)
        margin = abs(fn_pp + b) if side(e_pp) > 0 else abs(fn_pp - b) if side(e_pp) < 0 else np.inf
    ok = (not same_decision) and margin <= C_EXPLAINED * diff
    return dict(k=k, test=test, margin=margin, difference=diff, explained=bool(ok))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default=str(HERE / "LEAP_FLIPS.md"))
    args = ap.parse_args()

    from test_leap import COUNTS, count_differs, random_runs
    from vbmsweep import integrate
    from vbmsweep.params import RunParams

    t0 = time.perf_counter()
    p, steps = random_runs(args.runs, seed=args.seed, horizon_s=3600.0)
    a = integrate.simulate(p, n_periods=steps, leap=False)
    b = integrate.simulate(p, n_periods=steps, leap=True)
    differ = count_differs(a, b, COUNTS)
    n_run = np.round(np.asarray(p.horizon_s) / np.asarray(p.ts_s)).astype(int)
    rows = []
    for i in np.flatnonzero(differ):
        one = RunParams(*(np.asarray(x)[i] for x in p))
        _, traj = integrate.simulate_trajectory(one, n_periods=steps)
        got = first_flip(p, int(i), int(n_run[i]), steps)
        if got is None:  # neither explained nor unexplained: the copies do not show the difference
            rows.append(dict(run=int(i), k=None, test="not reproduced", margin=np.nan, difference=np.nan,
                             explained=None))
            continue
        k, st = got
        rows.append(dict(run=int(i), ts_s=float(np.asarray(p.ts_s)[i]),
                         switches=(int(a["switch_count"][i]), int(b["switch_count"][i])), **explain(p, int(i), k, st, traj)))
        print(rows[-1], flush=True)
    bad = [r for r in rows if r["explained"] is False]
    unseen = [r for r in rows if r["explained"] is None]
    lines = ["# Leap against per-period over one hour: where decisions differ", "",
             f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/leap_flips.py --runs {args.runs} "
             f"--seed {args.seed}` ({time.perf_counter() - t0:.0f} s).", "",
             f"{args.runs} random 1 h runs (tests/test_leap.py::random_runs); {int(differ.sum())} differ in a count "
             f"({', '.join(COUNTS)}); {len(bad)} flips not explained by a near-tie "
             f"(margin > {C_EXPLAINED:g} x difference, or the leap's state at k gives the per-period decision); "
             f"{len(unseen)} not reproduced by the copies (another compiled program: neither engine's copies "
             "differ at any horizon).", "",
             "The criterion passes every flip whose two states straddle the threshold; the difference "
             "column says how far the trajectories had separated by k. A difference of 0.1 m and more "
             "(opposite band sides need 2a) means they separated before k: by the closed loop's "
             "amplification of rounding under the same decisions, or by an earlier flip the detector "
             f"({', '.join(EXACT)}) did not see.", "",
             "| run | ts [s] | first differing decision k | test | per-period margin | engines' difference | "
             "switches (per-period, leap) | explained |",
             "|---:|---:|---:|---|---:|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r.get('ts_s', float('nan')):.3g} | {r['k']} | {r['test']} | {r['margin']:.3g} | "
                     f"{r['difference']:.3g} | {r.get('switches', '')} | "
                     f"{'yes' if r['explained'] else '—' if r['explained'] is None else 'NO'} |")
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:6]))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
