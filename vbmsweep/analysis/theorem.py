"""The paper's theorem (§4, conditions 2, 3(a), 3(b)) checked run by run, on the paper's own points.

A run is **covered** by the theorem, per variant of the bounds (:data:`VARIANTS`), when

- it is a VSC run (``controller_id == 0``) with the proof's assumptions: constant F_dist (no step,
  sine or ramp term), exact F_net (no observer, no depth-sensor noise or quantisation), a start at
  rest with F_net(0) = 0;
- it has a point alpha (``alpha_e_m`` finite: |E(alpha)| > a by definition);
- U_switch is admissible (eqs. 95, 107, 113) for E_alpha = |E(alpha)| with Z_max as chosen
  (:data:`Z_MAX_CHOICES`: by default ``z_deepest_m``, the deepest point the run reached);
- and some admissible eta is at most ``eta_measured_n_per_s``: condition 2 holds with an
  admissible eta (the admissible set is the open interval (eta_min, eta_max), so this is
  ``eta_min < eta_measured``).

Its conclusions are checked separately: **3(a)** ``growth_3a_m <= tol_3a`` (|E(eps2)| <= |E(alpha)|
for each same-side pair of turning points), **3(b)** ``growth_3b_n <= tol_3b`` (|F_net(zeta)| <=
|F_net(beta)|), and **bounded** (not diverged, ``cycle_amplitude_m <= max_amplitude_m``), the
tolerances scaled by a and b (:class:`Tolerances`).  A **counter-example** at the dataset's ts is a
covered run that breaks a conclusion there.  The proof is continuous-time, so :func:`confirm`
re-checks every covered run in continuous time (:mod:`vbmsweep.analysis.verdicts`) and gives each
conclusion a verdict: confirmed, cleared or unresolved.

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
VARIANTS = bounds.VARIANTS + ("repaired",)
"""The statements compared with the runs: the paper's bounds as printed and with the consistent
crossing time (``bounds.VARIANTS``), and the repaired statement (:mod:`vbmsweep.analysis.repaired`:
its condition checked before the run, its conclusions contraction onto the predicted limit cycle)."""

INPUT_NAMES = tuple(dict.fromkeys([*(n for n in PARAMETERS if not PARAMETERS[n].static),
                                   *(f"step{i}_{k}" for i in range(N_STEPS_MAX) for k in ("time_s", "n"))]))
"""The traced inputs a dataset row carries (enough to re-simulate it)."""


@dataclass(frozen=True)
class Tolerances:
    """What counts as breaking a conclusion (SI).  3(a) is broken when a same-side turning point
    grows by more than ``tol_3a_frac_a`` x a (or the absolute ``tol_3a_m``), 3(b) when |F_net| at
    same-side band exits grows by more than ``tol_3b_frac_b`` x b (or ``tol_3b_n``): both scale with
    the band they are measured against (docs/theorem.md gives the choice and the counts at half and
    twice each)."""

    tol_3a_m: float | None = None
    tol_3b_n: float | None = None
    max_amplitude_m: float = 5.0
    tol_3a_frac_a: float = 0.02
    tol_3b_frac_b: float = 0.02

    def __post_init__(self):
        for name in ("tol_3a_m", "tol_3b_n", "max_amplitude_m", "tol_3a_frac_a", "tol_3b_frac_b"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} = {v!r} must be a finite number >= 0")

    def tol_3a(self, df: pd.DataFrame) -> np.ndarray:
        """The 3(a) tolerance of each row [m]."""
        if self.tol_3a_m is not None:
            return np.full(len(df), float(self.tol_3a_m))
        return self.tol_3a_frac_a * column_or_default(df, "a_m")

    def tol_3b(self, df: pd.DataFrame) -> np.ndarray:
        """The 3(b) tolerance of each row [N]."""
        if self.tol_3b_n is not None:
            return np.full(len(df), float(self.tol_3b_n))
        return self.tol_3b_frac_b * column_or_default(df, "b_n")

    def describe(self) -> dict:
        return {"tol_3a": f"{self.tol_3a_m:g} m" if self.tol_3a_m is not None else f"{self.tol_3a_frac_a:g} a",
                "tol_3b": f"{self.tol_3b_n:g} N" if self.tol_3b_n is not None else f"{self.tol_3b_frac_b:g} b",
                "max_amplitude_m": self.max_amplitude_m}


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
    """VSC rows under the proof's assumptions: constant F_dist, exact F_net, a start at rest with
    F_net(0) = 0 (a neutral start with a disturbance has F_net(0) = F_dist)."""
    steps = np.zeros(len(df), bool)
    for i in range(N_STEPS_MAX):
        steps |= column_or_default(df, f"step{i}_n", 0.0) != 0
    varying = steps | (column_or_default(df, "sine_amp_n", 0.0) != 0) | (column_or_default(df, "ramp_delta_n", 0.0) != 0)
    sensed = (column_or_default(df, "use_observer", 0.0) != 0) | (column_or_default(df, "depth_noise_m", 0.0) > 0) | (
        column_or_default(df, "depth_quant_m", 0.0) > 0)
    loaded = np.zeros(len(df), bool)
    if "start" in df:
        loaded = (df["start"].astype(str).to_numpy() == "neutral") & (column_or_default(df, "f_dist_n", 0.0) != 0)
    return vsc_rows(df) & ~varying & ~sensed & ~loaded


Z_MAX_CHOICES = ("deepest", "rated")
"""How coverage takes Z_max (eqs. 107, 113): ``deepest``, each run's deepest sampled point (the
default: what the run met); ``rated``, the rated depth :data:`vbmsweep.analysis.bounds.RATED_DEPTH_M`
(what a designer knows before the run); or a number of metres."""


def z_max_of(df: pd.DataFrame, z_max="deepest") -> np.ndarray:
    """Z_max per row under the choice ``z_max`` (:data:`Z_MAX_CHOICES` or metres)."""
    if z_max == "deepest":
        return column_or_default(df, "z_deepest_m", np.nan)
    if z_max == "rated":
        return np.full(len(df), bounds.RATED_DEPTH_M)
    return np.full(len(df), float(z_max))


def coverage(df: pd.DataFrame, variant: str, z_max="deepest") -> dict[str, np.ndarray]:
    """Per row: ``has_alpha``, ``admissible`` (at |E(alpha)|, Z_max as ``z_max`` says), ``eta_ok``
    (an admissible eta <= eta_measured), ``covered``, and the admissible ``eta_min``/``eta_max`` [N/s].
    The ``repaired`` variant is admitted from the mission alone (U_switch, E0, a, b, Z_ref, the
    plant; :func:`vbmsweep.analysis.repaired.admissible_repaired`), whatever ``z_max``."""
    ea = np.abs(column_or_default(df, "alpha_e_m", np.nan))
    has = np.isfinite(ea)
    if variant == "repaired":
        from .repaired import admissible_repaired

        adm_r, _, _ = admissible_repaired(column_or_default(df, "u_switch_v"), column_or_default(df, "e0_m"),
                                          column_or_default(df, "a_m"), column_or_default(df, "b_n"),
                                          column_or_default(df, "z_ref_m"), plant_of(df))
        admissible = has & np.asarray(adm_r, bool)
        nan = np.full(len(df), np.nan)
        return {"has_alpha": has, "admissible": admissible, "eta_ok": admissible,
                "covered": in_scope(df) & admissible, "eta_min": nan, "eta_max": nan}
    adm = bounds.admissible(column_or_default(df, "u_switch_v"), np.where(has, ea, 1.0), column_or_default(df, "b_n"), column_or_default(df, "a_m"),
                            z_max_of(df, z_max), p=plant_of(df), variant=variant)
    eta_meas = column_or_default(df, "eta_measured_n_per_s", np.nan)
    admissible = has & np.asarray(adm.admissible, bool)
    with np.errstate(invalid="ignore"):
        eta_ok = admissible & (adm.eta_min < eta_meas)
    return {"has_alpha": has, "admissible": admissible, "eta_ok": eta_ok, "covered": in_scope(df) & eta_ok,
            "eta_min": adm.eta_min, "eta_max": adm.eta_max}


def repaired_columns(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The repaired conclusions' margins of each row (:func:`vbmsweep.analysis.repaired.repaired_growths`)
    from its turning points and band-exit forces (NaN where the dataset lacks them)."""
    from .classify import list_matrix
    from .repaired import repaired_growths

    if "peak_errors_m" not in df or "exit_f_net_n" not in df or len(df) == 0:
        nan = np.full(len(df), np.nan)
        return nan, nan.copy()
    return repaired_growths(list_matrix(df["peak_errors_m"]), list_matrix(df["exit_f_net_n"]),
                            column_or_default(df, "alpha_e_m", np.nan), column_or_default(df, "u_switch_v"),
                            column_or_default(df, "a_m"), column_or_default(df, "b_n"),
                            column_or_default(df, "z_ref_m"), plant_of(df), column_or_default(df, "e0_m"))


