"""The repaired statement: the proof's own half-cycle, with its crossing time corrected, as a
return map whose fixed point predicts the limit cycle, and a bound that can be checked before a run.

**The half-cycle map (paper §4.3-4.4, corrected).**  From a turning point on one side (|E| = E_in > a,
V = 0, F_net = -+b: the end of a slide, gamma2 or eps2) to the next turning point on the other side:

1. the brake holds F (eqs. 36-38), so F_net = -b - psi rho g w after the vehicle has moved w towards
   and past the target, and (w, V) is the brake mode's pair of exponentials from rest: the closed
   form, solved for the far band edge w = E_in + a (beta, eq. 39), gives V(beta) exactly;
2. region 2 is crossed from F_net(beta) = -b - psi rho g (a + E_in) (eq. 38) to +b, the corrected
   eq. 94 (the paper stops at 0): t = (2 b + psi rho g (a + E_in)) / eta with the plant's own rate
   eta = rho g K1 A (U_switch -+ (kz/ku) Z) - psi rho g V at the band edge (eq. 12; on the 2a side
   the pressure helps the motor); over t the vehicle moves V t and V changes by -t (V/T2 + k F_mean)
   with F_mean the mean F_net of the crossing (F_net is linear in time there);
3. it slides along F_net = +-b until V = 0 (eq. 50, exact): |E(gamma2)| = |E(gamma1)| + Delta E(V(gamma1)).

Composed for both sides this is the return map |E(alpha)| -> |E(eps2)| of the proof; its fixed
point (L_a on alpha's side, L_b on the other) is the **predicted limit cycle**
(:func:`predicted_limit_cycle_m`), a function of (U_switch, a, b, Z_ref, the plant) alone.
"""

from __future__ import annotations

import numpy as np

from .bounds import _rg, delta_e_m, plant_or_default


def _brake_exit(e_in, a, b, p):
    """Brake mode from rest at a turning point (F_net = -b towards the target): the time and the
    speed at which the vehicle has moved ``e_in + a`` (the far band edge, beta)."""
    rg = _rg(p)
    q, k, t2 = p.psi * rg, p.K2 / (p.T2_s * rg), p.T2_s
    disc = np.sqrt(1 / t2 ** 2 + 4 * k * q)
    l1, l2 = 0.5 * (-1 / t2 + disc), 0.5 * (-1 / t2 - disc)
    w_eq = -np.asarray(b) / q  # where F_net = -b - q w would vanish: behind the start
    c1 = -l2 * (-w_eq) / (l1 - l2)
    c2 = -w_eq - c1

    def w(t):
        with np.errstate(over="ignore", invalid="ignore"):
            return w_eq + c1 * np.exp(l1 * t) + c2 * np.exp(l2 * t)

    target = np.asarray(e_in) + np.asarray(a)
    lo, hi = np.zeros(np.shape(target)), np.full(np.shape(target), 1.0)
    for _ in range(200):  # bracket: w grows without bound (the psi mode)
        short = w(hi) < target
        if not short.any():
            break
        hi = np.where(short, 2 * hi, hi)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        below = w(mid) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    t = 0.5 * (lo + hi)
    return t, c1 * l1 * np.exp(l1 * t) + c2 * l2 * np.exp(l2 * t)


def half_cycle_m(e_in, u_switch_v, a_m, b_n, z_ref_m, towards: int, p=None):
    """|E| at the next turning point from a turning point with |E| = ``e_in`` (module docstring).
    ``towards`` = +1 when the far side is below the band (E < -a, region 2b: the motor raises F
    against the pressure), -1 when it is above (region 2a: the pressure helps)."""
    p = plant_or_default(p)
    rg = _rg(p)
    q, k, t2 = p.psi * rg, p.K2 / (p.T2_s * rg), p.T2_s
    e_in, a, b = (np.asarray(x, float) for x in (e_in, a_m, b_n))
    _, v_beta = _brake_exit(e_in, a, b, p)
    z_edge = np.asarray(z_ref_m, float) + towards * a
    eta = rg * p.K1 * p.A_m2 * (np.asarray(u_switch_v, float) - towards * p.kz_ku * z_edge) - q * v_beta
    force = 2 * b + q * (a + e_in)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cross = np.where(eta > 0, force / eta, np.inf)
    f_mean = 0.5 * (-b - q * (a + e_in) + b)  # F_net linear from F_net(beta) to +b (folded)
    v_gamma1 = v_beta - t_cross * (v_beta / t2 + k * f_mean)
    e_gamma1 = a + v_beta * t_cross
    ok = np.isfinite(t_cross) & (v_gamma1 > 0)
    with np.errstate(invalid="ignore"):
        return np.where(ok, e_gamma1 + delta_e_m(np.where(ok, v_gamma1, 1.0), b, p), np.inf)


def predicted_limit_cycle_m(u_switch_v, a_m, b_n, z_ref_m, p=None, iterations: int = 200):
    """The fixed point of the proof's return map: ``(L_above, L_below)``, the predicted |E| of the
    limit cycle's turning points above the band (E > a) and below it (E < -a) [m]; inf where a
    crossing cannot be made (the motor does not beat the pressure load)."""
    e = 2.0 * np.asarray(a_m, float) * np.ones(np.broadcast(u_switch_v, a_m, b_n, z_ref_m).shape)
    for _ in range(iterations):
        below = half_cycle_m(e, u_switch_v, a_m, b_n, z_ref_m, +1, p)  # from above the band to below it
        above = half_cycle_m(below, u_switch_v, a_m, b_n, z_ref_m, -1, p)
        with np.errstate(invalid="ignore"):
            done = np.all(~np.isfinite(above) | (np.abs(above - e) < 1e-12))
        if done:
            e = above
            break
        e = np.where(np.isfinite(above), above, np.inf)
    below = half_cycle_m(e, u_switch_v, a_m, b_n, z_ref_m, +1, p)
    return e, below
