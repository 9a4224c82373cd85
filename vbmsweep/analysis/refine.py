"""Boundary refinement: the critical U_switch (stable above, not below) for many settings at once,
by vectorised bisection with the batched engine."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..engine.integrate import simulate
from ..engine.params import BATTERY_V, make_params
from ..sweep.config import Experiment
from .classify import Thresholds, contracting

CRITERIA = ("stable", "bounded")


def _stable(values: dict[str, np.ndarray], exp: Experiment, th: Thresholds, criterion: str = "stable") -> np.ndarray:
    params, _ = make_params(values)
    steps = int(np.max(np.round(np.asarray(params.horizon_s) / np.asarray(params.ts_s))))
    from ..sweep.runner import controller_of, disturbance_terms_of, sensor_of

    # the same engine options as the experiment's own runs: observer, sensor, disturbances, controller, start
    m = simulate(params, n_periods=steps, substeps=exp.substeps, method=exp.method, dtype=exp.dtype,
                 chunk_size=exp.chunk_size, controller=controller_of(exp), terms=disturbance_terms_of(exp),
                 observer=exp.use_observer, sensor=sensor_of(exp), start=exp.start)
    bounded = ~m["diverged"] & (m["cycle_amplitude_m"] <= th.max_amplitude_m)
    if criterion == "bounded":
        return bounded
    return bounded & contracting(m["growth_3a_m"], th.contract_tol_m)


def critical_u_switch(settings: dict[str, np.ndarray], exp: Experiment, lo_v: float = 0.05,
                      hi_v: float = BATTERY_V, tol_v: float = 0.01, th: Thresholds = Thresholds(),
                      criterion: str = "bounded", progress: bool = False) -> pd.DataFrame:
    """Bisect, for each setting (row of ``settings``), the U_switch in [lo_v, hi_v] where the run
    turns stable, to ``tol_v``.  Assumes one crossing (unstable below, stable above), and reports
    ``status``: ``bracketed``, ``stable_everywhere`` (stable at lo_v) or ``never_stable`` (not at hi_v).
    ``criterion``: ``stable`` (bounded and contracting) or ``bounded`` (the divergence boundary).
    Where the verdict is not monotone in U_switch (the contracting test can flip within a few
    tens of mV near the boundary) bisection returns one of the crossings.  ``progress``: a bar of the
    bisection's batches on stderr."""
    from ..sweep.progress import bar

    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    n = len(next(iter(settings.values())))
    base = {k: np.broadcast_to(np.asarray(v, float), (n,)).copy() for k, v in settings.items()}
    lo = np.full(n, lo_v)
    hi = np.full(n, hi_v)
    iters = max(0, math.ceil(math.log2((hi_v - lo_v) / tol_v)))
    with bar((2 + iters) * n, "refine", progress) as b:
        st_lo = _stable({**base, "u_switch_v": lo}, exp, th, criterion)
        b.update(n)
        st_hi = _stable({**base, "u_switch_v": hi}, exp, th, criterion)
        b.update(n)
        active = ~st_lo & st_hi
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            st = _stable({**base, "u_switch_v": mid}, exp, th, criterion)
            hi = np.where(active & st, mid, hi)
            lo = np.where(active & ~st, mid, lo)
            b.update(n)
    status = np.where(st_lo, "stable_everywhere", np.where(st_hi, "bracketed", "never_stable"))
    out = pd.DataFrame({k: v for k, v in settings.items()})
    out["critical_u_switch_v"] = np.where(active, hi, np.where(st_lo, lo_v, np.nan))
    out["bracket_low_v"] = np.where(active, lo, np.nan)
    out["status"] = status
    out["simulations"] = n * (2 + iters)
    return out


def refine_experiment(exp: Experiment, out: str | Path | None = None, tol_v: float = 0.01,
                      th: Thresholds = Thresholds(), criterion: str = "bounded", progress: bool = False) -> Path:
    """Every design point of ``exp`` except its u_switch_v axis becomes a setting; writes a Parquet
    dataset ``<output>-critical/critical.parquet`` with the experiment as metadata."""
    from ..sweep import store

    if not 0 < tol_v <= 1:
        raise ValueError(f"tol_v = {tol_v:g} is outside its allowed range (0, 1] V")
    d = exp.design
    rows = d.rows(0, len(d))
    keys = [k for k in rows if k not in ("run_id", "point", "replicate", "scenario", "u_switch_v")]
    frame = pd.DataFrame({k: rows[k] for k in keys}).drop_duplicates().reset_index(drop=True)
    settings = {k: frame[k].to_numpy(float) for k in frame.columns}
    base = {k: v for k, v in d.base.items() if k not in settings and k != "u_switch_v"}
    full = {**{k: np.full(len(frame), v) for k, v in base.items()}, **settings}
    res = critical_u_switch(full, exp, tol_v=tol_v, th=th, criterion=criterion, progress=progress)
    res = res[[*settings, "critical_u_switch_v", "bracket_low_v", "status", "simulations"]]
    path = Path(out) if out else Path(f"{exp.output}-critical")
    meta = {"experiment_sha256": exp.sha256, "tol_v": str(tol_v), "criterion": criterion,
            **store.provenance()}
    return store.write_dataset(path, {k: res[k].to_numpy() for k in res.columns}, meta, f"{exp.name}-critical")