def broken(df: pd.DataFrame, tol: Tolerances = Tolerances(), variant: str = "paper") -> dict[str, np.ndarray]:
    """Per row and conclusion: True where the run breaks it (NaN growth: nothing to compare, holds).
    ``variant`` ``"repaired"``: its conclusions (contraction onto the predicted cycle)."""
    if variant == "repaired":
        g3a, g3b = repaired_columns(df)
    else:
        g3a, g3b = column_or_default(df, "growth_3a_m", np.nan), column_or_default(df, "growth_3b_n", np.nan)
    with np.errstate(invalid="ignore"):
        return {
            "3a": g3a > tol.tol_3a(df),
            "3b": g3b > tol.tol_3b(df),
            "bounded": df["diverged"].to_numpy(bool) | ~(column_or_default(df, "cycle_amplitude_m", np.nan) <= tol.max_amplitude_m),
        }


def verdicts(df: pd.DataFrame, tol: Tolerances = Tolerances(), z_max="deepest") -> pd.DataFrame:
    """Columns ``has_alpha``, ``admissible_<variant>`` (1.0/0.0, NaN without a point alpha),
    ``covered_<variant>``, ``broken_<conclusion>`` and ``counterexample_<conclusion>_<variant>``."""
    out = pd.DataFrame(index=df.index)
    br = broken(df, tol)
    for c in CONCLUSIONS:
        out[f"broken_{c}"] = br[c]
    br_rep = broken(df, tol, "repaired")
    for v in VARIANTS:
        full = coverage(df, v, z_max)
        cov = full["covered"]
        out["has_alpha"] = full["has_alpha"]
        out[f"admissible_{v}"] = np.where(full["has_alpha"], full["admissible"].astype(float), np.nan)
        out[f"covered_{v}"] = cov
        for c in CONCLUSIONS:
            out[f"counterexample_{c}_{v}"] = cov & (br_rep if v == "repaired" else br)[c]
    return out


