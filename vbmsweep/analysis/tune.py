"""Bounded tuning of a controller family for the energy comparison.

Per operating condition a family (the PID-based baselines, or the VSC itself) is tuned by scipy's
``differential_evolution`` (``vectorized=True``, Sobol start, ``updating="deferred"``): each
population is one batch of the engine.  The objective is the run's ``energy_j`` when it does not
diverge and tracks at least as well as the reference (``rms_error_m <= rms_max_m``), and a penalty
growing with the tracking excess otherwise, so the search ends on the lowest-energy setting that
meets the tolerance inside the box.  Optima that sit on the box's edge are reported (``at_edge``),
so a reader sees where a wider box could go lower.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy, pandas and scipy load where they are used: the CLI's parser reads DEFAULT_BUDGET
    import numpy as np
    import pandas as pd

PID_BOX = {
    "pid_kp": (0.0, 20.0),  # V/m
    "pid_ki": (0.0, 0.05),  # V/(m s)
    "pid_kd": (0.0, 1000.0),  # V s/m
    "pid_kf": (0.0, 3000.0),  # V/N
    "pid_u_min_v": (0.0, 14.8),  # V
}
"""The PID tuning box: wider than the old grid (kp <= 8, kd <= 200, kf <= 300, brake <= 4 V) on
every axis, up to the battery for the brake threshold."""

VSC_BOX = {
    "u_switch_v": (1.0, 14.8),  # V: up to the battery (paper, Table 2)
    "a_m": (0.05, 2.0),  # m: the dead band's half-width
    "b_n": (1.0e-4, 0.3),  # N: the F_net band (the paper's figures use 0.0175-0.1)
}
"""The VSC tuning box (the paper's Table 1 controller): every axis wider than the energy
experiments' 27-setting grid (6-14 V, 0.25-1 m, 0.0175-0.07 N).  The VSC's energy falls as b
shrinks, so its optimum sits near b's lower edge; 0.1 mN (0.003 % of the VBM's force range) is
finer than any F_net estimate resolves, so the tuned VSC is, if anything, favoured."""

INFEASIBLE_J = 1.0e6
"""Objective of a diverged run; a run that tracks worse than the tolerance pays this times its
relative excess, plus its energy."""

DEFAULT_BUDGET = 4000
"""Runs per tuning.  Against a scrambled Sobol search of the box at 10x the budget
(``benchmarks/TUNER_CONVERGENCE.md``) the tuner fell short in 4 of 16 conditions at 400 runs and
in 3 of 24 at 1 600; at 4 000 the shortfalls left are optima of the search that 1 % gain errors
multiply many times over (that benchmark's robustness columns)."""

REPORTED = ("energy_j", "rms_error_m", "on_time_s", "brake_releases", "hydraulic_work_out_j")
"""The metrics a tuning returns beside its settings."""


def _objective(sim: pd.DataFrame, rms_max_m: float) -> np.ndarray:
    import numpy as np

    e = sim["energy_j"].to_numpy(float)
    rms = sim["rms_error_m"].to_numpy(float)
    excess = np.maximum(0.0, rms - rms_max_m) / max(rms_max_m, 1e-9)
    return np.where(sim["diverged"].to_numpy(bool), 10 * INFEASIBLE_J, e + INFEASIBLE_J * excess)


def tune(condition: dict, rms_max_m: float, box: dict, fixed: dict, budget: int = DEFAULT_BUDGET, seed: int = 0,
         observer: bool = False, x0: dict | None = None, start: str = "trimmed") -> tuple[dict, pd.DataFrame]:
    """The lowest-energy setting in ``box`` (name -> (low, high)) for one condition (a dict of
    simulator inputs; ``fixed`` adds inputs every run shares, such as the controller) that does not
    diverge and has ``rms_error_m <= rms_max_m``.  Returns the settings, their metrics
    (:data:`REPORTED`), ``feasible``, ``evaluated`` (runs simulated) and ``at_edge`` (settings within
    1 % of the box's upper edge; ``at_lower_edge``: within 1 % of the range, or twice the edge, of a
    lower edge above 0), and every run
    evaluated (a DataFrame).  ``observer``: the
    controller sees the disturbance observer's estimates; ``start``: trimmed or neutral
    (vbmsweep.engine.integrate.simulate).  ``x0``: settings to start from (e.g. the best of a grid);
    they join the initial population, so the result is never worse than them."""
    import numpy as np
    import pandas as pd
    from scipy.optimize import differential_evolution

    from ..sweep.runner import simulate_table

    names = list(box)
    lims = [box[k] for k in names]
    pop = 1 << int(np.ceil(np.log2(max(8, min(64, budget // 8)))))
    maxiter = max(0, budget // pop - 1)
    seen: list[pd.DataFrame] = []
    shared = {**condition, **fixed}

    def f(x):
        x = np.atleast_2d(x)
        n = x.shape[1]
        rows = pd.DataFrame({**{k: np.full(n, float(v)) for k, v in shared.items() if k not in box},
                             **{k: x[i] for i, k in enumerate(names)}})
        if start != "trimmed":
            rows["start"] = start
        # every population of every condition in one program shape: pop rows, every tuned input per
        # run (without this an energy report compiled ten programs, 2.5 s each)
        sim = simulate_table(rows, observer=observer, pad_to=pop, vary=tuple(sorted({*box, *fixed} - {"controller_id"})))
        seen.append(sim)
        return _objective(sim, rms_max_m)

    x_start = None
    if x0 is not None:
        x_start = np.clip([float(x0.get(k, lo)) for k, (lo, hi) in zip(names, lims)], [lo for lo, _ in lims],
                          [hi for _, hi in lims])
    differential_evolution(f, lims, vectorized=True, updating="deferred", init="sobol", popsize=max(1, pop // len(names)),
                           maxiter=maxiter, seed=seed, polish=False, tol=0.0, atol=0.0, x0=x_start)
    allr = pd.concat(seen, ignore_index=True)
    ok = allr[~allr["diverged"] & (allr["rms_error_m"] <= rms_max_m)]
    out = {"feasible": bool(len(ok)), "evaluated": int(len(allr))}
    if len(ok):
        best = ok.loc[ok["energy_j"].idxmin()]
        out.update({k: float(best[k]) for k in (*names, *fixed, *REPORTED) if k != "controller_id"})
        # the lower edges are 0 (no such term) for the PID, a natural optimum; an optimum at an upper
        # edge means a wider box might go lower
        out["at_edge"] = [k for k in names if box[k][1] - best[k] < 0.01 * (box[k][1] - box[k][0])]
        # a lower edge above 0 is a choice of the box, not of the physics: within 1 % of the range
        # of it, or within the edge's own value where that is less (b's edge is 0.1 mN)
        out["at_lower_edge"] = [k for k in names if box[k][0] > 0
                                and best[k] - box[k][0] < min(box[k][0], 0.01 * (box[k][1] - box[k][0]))]
    return out, allr


def tune_pid(condition: dict, rms_max_m: float, plain: bool = False, budget: int = DEFAULT_BUDGET, seed: int = 0,
             box: dict | None = None, observer: bool = False, x0: dict | None = None,
             start: str = "trimmed") -> tuple[dict, pd.DataFrame]:
    """:func:`tune` over the PID box (:data:`PID_BOX`, or ``box``).  ``plain``: no F_net feedback
    (kf = 0)."""
    box = dict(box or PID_BOX)
    fixed = {"controller_id": 1.0}
    if plain:
        box.pop("pid_kf")
        fixed["pid_kf"] = 0.0
    return tune(condition, rms_max_m, box, fixed, budget=budget, seed=seed, observer=observer, x0=x0, start=start)


def tune_vsc(condition: dict, rms_max_m: float, budget: int = DEFAULT_BUDGET, seed: int = 0, box: dict | None = None,
             observer: bool = False, x0: dict | None = None, start: str = "trimmed") -> tuple[dict, pd.DataFrame]:
    """:func:`tune` over the VSC's own settings (:data:`VSC_BOX`, or ``box``): the VSC family tuned
    by the same optimiser, budget and tolerance as the PID."""
    return tune(condition, rms_max_m, dict(box or VSC_BOX), {"controller_id": 0.0}, budget=budget, seed=seed,
                observer=observer, x0=x0, start=start)
