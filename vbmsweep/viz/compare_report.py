"""``compare.md`` and its figures: the theorem against simulation, per variant, with the return
map and the run-by-run verdict maps (``vbmsweep compare``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis import theorem
from ..analysis.compare import (
    COUNTEREXAMPLES_FILE,
    VERDICT_CLASSES,
    analyse,
    lowest_bounded,
    same_side_pairs,
    verdict_classes,
)
from .plots import new_subplots, save_figure


def return_map_figure(ev: pd.DataFrame):
    x, y = same_side_pairs(ev["peak_errors_m"])
    fig, ax = new_subplots(figsize=(6.2, 5.5), constrained_layout=True)
    hi = float(np.nanmax(np.r_[x, y, 1.0])) * 1.02
    if len(x):
        hb = ax.hexbin(x, y, gridsize=60, bins="log", cmap="viridis", mincnt=1, extent=(0, hi, 0, hi))
        fig.colorbar(hb, ax=ax, label="pairs (log count)")
    ax.plot([0, hi], [0, hi], "k--", lw=1, label="identity: |E(ε2)| = |E(α)| (condition 3(a))")
    ax.set_xlabel("|E| at a turning point [m]")
    ax.set_ylabel("|E| at the next turning point on the same side [m]")
    ax.set_title("Return map of the same-side turning points (γ2, ε2, …)", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    return fig


def verdict_map_figure(ev: pd.DataFrame, cex: pd.DataFrame, variant: str = "paper", max_panels: int = 5):
    """Per run over (U_switch, E0), one panel per Z_ref (at most ``max_panels``, evenly chosen): the
    theorem's verdict class (:data:`VERDICT_CLASSES`).  None unless the dataset is a grid over both."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from .maps import cell_edges

    if not {"u_switch_v", "e0_m"} <= set(ev) or ev["u_switch_v"].nunique() < 2 or ev["e0_m"].nunique() < 2:
        return None
    ev = ev.assign(_cls=verdict_classes(ev, cex, variant))
    zs = np.sort(ev["z_ref_m"].unique()) if "z_ref_m" in ev else np.array([np.nan])
    if len(zs) > max_panels:
        zs = zs[np.unique(np.round(np.linspace(0, len(zs) - 1, max_panels)).astype(int))]
    fig, axes = new_subplots(1, len(zs), figsize=(3.3 * len(zs) + 0.5, 3.9), squeeze=False, constrained_layout=True)
    cmap = ListedColormap([c for _, c in VERDICT_CLASSES])
    us, es = np.sort(ev["u_switch_v"].unique()), np.sort(ev["e0_m"].unique())
    for ax, z in zip(axes[0], zs):
        sub = ev if np.isnan(z) else ev[ev["z_ref_m"] == z]
        # several runs per cell (other inputs): show the worst class
        grid = sub.groupby(["e0_m", "u_switch_v"])["_cls"].max().unstack().reindex(index=es, columns=us)
        ax.pcolormesh(cell_edges(us), cell_edges(es), grid.to_numpy(float), cmap=cmap, vmin=-0.5,
                      vmax=len(VERDICT_CLASSES) - 0.5, shading="flat")
        ax.set_title(f"Z_ref = {z:g} m", fontsize=9)
        ax.set_xlabel("U_switch [V]")
        ax.set_ylabel("E0 [m]")
    fig.legend(handles=[Patch(color=c, label=l) for l, c in VERDICT_CLASSES], loc="outside lower center", ncol=4,
               fontsize=7, frameon=False)
    fig.suptitle(f"The theorem run by run ({variant} variant; confirmed = broken in continuous time)",
                 fontsize=10)
    return fig


def _median_ratio(low: pd.DataFrame, column: str) -> str:
    r = (low[column] / low["lowest_bounded_u_v"]).to_numpy(float)
    return f"{np.nanmedian(r):.2f}" if np.isfinite(r).any() else "n/a"


def _z_max_text(z_max: str) -> str:
    return {"deepest": "the deepest point the run reached", "rated": "the rated depth (100 m)"}.get(z_max, f"{z_max} m")


def _fmt_rate(k: int, n: int, cp_hi: float) -> str:
    if n == 0:
        return "no covered run"
    return f"{k} of {n} ⇒ rate {k / n:.3g}, one-sided 95 % upper bound {cp_hi:.2g}"