ENERGY_INPUTS = ("drive_efficiency", "motor_r_ohm", "motor_i0_a", "brake_release_j")
"""Inputs of the energy model only: they do not change the trajectory, so a re-simulation for the
theorem leaves them at their defaults (datasets written before the energy-conserving drive carry a
motor_r_ohm that is refused today)."""


def resimulate(rows: pd.DataFrame, factor: int = 1, chunk_size: int = 4096) -> pd.DataFrame:
    """The rows' (VSC) runs again with ts/``factor`` (exact stepping, float64): inputs and metrics
    (the energy model's inputs at their defaults: they do not change the trajectory)."""
    from ..sweep.runner import simulate_table

    return simulate_table(rows.drop(columns=[c for c in ENERGY_INPUTS if c in rows]), ts_factor=factor,
                          chunk_size=chunk_size)


def confirm(df: pd.DataFrame, ver: pd.DataFrame, tol: Tolerances = Tolerances(), max_runs: int | None = None,
            progress: bool = False, z_max="deepest") -> pd.DataFrame:
    """Re-check every conclusion of every run covered at the dataset's ts (in some variant) in
    continuous time (:mod:`vbmsweep.analysis.verdicts`).  Returns, per re-simulated row (index of
    ``df``), the continuous-time values and their uncertainties (``<metric>_ct``,
    ``growth_3a_ct_unc_m``, ``growth_3b_ct_unc_n``, ``cycle_amplitude_ct_unc_m``), the tolerances
    ``tol_3a_m``/``tol_3b_n``, ``covered_ct_<variant>`` and per conclusion and variant
    ``verdict_<conclusion>_<variant>`` (confirmed, cleared or unresolved; empty where not covered at
    ts) with its code ``confirmed_<conclusion>_<variant>`` (1, 0, 0.5; NaN where not covered at ts).
    ``max_runs`` re-simulates a seeded uniform random sample of that many covered runs instead (the
    ``attrs`` then say how many of how many)."""
    from . import verdicts as vd

    covered_any = np.zeros(len(df), bool)
    for v in VARIANTS:
        covered_any |= ver[f"covered_{v}"].to_numpy(bool)
    idx = df.index[covered_any]
    n_covered = len(idx)
    if max_runs is not None and len(idx) > max_runs:
        rng = np.random.default_rng(0)
        idx = idx[np.sort(rng.choice(len(idx), size=max_runs, replace=False))]
    rows = df.loc[idx]
    ct = vd.continuous_metrics(rows, progress=progress)
    res = ct.copy()
    res["tol_3a_m"] = tol.tol_3a(rows)
    res["tol_3b_n"] = tol.tol_3b(rows)
    as_ct = rows.copy()
    for k in ("alpha_e_m", "z_deepest_m", "eta_measured_n_per_s"):
        as_ct[k] = ct[f"{k}_ct"].to_numpy(float)
    div = ct["diverged_ct"].to_numpy(bool)
    three = {tag: (vd.three_way(ct[f"growth_3a{tag}_m_ct"], res["tol_3a_m"], ct[f"growth_3a{tag}_ct_unc_m"]),
                   vd.three_way(ct[f"growth_3b{tag}_n_ct"], res["tol_3b_n"], ct[f"growth_3b{tag}_ct_unc_n"]))
             for tag in ("", "_rep")}
    vb = np.where(div, "confirmed", vd.three_way(ct["cycle_amplitude_m_ct"], tol.max_amplitude_m,
                                                  ct["cycle_amplitude_ct_unc_m"]))
    for v in VARIANTS:
        cov_ts = ver.loc[idx, f"covered_{v}"].to_numpy(bool)
        cov_ct = coverage(as_ct, v, z_max)["covered"] if len(as_ct) else np.zeros(0, bool)
        res[f"covered_ct_{v}"] = cov_ct
        v3a, v3b = three["_rep" if v == "repaired" else ""]
        for c, verdict in (("3a", v3a), ("3b", v3b), ("bounded", vb)):
            verdict = np.where(cov_ct, verdict, "cleared")  # not covered in continuous time: no claim
            res[f"verdict_{c}_{v}"] = np.where(cov_ts, verdict, "")
            res[f"confirmed_{c}_{v}"] = np.where(cov_ts, [vd.CODES.get(x, np.nan) for x in verdict], np.nan) \
                if len(verdict) else np.zeros(0)
    res.attrs["sampled"] = [len(idx), n_covered]
    return res


