"""The VSC-versus-PID energy comparison (``vbmsweep energy-report``).

Per operating condition (scenario): the reference VSC is the run at the reference setting
(default U_switch = 14 V, a = 0.5 m, b = 0.035 N); its RMS depth error is the tracking tolerance.
The PID is tuned by the sweep itself: among the PID runs of that condition that did not diverge
and track at least as well (``rms_error_m`` <= the reference's), the one with the lowest
``energy_j``.  The report gives energy per condition, the VSC/PID energy ratio and its mean, the
tracking cost, and the energy-tracking Pareto fronts of both families.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

REFERENCE = {"u_switch_v": 14.0, "a_m": 0.5, "b_n": 0.035}
CLAIMED_SAVING = 0.22  # Sensors 2024, 24(17), 5771: 22 % less energy than the next best PID


def pareto_front(rms: np.ndarray, energy: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated points (lower RMS error and lower energy are better), sorted by RMS."""
    order = np.lexsort((energy, rms))
    front, best = [], np.inf
    for i in order:
        if energy[i] < best:
            front.append(i)
            best = energy[i]
    return np.array(front, dtype=int)


def compare_conditions(df: pd.DataFrame, reference: dict[str, float] = REFERENCE) -> pd.DataFrame:
    """One row per condition: reference VSC, tuned PID, their energies and tracking."""
    rows = []
    for cond, g in df.groupby("scenario", sort=False):
        vsc = g[g["controller_id"] == 0]
        pid = g[(g["controller_id"] == 1) & ~g["diverged"]]
        sel = np.ones(len(vsc), bool)
        for k, v in reference.items():
            sel &= np.isclose(vsc[k].to_numpy(float), v)
        if not sel.any():
            raise ValueError(f"condition {cond!r}: no VSC run at the reference setting {reference}")
        ref = vsc[sel].iloc[0]
        ok = pid[pid["rms_error_m"] <= ref["rms_error_m"]]
        rec = {"condition": cond, "vsc_energy_j": ref["energy_j"], "vsc_rms_error_m": ref["rms_error_m"],
               "vsc_on_time_s": ref["on_time_s"], "pid_feasible": len(ok), "pid_total": len(pid)}
        vsc_ok = vsc[~vsc["diverged"] & (vsc["rms_error_m"] <= ref["rms_error_m"])]
        rec["vsc_best_energy_j"] = float(vsc_ok["energy_j"].min())
        plain = ok[ok["pid_kf"] == 0]
        rec["plain_pid_energy_j"] = float(plain["energy_j"].min()) if len(plain) else np.nan
        rec["ratio_vsc_over_plain_pid"] = (ref["energy_j"] / rec["plain_pid_energy_j"]
                                           if len(plain) and rec["plain_pid_energy_j"] > 0 else np.nan)
        if len(ok):
            best = ok.loc[ok["energy_j"].idxmin()]
            rec.update(pid_energy_j=best["energy_j"], pid_rms_error_m=best["rms_error_m"], pid_on_time_s=best["on_time_s"],
                       pid_gains=f"kp {best['pid_kp']:g}, ki {best['pid_ki']:g}, kd {best['pid_kd']:g}, "
                                 f"kf {best['pid_kf']:g}, brake < {best['pid_u_min_v']:g} V")
            rec["ratio_vsc_over_pid"] = ref["energy_j"] / best["energy_j"] if best["energy_j"] > 0 else np.inf
        else:
            rec.update(pid_energy_j=np.nan, pid_rms_error_m=np.nan, pid_on_time_s=np.nan, pid_gains="none feasible",
                       ratio_vsc_over_pid=np.nan)
        tightest = pid.loc[pid["rms_error_m"].idxmin()] if len(pid) else None
        rec["pid_best_rms_error_m"] = np.nan if tightest is None else tightest["rms_error_m"]
        rec["pid_best_rms_energy_j"] = np.nan if tightest is None else tightest["energy_j"]
        rows.append(rec)
    return pd.DataFrame(rows)


