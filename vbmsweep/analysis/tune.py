"""Bounded tuning of the PID-based baselines for the energy comparison.

Per operating condition the PID is tuned by scipy's ``differential_evolution`` (``vectorized=True``,
Sobol start, ``updating="deferred"``): each population is one batch of the engine.  The objective
is the run's ``energy_j`` when it does not diverge and tracks at least as well as the reference
(``rms_error_m <= rms_max_m``), and a penalty growing with the tracking excess otherwise, so the
search ends on the lowest-energy PID that meets the tolerance inside the box.  Optima that sit on
the box's edge are reported (``at_edge``), so a reader sees where a wider box could go lower.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

PID_BOX = {
    "pid_kp": (0.0, 20.0),  # V/m
    "pid_ki": (0.0, 0.05),  # V/(m s)
    "pid_kd": (0.0, 1000.0),  # V s/m
    "pid_kf": (0.0, 3000.0),  # V/N
    "pid_u_min_v": (0.0, 14.8),  # V
}
"""The tuning box: wider than the old grid (kp <= 8, kd <= 200, kf <= 300, brake <= 4 V) on every
axis, up to the battery for the brake threshold."""

INFEASIBLE_J = 1.0e6
"""Objective of a diverged run; a run that tracks worse than the tolerance pays this times its
relative excess, plus its energy."""


def _objective(sim: pd.DataFrame, rms_max_m: float) -> np.ndarray:
    e = sim["energy_j"].to_numpy(float)
    rms = sim["rms_error_m"].to_numpy(float)
    excess = np.maximum(0.0, rms - rms_max_m) / max(rms_max_m, 1e-9)
    return np.where(sim["diverged"].to_numpy(bool), 10 * INFEASIBLE_J, e + INFEASIBLE_J * excess)


def tune_pid(condition: dict, rms_max_m: float, plain: bool = False, budget: int = 600, seed: int = 0,
             box: dict | None = None, observer: bool = False, x0: dict | None = None) -> tuple[dict, pd.DataFrame]:
    """The lowest-energy PID for one condition (a dict of simulator inputs) that does not diverge
    and has ``rms_error_m <= rms_max_m``.  ``plain``: no F_net feedback (kf = 0).  Returns the gains,
    its metrics, ``feasible``, ``evaluated`` (runs simulated) and ``at_edge`` (gains within 1 % of the
    box's upper edge), and every run evaluated (a DataFrame).  ``observer``: the PID sees the
    disturbance observer's estimates, as in the experiment.  ``x0``: gains to start from (e.g. the
    best of a grid); it joins the initial population, so the result is never worse than it."""
    from scipy.optimize import differential_evolution

    from ..sweep.runner import simulate_table

    box = dict(box or PID_BOX)
    if plain:
        box.pop("pid_kf")
    names = list(box)
    lims = [box[k] for k in names]
    pop = 1 << int(np.ceil(np.log2(max(8, min(64, budget // 8)))))
    maxiter = max(0, budget // pop - 1)
    seen: list[pd.DataFrame] = []

    def f(x):
        x = np.atleast_2d(x)
        n = x.shape[1]
        rows = pd.DataFrame({**{k: np.full(n, float(v)) for k, v in condition.items()},
                             **{k: x[i] for i, k in enumerate(names)}, "controller_id": np.ones(n)})
        if plain:
            rows["pid_kf"] = 0.0
        # every population of every condition, plain or not, in one program shape: pop rows, every gain
        # per run (without this an energy report compiled ten programs, 2.5 s each)
        sim = simulate_table(rows, observer=observer, pad_to=pop, vary=tuple(PID_BOX))
        seen.append(sim)
        return _objective(sim, rms_max_m)

    start = None
    if x0 is not None:
        start = np.clip([float(x0.get(k, lo)) for k, (lo, hi) in zip(names, lims)], [lo for lo, _ in lims],
                        [hi for _, hi in lims])
    differential_evolution(f, lims, vectorized=True, updating="deferred", init="sobol", popsize=max(1, pop // len(names)),
                           maxiter=maxiter, seed=seed, polish=False, tol=0.0, atol=0.0, x0=start)
    allr = pd.concat(seen, ignore_index=True)
    ok = allr[~allr["diverged"] & (allr["rms_error_m"] <= rms_max_m)]
    out = {"feasible": bool(len(ok)), "evaluated": int(len(allr))}
    if len(ok):
        best = ok.loc[ok["energy_j"].idxmin()]
        out.update({k: float(best[k]) for k in ("pid_kp", "pid_ki", "pid_kd", "pid_kf", "pid_u_min_v", "energy_j",
                                               "rms_error_m", "on_time_s", "brake_releases", "hydraulic_work_out_j")})
        # the lower edges are 0 (no such term), a natural optimum; an optimum at an upper edge means
        # a wider box might go lower
        out["at_edge"] = [k for k in names if box[k][1] - best[k] < 0.01 * (box[k][1] - box[k][0])]
    return out, allr
