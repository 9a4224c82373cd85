"""Maps of sweep datasets (matplotlib only here)."""

from __future__ import annotations

import functools

import numpy as np

from ..engine.params import BATTERY_V
from .plots import new_subplots

MAX_FACETS = 12
"""The automatic figure shows at most this many panels (an even choice of values, or bins)."""
FACET_COLUMNS = 4
MAX_CELLS = 60
"""Cells per axis of a panel: an axis with more distinct values (a continuous design) is binned."""
SYMBOLS = {"u_switch_v": "U_switch", "e0_m": "E0", "z_ref_m": "Z_ref", "b_n": "b", "a_m": "a",
           "f_dist_n": "F_dist", "ts_s": "ts", "horizon_s": "horizon"}
METRIC_UNITS = {"m": "m", "s": "s", "j": "J", "n": "N", "v": "V", "w": "W"}
"""Units of metric columns by their name's suffix (``energy_j`` -> J, ``on_time_s`` -> s)."""
COLOURS = {"diverged": "#d62728", "dead_band": "#bdbdbd", "bound": "white", "battery": "#e377c2"}


def _unit(name: str) -> str:
    from ..engine.params import PARAMETERS

    spec = PARAMETERS.get(name)
    return spec.unit if spec is not None else ""


def metric_unit(name: str) -> str:
    """A metric column's unit: the metric table's (``energy_per_hour_j`` -> J/h), else the unit its
    name ends in (``energy_j`` -> J, ``eta_measured_n_per_s`` -> N/s)."""
    from ..engine.metrics import METRIC_DOCS

    if name in METRIC_DOCS and METRIC_DOCS[name][0] not in ("bool", "count", ""):
        return METRIC_DOCS[name][0]
    parts = name.split("_")
    if len(parts) >= 4 and parts[-2] == "per":
        num, den = METRIC_UNITS.get(parts[-3], ""), METRIC_UNITS.get(parts[-1], "")
        return f"{num}/{den}" if num and den else ""
    return METRIC_UNITS.get(parts[-1], "") if len(parts) > 1 else ""


def axis_label(name: str) -> str:
    """Axis label with symbol and unit from the parameter table, e.g. ``U_switch [V]``."""
    sym, unit = SYMBOLS.get(name, name), _unit(name)
    return f"{sym} [{unit}]" if unit else sym


def _cells(values: np.ndarray, n_bins: int = MAX_CELLS):
    """``(centres, edges, index of each value)``: one cell per distinct value where there are at
    most :data:`MAX_CELLS` (a grid axis), else ``n_bins`` equal bins over the range."""
    u = np.unique(values)
    if len(u) <= MAX_CELLS:
        return u, cell_edges(u), np.searchsorted(u, values)
    edges = np.linspace(u[0], u[-1], n_bins + 1)
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)
    return 0.5 * (edges[1:] + edges[:-1]), edges, idx


def _even_choice(values: np.ndarray, k: int):
    """The facet values a grid axis shows in ``k`` panels (an even choice of its distinct values), or
    None where every value fits or the input is continuous (then quantile bins cover every value)."""
    u = np.unique(values)
    if len(u) <= k or len(u) * 4 > len(values):
        return None
    return u[np.unique(np.round(np.linspace(0, len(u) - 1, k)).astype(int))]


def _facet_groups(values: np.ndarray, k: int, name: str) -> list[tuple[str, np.ndarray]]:
    """At most ``k`` panels of one input: ``(title, row mask)`` each.  Every value when there are
    at most k; an even choice of k values on a grid (rows repeat each value); k quantile bins when
    the values are continuous (random, LHS, Sobol and Monte Carlo designs)."""
    u = np.unique(values)
    sym, unit = SYMBOLS.get(name, name), f" {_unit(name)}" if _unit(name) else ""
    if len(u) <= k:
        return [(f"{sym} = {v:.4g}{unit}", values == v) for v in u]
    chosen = _even_choice(values, k)
    if chosen is not None:
        return [(f"{sym} = {v:.3g}{unit} ({len(chosen)} of {len(u)})", values == v) for v in chosen]
    edges = np.unique(np.quantile(values, np.linspace(0.0, 1.0, k + 1)))
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
    return [(f"{sym} in [{edges[g]:.3g}, {edges[g + 1]:.3g}]{unit}", idx == g) for g in range(len(edges) - 1)]


