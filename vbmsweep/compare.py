"""The analytic-versus-empirical report: confusion tables, soundness violations, conservatism,
the empirical return map (``vbmsweep compare``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from . import bounds
from .classify import PLANT_NAMES, Thresholds, analytic_verdicts, classify, mission_depth_m, plant_of

COLUMNS = ["run_id", "u_switch_v", "a_m", "b_n", "z_ref_m", "e0_m", "diverged", "diverged_at_s",
           "cycle_amplitude_m", "alpha_errors_m", "on_time_s", *PLANT_NAMES]


def confusion(analytic: np.ndarray, empirical: np.ndarray) -> dict[str, float]:
    """Counts and rates of analytic (admissible) against empirical (stable) verdicts."""
    an = np.asarray(analytic, bool)
    em = np.asarray(empirical, bool)
    n = len(an)
    c = {"admissible & stable": int(np.sum(an & em)), "admissible & not stable": int(np.sum(an & ~em)),
         "not admissible & stable": int(np.sum(~an & em)), "not admissible & not stable": int(np.sum(~an & ~em))}
    c["n"] = n
    c["soundness violation rate"] = c["admissible & not stable"] / max(1, int(an.sum()))
    c["certified fraction of stable"] = c["admissible & stable"] / max(1, int(em.sum()))
    return c


def evaluate(df: pd.DataFrame, th: Thresholds = Thresholds()) -> pd.DataFrame:
    """Rows with empirical classes and analytic verdicts (runs without an alpha point dropped)."""
    out = classify(df, th)
    av = analytic_verdicts(out)
    for k, v in av.items():
        out[k] = v
    return out[out["has_alpha"]].copy()


def lowest_stable(ev: pd.DataFrame) -> pd.DataFrame:
    """Per (E0, Z_ref, b): the lowest empirically stable U_switch (above which every simulated
    U_switch is stable) against the analytic lowest admissible U_switch of each variant."""
    rows = []
    for (e0, z, b), g in ev.groupby(["e0_m", "z_ref_m", "b_n"]):
        g = g.sort_values("u_switch_v")
        u = g["u_switch_v"].to_numpy()
        st = g["stable"].to_numpy(bool)
        # lowest U from which all higher simulated U are stable
        ok_above = np.flip(np.cumprod(np.flip(st))).astype(bool)
        u_emp = float(u[ok_above][0]) if ok_above.any() else np.nan
        first = g.iloc[[0]]
        rec = {"e0_m": e0, "z_ref_m": z, "b_n": b, "lowest_stable_u_v": u_emp,
               "any_stable": bool(st.any())}
        for v in bounds.VARIANTS:
            val = bounds.min_admissible_u_switch_v(abs(e0), b, float(first["a_m"].iloc[0]),
                                                   float(mission_depth_m(first)[0]), p=plant_of(first), variant=v)
            rec[f"lowest_admissible_{v}_v"] = float(np.asarray(val).ravel()[0])
        rows.append(rec)
    return pd.DataFrame(rows)


def return_map_figure(ev: pd.DataFrame, path: Path) -> Path:
    from .classify import alpha_matrix
    from .plots import _pyplot

    plt = _pyplot()
    al = alpha_matrix(ev["alpha_errors_m"])
    x, y = al[:, :-1].ravel(), al[:, 1:].ravel()
    ok = np.isfinite(x) & np.isfinite(y)
    fig, ax = plt.subplots(figsize=(6, 5.5), constrained_layout=True)
    ax.hexbin(x[ok], y[ok], gridsize=60, bins="log", cmap="viridis", mincnt=1)
    hi = float(np.nanmax(np.r_[x[ok], y[ok], 1.0]))
    ax.plot([0, hi], [0, hi], "k--", lw=1, label="identity |E(α_k+1)| = |E(α_k)|")
    ax.set_xlabel("|E(α_k)| [m]")
    ax.set_ylabel("|E(α_k+1)| [m]")
    ax.set_title("Empirical return map of the α points (log count)", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def report(dataset: str | Path, out_dir: str | Path | None = None, th: Thresholds = Thresholds()) -> Path:
    """Write ``compare.md`` and its figures next to the dataset (or into ``out_dir``)."""
    from .maps import map_figure
    from .store import load, read_manifest

    dataset = Path(dataset)
    out_dir = Path(out_dir) if out_dir is not None else dataset / "compare"
    out_dir.mkdir(parents=True, exist_ok=True)
    df = load(dataset)
    df = df[[c for c in COLUMNS if c in df.columns]]
    ev = evaluate(df, th)
    name = (read_manifest(dataset) or {}).get("experiment", dataset.name)
    lines = [f"# Analytic bounds against simulation: `{name}`", "",
             f"{len(df)} simulated runs; {len(ev)} start outside the dead band (|E0| > a) and are compared "
             f"(E_α = |E0|, Z_max = deepest of start and reference + a, each run's own b, a and plant).", "",
             f"Empirical classes: stable = bounded (not diverged, cycle amplitude ≤ {th.max_amplitude_m:g} m) and "
             f"contracting (|E(α_k+1)| ≤ |E(α_k)| + {th.contract_tol_m:g} m while |E(α_k)| > {th.band_factor:g}·a).", "",
             f"- diverged: {int(ev['diverged'].sum())}, bounded: {int(ev['bounded'].sum())}, "
             f"contracting: {int(ev['contracting'].sum())}, stable: {int(ev['stable'].sum())}", ""]
    for v in bounds.VARIANTS:
        c = confusion(ev[f"admissible_{v}"].to_numpy() == 1.0, ev["stable"].to_numpy())
        lines += [f"## Variant `{v}`", "", "| | empirically stable | not stable |", "|---|---:|---:|",
                  f"| admissible | {c['admissible & stable']} | {c['admissible & not stable']} |",
                  f"| not admissible | {c['not admissible & stable']} | {c['not admissible & not stable']} |", "",
                  f"- soundness violations (admissible but not stable): **{c['admissible & not stable']}** "
                  f"({100 * c['soundness violation rate']:.2f} % of admissible runs)",
                  f"- fraction of the empirically stable runs that the bound certifies: "
                  f"**{100 * c['certified fraction of stable']:.1f} %**", ""]
        viol = ev[(ev[f"admissible_{v}"] == 1.0) & ~ev["stable"]]
        if len(viol):
            cols = ["run_id", "u_switch_v", "e0_m", "z_ref_m", "b_n", "diverged", "cycle_amplitude_m", "contracting"]
            lines += [f"Violations (first 20 of {len(viol)}; all in `violations_{v}.csv`):", "",
                      _table(viol.head(20)[cols]), ""]
            viol[cols].to_csv(out_dir / f"violations_{v}.csv", index=False)
    low = lowest_stable(ev)
    if len(low):
        ratio = low["lowest_admissible_paper_v"] / low["lowest_stable_u_v"]
        lines += ["## Conservatism", "",
                  "Lowest empirically stable U_switch (every higher simulated U_switch stable) against the lowest "
                  "admissible U_switch of the bounds, per (E0, Z_ref, b):", "",
                  f"- lowest stable U_switch: median {np.nanmedian(low['lowest_stable_u_v']):.2f} V, "
                  f"range {np.nanmin(low['lowest_stable_u_v']):.2f} to {np.nanmax(low['lowest_stable_u_v']):.2f} V",
                  f"- paper bound's lowest admissible U_switch: median {np.nanmedian(low['lowest_admissible_paper_v']):.2f} V "
                  f"(median {np.nanmedian(ratio):.1f}x the empirical one)",
                  f"- consistent bound: admissible below the battery for "
                  f"{int(np.sum(low['lowest_admissible_consistent_v'] <= 14.8))} of {len(low)} settings", "",
                  "Per Z_ref (median over E0 and b):", "",
                  _table(low.groupby("z_ref_m")[["lowest_stable_u_v", "lowest_admissible_paper_v"]].median().reset_index()),
                  ""]
        low.to_csv(out_dir / "lowest_stable.csv", index=False)
    rm = return_map_figure(ev, out_dir / "return_map.png")
    lines += ["## Return map", "", f"![return map]({rm.name})", ""]
    try:
        facet = next((f for f in ("z_ref_m", "b_n") if df[f].nunique() > 1), None)
        mp = map_figure(dataset, x="u_switch_v", y="e0_m", facet=facet, metric="stable",
                        out=out_dir / "stable_map.png", df=df, th=th)
        lines += ["## Stability map", "", f"![stable map]({mp.name})", ""]
    except ValueError:
        pass
    path = out_dir / "compare.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    out = ["| " + " | ".join(cols) + " |", "|" + "---:|" * len(cols)]
    for _, r in df.iterrows():
        out.append("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(out)