def pareto_figure(df: pd.DataFrame, path: Path) -> Path:
    from .plots import _pyplot

    plt = _pyplot()
    conds = list(dict.fromkeys(df["scenario"]))
    ncol = min(4, len(conds))
    nrow = -(-len(conds) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.6 * nrow), squeeze=False, constrained_layout=True)
    for ax in axes.ravel()[len(conds):]:
        ax.set_visible(False)
    for ax, cond in zip(axes.ravel(), conds):
        g = df[(df["scenario"] == cond) & ~df["diverged"]]
        for cid, name, col in ((0, "VSC", "C0"), (1, "PID", "C3")):
            s = g[g["controller_id"] == cid]
            e = np.maximum(s["energy_j"].to_numpy(float), 1e-1)
            r = s["rms_error_m"].to_numpy(float)
            ax.scatter(r, e, s=6, color=col, alpha=0.35)
            f = pareto_front(r, e)
            ax.step(r[f], e[f], where="post", color=col, lw=1.8, label=f"{name} front")
        ax.set_yscale("log")
        ax.set_xlim(0, max(2.0, 2.5 * float(g.loc[g["controller_id"] == 0, "rms_error_m"].max())))
        ax.set_xlabel("RMS depth error [m]")
        ax.set_ylabel("energy [J per hour]")
        ax.set_title(cond, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("Energy-tracking trade-off: every run (dots) and each family's Pareto front", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def report(dataset: str | Path, out_dir: str | Path | None = None, reference: dict[str, float] = REFERENCE) -> Path:
    """Write ``energy.md``, ``energy_conditions.csv`` and ``pareto.png``."""
    from .store import load

    dataset = Path(dataset)
    out_dir = Path(out_dir) if out_dir else dataset / "energy"
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = ["scenario", "controller_id", "u_switch_v", "a_m", "b_n", "pid_kp", "pid_ki", "pid_kd", "pid_kf",
            "pid_u_min_v", "diverged", "rms_error_m", "energy_j", "on_time_s", "volt_seconds", "brake_releases"]
    df = load(dataset, columns=cols)
    if set(df["controller_id"].unique()) != {0.0, 1.0}:
        raise ValueError("the dataset needs both VSC (controller_id 0) and PID (controller_id 1) runs")
    table = compare_conditions(df, reference)
    table.to_csv(out_dir / "energy_conditions.csv", index=False)
    fig = pareto_figure(df, out_dir / "pareto.png")
    ratios = table["ratio_vsc_over_pid"].to_numpy(float)
    fin = ratios[np.isfinite(ratios)]
    mean_ratio = float(np.mean(fin)) if len(fin) else np.nan
    holds = table[np.isfinite(ratios) & (ratios <= 1 - CLAIMED_SAVING)]["condition"].tolist()
    lines = [f"# VSC against tuned PID-based controllers: `{dataset.name}`", "",
             f"Reference VSC: {', '.join(f'{k} = {v:g}' for k, v in reference.items())}. Tuned PID per condition: the "
             f"lowest-energy PID run (of {int(table['pid_total'].max())}) that did not diverge and whose RMS depth error "
             "is at most the reference VSC's.", "",
             "| condition | VSC energy [J] | VSC RMS [m] | tuned PID energy [J] | PID RMS [m] | VSC/PID | "
             "tuned plain PID (kf = 0) [J] | VSC/plain PID | feasible PIDs | tuned PID gains |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for _, r in table.iterrows():
        lines.append(f"| {r['condition']} | {r['vsc_energy_j']:.1f} | {r['vsc_rms_error_m']:.3f} | {r['pid_energy_j']:.1f} | "
                     f"{r['pid_rms_error_m']:.3f} | {r['ratio_vsc_over_pid']:.2f} | {r['plain_pid_energy_j']:.1f} | "
                     f"{r['ratio_vsc_over_plain_pid']:.2f} | {r['pid_feasible']} | {r['pid_gains']} |")
    lines += ["", f"- **mean VSC/PID energy ratio over the {len(fin)} conditions with a feasible PID: {mean_ratio:.2f}** "
                  f"(the group's claim is about 0.78, i.e. 22 % less); geometric mean {float(np.exp(np.mean(np.log(fin)))):.2f}"
              if len(fin) else "- no condition has a feasible PID",
              f"- conditions where the VSC saves at least 22 % against the tuned PID: {', '.join(holds) if holds else 'none'}",
              f"- against the tuned plain PID (no F_net feedback): mean ratio "
              f"{float(np.nanmean(table['ratio_vsc_over_plain_pid'])):.2f}; VSC saves at least 22 % in "
              f"{int(np.sum(table['ratio_vsc_over_plain_pid'] <= 1 - CLAIMED_SAVING))} of {len(table)} conditions",
              f"- the VSC family's own best setting at the same tolerance: mean ratio (best VSC)/(tuned PID) "
              f"{float(np.nanmean(table['vsc_best_energy_j'] / table['pid_energy_j'])):.2f}, "
              f"(best VSC)/(tuned plain PID) {float(np.nanmean(table['vsc_best_energy_j'] / table['plain_pid_energy_j'])):.2f}",
              f"- tracking: the tightest PID of each condition reaches a median RMS error of "
              f"{np.nanmedian(table['pid_best_rms_error_m']):.3f} m against the reference VSC's "
              f"{np.nanmedian(table['vsc_rms_error_m']):.3f} m, at a median {np.nanmedian(table['pid_best_rms_energy_j']):.0f} J",
              "", f"![Pareto fronts]({fig.name})", ""]
    path = out_dir / "energy.md"
    path.write_text("\n".join(lines) + "\n")
    return path
