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
