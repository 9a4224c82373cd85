"""The paper's analytic bounds on U_switch (§4.5, eqs. 12, 82, 84, 88/97, 95, 107, 113).

Signs and closed forms as in ``docs/MODEL.md``.  All functions are vectorised (numpy
broadcasting) and read the plant from the same parameter object as the simulator
(:class:`vbmsweep.engine.params.RunParams`, or anything with its attribute names).

Two variants of the region-2 crossing time (eqs. 93/103):

- ``"paper"``: ``(b + psi*rho*g*(a + E_alpha)) / eta`` -- F_net from F_net(beta) to 0, as printed;
- ``"consistent"``: ``(2b + psi*rho*g*(a + E_alpha)) / eta`` -- to +-b, where region 2 is left.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

VARIANTS = ("paper", "consistent")

RATED_DEPTH_M = 100.0
"""The prototype's rated depth Z_max [m] (Table 2)."""


def _default_plant():
    from ..engine.params import make_params

    return make_params()[0]


def plant_or_default(p):
    return _default_plant() if p is None else p


def _rg(p):
    return np.asarray(p.rho) * np.asarray(p.g)


def delta_e_m(v_mps, b_n, p=None):
    """Delta E(V) = T2*(V - c*ln(1 + V/c)) >= 0 with c = K2*b/(rho*g) [m] (closed form of eqs. 88/97)."""
    p = plant_or_default(p)
    c = p.K2 * np.asarray(b_n) / _rg(p)
    v = np.asarray(v_mps)
    return p.T2_s * (v - c * np.log1p(v / c))


def v_gamma1_mps(e_alpha_m, b_n, a_m, p=None):
    """V_gamma1 = K2*psi*(a + E_alpha) + K2*b/(rho*g) [m/s] (eq. 92; = |V_eps1|, eq. 100)."""
    p = plant_or_default(p)
    return p.K2 * p.psi * (np.asarray(a_m) + np.asarray(e_alpha_m)) + p.K2 * np.asarray(b_n) / _rg(p)


def lower_113_v(eta, e_alpha_m, b_n, a_m=None, z_max_m=100.0, p=None):
    """Lower bound eq. 113 [V]: eta/(rho g K1 A) + (kz/ku) Z_max + K2 psi b/(rho g K1 A)
    + K2 psi^2 (a + E_alpha)/(K1 A).  ``eta`` in N/s."""
    p = plant_or_default(p)
    a = p.a_m if a_m is None else a_m
    k1a = p.K1 * p.A_m2
    rg = _rg(p)
    return (np.asarray(eta) / (rg * k1a) + p.kz_ku * np.asarray(z_max_m)
            + p.K2 * p.psi * np.asarray(b_n) / (rg * k1a)
            + p.K2 * p.psi ** 2 * (np.asarray(a) + np.asarray(e_alpha_m)) / k1a)


def lower_12_v(eta, e_m, z_m, v_mps, f_dist_rate_n_per_s=0.0, p=None):
    """State-dependent lower bound eq. 12 (condition 2) [V]: in region 2 the rate of F_net is at
    least ``eta`` in the right direction when

        U_switch > eta/(rho g K1 A) - sign(E) * ((kz/ku) Z + psi V/(K1 A) - dF_dist/dt/(rho g K1 A)),

    derived from dF_net/dt = rho g K1 A (U - (kz/ku) Z) + dF_dist/dt - psi rho g V with
    U = -U_switch sign(E) (eqs. 14-18)."""
    p = plant_or_default(p)
    k1a = p.K1 * p.A_m2
    rg = _rg(p)
    s = np.sign(np.asarray(e_m))
    return (np.asarray(eta) / (rg * k1a)
            - s * (p.kz_ku * np.asarray(z_m) + p.psi * np.asarray(v_mps) / k1a
                   - np.asarray(f_dist_rate_n_per_s) / (rg * k1a)))