def facet_left_out(values: np.ndarray, k: int) -> list[float]:
    """The values :func:`_facet_groups` with ``k`` panels shows in no panel (a grid axis with more
    values than panels; quantile bins of a continuous input cover every value)."""
    chosen = _even_choice(values, k)
    return [] if chosen is None else [float(v) for v in np.setdiff1d(np.unique(values), chosen)]


def aggregated_inputs(table, shown) -> list[str]:
    """The inputs that vary in ``table`` but are not among ``shown`` (the axes and facets): what
    each cell of a map folds together."""
    from ..engine.params import PARAMETERS

    return [c for c in PARAMETERS if c in table and c not in shown and table[c].nunique(dropna=True) > 1]


def _left_out_text(name: str, values: list[float]) -> str:
    sym, unit = SYMBOLS.get(name, name), f" {_unit(name)}" if _unit(name) else ""
    return f"{sym} = {', '.join(f'{v:.4g}' for v in values)}{unit} not shown"


SCOPE_COLUMNS = tuple(f"step{i}_n" for i in range(4)) + ("sine_amp_n", "ramp_delta_n", "use_observer",
                                                         "depth_noise_m", "depth_quant_m")
"""Inputs that decide whether a run is inside the theorem's scope (:func:`vbmsweep.analysis.theorem.in_scope`)."""

OVERVIEW_COLUMNS = ("u_switch_v", "e0_m", "z_ref_m", "b_n", "a_m", "diverged", "cycle_amplitude_m", "alpha_e_m",
                    "growth_3a_m", "z_deepest_m", "controller_id", "A_m2", "K1", "K2", "kz_ku", "T2_s", "psi", "rho",
                    "g") + SCOPE_COLUMNS
"""The columns :func:`overview_figure`'s table needs from a dataset (its :func:`run_table` adds the rest)."""


def _hatch(ax, x_edges, y_edges, cells) -> None:
    """Hatch the cells outside the theorem's scope (its bound says nothing there)."""
    ax.pcolor(x_edges, y_edges, np.ma.masked_where(~cells, np.ones(cells.shape)), hatch="///",
              facecolor="none", edgecolor="0.15", linewidth=0.0)


def _outline():
    """A black outline that keeps the white bound lines visible on light and dark cells."""
    from matplotlib import patheffects

    return [patheffects.withStroke(linewidth=3.2, foreground="black")]


def _cell_grid(g, shape, col: str, fill: float) -> np.ndarray:
    """Column ``col`` of the per-cell aggregate ``g`` (indexed by (row, column) cell) as a
    ``shape`` array; cells without runs hold ``fill``."""
    out = np.full(shape, fill, dtype=float)
    out[g.index.get_level_values(0), g.index.get_level_values(1)] = g[col].to_numpy(float)
    return out


def _bound_contour(ax, xs, ys, admitted_fraction, ls: str) -> None:
    """The theorem's bound: the outlined white 0.5 contour of the admitted fraction."""
    cs = ax.contour(xs, ys, admitted_fraction, levels=[0.5], colors=COLOURS["bound"], linewidths=1.6, linestyles=ls)
    for c in getattr(cs, "collections", [cs]):
        c.set_path_effects(_outline())


def _scope_patch():
    from matplotlib.patches import Patch

    return Patch(facecolor="none", edgecolor="0.15", hatch="///",
                 label="outside the theorem's scope (time-varying disturbance, observer or sensor)")


