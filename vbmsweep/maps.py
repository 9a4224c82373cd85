"""Maps of sweep datasets (matplotlib only here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import bounds
from .params import BATTERY_V
from .plots import _pyplot


def _levels(df, name):
    return np.sort(df[name].unique()) if name in df else np.array([np.nan])


def overview_figure(dataset: str | Path, path: str | Path):
    """Cycle amplitude over (U_switch, E0), one panel per (b, Z_ref), diverged runs in black, with
    the paper's lowest admissible U_switch at E_alpha = |E0| (paper variant; the consistent variant
    admits nothing below the battery) and the battery line.  Returns the path, or None when the
    dataset does not sweep both u_switch_v and e0_m."""
    from .store import load

    cols = ["u_switch_v", "e0_m", "z_ref_m", "b_n", "a_m", "diverged", "cycle_amplitude_m"]
    df = load(dataset, columns=cols)
    if df["u_switch_v"].nunique() < 2 or df["e0_m"].nunique() < 2:
        return None
    plt = _pyplot()
    from matplotlib.colors import LogNorm

    bs, zs = _levels(df, "b_n"), _levels(df, "z_ref_m")
    fig, axes = plt.subplots(len(bs), len(zs), figsize=(4.2 * len(zs) + 1.2, 3.4 * len(bs) + 0.8),
                             squeeze=False, constrained_layout=True)
    us, es = np.sort(df["u_switch_v"].unique()), np.sort(df["e0_m"].unique())
    bounded = df.loc[~df["diverged"], "cycle_amplitude_m"]
    norm = LogNorm(vmin=1e-2, vmax=max(1.0, float(bounded.max()) if len(bounded) else 1.0))
    im = None
    for i, b in enumerate(bs):
        for j, z in enumerate(zs):
            ax = axes[i, j]
            sub = df[(df["b_n"] == b) & (df["z_ref_m"] == z)]
            # aggregate over any other inputs: the worst (largest) amplitude, diverged if any run diverged
            g = sub.groupby(["e0_m", "u_switch_v"]).agg(amp=("cycle_amplitude_m", "max"), div=("diverged", "any"))
            amp = g["amp"].unstack().reindex(index=es, columns=us).to_numpy()
            div = g["div"].unstack().reindex(index=es, columns=us).to_numpy().astype(bool)
            shown = np.where(div, np.nan, np.clip(amp, 1e-2, None))
            im = ax.pcolormesh(_edges(us), _edges(es), shown, norm=norm, cmap="viridis", shading="flat")
            ax.pcolormesh(_edges(us), _edges(es), np.where(div, 1.0, np.nan), cmap="gray_r", vmin=0, vmax=1,
                          shading="flat")
            e_abs = np.linspace(max(1e-3, np.min(np.abs(es[es != 0])) if np.any(es != 0) else 0.1), np.max(np.abs(es)), 100)
            u_min = bounds.min_admissible_u_switch_v(e_abs, b, float(sub["a_m"].iloc[0]), z_max_m=100.0)
            for sgn in (1, -1):
                ax.plot(u_min, sgn * e_abs, color="w", lw=1.6, ls="--")
            ax.axvline(BATTERY_V, color="m", lw=1.2)
            ax.set_title(f"b = {b:g} N, Z_ref = {z:g} m", fontsize=9)
            ax.set_xlabel("U_switch [V]")
            ax.set_ylabel("E0 [m]")
    fig.colorbar(im, ax=axes, label="cycle amplitude [m] (black: diverged)")
    fig.suptitle("Empirical stability: cycle amplitude over (U_switch, E0); white dashed: paper's lowest "
                 "admissible U_switch at E_α = |E0| (Z_max = 100 m); magenta: battery", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _edges(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    if len(c) == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.concatenate([[c[0] - (mid[0] - c[0])], mid, [c[-1] + (c[-1] - mid[-1])]])


AGGREGATES = ("mean", "max", "min", "median", "any", "all")


SCALAR_ALTERNATIVES = {
    "alpha_errors_m": "alpha_e_m (E at the first alpha point), growth_3a_m, cycle_amplitude_m or limit_cycle_m",
    "peak_errors_m": "max_abs_error_m, cycle_amplitude_m or growth_3a_m",
    "exit_f_net_n": "alpha_f_net_n or growth_3b_n",
}
"""Scalar metrics that summarise each list metric (MODEL.md's empirical notions)."""


def map_figure(dataset, x: str, y: str, out, facet: str | None = None, metric: str = "stable",
               agg: str | None = None, where: dict[str, float] | None = None, df=None, th=None,
               z_max_m: float | None = None):
    """Heatmap of ``metric`` over inputs ``x`` and ``y`` (one panel per ``facet`` value), other
    inputs reduced by ``agg`` (default: mean; for ``stable`` the fraction of stable runs) after
    keeping rows equal to ``where``.  Overlays, where ``x`` is ``u_switch_v``: the analytic lowest
    admissible U_switch (both variants; E_alpha = |y| when ``y`` is ``e0_m``, else 1 m), the battery
    line, and the empirical stable/unstable boundary (the 0.5 contour of the stable fraction)."""
    from .classify import Thresholds, classify
    from .metrics import LIST_METRICS
    from .store import load

    if metric in LIST_METRICS:
        raise ValueError(f"metric '{metric}' is a list per run and has no one value to map; map a scalar "
                         f"instead: {SCALAR_ALTERNATIVES[metric]}")
    if agg is not None and agg not in AGGREGATES:
        raise ValueError(f"agg must be one of {', '.join(AGGREGATES)}")
    if df is None:
        df = load(dataset)
    for k in [x, y] + ([facet] if facet else []) + list(where or {}):
        if k not in df:
            raise ValueError(f"'{k}' is not a column of the dataset")
    for k, v in (where or {}).items():
        df = df[np.isclose(df[k].astype(float), float(v))]
    if "controller_id" in df and metric != "energy_j":
        df = df[df["controller_id"] == 0]  # the VSC's map (energy maps may compare controllers)
    if len(df) == 0:
        raise ValueError("no rows left after the filters")
    cl = classify(df, th or Thresholds())
    if metric not in cl:
        raise ValueError(f"metric '{metric}' is not a column (try stable, bounded, contracting, diverged, "
                         "cycle_amplitude_m, on_time_s, ...)")
    agg = agg or "mean"
    plt = _pyplot()
    facets = np.sort(cl[facet].unique()) if facet else [None]
    ncol = min(5, len(facets))
    nrow = -(-len(facets) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.4 * ncol + 1, 3.8 * nrow + 0.6), squeeze=False,
                             constrained_layout=True)
    for ax in axes.ravel()[len(facets):]:
        ax.set_visible(False)
    xs, ys = np.sort(cl[x].unique()), np.sort(cl[y].unique())
    vals = cl[metric].astype(float)
    vmin, vmax = float(vals.min()), float(vals.max())
    if vmin == vmax:
        vmax = vmin + 1.0
    norm = None
    pos = vals[vals > 0]
    if metric not in ("stable", "bounded", "contracting", "contracting_band", "diverged") and len(pos) and vmin >= 0 and \
            vmax / float(pos.min()) > 20:
        from matplotlib.colors import LogNorm

        norm = LogNorm(vmin=max(float(pos.min()), vmax * 1e-4), vmax=vmax)  # wide positive range: log scale
    im = None
    for ax, fv in zip(axes.ravel(), facets):
        sub = cl if fv is None else cl[cl[facet] == fv]
        grid = sub.assign(_m=sub[metric].astype(float)).groupby([y, x])["_m"].agg(
            {"any": "max", "all": "min"}.get(agg, agg)).unstack().reindex(index=ys, columns=xs)
        kw = {"norm": norm} if norm is not None else {"vmin": vmin, "vmax": vmax}
        im = ax.pcolormesh(_edges(xs), _edges(ys), grid.to_numpy(), cmap="viridis", shading="flat", **kw)
        if metric in ("stable", "bounded") and grid.shape[0] > 1 and grid.shape[1] > 1:
            ax.contour(xs, ys, np.nan_to_num(grid.to_numpy(), nan=0.0), levels=[0.5], colors="r", linewidths=1.5)
        if x == "u_switch_v":
            b = float(fv) if facet == "b_n" else float(sub["b_n"].median())
            a = float(sub["a_m"].median())
            # Z_max as in the report: the deepest of the reference and the start, plus a
            zmax = z_max_m if z_max_m is not None else float(sub["z_ref_m"].max()) + a + (
                np.maximum(0.0, -ys) if y == "e0_m" else 0.0)
            e0_fixed = float(abs(sub["e0_m"].iloc[0])) if "e0_m" in sub and sub["e0_m"].nunique() == 1 else 1.0
            e = np.abs(ys) if y == "e0_m" else np.full(len(ys), e0_fixed)
            keep = e > a if y == "e0_m" else np.ones_like(e, bool)
            if y == "a_m":  # the bound depends on a itself
                a = ys
            for v, ls in (("paper", "--"), ("consistent", ":")):
                u = bounds.min_admissible_u_switch_v(np.where(keep, e, 1.0), b, a, zmax, variant=v)
                ax.plot(np.where(keep & np.isfinite(u), u, np.nan), ys, color="w", ls=ls, lw=1.6,
                        label=f"lowest admissible ({v})")
            ax.axvline(BATTERY_V, color="m", lw=1.2, label="battery")
        ax.set_xlim(_edges(xs)[0], max(_edges(xs)[-1], BATTERY_V + 0.2) if x == "u_switch_v" else _edges(xs)[-1])
        ax.set_ylim(_edges(ys)[0], _edges(ys)[-1])
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(f"{facet} = {fv:g}" if facet else f"{metric} ({agg})", fontsize=9)
    if x == "u_switch_v":
        axes[0][0].legend(fontsize=7, loc="lower left")
    fig.colorbar(im, ax=axes, label=f"{metric} ({agg} over other inputs)")
    filt = ", ".join(f"{k} = {v:g}" for k, v in (where or {}).items())
    fig.suptitle(f"{metric} over ({x}, {y})" + (f", {filt}" if filt else "") +
                 (f"; red: empirical {metric} boundary" if metric in ("stable", "bounded") else ""), fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
