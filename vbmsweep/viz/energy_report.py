"""``energy.md`` and the Pareto figure: the VSC-versus-PID energy comparison per operating
condition (``vbmsweep energy-report``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..analysis.energy import (
    REFERENCE,
    compare_conditions,
    condition_inputs_of,
    de_tuner,
    pareto_front,
    verdict_22,
)
from ..analysis.tune import DEFAULT_BUDGET, PID_BOX
from ..sweep import store
from .plots import new_subplots, save_figure


def pareto_figure(df: pd.DataFrame, pid_runs: pd.DataFrame, drive: dict | None = None):
    """Energy against RMS error per operating condition (one panel each): the VSC family's runs and
    the PID runs the tuning evaluated, with each family's Pareto front.  ``drive`` picks the drive
    assumptions shown (default: the middle efficiency, no brake energy)."""
    drive = drive or {}
    sub, psub = _at_drive(df, drive), _at_drive(pid_runs, drive)
    conds = list(dict.fromkeys(sub["scenario"]))
    ncol = min(4, len(conds))
    nrow = -(-len(conds) // ncol)
    fig, axes = new_subplots(nrow, ncol, figsize=(4.2 * ncol, 3.6 * nrow + 0.4), squeeze=False, constrained_layout=True)
    for ax in axes.ravel()[len(conds):]:
        ax.set_visible(False)
    for ax, cond in zip(axes.ravel(), conds):
        g = sub[(sub["scenario"] == cond) & ~sub["diverged"]]
        fams = [("VSC", "C0", g[g["controller_id"] == 0])]
        if len(psub):
            p = psub[(psub["scenario"] == cond) & ~psub["diverged"]]
            fams.append(("PID (F_net feedback)", "C3", p[p["pid_family"] == "pid"]))
            fams.append(("plain PID", "C2", p[p["pid_family"] == "plain_pid"]))
        for name, col, s in fams:
            if not len(s):
                continue
            e = np.maximum(s["energy_j"].to_numpy(float), 1e-1)
            r = s["rms_error_m"].to_numpy(float)
            ax.scatter(r, e, s=5, color=col, alpha=0.25)
            f = pareto_front(r, e)
            ax.step(r[f], e[f], where="post", color=col, lw=1.8, label=f"{name} front")
        ax.set_yscale("log")
        ax.set_xlim(0, max(2.0, 2.5 * float(g.loc[g["controller_id"] == 0, "rms_error_m"].max())))
        ax.set_xlabel("RMS depth error [m]")
        ax.set_ylabel("energy [J per hour]")
        n_div = int(sub.loc[sub["scenario"] == cond, "diverged"].sum()) + (
            int(psub.loc[psub["scenario"] == cond, "diverged"].sum()) if len(psub) else 0)
        ax.set_title(cond + (f" ({n_div} diverged run{'s' if n_div > 1 else ''} not drawn)" if n_div else ""), fontsize=9)
        ax.legend(fontsize=7)
    shown = ", ".join(f"{k} = {v:g}" for k, v in drive.items())
    fig.suptitle("Energy-tracking trade-off per operating condition: runs (dots) and Pareto fronts"
                 + (f" ({shown})" if shown else ""), fontsize=10)
    return fig


def _at_drive(df: pd.DataFrame, drive: dict) -> pd.DataFrame:
    """The rows of ``df`` at the drive assumptions ``drive`` (column -> value; a column ``df``
    lacks does not select)."""
    sel = np.ones(len(df), bool)
    for k, v in drive.items():
        if k in df:
            sel &= np.isclose(df[k].to_numpy(float), v)
    return df[sel]


def _f(x, fmt=".1f"):
    return "–" if not np.isfinite(x) else format(x, fmt)


def report(dataset: str | Path, out_dir: str | Path | None = None, reference: dict[str, float] = REFERENCE,
           tune: str = "de", budget: int = DEFAULT_BUDGET, seed: int = 0, progress: bool = False,
           fairness: bool = True) -> Path:
    """Write ``energy.md``, ``energy_conditions.csv``, ``pid_runs.parquet`` (every PID run the
    tuning evaluated), ``pareto.png``, ``mechanism.csv``, ``start_energy.csv`` and (``fairness``,
    with ``tune = "de"``) ``fairness.csv``.  ``tune``: ``de`` (differential evolution, ``budget``
    runs per tuning) or ``grid`` (the sweep's own PID runs).  ``progress``: a bar of the tunings
    on stderr."""
    from ..analysis.energy import GROUP_KEYS
    from ..sweep.progress import bar
    from ..sweep.store import load, read_manifest

    dataset = Path(dataset)
    out_dir = Path(out_dir) if out_dir else dataset / "energy"
    df = load(dataset)  # first: nothing is created beside a folder that is not a dataset
    out_dir.mkdir(parents=True, exist_ok=True)
    if not (df["controller_id"] == 0).any():
        raise ValueError("the dataset needs VSC runs (controller_id 0) under each condition")
    for k, d in (("drive_efficiency", None), ("brake_release_j", 0.0)):
        if k not in df:
            df[k] = d if d is not None else np.nan
    observer = False
    exp_file = dataset / "experiment.toml"
    if exp_file.exists():
        from ..sweep.config import parse

        observer = parse(exp_file.read_text()).use_observer
    if tune == "de":
        tuner = de_tuner(budget=budget, seed=seed, observer=observer, grid=df[df["controller_id"] == 1])
    elif tune == "grid":
        if not (df["controller_id"] == 1).any():
            raise ValueError("tune = grid needs PID runs (controller_id 1) in the dataset")
        tuner = None
    else:
        raise ValueError(f"tune must be 'de' or 'grid', got {tune!r}")
    runs: list[pd.DataFrame] = []
    n_tunings = 2 * df.groupby([k for k in GROUP_KEYS if k in df], sort=False).ngroups if tuner else 0
    with bar(n_tunings, "tune PID", progress and tuner is not None, unit="tunings") as b:
        def counted(*args, tuner=tuner):
            out = tuner(*args)
            b.update()
            return out

        table = compare_conditions(df, reference, counted if tuner else None, runs_out=runs)
    pid_runs = pd.concat(runs, ignore_index=True) if runs else pd.DataFrame()
    store.write_text_atomic(out_dir / "energy_conditions.csv", table.to_csv(index=False))
    if len(pid_runs):
        from ..engine.metrics import LIST_METRICS

        store.write_parquet_atomic(pid_runs.drop(columns=[c for c in LIST_METRICS if c in pid_runs]), out_dir / "pid_runs.parquet")
    etas = sorted(df["drive_efficiency"].dropna().unique())
    drive = {"drive_efficiency": etas[len(etas) // 2]} if etas else {}
    drive["brake_release_j"] = float(df["brake_release_j"].min())
    fig = out_dir / "pareto.png"
    save_figure(pareto_figure(df, pid_runs, drive), fig)
    name = (read_manifest(dataset) or {}).get("experiment", dataset.name)
    lines = [f"# VSC against tuned PID-based controllers: `{name}`", "",
             f"Reference VSC: {', '.join(f'{k} = {v:g}' for k, v in reference.items())}. Per condition (scenario × drive "
             "efficiency × brake-release energy) the PID is tuned "
             + ("by differential evolution on the batched engine (box: "
                + ", ".join(f"{k} {lo:g}–{hi:g}" for k, (lo, hi) in PID_BOX.items())
                + f"; {budget} runs per tuning, started from the best run of the sweep's PID grid where one is feasible)"
                if tune == "de" else "by the sweep's own PID grid")
             + ": the lowest-energy PID that does not diverge and tracks at least as well (RMS depth error at most the "
             "reference VSC's). *Plain PID*: the same without F_net feedback (kf = 0)."
             + (" Every controller uses the disturbance observer and the experiment's depth sensor." if observer else ""),
             "", "| condition | η | brake [J] | VSC energy [J] | VSC RMS [m] | VSC releases | tuned PID [J] | PID RMS [m] "
             "| VSC/PID | tuned plain PID [J] | VSC/plain PID | tuned PID gains |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for _, r in table.iterrows():
        lines.append(f"| {r['condition']} | {r.get('drive_efficiency', np.nan):g} | {r.get('brake_release_j', 0.0):g} | "
                     f"{r['vsc_energy_j']:.1f} | {r['vsc_rms_error_m']:.3f} | {int(r['vsc_brake_releases'])} | "
                     f"{_f(r['pid_energy_j'])} | {_f(r['pid_rms_error_m'], '.3f')} | {_f(r['ratio_vsc_over_pid'], '.2f')} | "
                     f"{_f(r['plain_pid_energy_j'])} | {_f(r['ratio_vsc_over_plain_pid'], '.2f')} | {r['pid_gains']} |")
    lines += ["", "Per drive assumption (geometric means over the conditions with a feasible PID), against the group's "
              "\"22 % less than the best PID-based controller\" (reproduced: a saving of 12–32 %; exceeded: more; "
              "contradicted: less, or the VSC uses more):", "",
              "| η | brake [J] | VSC/PID | verdict | VSC/plain PID | verdict | best VSC/PID |", "|---:|---:|---:|---|---:|---|---:|"]
    dkeys = [k for k in ("drive_efficiency", "brake_release_j") if k in table]
    for key, g in table.groupby(dkeys, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        gm = {c: _gmean(g[c]) for c in ("ratio_vsc_over_pid", "ratio_vsc_over_plain_pid")}
        best = _gmean(g["vsc_best_energy_j"] / g["pid_energy_j"])
        lines.append(f"| {key[0]:g} | {key[1] if len(key) > 1 else 0:g} | {_f(gm['ratio_vsc_over_pid'], '.2f')} | "
                     f"{verdict_22(gm['ratio_vsc_over_pid'])} | {_f(gm['ratio_vsc_over_plain_pid'], '.2f')} | "
                     f"{verdict_22(gm['ratio_vsc_over_plain_pid'])} | {_f(best, '.2f')} |")
    edges = table["pid_gains"].str.contains("box edge").sum() + table["plain_pid_gains"].str.contains("box edge").sum()
    lines += ["", f"- tuned optima on the upper edge of the box: {int(edges)} of {2 * len(table)}",
              f"- reference VSC brake releases per hour: median {np.median(table['vsc_brake_releases']):.0f}; tuned PID: "
              f"median {np.nanmedian(table['pid_brake_releases']):.0f}",
              "", f"![Pareto fronts]({fig.name})", ""]
    at_drive = _at_drive(table, drive)
    mech_lines, mech = _mechanism_lines(at_drive, reference, drive, out_dir)
    lines += mech_lines + _start_energy_lines(mech, out_dir)
    if fairness and tune == "de":
        lines += _fairness_lines(at_drive, reference, drive, budget, seed, observer, out_dir, progress)
    path = out_dir / "energy.md"
    store.write_text_atomic(path, "\n".join(lines) + "\n")
    return path


def _mechanism_lines(table: pd.DataFrame, reference: dict, drive: dict, out_dir: Path) -> list[str]:
    """The mechanism, measured: per scenario of ``table`` (its rows at ``drive``, the middle drive
    efficiency and the lowest brake energy), the reference VSC and the tuned PID with F_net
    feedback re-run with their trajectories (:func:`vbmsweep.analysis.energy.mechanism`); also
    written to ``mechanism.csv``."""
    from ..analysis.energy import TUNED, mechanism

    rows = []
    for _, r in table.iterrows():
        inputs = condition_inputs_of(r)
        for who, extra in (("VSC", {**reference, "controller_id": 0.0}),
                           ("tuned PID", {"controller_id": 1.0, **{k: r[f"pid_{k}"] for k in TUNED}})):
            if who == "tuned PID" and not r.get("pid_feasible", False):
                continue
            rows.append({"condition": r["condition"], "controller": who, **mechanism({**inputs, **extra})})
    if not rows:
        return [], pd.DataFrame()
    mech = pd.DataFrame(rows)
    store.write_text_atomic(out_dir / "mechanism.csv", mech.to_csv(index=False))
    lines = ["## How each spends its energy", "",
             f"Per scenario at η = {drive.get('drive_efficiency', float('nan')):g} and {drive.get('brake_release_j', 0):g} J "
             "per brake release: the reference VSC and the tuned PID with F_net feedback, re-run with their "
             "trajectories (`mechanism.csv`). A release is a stretch with U ≠ 0; the stroke is the piston's total "
             "travel, Σ|ΔF|/(ρg).", "",
             "| condition | controller | releases per hour | motor starts per hour | median release [s] "
             "| time with \\|E\\| > a | stroke [cm³/h] | hydraulic work [J] | energy [J] |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for _, m in mech.iterrows():
        lines.append(f"| {m['condition']} | {m['controller']} | {m['releases_per_h']:.0f} | {m['motor_starts_per_h']:.0f} | "
                     f"{m['pulse_median_s']:.1f} | {m['share_outside_band']:.0%} | {m['stroke_cm3_per_h']:.0f} | "
                     f"{m['hydraulic_work_j']:.1f} | {m['energy_j']:.1f} |")
    return lines + [""], mech


def _start_energy_lines(mech: pd.DataFrame, out_dir: Path) -> list[str]:
    """The sensitivity to an energy per motor start (:func:`vbmsweep.analysis.energy.start_energy_sensitivity`),
    also written to ``start_energy.csv``."""
    from ..analysis.energy import start_energy_sensitivity

    if not len(mech):
        return []
    sens = start_energy_sensitivity(mech)
    store.write_text_atomic(out_dir / "start_energy.csv", sens.to_csv(index=False))
    xs = [c for c in sens.columns if c.startswith("ratio_at_")]
    lines = ["## An energy per motor start", "",
             "A motor start (U becomes non-zero from 0, or reverses without braking) costs x J more, at the gains "
             "of the mechanism table: VSC / tuned PID = (E_VSC + x·n_VSC) / (E_PID + x·n_PID), exact for those gains "
             "(the trajectory does not depend on x); the main table re-tunes per brake-release energy instead "
             "(`start_energy.csv`).", "",
             "| condition | VSC starts/h | PID starts/h | " + " | ".join(f"x = {c[9:-2]} J" for c in xs)
             + " | x → ∞ | break-even x [J] |", "|---|---:|---:|" + "---:|" * (len(xs) + 2)]
    for _, r in sens.iterrows():
        lines.append(f"| {r['condition']} | {r['vsc_motor_starts_per_h']:.0f} | {r['pid_motor_starts_per_h']:.0f} | "
                     + " | ".join(_f(r[c], ".2f") for c in xs)
                     + f" | {_f(r['ratio_limit'], '.2f')} | {_f(r['break_even_j'], '.1f') if np.isfinite(r['break_even_j']) else 'none'} |")
    return lines + [""]


def _fairness_lines(table, reference, drive, budget, seed, observer, out_dir: Path, progress: bool) -> list[str]:
    """The fairness variants (:func:`vbmsweep.analysis.energy.fairness`) per scenario of ``table``
    (its rows at the mechanism's drive assumption ``drive``), also written to ``fairness.csv``."""
    from ..analysis.energy import FAIR_SENSOR, OFF_TRIM_N, fairness
    from ..sweep.progress import bar

    n = len(table) * (3 if observer else 5)
    with bar(n, "fairness", progress, unit="tunings") as b:
        fair = fairness(table, reference, budget=budget, seed=seed, observer=observer, progress=b.update)
    store.write_text_atomic(out_dir / "fairness.csv", fair.to_csv(index=False))
    lines = ["## Fairness variants", "",
             f"Per scenario at η = {drive.get('drive_efficiency', float('nan')):g} and {drive.get('brake_release_j', 0):g} J "
             f"per brake release, each tuning by the same optimiser and budget ({budget} runs) at the VSC's tolerance "
             "(`fairness.csv`): *as tuned* is the main table; "
             + ("" if observer else "*PID measured, VSC exact*: the PIDs see only the disturbance observer's V and F_net and "
                f"a depth sensor with {FAIR_SENSOR['depth_noise_m'] * 1e3:g} mm noise and "
                f"{FAIR_SENSOR['depth_quant_m'] * 1e3:g} mm resolution, the VSC the true state; ")
             + "*VSC tuned the same way*: the VSC's U_switch, a and b tuned like the PID; "
             f"*start off trim*: a constant {OFF_TRIM_N:g} N acts from t = 0 (neutral start), so no controller starts "
             "in an equilibrium.", "",
             "| condition | variant | VSC [J] | VSC RMS [m] | VSC setting | tuned PID [J] | VSC/PID | tuned plain PID [J] "
             "| VSC/plain PID |", "|---|---|---:|---:|---|---:|---:|---:|---:|"]
    for _, r in fair.iterrows():
        lines.append(f"| {r['condition']} | {r['variant']} | {_f(r['vsc_energy_j'])} | {_f(r['vsc_rms_error_m'], '.3f')} | "
                     f"{r['vsc_setting']} | {_f(r['pid_energy_j'])} | {_f(r['ratio_vsc_over_pid'], '.2f')} | "
                     f"{_f(r['plain_pid_energy_j'])} | {_f(r['ratio_vsc_over_plain_pid'], '.2f')} |")
    lines += ["", "Geometric means over the scenarios:", "", "| variant | VSC/PID | VSC/plain PID |", "|---|---:|---:|"]
    for v, g in fair.groupby("variant", sort=False):
        lines.append(f"| {v} | {_f(_gmean(g['ratio_vsc_over_pid']), '.2f')} | {_f(_gmean(g['ratio_vsc_over_plain_pid']), '.2f')} |")
    return lines + [""]


def _gmean(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x) & (x > 0)]
    return float(np.exp(np.mean(np.log(x)))) if len(x) else np.nan
