"""A falsifier for the theorem (``vbmsweep falsify``): search the covered set for the worst
violation of 3(a), 3(b) and boundedness with a batched optimiser.

For each conclusion, scipy's ``differential_evolution`` (``vectorized=True``, started from a Sobol
sample, ``updating="deferred"``) evaluates whole populations with the batched engine.  The
objective of a run is its violation (``growth_3a_m`` [m], ``growth_3b_n`` [N], or for
boundedness the cycle amplitude [m], 1e3 m when diverged) where the run is covered by the theorem
(:mod:`vbmsweep.analysis.theorem`), and a penalty where it is not.  The best cases found at the device's ts
are then re-checked in continuous time (:mod:`vbmsweep.analysis.verdicts`), and the worst confirmed
one reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..engine.params import PARAMETERS, validate_value
from . import theorem

PAPER_BOX = {"u_switch_v": (0.5, 14.8), "b_n": (0.0175, 0.07), "z_ref_m": (5.0, 95.0), "e0_m": (-5.0, 5.0)}
"""The paper's ranges (§4.5): U_switch up to the battery, b from 0.5 % to 2 % of the buoyancy
range, missions within the 100 m rated depth, |E_alpha| up to 5 m (Figs. 8-10)."""
PAPER_BASE = {"a_m": 0.5, "ts_s": 0.1, "horizon_s": 600.0}

PENALTY = 1.0e6
DIVERGED_SCORE_M = 1.0e3


@dataclass(frozen=True)
class Search:
    """The search box (name -> (low, high)), the fixed inputs, and the tolerances."""

    box: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(PAPER_BOX))
    base: dict[str, float] = field(default_factory=lambda: dict(PAPER_BASE))
    tol: theorem.Tolerances = theorem.Tolerances()

    def __post_init__(self):
        if not self.box:
            raise ValueError("the search box is empty: give at least one axis with low < high")
        for k, (lo, hi) in self.box.items():
            validate_value(k, lo)
            validate_value(k, hi)
            if not lo < hi:
                raise ValueError(f"search axis '{k}': low = {lo:g} must be below high = {hi:g}")
        for k, v in self.base.items():
            validate_value(k, v)


def search_from_experiment(exp) -> Search:
    """A search from an experiment file: its random/LHS/Sobol axes with ``low``/``high`` become the
    box (wider than the paper's if the file says so), its base values the fixed inputs."""
    box = {a.name: (float(a.low), float(a.high)) for a in exp.design.axes if a.low is not None and a.high is not None}
    box = box or dict(PAPER_BOX)
    base = {k: float(v) for k, v in exp.design.base.items()
            if k in PARAMETERS and not PARAMETERS[k].static and k not in box
            and (k in PAPER_BASE or float(v) != PARAMETERS[k].default)}
    return Search(box=box, base=base)


def score(df: pd.DataFrame, conclusion: str, variant: str, tol: theorem.Tolerances) -> np.ndarray:
    """Violation of ``conclusion`` per row where covered in ``variant`` (larger: worse), else ``-PENALTY``."""
    cov = theorem.coverage(df, variant)["covered"]
    g3a, g3b = theorem.repaired_columns(df) if variant == "repaired" else (
        df["growth_3a_m"].to_numpy(float), df["growth_3b_n"].to_numpy(float))
    if conclusion == "3a":
        s = g3a
    elif conclusion == "3b":
        s = g3b
    else:
        s = np.where(df["diverged"].to_numpy(bool), DIVERGED_SCORE_M, df["cycle_amplitude_m"].to_numpy(float))
    s = np.where(np.isfinite(s), s, -1.0)  # nothing to compare: no violation
    return np.where(cov, s, -PENALTY)


def _threshold(conclusion: str, tol: theorem.Tolerances, df: pd.DataFrame) -> np.ndarray:
    """The tolerance of ``conclusion`` per row of ``df`` (scaled by its a or b)."""
    if conclusion == "3a":
        return tol.tol_3a(df)
    if conclusion == "3b":
        return tol.tol_3b(df)
    return np.full(len(df), tol.max_amplitude_m)


def falsify(search: Search = Search(), variant: str = "paper", budget: int = 3000, seed: int = 0,
            conclusions=theorem.CONCLUSIONS, confirm_top: int = 10, progress: bool = False):
    """Run the search: ``(evaluated, worst)``.  ``evaluated`` holds every simulated run (inputs,
    metrics, verdicts, the conclusion searched, the generation); ``worst`` per conclusion the worst
    case found and confirmed (a dict with the inputs, the growths at ts and in continuous time with
    their uncertainties, the verdict, and a reproduce line), or the worst unconfirmed one with
    ``confirmed = False``, or None where no
    covered point broke it.  ``budget`` is the number of simulations, split over the conclusions
    (confirmation not counted).  ``progress``: a bar of the simulations on stderr, with the
    conclusion searched and the worst violation found so far."""
    from scipy.optimize import differential_evolution

    from ..sweep.progress import bar

    if variant not in theorem.VARIANTS:
        raise ValueError(f"variant must be one of {theorem.VARIANTS}, got {variant!r}")
    if budget < 16 * len(conclusions):
        raise ValueError(f"budget = {budget} must be at least {16 * len(conclusions)} (16 runs per conclusion)")
    names = list(search.box)
    lims = [search.box[k] for k in names]
    dim = len(names)
    per = budget // len(conclusions)
    popsize = max(2, min(15, per // (4 * dim)))
    pop = 1 << int(np.ceil(np.log2(popsize * dim)))  # a Sobol initial population is a power of 2
    maxiter = max(0, per // pop - 1)
    evaluated: list[pd.DataFrame] = []
    worst: dict[str, dict | None] = {}
    b = bar(len(conclusions) * pop * (maxiter + 1), "falsify", progress)
    for ci, conclusion in enumerate(conclusions):
        gen = [0]

        def f(x, conclusion=conclusion, gen=gen):
            x = np.atleast_2d(x)
            rows = pd.DataFrame({**{k: np.full(x.shape[1], v) for k, v in search.base.items()},
                                 **{k: x[i] for i, k in enumerate(names)}})
            sim = theorem.resimulate(rows, 1)
            s = score(sim, conclusion, variant, search.tol)
            sim["conclusion_searched"] = conclusion
            sim["generation"] = gen[0]
            sim[f"covered_{variant}"] = s > -PENALTY
            sim["violation"] = s
            evaluated.append(sim)
            gen[0] += 1
            b.update(x.shape[1])
            b.set_postfix_str(f"{conclusion}: generation {gen[0]}, worst violation {float(np.max(s)):.4g}")
            return -s

        differential_evolution(f, lims, vectorized=True, updating="deferred", init="sobol", popsize=popsize,
                               maxiter=maxiter, seed=seed + ci, polish=False, tol=0.0, atol=0.0)
        worst[conclusion] = None
    b.close()
    df = pd.concat(evaluated, ignore_index=True)
    df.insert(0, "run_id", np.arange(len(df)))
    for conclusion in conclusions:
        worst[conclusion] = _confirm_worst(df, conclusion, variant, search.tol, confirm_top, names)
    return df, worst


def _confirm_worst(df, conclusion, variant, tol, top, names):
    mine = df[(df["conclusion_searched"] == conclusion) & (df["violation"] > _threshold(conclusion, tol, df))]
    if len(mine) == 0:
        return None
    cand = mine.sort_values("violation", ascending=False).drop_duplicates(subset=names).head(top)
    ver = theorem.verdicts(cand, tol)
    conf = theorem.confirm(cand, ver, tol)
    key = f"confirmed_{conclusion}_{variant}"
    ok = conf[key] == 1.0
    tag = "_rep" if variant == "repaired" else ""  # the repaired variant's own conclusions
    fine = {"3a": f"growth_3a{tag}_m_ct", "3b": f"growth_3b{tag}_n_ct"}.get(conclusion)
    if ok.any():  # the worst in continuous time
        pick = conf.loc[ok, fine].idxmax() if fine else conf.index[ok][0]
    else:
        pick = cand.index[0]
    row = cand.loc[pick]
    out = {k: float(row[k]) for k in theorem.INPUT_NAMES if k in row and k != "run_id"}
    out.update(run_id=int(row["run_id"]), conclusion=conclusion, variant=variant, violation=float(row["violation"]),
               e_alpha_m=float(abs(row["alpha_e_m"])), growth_3a_m=float(row["growth_3a_m"]),
               growth_3b_n=float(row["growth_3b_n"]), diverged=bool(row["diverged"]), confirmed=bool(ok.any()),
               candidates_checked=int(len(cand)), reproduce=theorem.reproduce_line(row))
    for k, src in (("growth_3a_m_ct", f"growth_3a{tag}_m_ct"), ("growth_3b_n_ct", f"growth_3b{tag}_n_ct"),
                   ("growth_3a_ct_unc_m", f"growth_3a{tag}_ct_unc_m"), ("growth_3b_ct_unc_n", f"growth_3b{tag}_ct_unc_n"),
                   ("cycle_amplitude_m_ct", "cycle_amplitude_m_ct")):
        out[k] = float(conf.loc[pick, src]) if pick in conf.index else float("nan")
    out["verdict"] = str(conf.loc[pick, f"verdict_{conclusion}_{variant}"]) if pick in conf.index else "not covered"
    return out


def write(evaluated: pd.DataFrame, worst: dict, out: str | Path, meta: dict) -> Path:
    """The evaluated runs as ``OUT/evaluated.parquet`` (with ``meta`` and provenance) and the worst
    cases as ``OUT/worst.json``."""
    import json

    from ..sweep import store

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = {k: (np.stack(v.to_numpy()) if v.dtype == object and k not in ("conclusion_searched",) else v.to_numpy())
            for k, v in evaluated.items()}
    cols["conclusion_searched"] = evaluated["conclusion_searched"].to_numpy(object)
    table = store.to_table(cols, {**meta, **store.provenance()})
    store.write_parquet_atomic(table, out / "evaluated.parquet")
    store.write_text_atomic(out / "worst.json", json.dumps(worst, indent=1, default=float) + "\n")
    return out
