"""Maps of sweep datasets (matplotlib only here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import bounds
from .params import BATTERY_V
from .plots import _pyplot, save_figure


MAX_FACETS = 12
"""The automatic figure shows at most this many panels (an even choice of values, or bins)."""
FACET_COLUMNS = 4
MAX_CELLS = 60
"""Cells per axis of a panel: an axis with more distinct values (a continuous design) is binned."""
SYMBOLS = {"u_switch_v": "U_switch", "e0_m": "E0", "z_ref_m": "Z_ref", "b_n": "b", "a_m": "a",
           "f_dist_n": "F_dist", "ts_s": "ts", "horizon_s": "horizon"}
COLOURS = {"diverged": "#d62728", "dead_band": "#bdbdbd", "bound": "white", "battery": "#e377c2"}


def _unit(name: str) -> str:
    from .params import PARAMETERS

    spec = PARAMETERS.get(name)
    return spec.unit if spec is not None else ""


def axis_label(name: str) -> str:
    """Axis label with symbol and unit from the parameter table, e.g. ``U_switch [V]``."""
    sym, unit = SYMBOLS.get(name, name), _unit(name)
    return f"{sym} [{unit}]" if unit else sym


def _cells(values: np.ndarray, n_bins: int = MAX_CELLS):
    """``(centres, edges, index of each value)``: one cell per distinct value where there are at
    most :data:`MAX_CELLS` (a grid axis), else ``n_bins`` equal bins over the range."""
    u = np.unique(values)
    if len(u) <= MAX_CELLS:
        return u, _edges(u), np.searchsorted(u, values)
    edges = np.linspace(u[0], u[-1], n_bins + 1)
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)
    return 0.5 * (edges[1:] + edges[:-1]), edges, idx


def _facet_groups(values: np.ndarray, k: int, name: str) -> list[tuple[str, np.ndarray]]:
    """At most ``k`` panels of one input: ``(title, row mask)`` each.  Every value when there are
    at most k; an even choice of k values on a grid (rows repeat each value); k quantile bins when
    the values are continuous (random, LHS, Sobol and Monte Carlo designs)."""
    u = np.unique(values)
    sym, unit = SYMBOLS.get(name, name), f" {_unit(name)}" if _unit(name) else ""
    if len(u) <= k:
        return [(f"{sym} = {v:.4g}{unit}", values == v) for v in u]
    if len(u) * 4 <= len(values):
        chosen = u[np.unique(np.round(np.linspace(0, len(u) - 1, k)).astype(int))]
        return [(f"{sym} = {v:.3g}{unit} ({len(chosen)} of {len(u)})", values == v) for v in chosen]
    edges = np.unique(np.quantile(values, np.linspace(0.0, 1.0, k + 1)))
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
    return [(f"{sym} in [{edges[g]:.3g}, {edges[g + 1]:.3g}]{unit}", idx == g) for g in range(len(edges) - 1)]


def overview_figure(dataset: str | Path, path: str | Path):
    """The automatic figure of ``vbmsweep run``: cycle amplitude over (U_switch, E0) for the VSC
    runs, at most :data:`MAX_FACETS` panels over (b, Z_ref) wrapped in rows of
    :data:`FACET_COLUMNS`, each cell the worst run over the other inputs (largest amplitude;
    diverged if any run diverged).  Diverged cells and dead-band starts (|E0| <= a: the run never
    leaves the band, so it says nothing about stability) have colours of their own.  The white
    line bounds the cells where the paper's condition admits U_switch, computed per run as
    ``compare`` does (eqs. 95, 107, 113 at E_alpha = |E(alpha)|, Z_max = z_deepest_m; the 0.5
    contour of the admitted fraction).  Works on every design kind: continuous inputs are binned.
    Returns the path, or None when the dataset does not vary both u_switch_v and e0_m."""
    from matplotlib import patheffects
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from . import theorem
    from .classify import PLANT_NAMES
    from .store import column_names, load

    wanted = ["u_switch_v", "e0_m", "z_ref_m", "b_n", "a_m", "diverged", "cycle_amplitude_m", "alpha_e_m",
              "z_deepest_m", "controller_id", *PLANT_NAMES]
    names = set(column_names(dataset))
    df = load(dataset, columns=[c for c in wanted if c in names])
    df = df[theorem.vsc_rows(df)]
    if len(df) == 0 or df["u_switch_v"].nunique() < 2 or df["e0_m"].nunique() < 2:
        return None
    df = df.assign(_adm=theorem.coverage(df, "paper")["admissible"].astype(float),
                   _dead=np.abs(df["e0_m"].to_numpy(float)) <= theorem._col(df, "a_m"))
    plt = _pyplot()
    b_groups = _facet_groups(theorem._col(df, "b_n"), 3, "b_n")
    z_groups = _facet_groups(theorem._col(df, "z_ref_m"), max(1, MAX_FACETS // len(b_groups)), "z_ref_m")
    panels = [(f"{tb}, {tz}", mb & mz) for tb, mb in b_groups for tz, mz in z_groups]
    panels = [(t, m) for t, m in panels if m.any()][:MAX_FACETS]
    ncol = min(FACET_COLUMNS, int(np.ceil(np.sqrt(len(panels)))))
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.0 * ncol + 1.6, 3.3 * nrow + 1.4), squeeze=False,
                             constrained_layout=True)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    # continuous inputs: about 3 runs per cell of a panel, so that cells are filled
    n_bins = int(np.clip(np.sqrt(len(df) / len(panels) / 3.0), 6, MAX_CELLS))
    us, u_edges, iu = _cells(df["u_switch_v"].to_numpy(float), n_bins)
    es, e_edges, ie = _cells(df["e0_m"].to_numpy(float), n_bins)
    contour_drawn = False
    df = df.assign(_iu=iu, _ie=ie)
    bounded = df.loc[~df["diverged"].astype(bool) & ~df["_dead"], "cycle_amplitude_m"]
    lo, hi = (float(np.nanpercentile(bounded, 1)), float(np.nanmax(bounded))) if bounded.notna().any() else (0.01, 1.0)
    lo, hi = max(lo, 1e-3), max(hi, lo * 1.01, 1e-3 * 1.01)
    norm = LogNorm(vmin=lo, vmax=hi) if hi / lo > 20 else Normalize(vmin=lo, vmax=hi)
    cmap = plt.get_cmap("YlGnBu")
    outline = [patheffects.withStroke(linewidth=3.2, foreground="black")]
    for ax, (title, mask) in zip(axes.ravel(), panels):
        g = df[mask].groupby(["_ie", "_iu"]).agg(amp=("cycle_amplitude_m", "max"), div=("diverged", "any"),
                                                 dead=("_dead", "all"), adm=("_adm", "mean"))
        shape = (len(es), len(us))

        def grid(col, fill):
            out = np.full(shape, fill, dtype=float)
            out[g.index.get_level_values(0), g.index.get_level_values(1)] = g[col].to_numpy(float)
            return out

        amp, div, dead, adm = grid("amp", np.nan), grid("div", 0.0) > 0, grid("dead", 0.0) > 0, grid("adm", 0.0)
        ax.pcolormesh(u_edges, e_edges, np.where(~div & ~dead, np.clip(amp, lo, None), np.nan), norm=norm,
                      cmap=cmap, shading="flat")
        ax.pcolormesh(u_edges, e_edges, np.where(div, 1.0, np.nan), cmap=_solid(COLOURS["diverged"]), vmin=0, vmax=1,
                      shading="flat")
        ax.pcolormesh(u_edges, e_edges, np.where(dead & ~div, 1.0, np.nan), cmap=_solid(COLOURS["dead_band"]),
                      vmin=0, vmax=1, shading="flat")
        filled = np.isfinite(amp) | div | dead
        if len(us) > 1 and len(es) > 1 and np.nanmax(adm) > 0.5 and filled.mean() >= 0.9:
            contour_drawn = True
            # dead-band starts have no alpha point (nothing to admit), empty cells no runs: left out
            cs = ax.contour(us, es, np.ma.masked_where(dead | ~filled, adm), levels=[0.5], colors=COLOURS["bound"], linewidths=1.6, linestyles="--")
            for c in getattr(cs, "collections", [cs]):
                c.set_path_effects(outline)
        ax.axvline(BATTERY_V, color=COLOURS["battery"], lw=1.4)
        ax.set_xlim(u_edges[0], max(u_edges[-1], BATTERY_V + 0.4))
        ax.set_ylim(e_edges[0], e_edges[-1])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(axis_label("u_switch_v"))
        ax.set_ylabel(axis_label("e0_m"))
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes, label="cycle amplitude [m] (worst run of the cell)", shrink=0.9)
    handles = [Patch(color=COLOURS["diverged"], label="diverged"),
               Patch(color=COLOURS["dead_band"], label="dead-band start (|E0| ≤ a)"),
               Line2D([], [], color=COLOURS["bound"], ls="--", lw=1.6, path_effects=outline,
                      label="paper's condition admits U_switch (right of the line; as compare)" if contour_drawn
                      else "paper's condition: not drawn (cells too sparse; see compare)"),
               Line2D([], [], color=COLOURS["battery"], lw=1.4, label="battery 14.8 V")]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"Empirical stability of {len(df):,} VSC runs: cycle amplitude over (U_switch, E0)", fontsize=10)
    path = Path(path)
    save_figure(fig, path, dpi=100)
    return path


def _solid(colour):
    from matplotlib.colors import ListedColormap

    return ListedColormap([colour])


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
    save_figure(fig, out, dpi=100)
    return out
