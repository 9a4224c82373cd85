"""The paper's theorem (§4, conditions 2, 3(a), 3(b)) checked run by run, on the paper's own points.

A run is **covered** by the theorem, per variant of the bounds (``bounds.VARIANTS``), when

- it is a VSC run (``controller_id == 0``) with the proof's assumptions: constant F_dist (no step,
  sine or ramp term), exact F_net (no observer, no depth-sensor noise or quantisation);
- it has a point alpha (``alpha_e_m`` finite: |E(alpha)| > a by definition);
- U_switch is admissible (eqs. 95, 107, 113) for E_alpha = |E(alpha)| with Z_max = ``z_deepest_m``;
- and some admissible eta is at most ``eta_measured_n_per_s``: condition 2 holds with an
  admissible eta (the admissible set is the open interval (eta_min, eta_max), so this is
  ``eta_min < eta_measured``).

Its conclusions are checked separately: **3(a)** ``growth_3a_m <= tol_3a_m`` (|E(eps2)| <= |E(alpha)|
for each same-side pair of turning points), **3(b)** ``growth_3b_n <= tol_3b_n`` (|F_net(zeta)| <=
|F_net(beta)|), and **bounded** (not diverged, ``cycle_amplitude_m <= max_amplitude_m``).  A
**counter-example** is a covered run that breaks a conclusion.  The proof is continuous-time: a
counter-example is **confirmed** when the same run, re-simulated with exact stepping at ts/10 and
at ts/100, is still covered and still breaks the conclusion; otherwise it is *sampled-only*, a
property of the sampled controller at the device's ts.

VSC runs outside the assumptions are counted as ``out_of_scope``; PID rows are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..engine.params import N_STEPS_MAX, PARAMETERS
from . import bounds
from .classify import plant_of

CONCLUSIONS = ("3a", "3b", "bounded")
CONFIRM_FACTORS = (10, 100)
"""ts is divided by each of these to confirm a counter-example (docs/MODEL.md: re-simulate at ts/10, ts/100)."""

INPUT_NAMES = tuple(dict.fromkeys([*(n for n in PARAMETERS if not PARAMETERS[n].static),
                                   *(f"step{i}_{k}" for i in range(N_STEPS_MAX) for k in ("time_s", "n"))]))
"""The traced inputs a dataset row carries (enough to re-simulate it)."""


@dataclass(frozen=True)
class Tolerances:
    """What counts as breaking a conclusion (SI)."""

    tol_3a_m: float = 0.01
    tol_3b_n: float = 1e-3
    max_amplitude_m: float = 5.0

    def __post_init__(self):
        for name in ("tol_3a_m", "tol_3b_n", "max_amplitude_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} = {v!r} must be a finite number >= 0")


def column_or_default(df: pd.DataFrame, name: str, default: float | None = None) -> np.ndarray:
    """A column as floats; missing (column or value) means ``default`` (the parameter's own)."""
    d = PARAMETERS[name].default if default is None else default
    if name in df:
        x = df[name].to_numpy(float)
        return np.where(np.isnan(x), d, x)
    return np.full(len(df), d, dtype=float)


def vsc_rows(df: pd.DataFrame) -> np.ndarray:
    """True for VSC rows (``controller_id == 0``; datasets without the column are all VSC)."""
    return column_or_default(df, "controller_id", 0.0) == 0


def vsc_only(df: pd.DataFrame) -> pd.DataFrame:
    """The VSC rows of ``df``: ``df`` itself where every row is one (a boolean take copies every
    column, the list columns too: seconds on a 10^6-run dataset)."""
    vsc = vsc_rows(df)
    return df if vsc.all() else df[vsc]


def in_scope(df: pd.DataFrame) -> np.ndarray:
    """VSC rows under the proof's assumptions: constant F_dist, exact F_net."""
    steps = np.zeros(len(df), bool)
    for i in range(N_STEPS_MAX):
        steps |= column_or_default(df, f"step{i}_n", 0.0) != 0
    varying = steps | (column_or_default(df, "sine_amp_n", 0.0) != 0) | (column_or_default(df, "ramp_delta_n", 0.0) != 0)
    sensed = (column_or_default(df, "use_observer", 0.0) != 0) | (column_or_default(df, "depth_noise_m", 0.0) > 0) | (
        column_or_default(df, "depth_quant_m", 0.0) > 0)
    return vsc_rows(df) & ~varying & ~sensed


def coverage(df: pd.DataFrame, variant: str) -> dict[str, np.ndarray]:
    """Per row: ``has_alpha``, ``admissible`` (at |E(alpha)|, Z_max = z_deepest_m), ``eta_ok``
    (an admissible eta <= eta_measured), ``covered``, and the admissible ``eta_min``/``eta_max`` [N/s]."""
    ea = np.abs(column_or_default(df, "alpha_e_m", np.nan))
    has = np.isfinite(ea)
    adm = bounds.admissible(column_or_default(df, "u_switch_v"), np.where(has, ea, 1.0), column_or_default(df, "b_n"), column_or_default(df, "a_m"),
                            column_or_default(df, "z_deepest_m", np.nan), p=plant_of(df), variant=variant)
    eta_meas = column_or_default(df, "eta_measured_n_per_s", np.nan)
    admissible = has & np.asarray(adm.admissible, bool)
    with np.errstate(invalid="ignore"):
        eta_ok = admissible & (adm.eta_min < eta_meas)
    return {"has_alpha": has, "admissible": admissible, "eta_ok": eta_ok, "covered": in_scope(df) & eta_ok,
            "eta_min": adm.eta_min, "eta_max": adm.eta_max}


def broken(df: pd.DataFrame, tol: Tolerances = Tolerances()) -> dict[str, np.ndarray]:
    """Per row and conclusion: True where the run breaks it (NaN growth: nothing to compare, holds)."""
    with np.errstate(invalid="ignore"):
        return {
            "3a": column_or_default(df, "growth_3a_m", np.nan) > tol.tol_3a_m,
            "3b": column_or_default(df, "growth_3b_n", np.nan) > tol.tol_3b_n,
            "bounded": df["diverged"].to_numpy(bool) | ~(column_or_default(df, "cycle_amplitude_m", np.nan) <= tol.max_amplitude_m),
        }


def verdicts(df: pd.DataFrame, tol: Tolerances = Tolerances()) -> pd.DataFrame:
    """Columns ``has_alpha``, ``admissible_<variant>`` (1.0/0.0, NaN without a point alpha),
    ``covered_<variant>``, ``broken_<conclusion>`` and ``counterexample_<conclusion>_<variant>``."""
    out = pd.DataFrame(index=df.index)
    br = broken(df, tol)
    for c in CONCLUSIONS:
        out[f"broken_{c}"] = br[c]
    for v in bounds.VARIANTS:
        full = coverage(df, v)
        cov = full["covered"]
        out["has_alpha"] = full["has_alpha"]
        out[f"admissible_{v}"] = np.where(full["has_alpha"], full["admissible"].astype(float), np.nan)
        out[f"covered_{v}"] = cov
        for c in CONCLUSIONS:
            out[f"counterexample_{c}_{v}"] = cov & br[c]
    return out


ENERGY_INPUTS = ("drive_efficiency", "motor_r_ohm", "motor_i0_a", "brake_release_j")
"""Inputs of the energy model only: they do not change the trajectory, so a re-simulation for the
theorem leaves them at their defaults (datasets written before the energy-conserving drive carry a
motor_r_ohm that is refused today)."""


def resimulate(rows: pd.DataFrame, factor: int = 1, chunk_size: int = 4096, progress=None) -> pd.DataFrame:
    """The rows' (VSC) runs again with ts/``factor`` (exact stepping, float64): inputs and metrics
    (the energy model's inputs at their defaults: they do not change the trajectory).
    ``progress``: a callable given the runs of each finished chunk."""
    from ..sweep.runner import simulate_table

    return simulate_table(rows.drop(columns=[c for c in ENERGY_INPUTS if c in rows]), ts_factor=factor,
                          chunk_size=chunk_size, progress=progress)


def confirm(df: pd.DataFrame, ver: pd.DataFrame, tol: Tolerances = Tolerances(),
            factors=CONFIRM_FACTORS, max_runs: int | None = None,
            max_final: int | None = None, progress: bool = False) -> pd.DataFrame:
    """Re-simulate the counter-examples at ts/factor for each factor in turn; a run goes on to the
    next factor only while it still breaks something there.  Returns, per counter-example row
    (index of ``df``), ``confirmed_<conclusion>_<variant>`` and, per factor, the growths seen
    (``growth_3a_m_ts<f>``, ``growth_3b_n_ts<f>``, ``diverged_ts<f>``).  ``max_runs`` caps the
    number re-simulated at the first factor and ``max_final`` at the last (the costly ts/100 stage):
    each a seeded uniform random sample of that stage's candidates, so the confirmed fraction among
    them estimates the whole's; the runs left out get ``confirmed`` = NaN.  ``progress``: a bar
    per stage on stderr."""
    from ..sweep.progress import bar
    cex_cols = [f"counterexample_{c}_{v}" for c in CONCLUSIONS for v in bounds.VARIANTS]
    any_cex = ver[cex_cols].any(axis=1).to_numpy()
    idx = df.index[any_cex]
    rng = np.random.default_rng(0)

    def sample(ix, cap):
        if cap is None or len(ix) <= cap:
            return ix
        return ix[np.sort(rng.choice(len(ix), size=cap, replace=False))]

    res = pd.DataFrame(index=idx)
    alive = {(c, v): ver.loc[idx, f"counterexample_{c}_{v}"].to_numpy(bool).copy()
             for c in CONCLUSIONS for v in bounds.VARIANTS}
    checked = np.zeros(len(idx), bool)  # re-simulated at every factor (or dropped out on the way)
    todo = idx
    for i, f in enumerate(factors):
        for k in ("growth_3a_m", "growth_3b_n", "diverged", "alpha_e_m", "z_deepest_m"):
            res[f"{k}_ts{f}"] = np.nan
        cap = max_runs if i == 0 else (max_final if i == len(factors) - 1 else None)
        keep = sample(todo, cap)
        kept = np.isin(idx, keep)
        # per conclusion: candidates at this stage, and how many of them the sample keeps
        res.attrs[f"stage_ts{f}"] = {f"{c}_{v}": [int(a.sum()), int((a & kept).sum())] for (c, v), a in alive.items()}
        left_out = idx.get_indexer(todo.difference(keep))
        for a in alive.values():
            a[left_out] = False
        checked[left_out] = False
        todo = keep
        if i == 0:
            checked[idx.get_indexer(todo)] = True
        if len(todo) == 0:
            continue
        with bar(len(todo), f"confirm at ts/{f}", progress) as b:
            fine = resimulate(df.loc[todo], f, progress=b.update)
        fine.index = todo
        fv = verdicts(fine, tol)
        for k in ("growth_3a_m", "growth_3b_n", "diverged", "alpha_e_m", "z_deepest_m"):
            res.loc[todo, f"{k}_ts{f}"] = fine[k].to_numpy(float)
        pos = idx.get_indexer(todo)
        still = np.zeros(len(todo), bool)
        for (c, v), a in alive.items():
            a[pos] &= fv[f"counterexample_{c}_{v}"].to_numpy(bool)
            still |= a[pos]
        todo = todo[still]
    for (c, v), a in alive.items():
        res[f"confirmed_{c}_{v}"] = np.where(checked, a.astype(float), np.nan)
    return res


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> dict[str, float]:
    """Exact (Clopper-Pearson) binomial bounds on a rate from ``k`` of ``n``, via scipy.stats:
    the two-sided ``confidence`` interval and the one-sided upper bound at ``confidence``."""
    from scipy.stats import binomtest

    if n == 0:
        return {"rate": float("nan"), "ci_low": float("nan"), "ci_high": float("nan"), "upper": float("nan")}
    two = binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    one = binomtest(k, n).proportion_ci(confidence_level=2 * confidence - 1, method="exact")
    return {"rate": k / n, "ci_low": float(two.low), "ci_high": float(two.high), "upper": float(one.high)}


ALWAYS_SET = ("u_switch_v", "a_m", "b_n", "z_ref_m", "e0_m", "ts_s", "horizon_s")
"""Inputs a reproduce line names even at their default (the ones a reader looks for first)."""


def reproduce_lines(df: pd.DataFrame, ts_factor: int = 1) -> list[str]:
    """For each row of ``df``, a ``vbmsweep simulate`` command that re-runs it: the inputs that
    differ from the defaults (and :data:`ALWAYS_SET`), each value written so that it parses back to
    the same float64 (``repr``), ``ts_s`` divided by ``ts_factor``, ``start`` where the run starts
    neutral; the energy model's inputs left out.  Each column's distinct values are formatted once (a 10^6-row grid has a few hundred)."""
    pieces = []
    for k in INPUT_NAMES:
        if k not in df or k in ENERGY_INPUTS:
            continue
        v = df[k].to_numpy(dtype=np.float64) / (ts_factor if k == "ts_s" else 1)
        default = PARAMETERS[k].default if k in PARAMETERS else 0.0
        bits, inverse = np.unique(v.view(np.uint64), return_inverse=True)  # bit patterns: -0.0 stays -0.0
        text = np.array([f" --set {k}={u!r}" if (k in ALWAYS_SET or u != default) else ""
                         for u in bits.view(np.float64).tolist()], dtype=object)
        pieces.append(text[inverse.reshape(-1)])
    if "start" in df:  # a neutral-start dataset's runs (vbmsweep.engine.period.STARTS)
        pieces.append(np.where(df["start"].to_numpy(object) == "neutral", " --set start=neutral", ""))
    return ["vbmsweep simulate" + "".join(t) + " --json" for t in zip(*pieces)] if pieces else \
        ["vbmsweep simulate --json"] * len(df)


def reproduce_line(row: pd.Series, ts_factor: int = 1) -> str:
    """:func:`reproduce_lines` of one dataset row."""
    return reproduce_lines(row.to_frame().T, ts_factor)[0]


def summary(df: pd.DataFrame, tol: Tolerances = Tolerances(), confirm_runs: bool = True,
            max_confirm: int | None = None, max_confirm_fine: int | None = None,
            progress: bool = False) -> tuple[dict, pd.DataFrame]:
    """The theorem against a dataset: ``(report, counterexamples)``.

    ``report`` has, per variant, ``covered``, ``counterexamples_3a``, ``confirmed_3a``,
    ``counterexamples_3b``, ``confirmed_3b``, ``unbounded``, ``confirmed_unbounded``,
    ``counterexamples`` (any conclusion), ``rate``, ``rate_ci95`` and ``rate_upper95`` (exact
    Clopper-Pearson; the upper bound one-sided), and the same for confirmed ones; plus the counts of
    VSC rows and of rows out of the proof's scope.  ``counterexamples`` is one row per run that is a
    counter-example in some variant, with every input, the verdicts, the confirmation and a
    reproduce line."""
    df = vsc_only(df)
    ver = verdicts(df, tol)
    conf = confirm(df, ver, tol, max_runs=max_confirm, max_final=max_confirm_fine,
                   progress=progress) if confirm_runs else None
    scope = in_scope(df)
    rep: dict = {"vsc_runs": int(len(df)), "out_of_scope": int((~scope).sum()),
                 "with_alpha": int(np.isfinite(column_or_default(df, "alpha_e_m", np.nan)).sum()),
                 "tolerances": {"tol_3a_m": tol.tol_3a_m, "tol_3b_n": tol.tol_3b_n,
                                "max_amplitude_m": tol.max_amplitude_m},
                 "confirm_ts_factors": list(CONFIRM_FACTORS) if confirm_runs else []}
    for v in bounds.VARIANTS:
        cov = ver[f"covered_{v}"].to_numpy(bool)
        n = int(cov.sum())
        r = {"covered": n}
        anyc = np.zeros(len(df), bool)
        anyconf = np.zeros(len(df), bool)
        for c in CONCLUSIONS:
            cx = ver[f"counterexample_{c}_{v}"].to_numpy(bool)
            anyc |= cx
            key = "unbounded" if c == "bounded" else f"counterexamples_{c}"
            r[key] = int(cx.sum())
            if conf is not None:
                col = pd.Series(np.nan, index=df.index)
                col.loc[conf.index] = conf[f"confirmed_{c}_{v}"]
                ok = (col == 1.0).to_numpy()
                anyconf |= ok
                r["confirmed_unbounded" if c == "bounded" else f"confirmed_{c}"] = int(ok.sum())
                r[f"unchecked_{c}"] = int((cx & col.isna().to_numpy()).sum())
                for f in CONFIRM_FACTORS:  # sampled stages: estimate the confirmed count of the whole
                    n_cand, n_kept = conf.attrs.get(f"stage_ts{f}", {}).get(f"{c}_{v}", [0, 0])
                    if n_kept < n_cand:
                        stage_hits = int(ok.sum())  # every confirmed run went through every stage's sample
                        cf = clopper_pearson(stage_hits, n_kept) if n_kept else None
                        if cf is not None:
                            key = "unbounded" if c == "bounded" else c
                            r[f"confirmed_{key}_estimate"] = n_cand * cf["rate"]
                            r[f"confirmed_{key}_estimate_ci95"] = [n_cand * cf["ci_low"], n_cand * cf["ci_high"]]
                            r[f"sampled_{key}_ts{f}"] = [n_kept, n_cand]
        cp = clopper_pearson(int(anyc.sum()), n)
        r.update(counterexamples=int(anyc.sum()), rate=cp["rate"], rate_ci95=[cp["ci_low"], cp["ci_high"]],
                 rate_upper95=cp["upper"])
        if conf is not None:
            cpc = clopper_pearson(int(anyconf.sum()), n)
            r.update(confirmed=int(anyconf.sum()), confirmed_rate=cpc["rate"],
                     confirmed_rate_ci95=[cpc["ci_low"], cpc["ci_high"]], confirmed_rate_upper95=cpc["upper"])
        rep[v] = r
    cex_cols = [c for c in ver.columns if c.startswith("counterexample_")]
    mask = ver[cex_cols].any(axis=1)
    rows = df.loc[mask, ["run_id", *[k for k in INPUT_NAMES if k in df]]].copy()
    rows["e_alpha_m"] = df.loc[mask, "alpha_e_m"].abs()
    for k in ("alpha_e_m", "growth_3a_m", "growth_3b_n", "eta_measured_n_per_s", "z_deepest_m", "diverged",
              "cycle_amplitude_m", "limit_cycle_m"):
        rows[k] = df.loc[mask, k]
    rows = rows.join(ver.loc[mask, [c for c in ver.columns if c.startswith(("broken_", "covered_", "counterexample_"))]])
    if conf is not None:
        rows = rows.join(conf)
        cc = [c for c in conf.columns if c.startswith("confirmed_")]
        checked = ~conf[cc].isna().all(axis=1).reindex(rows.index).to_numpy()
        hit = conf[cc].eq(1.0).any(axis=1).reindex(rows.index).to_numpy()
        rows["confirmed"] = np.where(checked, hit.astype(float), np.nan)
    rows["reproduce"] = reproduce_lines(rows)
    return rep, rows.reset_index(drop=True)
