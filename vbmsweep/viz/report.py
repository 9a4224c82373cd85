"""``vbmsweep report PATH``: one Markdown page per dataset (``PATH/report.md``) with what was swept,
the theorem's headline per variant of the bounds, the worst counter-examples with the line that
reproduces each, an energy summary where the dataset has one, and the maps as relative links."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis import theorem

REPORT_FILE = "report.md"
CONFIRM_SAMPLE_HINT = 50_000
"""From this many covered runs on, the report suggests re-checking a seeded sample of them in
continuous time (about 10 ms per run-hour and core, twice for the uncertainty)."""
AUTO_REPORT_MAX_RUNS = 100_000
"""``vbmsweep run`` writes the report itself up to this many runs (``vbmsweep report`` takes about 24 s per
10^6 runs on 2 cores)."""
INPUTS = ("u_switch_v", "e0_m", "z_ref_m", "b_n", "a_m", "f_dist_n", "ts_s", "horizon_s", "controller_id")


def swept_inputs(df: pd.DataFrame) -> list[tuple[str, int, float, float]]:
    """``(name, distinct values, min, max)`` of each input that varies in the dataset."""
    out = []
    for name in INPUTS:
        if name in df and df[name].nunique() > 1:
            x = df[name].to_numpy(float)
            out.append((name, int(df[name].nunique()), float(np.nanmin(x)), float(np.nanmax(x))))
    return out


def _energy_lines(df: pd.DataFrame) -> list[str]:
    if "energy_j" not in df:
        return []
    names = {0: "VSC", 1: "PID", 2: "PID + F_net feedback"}
    ctrl = df["controller_id"] if "controller_id" in df else pd.Series(0, index=df.index)
    per_hour = "energy_per_hour_j" in df
    lines = ["## Energy", "", "Per controller, over the runs that did not diverge (the drive model of docs/energy.md). "
             "`energy_j` is over the whole horizon, the start transient included"
             + ("; `energy_per_hour_j` is the settled cost, over the last quarter of the horizon, per hour" if per_hour
                else "") + ":", "",
             "| controller | runs | energy_j median | energy_j mean |" + (" energy_per_hour_j median |" if per_hour else "")
             + " on_time_s median | rms_error_m median |",
             "|---|---:|---:|---:|" + ("---:|" if per_hour else "") + "---:|---:|"]
    for cid, g in df[~df["diverged"].astype(bool)].groupby(ctrl):
        lines.append(f"| {names.get(int(cid), int(cid))} | {len(g)} | {g['energy_j'].median():.1f} | "
                     f"{g['energy_j'].mean():.1f} |" + (f" {g['energy_per_hour_j'].median():.1f} |" if per_hour else "")
                     + f" {g['on_time_s'].median():.1f} | {g['rms_error_m'].median():.3f} |")
    return lines + [""]


def _n(x) -> str:
    return f"{int(x):,}".replace(",", "\u202f")


def verdict_lines(rep: dict, ev, confirmed: bool) -> list[str]:
    """The report's opening: per variant of the bounds, in plain words, whether every admitted run
    is bounded, how conservative the bound is (paper variant: the lowest admissible against the
    lowest bounded U_switch per depth), and the 3(a) and 3(b) counts, confirmed ones apart from
    sampled-only ones, each with its one-sided 95 % bound.  ``confirmed``: the runs were re-checked in
    continuous time (``rep`` has their verdicts)."""
    from ..analysis.compare import lowest_bounded
    from ..analysis.theorem import clopper_pearson

    lines = ["## Verdict", ""]
    for v in theorem.VARIANTS:
        r = rep[v]
        n = int(r["covered"])
        if not n:
            lines += [f"- **{v} variant**: no run is covered (no admitted U_switch at the runs' own |E(α)| and "
                      "deepest point): the theorem says nothing about these runs.", ""]
            continue
        k = int(r["unbounded"])
        up = clopper_pearson(k, n)["upper"]
        head = (f"**boundedness holds on every covered run** (0 of {_n(n)} unbounded; rate < {up:.2g})" if k == 0 else
                f"**{_n(k)} of {_n(n)} covered runs are unbounded** (rate < {up:.2g}): the bound admits runs that diverge")
        lines.append(f"- **{v} variant**: {_n(n)} runs covered; {head}.")
        if v == "paper":
            low = lowest_bounded(ev)
            if len(low) and low["lowest_bounded_u_v"].notna().any() and low["lowest_admissible_paper_v"].notna().any():
                ratio = (low["lowest_admissible_paper_v"] / low["lowest_bounded_u_v"]).median()
                per = low.groupby("z_ref_m")[["lowest_admissible_paper_v", "lowest_bounded_u_v"]].median()
                depths = "; ".join(f"Z_ref {z:g} m: {a:.2f} V against {b:.2f} V" for z, (a, b) in per.iterrows()
                                   if np.isfinite(a) and np.isfinite(b))
                cens = int(low["lowest_bounded_censored"].sum())
                lines.append(f"  The bound is conservative by a median {ratio:.1f}× on U_switch: the lowest admissible "
                             f"U_switch against the lowest from which every higher one stays bounded ({depths})"
                             + (f"; {cens} of {len(low)} groups are bounded down to the lowest U_switch swept, where "
                                "the ratio is only a lower bound" if cens else "") + ".")
        labels = ((("3a", "3(a)′ (turning points stay within max(|E(α)|, the predicted cycle))"),
                   ("3b", "3(b)′ (band-exit forces stay within those of that cycle)")) if v == "repaired" else
                  (("3a", "3(a) (turning points do not grow)"), ("3b", "3(b) (band-exit forces do not grow)")))
        for c, label in labels:
            sampled = int(r[f"counterexamples_{c}"])
            if confirmed and "verdicts" in r:
                cnt = r["verdicts"][c]
                kc = cnt["confirmed"]
                lines.append(f"  {label}: {_n(sampled)} covered runs break it at the dataset's ts; in continuous time "
                             f"**{_n(kc)} confirmed** (rate < {clopper_pearson(kc, n)['upper']:.2g}), {_n(cnt['cleared'])} "
                             f"cleared, {_n(cnt['unresolved'])} unresolved"
                             + (f", {_n(cnt['unchecked'])} not re-simulated" if cnt["unchecked"] else "") + ".")
            else:
                lines.append(f"  {label}: {_n(sampled)} covered runs break it at the dataset's ts, **sampled only, not "
                             f"re-simulated** (a 10 Hz controller's limit cycle wanders; `vbmsweep compare` re-checks them in "
                             "continuous time).")
        lines.append("")
    return lines + ["Rates are one-sided 95 % upper bounds (exact binomial).", ""]


REPORT_STEPS = 4
"""What a report's progress bar counts: load the rows, evaluate them, draw the stability figure,
write compare/ (its confirmation, with --confirm, has bars of its own)."""


def write_report(dataset: str | Path, confirm: bool = False, max_confirm: int | None = None,
                 progress: bool = False) -> Path:
    """Write ``DATASET/report.md`` (and the figures it links: ``stability.png`` and ``compare/``).
    ``confirm`` re-checks every covered run in continuous time (:func:`vbmsweep.viz.compare_report.report`);
    without it the verdicts a ``vbmsweep compare`` stored for the same tolerances are quoted, or,
    where there are none, every counter-example as seen at the dataset's ts.  ``progress``: a bar
    of its :data:`REPORT_STEPS` steps on stderr."""
    from ..sweep.progress import bar

    with bar(REPORT_STEPS, "report", progress, unit="steps") as steps:
        return _write_report(Path(dataset), confirm, max_confirm, progress, steps)


def _write_report(dataset: Path, confirm: bool, max_confirm: int | None, progress: bool, steps) -> Path:
    from ..analysis.compare import evaluate
    from ..sweep.store import load, read_manifest, read_metadata, write_text_atomic
    from . import compare_report
    from .maps import overview_figure
    from .plots import save_figure

    scalar = INPUTS + ("diverged", "energy_j", "energy_per_hour_j", "on_time_s", "rms_error_m", "cycle_amplitude_m")
    steps.set_postfix_str("load")
    rows = load(dataset)  # every column, once
    steps.update()
    steps.set_postfix_str("evaluate")
    ev = evaluate(rows)  # the per-run table, once: the figures and the comparison only read it
    steps.update()
    df = rows[[c for c in scalar if c in rows]]
    manifest = read_manifest(dataset) or {}
    meta = read_metadata(dataset)
    name = meta.get("experiment_name", dataset.name)
    lines = [f"# `{name}`: stability and energy of the VSC", "",
             f"{len(df):,} runs; vbmsweep {meta.get('version', '?')}, code revision "
             f"`{meta.get('git_revision', '?')}`; dataset {'complete' if manifest.get('complete') else 'INCOMPLETE'}.", "",
             "## What was swept", "", "| input | values | from | to |", "|---|---:|---:|---:|"]
    lines += [f"| {n} | {k} | {lo:g} | {hi:g} |" for n, k, lo, hi in swept_inputs(df)]
    lines += ["", f"Diverged: {int(df['diverged'].sum()):,} runs ({df['diverged'].mean():.1%}).", ""]
    steps.set_postfix_str("stability figure")
    fig = overview_figure(ev)
    if fig is not None:
        save_figure(fig, dataset / "stability.png")
        lines += ["![stability](stability.png)", ""]
    steps.update()
    steps.set_postfix_str("compare")
    path_c, rep, cex = compare_report.report(dataset, dataset / "compare", confirm=confirm, max_confirm=max_confirm,
                                             df=rows, ev=ev, progress=progress)
    steps.update()
    checked = rep.get("confirmation") == "continuous-time"
    covered = max(rep[v]["covered"] for v in theorem.VARIANTS)
    lines += ["## The theorem against the runs", "",
              "A run is covered when the paper's conditions admit it (eqs. 95, 107, 113 at its own |E(α)| and deepest "
              "point, an admissible η at most the F_net rate it measured). "
              + ("Every covered run was re-checked in continuous time (the proof's own setting): `confirmed` counts "
                 "conclusions broken there by more than their numerical uncertainty." if checked else
                 "Counter-examples are as seen at the dataset's ts, **not re-simulated**: "
                 f"`vbmsweep compare {dataset}` re-checks every covered run in continuous time, and this report "
                 "then quotes its verdicts."
                 + (f" With {covered:,} covered runs, a seeded sample gives the confirmed fraction with its exact "
                    f"95 % interval at a fraction of the cost: `vbmsweep compare {dataset} --max-confirm 5000`."
                    if covered >= CONFIRM_SAMPLE_HINT else "")), "",
              "| variant | covered | 3(a) broken | 3(b) broken | unbounded | confirmed |", "|---|---:|---:|---:|---:|---:|"]
    for v in theorem.VARIANTS:
        r = rep[v]
        lines.append(f"| {v} | {r['covered']} | {r['counterexamples_3a']} | {r['counterexamples_3b']} | "
                     f"{r['unbounded']} | {r.get('confirmed', '–')} |")
    lines += ["", f"Details, confusion tables and maps: [compare/compare.md](compare/{path_c.name}).", ""]
    at = lines.index("## What was swept")
    lines[at:at] = verdict_lines(rep, ev, confirmed=checked)
    if len(cex):
        worst = cex.sort_values("growth_3a_m", ascending=False, na_position="last").head(5)
        lines += ["Largest 3(a) growths, with the line that reproduces each:", "", "```bash",
                  *[f"{r}   # growth_3a_m = {g:.3g} m" for r, g in zip(worst["reproduce"], worst["growth_3a_m"])],
                  "```", ""]
    lines += _energy_lines(df)
    images = sorted(p.name for p in (dataset / "compare").glob("*.png"))
    if images:
        lines += ["## Maps", ""] + [f"![{Path(n).stem}](compare/{n})" for n in images] + [""]
    path = dataset / REPORT_FILE
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
