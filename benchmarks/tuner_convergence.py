"""Does the energy report's PID tuner converge?  Its differential-evolution optimum per condition
against a dense scrambled-Sobol search of the same box at 10x its budget.  Writes TUNER_CONVERGENCE.md.

    python benchmarks/tuner_convergence.py DATASET [--budget 400] [--factor 10]

DATASET is an ``energy-vs-pid`` dataset on which ``vbmsweep energy-report`` has run (its
``energy/energy_conditions.csv`` holds the tuned optima).  The check runs at the middle drive
efficiency and the lowest brake energy of the dataset (the trajectories do not depend on either;
the tuner's objective does, through the energy).  A condition passes when the tuned energy is at
most 5 % above the search's best feasible energy (lower is allowed: the search is not an optimum).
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
    ap.add_argument("dataset")
    ap.add_argument("--budget", type=int, default=400)
    ap.add_argument("--factor", type=int, default=10)
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "TUNER_CONVERGENCE.md"))
    args = ap.parse_args(argv)
    from scipy.stats import qmc

    from vbmsweep.analysis.tune import PID_BOX
    from vbmsweep.sweep.runner import simulate_table

    table = pd.read_csv(Path(args.dataset) / "energy" / "energy_conditions.csv")
    etas = sorted(table["drive_efficiency"].unique())
    sel = table[np.isclose(table["drive_efficiency"], etas[len(etas) // 2])
                & np.isclose(table["brake_release_j"], table["brake_release_j"].min())]
    n = args.budget * args.factor
    rows, t0 = [], time.perf_counter()
    for _, r in sel.iterrows():
        cond = {k[len("input_"):]: r[k] for k in table.columns if k.startswith("input_") and np.isfinite(r[k])}
        for tag, plain in (("pid", False), ("plain_pid", True)):
            box = {k: v for k, v in PID_BOX.items() if not (plain and k == "pid_kf")}
            x = qmc.scale(qmc.Sobol(len(box), scramble=True, seed=0).random(n), *np.array(list(box.values())).T)
            runs = pd.DataFrame({**{k: np.full(n, v) for k, v in cond.items()}, **{k: x[:, i] for i, k in enumerate(box)},
                                 "controller_id": np.ones(n)})
            if plain:
                runs["pid_kf"] = 0.0
            sim = simulate_table(runs, chunk_size=4096)
            ok = sim[~sim["diverged"] & (sim["rms_error_m"] <= r["vsc_rms_error_m"])]
            best = float(ok["energy_j"].min()) if len(ok) else np.nan
            tuned = float(r[f"{tag}_energy_j"])
            rows.append(dict(condition=r["condition"], family=tag, tuned_j=tuned, search_j=best,
                             ratio=tuned / best if best > 0 else np.nan, feasible_in_search=len(ok)))
    dt = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    passed = int((df["ratio"] <= 1.05).sum())
    lines = ["# The PID tuner against a dense search of its box", "",
             written_by(f"python benchmarks/tuner_convergence.py {args.dataset} --budget {args.budget} "
                        f"--factor {args.factor}") + f"; {len(df) * n:,} one-hour runs "
             f"in {dt:.0f} s.", "",
             f"Per condition (η = {etas[len(etas) // 2]:g}, {table['brake_release_j'].min():g} J per release) and PID "
             f"family: the tuned energy (differential evolution, {args.budget} runs, started from the grid's best) "
             f"against the best feasible energy of a scrambled Sobol search of the same box with {n:,} runs. "
             f"**{passed} of {len(df)}** are within 5 % of the search (or below it).", "",
             "| condition | family | tuned [J] | Sobol search [J] | tuned / search | feasible in the search |",
             "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r.condition} | {r.family} | {r.tuned_j:.1f} | {r.search_j:.1f} | {r.ratio:.3f} | {r.feasible_in_search} |"
              for r in df.itertuples()]
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
