"""Does the energy report's tuner converge?  Its differential-evolution optimum per condition and
family (the PID with F_net feedback, the plain PID, and the VSC tuned the same way) against a dense
scrambled-Sobol search of the same box at 10x its budget.  Writes TUNER_CONVERGENCE.md.

    python benchmarks/tuner_convergence.py DATASET [--budget 4000] [--factor 10]

DATASET is an ``energy-vs-pid`` dataset on which ``vbmsweep energy-report --budget BUDGET`` has
run (its ``energy/energy_conditions.csv`` holds the tuned PIDs, ``energy/fairness.csv`` the tuned
VSC).  The check runs at the middle drive efficiency and the lowest brake energy of the dataset
(the trajectories do not depend on either; the tuner's objective does, through the energy).  A
condition passes when the tuned energy is at most 5 % above the search's best feasible energy
(lower is allowed: the search is not an optimum).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import written_by

REPO = Path(__file__).resolve().parents[1]
PERTURBATIONS = 64
REL_ERROR = 0.01


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--budget", type=int, default=4000)
    ap.add_argument("--factor", type=int, default=10)
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "TUNER_CONVERGENCE.md"))
    args = ap.parse_args(argv)
    from scipy.stats import qmc

    warnings.filterwarnings("ignore", message="The balance properties of Sobol")  # 10x the budget, not 2^m

    from vbmsweep.analysis.energy import condition_inputs_of
    from vbmsweep.analysis.tune import PID_BOX, VSC_BOX
    from vbmsweep.sweep.runner import simulate_table

    energy = Path(args.dataset) / "energy"
    table = pd.read_csv(energy / "energy_conditions.csv")
    fair = pd.read_csv(energy / "fairness.csv") if (energy / "fairness.csv").exists() else None
    etas = sorted(table["drive_efficiency"].unique())
    sel = table[np.isclose(table["drive_efficiency"], etas[len(etas) // 2])
                & np.isclose(table["brake_release_j"], table["brake_release_j"].min())]
    n = args.budget * args.factor
    families = [("pid", PID_BOX, {"controller_id": 1.0}), ("plain_pid", {k: v for k, v in PID_BOX.items() if k != "pid_kf"},
                                                           {"controller_id": 1.0, "pid_kf": 0.0})]
    if fair is not None:
        families.append(("vsc", VSC_BOX, {"controller_id": 0.0}))
    rng = np.random.default_rng(0)

    def robust(shared, setting, box):
        """Median energy over PERTURBATIONS runs with every tuned setting off by 1 % (1 sigma),
        kept inside the box (the battery bounds U_switch)."""
        x = {k: np.clip(setting[k] * (1.0 + REL_ERROR * rng.standard_normal(PERTURBATIONS)), *box[k]) for k in box}
        runs = pd.DataFrame({**{k: np.full(PERTURBATIONS, v) for k, v in shared.items() if k not in box}, **x})
        return float(np.median(simulate_table(runs)["energy_j"]))

    rows, t0 = [], time.perf_counter()
    for _, r in sel.iterrows():
        cond = condition_inputs_of(r)
        for tag, box, fixed in families:
            shared = {**cond, **fixed}
            if tag == "vsc":
                f = fair[(fair["condition"] == r["condition"]) & (fair["variant"] == "VSC tuned the same way")].iloc[0]
                tuned, setting = float(f["vsc_energy_j"]), {k: float(f[f"vsc_{k}"]) for k in box}
            else:
                tuned, setting = float(r[f"{tag}_energy_j"]), {k: float(r[f"{tag}_{k}"]) for k in box}
            x = qmc.scale(qmc.Sobol(len(box), scramble=True, seed=0).random(n), *np.array(list(box.values())).T)
            runs = pd.DataFrame({**{k: np.full(n, v) for k, v in shared.items() if k not in box},
                                 **{k: x[:, i] for i, k in enumerate(box)}})
            sim = simulate_table(runs, chunk_size=4096)
            ok = sim[~sim["diverged"] & (sim["rms_error_m"] <= r["vsc_rms_error_m"])]
            best = float(ok["energy_j"].min()) if len(ok) else np.nan
            rows.append(dict(condition=r["condition"], family=tag, tuned_j=tuned, search_j=best,
                             ratio=tuned / best if best > 0 else np.nan, feasible_in_search=len(ok),
                             tuned_robust_j=robust(shared, setting, box),
                             search_robust_j=robust(shared, ok.loc[ok["energy_j"].idxmin()], box) if len(ok) else np.nan))
    dt = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    passed = int((df["ratio"] <= 1.05).sum())
    lines = ["# The energy report's tuner against a dense search of its box", "",
             written_by(f"python benchmarks/tuner_convergence.py {args.dataset} --budget {args.budget} "
                        f"--factor {args.factor}") + f"; {len(df) * n:,} one-hour runs in {dt:.0f} s.", "",
             f"Per condition (η = {etas[len(etas) // 2]:g}, {table['brake_release_j'].min():g} J per release) and family "
             f"(the PID with F_net feedback, the plain PID, the VSC's own U_switch, a, b): the tuned energy (differential "
             f"evolution, {args.budget} runs; the PIDs started from the grid's best, the VSC from the reference) against "
             f"the best feasible energy of a scrambled Sobol search of the same box with {n:,} runs. "
             f"**{passed} of {len(df)}** are within 5 % of the search (or below it).", "",
             f"Robustness: the median energy of {PERTURBATIONS} runs with every tuned setting off by a random "
             f"{REL_ERROR:.0%} (1 σ, seeded), for the tuned optimum and for the search's: an optimum that such "
             "errors multiply is not a design a controller can hold.", "",
             "| condition | family | tuned [J] | Sobol search [J] | tuned / search | feasible in the search "
             f"| tuned, {REL_ERROR:.0%} errors [J] | search, {REL_ERROR:.0%} errors [J] |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r.condition} | {r.family} | {r.tuned_j:.1f} | {r.search_j:.1f} | {r.ratio:.3f} | {r.feasible_in_search} "
              f"| {r.tuned_robust_j:.1f} | {r.search_robust_j:.1f} |" for r in df.itertuples()]
    Path(args.md).write_text("\n".join(lines) + "\n")
    print(args.md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
