"""The theorem's conclusions re-checked in continuous time: three verdicts per conclusion and run.

The proof (paper §4) is continuous-time, so a run covered at the dataset's ts is re-simulated with
the continuous-time reference (:mod:`vbmsweep.engine.continuous`): the plant under the continuous
VSC, every event located to the last bit, no sampling.  Each conclusion then gets one of

- ``confirmed``: its continuous-time margin is past the tolerance by more than its uncertainty;
- ``cleared``: inside the tolerance by more than its uncertainty (or the run is not covered in
  continuous time, or there is nothing to compare: no same-side pair);
- ``unresolved``: otherwise.

**Which runs.**  Every run covered at the dataset's ts in some variant is re-simulated, not only
those that break a conclusion there: the sampled 3(b) growth is uncertain by up to one period's
change of F_net (rho g K1 A U_switch ts, 47 mN at 14 V and ts = 0.1 s, more than b itself), and the
sampled 3(a) growth by the distance a run travels in a period, so no band around the tolerance
narrower than the whole covered set would be safe.  Runs not covered at ts are not re-simulated.

**Uncertainty.**  Each run is simulated twice, the second time with its start moved by 1e-12 m and
the event grid scaled by 0.7 (other rounding, other brackets); a value's uncertainty is the
difference of the two plus ``FLOOR`` (the closed forms' rounding).  The open loop's psi mode grows a
difference by at most exp(horizon / 370 s) (about 2e4 over an hour), so this is a few 1e-8 at most.

**Coverage in continuous time.**  A re-simulated run is covered again from its own continuous-time
E(alpha), deepest point (or the ``z_max`` chosen) and F_net rate (condition 2); where it is not, its
conclusions are ``cleared`` (the theorem claims nothing there) and ``covered_ct`` says so.
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from ..engine.params import PARAMETERS, make_params

VERDICTS = ("confirmed", "cleared", "unresolved")
CODES = {"confirmed": 1.0, "cleared": 0.0, "unresolved": 0.5}
"""How a verdict is stored in ``confirmed_<conclusion>_<variant>`` columns (NaN: not re-simulated)."""
FLOOR = {"3a": 1e-9, "3b": 1e-12, "bounded": 1e-9}
"""The rounding of the continuous-time values [m, N, m]: the least uncertainty stated."""
PERTURB_M = 1e-12
GRID_SCALE = 0.7
CHUNK = 2048
"""Runs per continuous-time batch (and per worker task)."""
CT_COLUMNS = ("alpha_e_m", "growth_3a_m", "growth_3b_n", "diverged", "cycle_amplitude_m", "z_deepest_m",
              "eta_measured_n_per_s", "limit_cycle_m", "saturated", "growth_3a_rep_m", "growth_3b_rep_n")
"""The continuous-time values kept per run (``growth_3*_rep_*``: the repaired conclusions' margins,
:func:`vbmsweep.analysis.repaired.repaired_growths`, from every turning point of the run)."""


def params_of_rows(rows: pd.DataFrame, e0_shift: float = 0.0):
    """The rows' parameters (their input columns, the rest at the defaults), E0 moved by
    ``e0_shift`` times max(1, |E0|) [m]."""
    from ..sweep.runner import table_inputs

    values = table_inputs(rows)
    values["e0_m"] = values.get("e0_m", np.full(len(rows), PARAMETERS["e0_m"].default))
    values["e0_m"] = values["e0_m"] + e0_shift * np.maximum(1.0, np.abs(values["e0_m"]))
    return make_params(values)[0]


def _one_batch(args):
    rows, start, grid_scale, e0_shift = args
    from ..engine import continuous as ct
    from .repaired import repaired_growths

    p = params_of_rows(rows, e0_shift)
    out = ct.simulate(p, start=start, grid_scale=grid_scale)
    width = max([len(x) for x in out["peak_errors_m"]] + [1])
    peaks = np.array([list(x) + [np.nan] * (width - len(x)) for x in out["peak_errors_m"]])
    n = len(rows)
    col = lambda x: np.broadcast_to(np.asarray(x, float), (n,))  # noqa: E731
    out["growth_3a_rep_m"], out["growth_3b_rep_n"] = repaired_growths(
        peaks, out["exit_f_net_n"], out["alpha_e_m"], col(p.u_switch_v), col(p.a_m), col(p.b_n), col(p.z_ref_m), p,
        col(p.e0_m))
    return {k: np.asarray(out[k]) for k in CT_COLUMNS}


def _run_batches(rows: pd.DataFrame, start: str, grid_scale: float, e0_shift: float, bar, workers: int):
    parts = [rows.iloc[i:i + CHUNK] for i in range(0, len(rows), CHUNK)]
    tasks = [(p, start, grid_scale, e0_shift) for p in parts]
    results = []
    if workers > 1 and len(parts) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            for part, res in zip(parts, ex.map(_one_batch, tasks)):
                results.append(res)
                bar.update(len(part))
    else:
        for part, task in zip(parts, tasks):
            results.append(_one_batch(task))
            bar.update(len(part))
    return {k: np.concatenate([r[k] for r in results]) for k in CT_COLUMNS}


def continuous_metrics(rows: pd.DataFrame, progress: bool = False, workers: int | None = None) -> pd.DataFrame:
    """The continuous-time values of ``rows`` (a dataset's rows: their input columns), twice for
    their uncertainty: a DataFrame on ``rows.index`` with ``<metric>_ct`` for each of
    :data:`CT_COLUMNS` and ``growth_3a_ct_unc_m``, ``growth_3b_ct_unc_n``, ``cycle_amplitude_ct_unc_m``."""
    from ..sweep.progress import bar

    workers = workers or min(2, os.cpu_count() or 1)
    out = pd.DataFrame(index=rows.index)
    if rows.empty:
        for k in CT_COLUMNS:
            out[f"{k}_ct"] = pd.Series(dtype=float)
        for k in ("growth_3a_ct_unc_m", "growth_3b_ct_unc_n", "growth_3a_rep_ct_unc_m", "growth_3b_rep_ct_unc_n",
                  "cycle_amplitude_ct_unc_m"):
            out[k] = pd.Series(dtype=float)
        return out
    starts = rows["start"].astype(str) if "start" in rows else pd.Series("trimmed", index=rows.index)
    with bar(2 * len(rows), "continuous time", progress) as b:
        for start in starts.unique():
            sel = (starts == start).to_numpy()
            part = rows[sel]
            base = _run_batches(part, start, 1.0, 0.0, b, workers)
            other = _run_batches(part, start, GRID_SCALE, PERTURB_M, b, workers)
            for k in CT_COLUMNS:
                out.loc[sel, f"{k}_ct"] = base[k]
            for k, unc, floor in (("growth_3a_m", "growth_3a_ct_unc_m", FLOOR["3a"]),
                                  ("growth_3b_n", "growth_3b_ct_unc_n", FLOOR["3b"]),
                                  ("growth_3a_rep_m", "growth_3a_rep_ct_unc_m", FLOOR["3a"]),
                                  ("growth_3b_rep_n", "growth_3b_rep_ct_unc_n", FLOOR["3b"]),
                                  ("cycle_amplitude_m", "cycle_amplitude_ct_unc_m", FLOOR["bounded"])):
                d = np.abs(base[k].astype(float) - other[k].astype(float))
                nan_differs = np.isfinite(base[k].astype(float)) != np.isfinite(other[k].astype(float))
                out.loc[sel, unc] = np.where(nan_differs, np.inf, np.nan_to_num(d, nan=0.0) + floor)
    for k in ("diverged", "saturated"):
        out[f"{k}_ct"] = out[f"{k}_ct"].astype(bool)
    return out


def three_way(value, tol, unc) -> np.ndarray:
    """``confirmed`` / ``cleared`` / ``unresolved`` of ``value > tol`` given its uncertainty (NaN
    value: nothing to compare, ``cleared``)."""
    value, tol, unc = (np.asarray(x, float) for x in (value, tol, unc))
    margin = value - tol
    with np.errstate(invalid="ignore"):
        return np.where(~np.isfinite(value), "cleared",
                        np.where(margin > unc, "confirmed", np.where(margin < -unc, "cleared", "unresolved")))


CONFIRMATION_FORMAT = 4
"""Bumped whenever what a stored confirmation holds changes (its columns, the variants, how a
variant's margins are computed)."""


def cache_key(dataset_fingerprint: str, tol, z_max) -> dict:
    """What a stored verdict table depends on: the dataset's chunks, the tolerances, Z_max and the
    reference's grid (its version)."""
    from .. import __version__

    return {"dataset": dataset_fingerprint, "tol_3a_frac_a": tol.tol_3a_frac_a, "tol_3a_m": tol.tol_3a_m,
            "tol_3b_frac_b": tol.tol_3b_frac_b, "tol_3b_n": tol.tol_3b_n, "max_amplitude_m": tol.max_amplitude_m,
            "z_max": str(z_max), "version": __version__, "format": CONFIRMATION_FORMAT}