def crossing_force_n(e_alpha_m, b_n, a_m, p=None, variant: str = "paper"):
    """The F_net change assumed to be swept at rate eta while crossing region 2 [N] (eqs. 93/103)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    p = plant_or_default(p)
    b = np.asarray(b_n)
    k = 1.0 if variant == "paper" else 2.0
    return k * b + p.psi * _rg(p) * (np.asarray(a_m) + np.asarray(e_alpha_m))


def upper_slope_v_s_per_n(e_alpha_m, b_n, a_m, p, variant):
    """d(upper_95)/d(eta) [V s/N]: psi/(K1 A) (2 E_alpha + 2b/(psi rho g) - Delta E(V_gamma1)) / crossing force."""
    b = np.asarray(b_n)
    e = np.asarray(e_alpha_m)
    bracket = 2.0 * e + 2.0 * b / (p.psi * _rg(p)) - delta_e_m(v_gamma1_mps(e, b, a_m, p), b, p)
    return p.psi / (p.K1 * p.A_m2) * bracket / crossing_force_n(e, b, a_m, p, variant)


def upper_95_v(eta, e_alpha_m, b_n, a_m=None, p=None, variant: str = "paper"):
    """Upper bound eq. 95 [V] (condition (i), E(gamma2) <= E(alpha))."""
    p = plant_or_default(p)
    a = p.a_m if a_m is None else a_m
    return np.asarray(eta) * upper_slope_v_s_per_n(e_alpha_m, b_n, a, p, variant)


def upper_107_v(eta, e_alpha_m, b_n, a_m=None, z_max_m=100.0, p=None, variant: str = "paper"):
    """Upper bound eq. 107 [V] (condition (ii), E(eps2) <= E(gamma2)): eq. 95 - (kz/ku) Z_max."""
    p = plant_or_default(p)
    return upper_95_v(eta, e_alpha_m, b_n, a_m, p, variant) - p.kz_ku * np.asarray(z_max_m)


class Admissibility(NamedTuple):
    """Whether some eta > 0 satisfies lower_113 < U_switch < min(upper_95, upper_107), and the open
    interval (eta_min, eta_max) [N/s] of such eta (NaN where none)."""

    admissible: Any
    eta_min: Any
    eta_max: Any


def admissible(u_switch_v, e_alpha_m, b_n, a_m=None, z_max_m=100.0, p=None, variant: str = "paper") -> Admissibility:
    """Exact eta interval where the bounds admit ``u_switch_v`` (closed form: all bounds are affine
    in eta, so each inequality is a half-line in eta)."""
    p = plant_or_default(p)
    a = p.a_m if a_m is None else a_m
    u = np.asarray(u_switch_v, dtype=float)
    k1a = p.K1 * p.A_m2
    rg = _rg(p)
    lower0 = lower_113_v(0.0, e_alpha_m, b_n, a, z_max_m, p)  # lower = lower0 + eta/(rho g K1 A)
    eta_max = (u - lower0) * rg * k1a
    slope = upper_slope_v_s_per_n(e_alpha_m, b_n, a, p, variant)
    kzz = p.kz_ku * np.asarray(z_max_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        # u < slope*eta (eq. 95) and u < slope*eta - kzz (eq. 107): eta above both
        eta_min = np.where(slope > 0, np.maximum(u, u + kzz) / slope, np.inf)
    eta_min = np.maximum(eta_min, 0.0)
    ok = (eta_min < eta_max) & (slope > 0)
    return Admissibility(ok, np.where(ok, eta_min, np.nan), np.where(ok, eta_max, np.nan))


def min_admissible_u_switch_v(e_alpha_m, b_n, a_m=None, z_max_m=100.0, p=None, variant: str = "paper"):
    """Infimum of the admissible U_switch [V] (where lower_113 meets min(upper)); inf if none."""
    p = plant_or_default(p)
    a = p.a_m if a_m is None else a_m
    k1a = p.K1 * p.A_m2
    rg = _rg(p)
    lower0 = lower_113_v(0.0, e_alpha_m, b_n, a, z_max_m, p)
    slope = upper_slope_v_s_per_n(e_alpha_m, b_n, a, p, variant)
    kzz = p.kz_ku * np.asarray(z_max_m)
    slope_low = 1.0 / (rg * k1a)
    offset = np.maximum(kzz, 0.0)  # min(upper_95, upper_107) = slope*eta - max(kzz, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta_star = np.where(slope > slope_low, (lower0 + offset) / (slope - slope_low), np.inf)
    return np.where(np.isfinite(eta_star), np.maximum(lower0 + slope_low * np.maximum(eta_star, 0.0),
                                                      lower0), np.inf)


# ----- pre-conservative conditions on measured trajectories (eqs. 82 and 84) -------------------------

def eq82_margin_vs(u_switch_v, t_region2_s, int_z_dt_m_s, e_alpha_m, e_gamma_m, b_n, p=None):
    """Margin of condition (i), eq. 82 [V s]: positive where it holds.

        psi/(K1 A) (2 E_alpha + 2b/(psi rho g) + E_gamma) + (kz/ku) int Z dt - U_switch * t_2b

    measured over the region-2b phase beta -> gamma1 (``t_region2_s`` its duration, ``int_z_dt_m_s``
    the integral of Z over it); ``e_alpha_m`` = |E(alpha)|; ``e_gamma_m`` = lambda_gamma * E_gamma
    (the gamma1 -> gamma2 term, <= 0: minus the measured |E(gamma2)| - |E(gamma1)|).  Eq. 95 is this
    condition with the paper's conservative estimates of each measured quantity."""
    p = plant_or_default(p)
    return (p.psi / (p.K1 * p.A_m2) * (2 * np.asarray(e_alpha_m) + 2 * np.asarray(b_n) / (p.psi * _rg(p))
                                       + np.asarray(e_gamma_m))
            + p.kz_ku * np.asarray(int_z_dt_m_s) - np.asarray(u_switch_v) * np.asarray(t_region2_s))


def eq84_margin_vs(u_switch_v, t_region2_s, int_z_dt_m_s, e_gamma2_m, e_eps_m, b_n, p=None):
    """Margin of condition (ii), eq. 84 [V s]: positive where it holds.

        psi/(K1 A) (2 E_gamma2 + 2b/(psi rho g) - E_eps) - (kz/ku) int Z dt - U_switch * t_2a

    over the region-2a phase delta -> eps1; ``e_gamma2_m`` = |E(gamma2)|; ``e_eps_m`` =
    lambda_eps * E_eps >= 0 (the eps1 -> eps2 term).  Eq. 107 is this condition with Z = Z_max."""
    p = plant_or_default(p)
    return (p.psi / (p.K1 * p.A_m2) * (2 * np.asarray(e_gamma2_m) + 2 * np.asarray(b_n) / (p.psi * _rg(p))
                                       - np.asarray(e_eps_m))
            - p.kz_ku * np.asarray(int_z_dt_m_s) - np.asarray(u_switch_v) * np.asarray(t_region2_s))