def report(dataset: str | Path, out_dir: str | Path | None = None, tol: theorem.Tolerances = theorem.Tolerances(),
           confirm: bool = True, max_confirm: int | None = None, df: pd.DataFrame | None = None,
           ev: pd.DataFrame | None = None, progress: bool = False, z_max="deepest"):
    """Write ``compare.md`` and its figures (default ``DATASET/compare``) and
    ``DATASET/counterexamples.parquet``; returns ``(path, report, counterexamples)``.  ``df``: the
    dataset's rows if already loaded (every column); ``ev``: their
    :func:`vbmsweep.analysis.compare.evaluate` with ``tol`` if already computed; ``progress``: bars
    on stderr for the confirmation; ``z_max`` as :data:`vbmsweep.analysis.theorem.Z_MAX_CHOICES`.
    The continuous-time confirmation is stored in ``compare/`` and reused (:func:`vbmsweep.analysis.compare.analyse`)."""
    from ..sweep import store
    from .maps import map_figure

    dataset = Path(dataset)
    out_dir = Path(out_dir) if out_dir is not None else dataset / "compare"
    ev, rep, cex = analyse(dataset, tol, confirm, max_confirm, df=df, ev=ev, progress=progress, z_max=z_max,
                           out_dir=out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # after the dataset is read: nothing made beside a non-dataset
    name = (store.read_manifest(dataset) or {}).get("experiment", dataset.name)
    ts = ", ".join(f"{t:g}" for t in rep["ts_s"])
    lines = [f"# The paper's theorem against simulation: `{name}`", "",
             f"{rep['vsc_runs']} VSC runs (ts = {ts} s); {rep['out_of_scope']} outside the proof's assumptions "
             f"(time-varying F_dist, observer or sensor); {rep['with_alpha']} reach a point α (|E(α)| > a).", "",
             "A run is **covered** when it is in scope, has a point α, U_switch is admissible (eqs. 95, 107, 113) at "
             f"E_α = |E(α)| with Z_max = {_z_max_text(rep['z_max'])}, and an admissible η is at most the smallest F_net "
             f"rate measured in region 2 (condition 2). Conclusions: **3(a)** no same-side turning point farther than "
             f"the one before (from α; tolerance {tol.describe()['tol_3a']}), **3(b)** |F_net| at same-side band exits "
             f"does not grow (tolerance {tol.describe()['tol_3b']}), **bounded** (not diverged, cycle amplitude ≤ "
             f"{tol.max_amplitude_m:g} m).", "",
             "The proof is continuous-time: every covered run is re-simulated with the continuous-time reference "
             "(the continuous VSC, events located exactly, sliding on F_net = ±b) and each conclusion gets a verdict: "
             "**confirmed** (broken by more than its numerical uncertainty), **cleared** (held by more than it, or "
             "the run is not covered in continuous time) or **unresolved**. Counts *at ts* are the dataset's own "
             "sampled runs, a property of the sampled controller."
             + ("" if rep.get("confirmation") == "continuous-time" else
                " **These runs were not re-simulated** (`vbmsweep compare` re-checks them)."), ""]
    inscope = ev.loc[ev["in_scope"].to_numpy(bool) & ev["has_alpha"].to_numpy(bool),
                     ["broken_3a", "broken_3b", "broken_bounded"] + [f"covered_{v}" for v in theorem.VARIANTS]]
    for v in theorem.VARIANTS:
        r = rep[v]
        lines += [f"## Variant `{v}`", "", f"Covered runs: **{r['covered']}**.", "",
                  "| conclusion | broken at ts (sampled) | confirmed | cleared | unresolved | not re-simulated |",
                  "|---|---:|---:|---:|---:|---:|"]
        for c, label in (("3a", "3(a) turning points"), ("3b", "3(b) exit forces"), ("bounded", "bounded")):
            k = "unbounded" if c == "bounded" else f"counterexamples_{c}"
            cnt = r.get("verdicts", {}).get(c, {})
            lines.append(f"| {label} | {r[k]} | {cnt.get('confirmed', '–')} | {cnt.get('cleared', '–')} | "
                         f"{cnt.get('unresolved', '–')} | {cnt.get('unchecked', r['covered'])} |")
        lines += ["", f"- broken at ts (any conclusion, sampled): {_fmt_rate(r['counterexamples'], r['covered'], r['rate_upper95'])}"]
        if "confirmed" in r:
            lines.append(f"- confirmed in continuous time (any conclusion): "
                         f"{_fmt_rate(r['confirmed'], r['covered'], r['confirmed_rate_upper95'])}")
            for c in ("3a", "3b", "unbounded"):
                if f"confirmed_{c}_estimate" in r:
                    lo, hi = r[f"confirmed_{c}_estimate_ci95"]
                    done, total = rep.get("confirmation_sample", [0, 0])
                    lines.append(f"- {c}: a seeded random sample of {done} of the {total} covered runs was re-simulated; "
                                 f"estimated confirmed count {r[f'confirmed_{c}_estimate']:.0f} (95 % CI {lo:.0f}–{hi:.0f})")
        lines += ["", "Runs in scope with a point α: covered against conclusion held (at ts):", "",
                  "| | 3(a) holds | 3(a) broken | 3(b) holds | 3(b) broken | bounded | unbounded |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        cov = inscope[f"covered_{v}"].to_numpy(bool)
        a_ok = ~inscope["broken_3a"].to_numpy(bool)
        f_ok = ~inscope["broken_3b"].to_numpy(bool)
        b_ok = ~inscope["broken_bounded"].to_numpy(bool)
        for label, m in (("covered", cov), ("not covered", ~cov)):
            lines.append(f"| {label} | {int((m & a_ok).sum())} | {int((m & ~a_ok).sum())} | "
                         f"{int((m & f_ok).sum())} | {int((m & ~f_ok).sum())} | "
                         f"{int((m & b_ok).sum())} | {int((m & ~b_ok).sum())} |")
        lines.append("")
    if len(cex):
        store.write_parquet_atomic(cex, dataset / COUNTEREXAMPLES_FILE)
        order = cex.sort_values("growth_3a_m", ascending=False, na_position="last")
        cols = [c for c in ("run_id", "u_switch_v", "b_n", "a_m", "z_ref_m", "e0_m", "ts_s", "e_alpha_m", "growth_3a_m",
                            "growth_3a_m_ct", "growth_3b_n", "growth_3b_n_ct", "diverged", "confirmed")
                if c in order]
        lines += [f"## Counter-examples ({len(cex)} runs; the 20 with the largest 3(a) growth; all in "
                  f"`{COUNTEREXAMPLES_FILE}`)", "", _table(order.head(20)[cols]), "",
                  "Reproduce the worst ones:", "", "```bash",
                  *[f"{line}" for line in order["reproduce"].head(5)], "```", ""]
    else:
        (dataset / COUNTEREXAMPLES_FILE).unlink(missing_ok=True)
        lines += ["## Counter-examples", "", "None among the covered runs.", ""]
    low = lowest_bounded(ev)
    if len(low) and low["lowest_bounded_u_v"].notna().any():
        ratio = low["lowest_admissible_paper_v"] / low["lowest_bounded_u_v"]
        censored = int(low["lowest_bounded_censored"].sum())
        lines += ["## Conservatism of the lower bound", "",
                  "Per (E0, Z_ref, b, a" + (", F_dist" if "f_dist_n" in low else "") + "): the lowest simulated "
                  "U_switch from which every higher one stays bounded, "
                  "against the lowest simulated U_switch the paper variant admits (each run at its own |E(α)| and "
                  "deepest point) and the pressure load (kz/ku)·Z_ref:", "",
                  f"- lowest bounded U_switch: median {np.nanmedian(low['lowest_bounded_u_v']):.2f} V "
                  f"({np.nanmedian(low['lowest_bounded_u_v'] / low['pressure_load_v']):.2f} × the pressure load)",
                  f"- lowest admissible U_switch (paper): median {np.nanmedian(low['lowest_admissible_paper_v']):.2f} V, "
                  f"{np.nanmedian(ratio):.1f} × the lowest bounded one; the repaired variant's lowest admissible "
                  f"U_switch (checked before the run): median {_median_ratio(low, 'lowest_admissible_repaired_v')} × "
                  "the lowest bounded one"
                  + (f" ({censored} of {len(low)} groups are bounded down to the lowest U_switch swept: their lowest "
                     "bounded value is an upper bound, so the ratio there is a lower bound)" if censored else ""), "",
                  _table(low.groupby("z_ref_m")[["lowest_bounded_u_v", "lowest_admissible_paper_v",
                                                 "lowest_admissible_repaired_v",
                                                 "pressure_load_v"]].median().reset_index()), ""]
        low.to_csv(out_dir / "lowest_bounded.csv", index=False)
    rm = out_dir / "return_map.png"
    save_figure(return_map_figure(ev), rm)
    lines += ["## Return map", "", f"![return map]({rm.name})", ""]
    for v in theorem.VARIANTS:
        fig = verdict_map_figure(ev, cex, variant=v)
        vm = out_dir / f"verdict_map_{v}.png"
        if fig is not None:
            save_figure(fig, vm)
            lines += [f"## Verdicts, {v} variant", "", f"![verdict map]({vm.name})", ""]
    try:
        facet = next((f for f in ("z_ref_m", "b_n") if f in ev and ev[f].nunique() > 1), None)
        mp = out_dir / "bounded_map.png"
        save_figure(map_figure(ev, x="u_switch_v", y="e0_m", facet=facet, metric="bounded"), mp)
        lines += ["## Bounded runs", "", f"![bounded map]({mp.name})", ""]
    except ValueError:
        pass
    path = out_dir / "compare.md"
    store.write_text_atomic(path, "\n".join(lines) + "\n")
    return path, rep, cex


def _table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    out = ["| " + " | ".join(cols) + " |", "|" + "---:|" * len(cols)]
    for _, r in df.iterrows():
        out.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(out)