def verdict_table(df: pd.DataFrame, ver: pd.DataFrame, conf: pd.DataFrame) -> pd.DataFrame:
    """One row per re-simulated run and variant it is covered in at the dataset's ts: ``run_id``,
    ``variant``, the continuous-time values with their uncertainties, the tolerances and the three
    verdicts (what ``compare`` writes as ``compare/verdicts.parquet``)."""
    parts = []
    for v in VARIANTS:
        sel = ver.loc[conf.index, f"covered_{v}"].to_numpy(bool)
        c = conf[sel]
        tag = "_rep" if v == "repaired" else ""  # the repaired variant's own conclusions
        parts.append(pd.DataFrame({
            "run_id": df.loc[c.index, "run_id"].to_numpy(np.int64), "variant": v,
            "covered_ct": c[f"covered_ct_{v}"].to_numpy(bool),
            "growth_3a_ct_m": c[f"growth_3a{tag}_m_ct"].to_numpy(float),
            "growth_3a_ct_unc_m": c[f"growth_3a{tag}_ct_unc_m"].to_numpy(float),
            "growth_3b_ct_n": c[f"growth_3b{tag}_n_ct"].to_numpy(float),
            "growth_3b_ct_unc_n": c[f"growth_3b{tag}_ct_unc_n"].to_numpy(float),
            "tol_3a_m": c["tol_3a_m"].to_numpy(float), "tol_3b_n": c["tol_3b_n"].to_numpy(float),
            "verdict_3a": c[f"verdict_3a_{v}"].to_numpy(str), "verdict_3b": c[f"verdict_3b_{v}"].to_numpy(str),
            "verdict_bounded": c[f"verdict_bounded_{v}"].to_numpy(str),
            "diverged_ct": c["diverged_ct"].to_numpy(bool),
            "cycle_amplitude_ct_m": c["cycle_amplitude_m_ct"].to_numpy(float),
            "alpha_e_ct_m": c["alpha_e_m_ct"].to_numpy(float), "saturated_ct": c["saturated_ct"].to_numpy(bool),
            "growth_3a_m": df.loc[c.index, "growth_3a_m"].to_numpy(float),
            "growth_3b_n": df.loc[c.index, "growth_3b_n"].to_numpy(float),
        }))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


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
            max_confirm: int | None = None, progress: bool = False, z_max="deepest",
            conf: pd.DataFrame | None = None, ver: pd.DataFrame | None = None) -> tuple[dict, pd.DataFrame]:
    """The theorem against a dataset: ``(report, counterexamples)``.

    ``report`` has, per variant: ``covered`` (at the dataset's ts); the sampled counts
    ``counterexamples_3a``, ``counterexamples_3b``, ``unbounded`` and ``counterexamples`` (any) with
    ``rate``, ``rate_ci95`` and ``rate_upper95`` (exact Clopper-Pearson, the upper bound one-sided);
    and, where the runs were re-checked in continuous time (:func:`confirm`), ``verdicts``: per
    conclusion the counts of ``confirmed``, ``cleared`` and ``unresolved`` (and ``unchecked``), with
    ``confirmed_3a``, ``confirmed_3b``, ``confirmed_unbounded``, ``confirmed`` (any) and its rate;
    plus the counts of VSC rows and of rows out of the proof's scope.  ``conf``: a confirmation
    already computed for these rows and tolerances (a stored one), used instead of re-simulating;
    ``ver``: their :func:`verdicts` with ``tol`` and ``z_max`` if already computed (the table
    :func:`vbmsweep.analysis.compare.evaluate` returns holds them).
    ``counterexamples`` is one row per run that breaks a conclusion at ts or is confirmed or
    unresolved in continuous time, in some variant, with every input, the verdicts and a reproduce
    line."""
    df = vsc_only(df)
    ver = verdicts(df, tol, z_max) if ver is None else ver
    if conf is None and confirm_runs:
        conf = confirm(df, ver, tol, max_runs=max_confirm, progress=progress, z_max=z_max)
    scope = in_scope(df)
    rep: dict = {"vsc_runs": int(len(df)), "out_of_scope": int((~scope).sum()),
                 "with_alpha": int(np.isfinite(column_or_default(df, "alpha_e_m", np.nan)).sum()),
                 "tolerances": tol.describe(), "z_max": str(z_max),
                 "confirmation": "continuous-time" if conf is not None else "none"}
    if conf is not None and conf.attrs.get("sampled"):
        rep["confirmation_sample"] = conf.attrs["sampled"]
    for v in VARIANTS:
        cov = ver[f"covered_{v}"].to_numpy(bool)
        n = int(cov.sum())
        r = {"covered": n}
        anyc = np.zeros(len(df), bool)
        anyconf = np.zeros(len(df), bool)
        if conf is not None:
            r["verdicts"] = {}
        for c in CONCLUSIONS:
            cx = ver[f"counterexample_{c}_{v}"].to_numpy(bool)
            anyc |= cx
            r["unbounded" if c == "bounded" else f"counterexamples_{c}"] = int(cx.sum())
            if conf is not None:
                code = pd.Series(np.nan, index=df.index)
                code.loc[conf.index] = conf[f"confirmed_{c}_{v}"].to_numpy(float)
                code = code.to_numpy()
                counts = {k: int((cov & (code == vcode)).sum()) for k, vcode in
                          (("confirmed", 1.0), ("cleared", 0.0), ("unresolved", 0.5))}
                counts["unchecked"] = int((cov & np.isnan(code)).sum())
                r["verdicts"][c] = counts
                anyconf |= cov & (code == 1.0)
                r["confirmed_unbounded" if c == "bounded" else f"confirmed_{c}"] = counts["confirmed"]
                r[f"unresolved_{c}"] = counts["unresolved"]
                sampled, total = conf.attrs.get("sampled", [n, n])
                if sampled < total and counts["confirmed"] + counts["cleared"] + counts["unresolved"]:
                    k_, n_ = counts["confirmed"], n - counts["unchecked"]
                    cf = clopper_pearson(k_, n_)
                    key = "unbounded" if c == "bounded" else c
                    r[f"confirmed_{key}_estimate"] = n * cf["rate"]
                    r[f"confirmed_{key}_estimate_ci95"] = [n * cf["ci_low"], n * cf["ci_high"]]
        cp = clopper_pearson(int(anyc.sum()), n)
        r.update(counterexamples=int(anyc.sum()), rate=cp["rate"], rate_ci95=[cp["ci_low"], cp["ci_high"]],
                 rate_upper95=cp["upper"])
        if conf is not None:
            checked = n - min(cnt["unchecked"] for cnt in r["verdicts"].values())
            cpc = clopper_pearson(int(anyconf.sum()), checked)
            r.update(confirmed=int(anyconf.sum()), confirmed_rate=cpc["rate"],
                     confirmed_rate_ci95=[cpc["ci_low"], cpc["ci_high"]], confirmed_rate_upper95=cpc["upper"])
        rep[v] = r
    cex_cols = [c for c in ver.columns if c.startswith("counterexample_")]
    mask = ver[cex_cols].any(axis=1).to_numpy().copy()
    if conf is not None:
        flagged = pd.Series(False, index=df.index)
        codes = conf[[c for c in conf.columns if c.startswith("confirmed_")]]
        flagged.loc[conf.index] = (codes >= 0.5).any(axis=1).to_numpy()
        mask |= flagged.to_numpy()
    cols = ["run_id", *[k for k in INPUT_NAMES if k in df]] + (["start"] if "start" in df else [])
    rows = df.loc[mask, cols].copy()
    rows["e_alpha_m"] = df.loc[mask, "alpha_e_m"].abs()
    for k in ("alpha_e_m", "growth_3a_m", "growth_3b_n", "eta_measured_n_per_s", "z_deepest_m", "diverged",
              "cycle_amplitude_m", "limit_cycle_m"):
        rows[k] = df.loc[mask, k]
    rows = rows.join(ver.loc[mask, [c for c in ver.columns if c.startswith(("broken_", "covered_", "counterexample_"))]])
    if conf is not None:
        rows = rows.join(conf.drop(columns=[c for c in conf.columns if c in rows.columns]))
        cc = [c for c in conf.columns if c.startswith("confirmed_")]
        checked = ~conf[cc].isna().all(axis=1).reindex(rows.index).fillna(True).to_numpy()
        hit = conf[cc].eq(1.0).any(axis=1).reindex(rows.index).fillna(False).to_numpy(bool)
        rows["confirmed"] = np.where(checked, hit.astype(float), np.nan)
    rows["reproduce"] = reproduce_lines(rows)
    return rep, rows.reset_index(drop=True)