def overview_figure(table):
    """The automatic figure of ``vbmsweep run``: cycle amplitude over (U_switch, E0) for the VSC
    runs, at most :data:`MAX_FACETS` panels over (b, Z_ref) wrapped in rows of
    :data:`FACET_COLUMNS`, each cell the worst run over the other inputs (largest amplitude;
    diverged if any run diverged).  Diverged cells and dead-band starts (|E0| <= a: the run never
    leaves the band, so it says nothing about stability) have colours of their own.  The white
    line bounds the cells where the paper's condition admits U_switch, computed per run as
    ``compare`` does (eqs. 95, 107, 113 at E_alpha = |E(alpha)|, Z_max = z_deepest_m; the 0.5
    contour of the admitted fraction).  Works on every design kind: continuous inputs are binned.
    ``table``: the dataset's :func:`vbmsweep.analysis.compare.run_table` (of at least
    :data:`OVERVIEW_COLUMNS`); the figure only reads it.  Returns the
    :class:`matplotlib.figure.Figure` (the caller saves or shows it), or None when the dataset does
    not vary both u_switch_v and e0_m."""
    import matplotlib
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from ..analysis import theorem

    df = theorem.vsc_only(table)
    if len(df) == 0 or df["u_switch_v"].nunique() < 2 or df["e0_m"].nunique() < 2:
        return None
    df = df[[c for c in ("u_switch_v", "e0_m", "z_ref_m", "b_n", "diverged", "cycle_amplitude_m") if c in df]].assign(
        _adm=df["admitted_paper"].to_numpy(float), _out=~df["in_scope"].to_numpy(bool), _dead=df["dead_band"].to_numpy(bool))
    b_groups = _facet_groups(theorem.column_or_default(df, "b_n"), 3, "b_n")
    z_groups = _facet_groups(theorem.column_or_default(df, "z_ref_m"), max(1, MAX_FACETS // len(b_groups)), "z_ref_m")
    panels = [(f"{tb}, {tz}", mb & mz) for tb, mb in b_groups for tz, mz in z_groups]
    panels = [(t, m) for t, m in panels if m.any()][:MAX_FACETS]
    ncol = min(FACET_COLUMNS, int(np.ceil(np.sqrt(len(panels)))))
    nrow = -(-len(panels) // ncol)
    fig, axes = new_subplots(nrow, ncol, figsize=(4.0 * ncol + 1.6, 3.3 * nrow + 1.4), squeeze=False,
                             constrained_layout=True)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    # continuous inputs: about 3 runs per cell of a panel, so that cells are filled
    n_bins = int(np.clip(np.sqrt(len(df) / len(panels) / 3.0), 6, MAX_CELLS))
    us, u_edges, iu = _cells(df["u_switch_v"].to_numpy(float), n_bins)
    es, e_edges, ie = _cells(df["e0_m"].to_numpy(float), n_bins)
    contour_drawn = scope_drawn = False
    df = df.assign(_iu=iu, _ie=ie)
    bounded = df.loc[~df["diverged"].astype(bool) & ~df["_dead"], "cycle_amplitude_m"]
    lo, hi = (float(np.nanpercentile(bounded, 1)), float(np.nanmax(bounded))) if bounded.notna().any() else (0.01, 1.0)
    lo, hi = max(lo, 1e-3), max(hi, lo * 1.01, 1e-3 * 1.01)
    norm = LogNorm(vmin=lo, vmax=hi) if hi / lo > 20 else Normalize(vmin=lo, vmax=hi)
    cmap = matplotlib.colormaps["YlGnBu"]
    for ax, (title, mask) in zip(axes.ravel(), panels):
        g = df[mask].groupby(["_ie", "_iu"]).agg(amp=("cycle_amplitude_m", "max"), div=("diverged", "any"),
                                                 dead=("_dead", "all"), adm=("_adm", "mean"), out=("_out", "all"))
        grid = functools.partial(_cell_grid, g, (len(es), len(us)))
        amp, div, dead, adm = grid("amp", np.nan), grid("div", 0.0) > 0, grid("dead", 0.0) > 0, grid("adm", 0.0)
        ax.pcolormesh(u_edges, e_edges, np.where(~div & ~dead, np.clip(amp, lo, None), np.nan), norm=norm,
                      cmap=cmap, shading="flat")
        ax.pcolormesh(u_edges, e_edges, np.where(div, 1.0, np.nan), cmap=_solid(COLOURS["diverged"]), vmin=0, vmax=1,
                      shading="flat")
        ax.pcolormesh(u_edges, e_edges, np.where(dead & ~div, 1.0, np.nan), cmap=_solid(COLOURS["dead_band"]),
                      vmin=0, vmax=1, shading="flat")
        filled = np.isfinite(amp) | div | dead
        out_of_scope = (grid("out", 0.0) > 0) & filled
        if out_of_scope.any():
            scope_drawn = True
            _hatch(ax, u_edges, e_edges, out_of_scope)
        if len(us) > 1 and len(es) > 1 and np.nanmax(np.where(out_of_scope, 0.0, adm)) > 0.5 and filled.mean() >= 0.9:
            contour_drawn = True
            # dead-band starts have no alpha point (nothing to admit), empty cells no runs: left out
            _bound_contour(ax, us, es, np.ma.masked_where(dead | ~filled | out_of_scope, adm), "--")
        ax.axvline(BATTERY_V, color=COLOURS["battery"], lw=1.4)
        ax.set_xlim(u_edges[0], max(u_edges[-1], BATTERY_V + 0.4))
        ax.set_ylim(e_edges[0], e_edges[-1])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(axis_label("u_switch_v"))
        ax.set_ylabel(axis_label("e0_m"))
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes, label="cycle amplitude [m] (worst run of the cell)", shrink=0.9)
    handles = [Patch(color=COLOURS["diverged"], label="diverged"),
               Patch(color=COLOURS["dead_band"], label="dead-band start (|E0| ≤ a)"),
               Line2D([], [], color=COLOURS["bound"], ls="--", lw=1.6, path_effects=_outline(),
                      label="paper's condition admits U_switch (right of the line; as compare)" if contour_drawn
                      else "paper's condition: not drawn (cells too sparse" + (" or outside its scope" if scope_drawn else "") + "; see compare)"),
               Line2D([], [], color=COLOURS["battery"], lw=1.4, label="battery 14.8 V")]
    if scope_drawn:
        handles.append(_scope_patch())
    fig.legend(handles=handles, loc="outside lower center", ncol=min(4, len(handles), 2 * ncol - 1), fontsize=8,
               frameon=False)  # one column under a single panel: the entries are long
    folded = aggregated_inputs(table, ("u_switch_v", "e0_m", "b_n", "z_ref_m"))
    notes = [_left_out_text(n, lo) for n, k in (("b_n", 3), ("z_ref_m", max(1, MAX_FACETS // len(b_groups))))
             if (lo := facet_left_out(theorem.column_or_default(df, n), k))]
    title = f"Empirical stability of {len(df):,} VSC runs: cycle amplitude over (U_switch, E0)"
    if folded:
        title += f"\neach cell: the worst run over {', '.join(axis_label(c) for c in folded)}"
    if notes:
        title += ("\n" if not folded else "; ") + "; ".join(notes)
    fig.suptitle(title, fontsize=10)
    return fig


def _solid(colour):
    from matplotlib.colors import ListedColormap

    return ListedColormap([colour])


def cell_edges(c: np.ndarray) -> np.ndarray:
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
"""Scalar metrics that summarise each list metric (docs/MODEL.md, "The paper's result and the quantities we measure")."""


def check_map_request(metric: str, agg: str | None) -> None:
    """A ValueError naming the problem where ``metric`` or ``agg`` cannot be mapped (before any
    data is read)."""
    from ..engine.metrics import LIST_METRICS

    if metric in LIST_METRICS:
        raise ValueError(f"metric '{metric}' is a list per run and has no one value to map; map a scalar "
                         f"instead: {SCALAR_ALTERNATIVES[metric]}")
    if agg is not None and agg not in AGGREGATES:
        raise ValueError(f"agg must be one of {', '.join(AGGREGATES)}")


def map_figure(table, x: str, y: str, facet: str | None = None, metric: str = "bounded",
               agg: str | None = None, where: dict[str, float] | None = None):
    """Heatmap of ``metric`` over inputs ``x`` and ``y`` (at most :data:`MAX_FACETS` panels over
    ``facet``, an even choice of its values or quantile bins), other inputs reduced by ``agg``
    (default: mean; for a verdict such as ``bounded``, the fraction of runs that meet it) after keeping rows equal to
    ``where``.  Cells where every run starts in the dead band (|E0| <= a) are grey; for metrics other
    than the stability fractions, cells with a diverged run are red (a diverged run's metric is not
    comparable).  Where ``x`` is ``u_switch_v``: the battery line and the bound of each variant
    computed per run as ``compare`` does (the table's ``admitted_<variant>``: eqs. 95, 107, 113 at
    E_alpha = |E(alpha)| and the table's Z_max), drawn as the 0.5 contour of the admitted fraction;
    for ``stable``/``bounded`` also the empirical boundary (the 0.5 contour of the stable fraction).
    ``table``: the dataset's :func:`vbmsweep.analysis.compare.run_table`; the figure only reads it.
    Returns the :class:`matplotlib.figure.Figure` (the caller saves or shows it)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from ..analysis import theorem

    check_map_request(metric, agg)
    df = table
    for k in [x, y] + ([facet] if facet else []) + list(where or {}):
        if k not in df:
            raise ValueError(f"'{k}' is not a column of the dataset")
    for k, v in (where or {}).items():
        kept = df[np.isclose(df[k].astype(float), float(v))]
        if len(kept) == 0:
            present = np.unique(df[k].dropna().astype(float))
            shown = ", ".join(f"{u:g}" for u in present[:12]) + (", ..." if len(present) > 12 else "")
            raise ValueError(f"--where {k}={float(v):g}: no run has this value; {k} takes {shown}")
        df = kept
    if "controller_id" in df and not metric.startswith("energy"):
        df = df[df["controller_id"] == 0]  # the VSC's map (energy maps may compare controllers)
    if len(df) == 0:
        raise ValueError("no rows left after the filters")
    for flag, k in (("--x", x), ("--y", y)):
        values = df[k].dropna().unique()
        if len(values) < 2:
            raise ValueError(f"{flag} {k}: {'no value' if not len(values) else f'one value ({float(values[0]):g})'} in "
                             "the rows mapped; an axis of the map needs at least two (choose an input the sweep varies)")
    cl = df
    if metric not in cl:
        raise ValueError(f"metric '{metric}' is not a column (try stable, bounded, contracting, diverged, "
                         "cycle_amplitude_m, on_time_s, ...)")
    agg = agg or "mean"
    fraction = metric in ("stable", "bounded", "contracting", "contracting_band", "diverged")
    extra = {"_dead": cl["dead_band"].to_numpy(bool),
             "_div": cl["diverged"].astype(bool).to_numpy() if "diverged" in cl else np.zeros(len(cl), bool),
             "_out": ~cl["in_scope"].to_numpy(bool)}
    bound_rows = x == "u_switch_v" and theorem.vsc_rows(cl).all()
    if bound_rows:
        for v in ("paper", "consistent"):
            extra[f"_adm_{v}"] = cl[f"admitted_{v}"].to_numpy(float)
    cl = cl.assign(**extra)
    panels = _facet_groups(cl[facet].to_numpy(float), MAX_FACETS, facet) if facet else [(None, np.ones(len(cl), bool))]
    nrow = -(-len(panels) // FACET_COLUMNS)
    ncol = -(-len(panels) // nrow)  # balanced rows: 5 panels as 3 + 2, not 4 + 1
    fig, axes = new_subplots(nrow, ncol, figsize=(4.4 * ncol + 1.4, 3.8 * nrow + 1.2), squeeze=False,
                             constrained_layout=True)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    n_bins = int(np.clip(np.sqrt(len(cl) / len(panels) / 3.0), 6, MAX_CELLS))  # continuous: ~3 runs per cell
    xs, x_edges, ix = _cells(cl[x].to_numpy(float), n_bins)
    ys, y_edges, iy = _cells(cl[y].to_numpy(float), n_bins)
    cl = cl.assign(_ix=ix, _iy=iy, _m=cl[metric].astype(float))
    vals = cl.loc[~cl["_dead"] & (fraction | ~cl["_div"]), "_m"]
    vals = vals[np.isfinite(vals)]
    vmin, vmax = (float(vals.min()), float(vals.max())) if len(vals) else (0.0, 1.0)
    if fraction:
        vmin, vmax = 0.0, 1.0
    if vmin == vmax:
        vmax = vmin + 1.0
    norm = None
    pos = vals[vals > 0]
    if not fraction and len(pos) and vmin >= 0 and vmax / float(pos.min()) > 20:
        from matplotlib.colors import LogNorm

        norm = LogNorm(vmin=max(float(pos.min()), vmax * 1e-4), vmax=vmax)  # wide positive range: log scale
    styles = {"paper": "--", "consistent": ":"}
    drawn = {"dead": False, "div": False, "paper": False, "consistent": False, "empirical": False, "sparse": False,
             "out": False}
    im = None
    reduce = {"any": "max", "all": "min"}.get(agg, agg)
    for ax, (title, mask) in zip(axes.ravel(), panels):
        sub = cl[mask]
        shape = (len(ys), len(xs))
        g = sub.groupby(["_iy", "_ix"]).agg(m=("_m", reduce), dead=("_dead", "all"), div=("_div", "any"),
                                            out=("_out", "all"),
                                            **({f"adm_{v}": (f"_adm_{v}", "mean") for v in styles} if bound_rows else {}))
        grid = functools.partial(_cell_grid, g, shape)
        m, dead, div = grid("m", np.nan), grid("dead", 0.0) > 0, grid("div", 0.0) > 0
        hide = dead | (div & (not fraction))
        kw = {"norm": norm} if norm is not None else {"vmin": vmin, "vmax": vmax}
        im = ax.pcolormesh(x_edges, y_edges, np.where(hide, np.nan, m), cmap="viridis", shading="flat", **kw)
        if not fraction and div.any():
            drawn["div"] = True
            ax.pcolormesh(x_edges, y_edges, np.where(div & ~dead, 1.0, np.nan), cmap=_solid(COLOURS["diverged"]),
                          vmin=0, vmax=1, shading="flat")
        if dead.any():
            drawn["dead"] = True
            ax.pcolormesh(x_edges, y_edges, np.where(dead, 1.0, np.nan), cmap=_solid(COLOURS["dead_band"]),
                          vmin=0, vmax=1, shading="flat")
        out_of_scope = (grid("out", 0.0) > 0) & np.isfinite(m)
        if out_of_scope.any():  # hatched: the proof's assumptions do not hold there (its bound says nothing)
            drawn["out"] = True
            _hatch(ax, x_edges, y_edges, out_of_scope)
        filled = np.isfinite(m) | dead
        contourable = len(xs) > 1 and len(ys) > 1 and filled.mean() >= 0.9
        drawn["sparse"] |= not contourable
        if metric in ("stable", "bounded") and contourable and np.nanmax(np.where(dead, np.nan, m)) > 0.5:
            drawn["empirical"] = True
            ax.contour(xs, ys, np.ma.masked_where(dead | ~filled, m), levels=[0.5], colors="r", linewidths=1.5)
        if bound_rows and contourable:
            for v, ls in styles.items():
                adm = grid(f"adm_{v}", 0.0)
                if np.nanmax(np.where(dead, 0.0, adm)) > 0.5:
                    drawn[v] = True
                    _bound_contour(ax, xs, ys, np.ma.masked_where(dead | ~filled | out_of_scope, adm), ls)
        if x == "u_switch_v":
            ax.axvline(BATTERY_V, color=COLOURS["battery"], lw=1.4)
        ax.set_xlim(x_edges[0], max(x_edges[-1], BATTERY_V + 0.4) if x == "u_switch_v" else x_edges[-1])
        ax.set_ylim(y_edges[0], y_edges[-1])
        ax.set_xlabel(axis_label(x))
        ax.set_ylabel(axis_label(y))
        ax.set_title(title or f"{metric} ({agg})", fontsize=9)
    unit = _unit(metric) or metric_unit(metric)
    fig.colorbar(im, ax=axes, label=f"{metric} ({agg} over the other inputs)" + (f" [{unit}]" if unit else ""), shrink=0.9)
    handles = []
    if drawn["empirical"]:
        handles.append(Line2D([], [], color="r", lw=1.5, label=f"empirical {metric} boundary (0.5 of the runs)"))
    for v, ls in styles.items():
        if bound_rows:
            handles.append(Line2D([], [], color=COLOURS["bound"], ls=ls, lw=1.6, path_effects=_outline(),
                                  label=f"edge of what the {v} variant admits (as compare)" if drawn[v]
                                  else f"{v} variant: not drawn (cells too sparse; see compare)" if drawn["sparse"]
                                  else f"{v} variant: admits no cell here"))
    if x == "u_switch_v":
        handles.append(Line2D([], [], color=COLOURS["battery"], lw=1.4, label=f"battery {BATTERY_V:g} V"))
    if drawn["div"]:
        handles.append(Patch(color=COLOURS["diverged"], label="a run diverged"))
    if drawn["dead"]:
        handles.append(Patch(color=COLOURS["dead_band"], label="dead-band start (|E0| ≤ a)"))
    if drawn["out"]:
        handles.append(_scope_patch())
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(3, len(handles), 2 * ncol - 1), fontsize=8,
                   frameon=False)
    filt = ", ".join(f"{axis_label(k)} = {v:g}" for k, v in (where or {}).items())
    title = f"{metric} over ({axis_label(x)}, {axis_label(y)})" + (f", {filt}" if filt else "")
    folded = aggregated_inputs(cl, (x, y, facet, *(where or {})))
    if folded:
        title += f"\neach cell: the {agg} over {', '.join(axis_label(c) for c in folded)}"
    left = facet_left_out(cl[facet].to_numpy(float), MAX_FACETS) if facet else []
    if left:
        title += ("\n" if not folded else "; ") + _left_out_text(facet, left)
    fig.suptitle(title, fontsize=10)
    return fig
