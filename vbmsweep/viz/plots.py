"""Figures of single runs (time series and the E-F_net phase plane, as the paper's Figs. 5-7)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def new_figure(**figure_kw):
    """A :class:`matplotlib.figure.Figure` outside pyplot: no backend is chosen or changed, nothing
    is registered with pyplot (so nothing needs closing), and a notebook can display it."""
    from matplotlib.figure import Figure

    return Figure(**figure_kw)


def new_subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, constrained_layout: bool = False,
                 **subplots_kw):
    """``(Figure, axes)`` as :func:`matplotlib.pyplot.subplots` returns them, built by
    :func:`new_figure`."""
    fig = new_figure(figsize=figsize, layout="constrained" if constrained_layout else None)
    return fig, fig.subplots(nrows, ncols, **subplots_kw)


def save_figure(fig, path, dpi: int = 100) -> None:
    """Write ``fig`` as PNG to ``path``; an OSError names the file (matplotlib's
    does not), so a full disk or a read-only folder gets a one-line error that says where."""
    from ..sweep.store import write_atomic

    write_atomic(Path(path), lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))  # never a half-written PNG


def plot_run(traj, values: dict[str, Any], metrics: dict[str, Any]):
    """One run's figure: Z with Z_ref +- a, F_net with +-b, U over time, and the E-F_net phase
    plane with the region boundaries of Table 1 (regions 1a, 1b, 1c, 2a, 2b)."""
    a, b, zr = float(values["a_m"]), float(values["b_n"]), float(values["z_ref_m"])
    t = np.asarray(traj.t_s)
    fig = new_figure(figsize=(12, 7.5), layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=[1.6, 1])
    ax_z = fig.add_subplot(gs[0, 0])
    ax_f = fig.add_subplot(gs[1, 0], sharex=ax_z)
    ax_u = fig.add_subplot(gs[2, 0], sharex=ax_z)
    ax_p = fig.add_subplot(gs[:, 1])

    ax_z.plot(t, traj.z_m, lw=1.0, color="C0", label="Z")
    ax_z.axhline(zr, color="k", lw=0.8, label="Z_ref")
    ax_z.axhspan(zr - a, zr + a, color="0.85", label="Z_ref ± a")
    ax_z.invert_yaxis()
    ax_z.set_ylabel("depth Z [m] (down)")
    ax_z.legend(loc="best", fontsize=8)
    ax_f.plot(t, traj.f_net_n, lw=1.0, color="C1", label="F_net")
    if np.any(np.asarray(traj.f_net_hat_n) != np.asarray(traj.f_net_n)):
        ax_f.plot(t, traj.f_net_hat_n, lw=0.8, color="C4", ls="--", label="F_net estimated (observer)")
        ax_f.legend(loc="best", fontsize=8)
    for s in (-b, b):
        ax_f.axhline(s, color="k", ls="--", lw=0.8)
    ax_f.set_ylabel("F_net [N] (± b dashed)")
    ax_u.step(t, traj.u_v, where="post", lw=1.0, color="C2")
    ax_u.set_ylabel("U [V]")
    ax_u.set_xlabel("time [s]")

    e = np.asarray(traj.e_m)
    fn = np.asarray(traj.f_net_n)
    ax_p.plot(e, fn, lw=0.8, color="C0")
    ax_p.plot(e[:1], fn[:1], "o", color="C3", label="start")
    e_span = max(np.max(np.abs(e)) * 1.15, 2 * a)
    f_span = max(np.max(np.abs(fn)) * 1.15, 3 * b)
    # Table 1: region boundaries E = +-a (all F_net) and F_net = -b for E > a, F_net = +b for E < -a
    ax_p.axvline(a, color="k", lw=0.8)
    ax_p.axvline(-a, color="k", lw=0.8)
    ax_p.plot([a, e_span], [-b, -b], color="k", lw=0.8)
    ax_p.plot([-e_span, -a], [b, b], color="k", lw=0.8)
    ax_p.fill_between([a, e_span], -b, f_span, color="C3", alpha=0.08)
    ax_p.fill_between([-e_span, -a], -f_span, b, color="C3", alpha=0.08)
    for txt, x, y in (("2a (U=-Us)", 0.5 * (a + e_span), 0.5 * f_span), ("1a", 0.5 * (a + e_span), -0.6 * f_span),
                      ("2b (U=+Us)", -0.5 * (a + e_span), -0.5 * f_span), ("1b", -0.5 * (a + e_span), 0.6 * f_span),
                      ("1c", 0.0, 0.8 * f_span)):
        ax_p.text(x, y, txt, ha="center", va="center", fontsize=9, color="0.3")
    ax_p.set_xlim(-e_span, e_span)
    ax_p.set_ylim(-f_span, f_span)
    ax_p.set_xlabel("E = Z_ref - Z [m]")
    ax_p.set_ylabel("F_net [N]")
    ax_p.set_title("phase plane (regions of Table 1)", fontsize=10)
    ax_p.legend(loc="lower right", fontsize=8)
    verdict = "DIVERGED at %.0f s" % metrics["diverged_at_s"] if metrics["diverged"] else "not diverged"
    if float(values.get("controller_id", 0)) > 0.5:
        law = (f"PID run (kp {float(values['pid_kp']):g}, ki {float(values['pid_ki']):g}, kd {float(values['pid_kd']):g}, "
               f"kf {float(values['pid_kf']):g}, brake below {float(values['pid_u_min_v']):g} V)")
    else:
        law = f"VSC run: U_switch = {float(values['u_switch_v']):g} V"
    fig.suptitle(
        f"{law}, a = {a:g} m, b = {b:g} N, Z_ref = {zr:g} m, "
        f"E0 = {float(values['e0_m']):g} m — {verdict}, cycle amplitude {float(metrics['cycle_amplitude_m']):.3f} m",
        fontsize=10,
    )
    return fig
