"""Where condition 3(a) starts to fail, measured off the grid: the runs of
``experiments/limit-cycle-boundary.toml`` (starts |E0| every 1.25 cm from 0.51 m to 2 m, both
sides, for three b, U_switch and Z_ref) in continuous time (vbmsweep.engine.continuous).  Per
setting and side it reports the boundary E*, between the largest start that breaks 3(a) (its next
same-side turning point farther out than |E(alpha)| by more than the tolerance, 0.02 a) and the
smallest start above it that holds, against the measured limit cycle on that side (the mean of the
settled turning points of the run that starts at 2 m) and the predicted one
(vbmsweep.analysis.repaired).  Writes LIMIT_CYCLE_BOUNDARY.md.

    python benchmarks/limit_cycle_boundary.py
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import written_by

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "LIMIT_CYCLE_BOUNDARY.md"))
    args = ap.parse_args(argv)
    from vbmsweep.analysis.repaired import predicted_limit_cycle_m
    from vbmsweep.analysis.verdicts import params_of_rows
    from vbmsweep.api import experiment_of
    from vbmsweep.engine import continuous as ct

    exp = experiment_of(REPO / "experiments" / "limit-cycle-boundary.toml")
    rows = pd.DataFrame({k: v for k, v in exp.design.rows(0, len(exp)).items() if np.ndim(v) == 1})
    rows["horizon_s"] = exp.design.base["horizon_s"]
    rows["a_m"] = exp.design.base["a_m"]
    t0 = time.perf_counter()
    out = ct.simulate(params_of_rows(rows))
    dt = time.perf_counter() - t0
    rows["alpha_e_m"] = out["alpha_e_m"]
    rows["growth_3a_m"] = out["growth_3a_m"]
    rows["diverged"] = out["diverged"]
    tol = 0.02 * rows["a_m"]
    rows["broken"] = rows["growth_3a_m"] > tol
    rows["side"] = np.sign(rows["e0_m"])
    rows["settled"] = [np.mean([abs(x) for x in pk[-6:] if np.sign(x) == s]) if len(pk) >= 6 else np.nan
                       for pk, s in zip(out["peak_errors_m"], rows["side"])]
    res = []
    for (b, u, z, s), g in rows.groupby(["b_n", "u_switch_v", "z_ref_m", "side"]):
        g = g.assign(e=np.abs(g["e0_m"])).sort_values("e")
        if g["diverged"].any():
            res.append(dict(b_n=b, u_switch_v=u, z_ref_m=z, side="above" if s > 0 else "below", note="diverges"))
            continue
        br = g["broken"].to_numpy()
        e = g["e"].to_numpy()
        last_broken = e[br].max() if br.any() else np.nan
        above = e[(e > last_broken) & ~br] if br.any() else e
        first_held = above.min() if above.size else np.nan
        mixed = int(((e < last_broken) & ~br).sum()) if br.any() else 0
        measured = float(g["settled"].iloc[-1])
        la, lb = predicted_limit_cycle_m(u, 0.5, b, z)
        pred = float(la if s > 0 else lb)
        res.append(dict(b_n=b, u_switch_v=u, z_ref_m=z, side="above" if s > 0 else "below",
                        last_broken_m=last_broken, first_held_m=first_held, held_below_it=mixed,
                        limit_cycle_measured_m=measured, limit_cycle_predicted_m=pred))
    df = pd.DataFrame(res)
    ok = df.dropna(subset=["last_broken_m"]) if "last_broken_m" in df else df
    gap = (ok["first_held_m"] - ok["limit_cycle_measured_m"]).abs()
    lines = ["# Where 3(a) starts to fail: the start against the limit cycle", "",
             written_by("python benchmarks/limit_cycle_boundary.py") + "; "
             f"{len(rows):,} continuous-time runs of 30 min in {dt:.0f} s.", "",
             "Per setting and side of the start: the largest start |E0| that breaks 3(a) in continuous time "
             "(tolerance 0.02 a = 1 cm), the smallest start above it that holds, how many starts below that "
             "boundary hold all the same, and the limit cycle on that side, measured (the settled turning points "
             "of the 2 m start) and predicted (the fixed point of the proof's corrected return map).", "",
             f"Across the {len(ok)} settings with a boundary, the first start that holds lies within "
             f"{gap.max() * 100:.1f} cm of the measured limit cycle (median {gap.median() * 100:.1f} cm; the starts "
             "are 1.25 cm apart).", "",
             "| b [N] | U_switch [V] | Z_ref [m] | side | last broken [m] | first held [m] | held below it | "
             "cycle measured [m] | cycle predicted [m] |", "|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    for _, r in df.iterrows():
        if r.get("note") == "diverges":
            lines.append(f"| {r.b_n:g} | {r.u_switch_v:g} | {r.z_ref_m:g} | {r.side} | diverges | | | | |")
            continue
        lines.append(f"| {r.b_n:g} | {r.u_switch_v:g} | {r.z_ref_m:g} | {r.side} | {r.last_broken_m:.4f} | "
                     f"{r.first_held_m:.4f} | {int(r.held_below_it)} | {r.limit_cycle_measured_m:.4f} | "
                     f"{r.limit_cycle_predicted_m:.4f} |")
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
