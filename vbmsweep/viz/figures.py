"""Reproductions of the paper's Figs. 8-10 (bounds on U_switch over eta and E_alpha), per variant."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..analysis import bounds
from ..engine.params import BATTERY_V
from .plots import new_figure, save_figure

PAPER_FIGURES = {8: 0.0175, 9: 0.035, 10: 0.07}
"""Figure number -> b [N] (0.5 %, 1 %, 2 % of the buoyancy range)."""

E_ALPHA_CUTS_M = (0.25, 0.5, 1.0, 2.0, 5.0)


def paper_figure(fig_no: int, b_n: float, variant: str, p=None, a_m: float = 0.5,
                 z_max_m: float = 100.0, eta_max: float = 0.6, e_alpha_max_m: float = 5.0):
    """(a) the two upper surfaces (eqs. 95, 107) and the lower plane (eq. 113) over (eta, E_alpha);
    (b) cross-sections for several E_alpha with the battery line and, shaded green, the admissible
    (eta, U_switch) band for E_alpha = 1 m."""
    eta = np.linspace(0.0, eta_max, 61)
    ea = np.linspace(0.05, e_alpha_max_m, 50)
    eg, eag = np.meshgrid(eta, ea)
    lo = bounds.lower_113_v(eg, eag, b_n, a_m, z_max_m, p)
    u95 = bounds.upper_95_v(eg, eag, b_n, a_m, p, variant)
    u107 = bounds.upper_107_v(eg, eag, b_n, a_m, z_max_m, p, variant)
    fig = new_figure(figsize=(13, 5.5), layout="constrained")
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.plot_surface(eg, eag, u95, color="C0", alpha=0.55, linewidth=0)
    ax3.plot_surface(eg, eag, u107, color="C1", alpha=0.55, linewidth=0)
    ax3.plot_surface(eg, eag, lo, color="C2", alpha=0.55, linewidth=0)
    ax3.set_xlabel("η [N/s]")
    ax3.set_ylabel("E_α [m]")
    ax3.set_zlabel("U_switch [V]")
    ax3.set_title("(a) upper eq. 95 (blue), upper eq. 107 (orange), lower eq. 113 (green)", fontsize=9)
    ax3.view_init(elev=22, azim=-128)

    ax = fig.add_subplot(1, 2, 2)
    for i, e in enumerate(E_ALPHA_CUTS_M):
        col = f"C{i}"
        ax.plot(eta, bounds.upper_95_v(eta, e, b_n, a_m, p, variant), "-.", color=col, lw=1.2)
        ax.plot(eta, bounds.upper_107_v(eta, e, b_n, a_m, z_max_m, p, variant), "-", color=col, lw=1.2,
                label=f"E_α = {e:g} m")
        ax.plot(eta, bounds.lower_113_v(eta, e, b_n, a_m, z_max_m, p), "--", color=col, lw=1.2)
    ax.axhline(BATTERY_V, color="m", lw=1.5, label="battery 14.8 V")
    lo1 = bounds.lower_113_v(eta, 1.0, b_n, a_m, z_max_m, p)
    up1 = np.minimum(np.minimum(bounds.upper_95_v(eta, 1.0, b_n, a_m, p, variant),
                                bounds.upper_107_v(eta, 1.0, b_n, a_m, z_max_m, p, variant)), BATTERY_V)
    if np.any(up1 > lo1):
        ax.fill_between(eta, lo1, up1, where=up1 > lo1, color="green", alpha=0.3, label="admissible, E_α = 1 m")
    else:  # nothing to shade: say so instead of a legend patch for an empty region
        ax.plot([], [], " ", label="admissible at E_α = 1 m: none")
    u_min = float(bounds.min_admissible_u_switch_v(1.0, b_n, a_m, z_max_m, p, variant))
    ax.set_ylim(0, 30)
    ax.set_xlim(0, eta_max)
    ax.set_xlabel("η [N/s]")
    ax.set_ylabel("U_switch [V]")
    txt = f"lowest admissible U_switch at E_α = 1 m: {u_min:.2f} V" if np.isfinite(u_min) else \
        "no admissible U_switch at E_α = 1 m"
    ax.set_title(f"(b) dash-dot eq. 95, solid eq. 107, dashed eq. 113\n{txt}", fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"Fig. {fig_no} reproduction: b = {b_n:g} N, a = {a_m:g} m, Z_max = {z_max_m:g} m, "
                 f"variant '{variant}'", fontsize=11)
    return fig


def paper_figures(out_dir: str | Path = "results/figures", p=None) -> list[Path]:
    """Write Figs. 8, 9, 10 for both variants as ``fig<N>_<variant>.png`` in ``out_dir``; their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for n, b in PAPER_FIGURES.items():
        for v in bounds.VARIANTS:
            paths.append(out / f"fig{n}_{v}.png")
            save_figure(paper_figure(n, b, v, p), paths[-1])
    return paths
