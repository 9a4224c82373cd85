"""The repaired statement: the proof's own half-cycle, with its crossing time corrected, as a
return map whose fixed point predicts the limit cycle, and a bound that can be checked before a run.

**The half-cycle map (paper §4.3-4.4, corrected).**  From a turning point on one side (|E| = E_in > a,
V = 0, F_net = -+b: the end of a slide, gamma2 or eps2) to the next turning point on the other side:

1. the brake holds F (eqs. 36-38), so F_net = -b - psi rho g w after the vehicle has moved w towards
   and past the target, and (w, V) is the brake mode's pair of exponentials from rest: the closed
   form, solved for the far band edge w = E_in + a (beta, eq. 39), gives V(beta) exactly;
2. region 2 is crossed from F_net(beta) = -b - psi rho g (a + E_in) (eq. 38) to +b, the corrected
   eq. 94 (the paper stops at 0), under the motor (eq. 12's rate, the pressure load growing as the
   vehicle sinks on; on the 2a side the pressure helps);
3. it slides along F_net = +-b until V = 0 (eq. 50, exact): |E(gamma2)| = |E(gamma1)| + Delta E(V(gamma1)).

The proof takes step 2 at constant speed with F_net linear in time: t = (2 b + psi rho g (a + E_in))
/ eta at the band edge's rate eta = rho g K1 A (U_switch -+ (kz/ku) Z) - psi rho g V
(:func:`half_cycle_linear_m`).  That holds while the crossing is short; where the motor barely beats
the load it is long (tens of seconds, against T2 = 36.3 s), V decays and the vehicle sinks on into
a rising load, and the constant-speed step overestimates the next turning point (by 9.6 % at 2.0 V,
b = 0.07 N, Z_ref = 56.3 m).  :func:`half_cycle_m` crosses region 2 in the motor mode's closed form
instead (the 3-D affine system with U = +-U_switch, :class:`vbmsweep.engine.continuous.ClosedForms`),
ending at F_net = +-b or where V turns first; a turn inside that motor stretch (F_net short of the
surface) starts the next half-cycle with the motor still on until F_net reaches the surface, so the
map carries (|E|, F_net) at each turning point.

Composed for both sides this is the return map |E(alpha)| -> |E(eps2)| of the proof; its fixed
point (L_a on alpha's side, L_b on the other) is the **predicted limit cycle**
(:func:`predicted_limit_cycle_m`), a function of (U_switch, a, b, Z_ref, the plant) alone.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from ..engine.continuous import ClosedForms
from .bounds import delta_e_m, plant_or_default

PLANT_ATTRS = ("rho", "g", "K1", "A_m2", "psi", "K2", "T2_s", "kz_ku")


def _rg(p):
    return np.asarray(p.rho, float) * np.asarray(p.g, float)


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


def half_cycle_linear_m(e_in, u_switch_v, a_m, b_n, z_ref_m, towards: int, p=None):
    """The proof's own half-cycle (module docstring, step 2 as the proof takes it: region 2 crossed at
    constant speed and a linear F_net): |E| at the next turning point from a turning point with
    |E| = ``e_in`` at the end of a slide.  ``towards`` = +1 when the far side is below the band
    (E < -a, region 2b: the motor raises F against the pressure), -1 when it is above (region 2a:
    the pressure helps).  It overestimates where the crossing is long (:func:`half_cycle_m`)."""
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



# ----- the half-cycle with region 2 crossed exactly ----------------------------------------------

CROSSING_GRID = 8
"""Grid points per look for the end of a region-2 crossing (then bisection to the last bit)."""
START_TURNS = 3
"""Turning points predicted from the start for the repaired conclusions' caps (the return map is
increasing, so later ones lie between these and the cycle)."""
START_OUTSIDE_BAND = 1e-3
"""The fixed-point iteration starts at |E| = a (1 + this), at rest on the surface."""
CROSSING_TIME_TOL_S = 1e-11
"""The bisection stops once every crossing time is bracketed this closely [s] (the turning point to
about 1e-12 m)."""
CROSSING_MAX_S = 20_000.0
"""A crossing not finished by then is not made (the motor does not beat the pressure load) [s]."""


def _first_event(forms, idx, x0, s, event, t_guess):
    """The first time after ``x0`` (m, 3) at which ``event(states, rows) >= 0`` under U = s U_switch
    (the motor mode's closed form): a grid over [0, T], T doubled from ``t_guess`` until it brackets
    the event (inf where none by CROSSING_MAX_S), then bisection.  ``(t, state)``."""
    m = len(idx)
    lo, hi = np.zeros(m), np.full(m, np.nan)
    start = np.zeros(m)
    span = np.clip(np.where(np.isfinite(t_guess), 2.0 * t_guess, 100.0), 1.0, CROSSING_MAX_S)
    frac = np.arange(1, CROSSING_GRID + 1) / CROSSING_GRID
    look = np.arange(m)
    with np.errstate(over="ignore", invalid="ignore"):  # the look past a crossing never made
        while len(look):
            tau = start[look, None] + span[look, None] * frac[None, :]
            hit = event(forms.motor_state(idx[look], x0[look], tau, s[look]), look) >= 0
            found = hit.any(axis=1)
            j = np.argmax(hit, axis=1)[found]
            got = look[found]
            hi[got] = tau[found, j]
            lo[got] = np.where(j > 0, tau[found, np.maximum(j - 1, 0)], start[got])
            look = look[~found]
            start[look] += span[look]
            span[look] *= 2.0
            look = look[start[look] < CROSSING_MAX_S]
        rows = np.flatnonzero(np.isfinite(hi))
        lo, hi = lo[rows], hi[rows]
        while len(rows) and np.max(hi - lo) > CROSSING_TIME_TOL_S:
            mid = 0.5 * (lo + hi)
            past = event(forms.motor_state(idx[rows], x0[rows], mid[:, None], s[rows]), rows)[:, 0] >= 0
            lo, hi = np.where(past, lo, mid), np.where(past, mid, hi)
    t, state = np.full(m, np.inf), np.full((m, 3), np.nan)
    t[rows] = hi
    state[rows] = forms.motor_state(idx[rows], x0[rows], hi[:, None], s[rows])[:, 0]
    return t, state


def _brake_to_edge(forms, idx, x0, edge, towards):
    """Brake mode from ``x0`` (moving towards the far band edge) to that edge, Z = ``edge``: the state
    there (the brake mode's two exponentials; the distance grows monotonically)."""
    m = len(idx)
    short = lambda t: towards * (forms.brake(idx, x0, t[:, None])[:, 0, 0] - edge) < 0  # noqa: E731
    lo, hi = np.zeros(m), np.ones(m)
    for _ in range(200):
        s = short(hi)
        if not s.any():
            break
        hi = np.where(s, 2.0 * hi, hi)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        s = short(mid)
        lo, hi = np.where(s, mid, lo), np.where(s, hi, mid)
    return forms.brake(idx, x0, hi[:, None])[:, 0]


def _half_cycle_exact(forms, pl, idx, e_in, phi_in, towards):
    """One half-cycle from a turning point (|E| = ``e_in``, V = 0, the force towards the target
    ``phi_in`` = -towards F_net, b at the end of a slide) on the side ``-towards`` of the band:
    ``(e_out, phi_out)`` at the next turning point, on the side ``towards`` (inf: not reached).

    1. Where ``phi_in < b`` (the turn came inside a motor stretch, F_net not yet at the surface, or
       the start at rest with F_net = 0) the motor goes on until -towards F_net = b or the band edge;
    2. the brake holds F until the far band edge (beta);
    3. the motor (U = towards U_switch) crosses region 2, in the motor mode's closed form, until
       towards F_net = b (gamma1, eq. 94 to +-b) or V = 0 first (then that is the turning point);
    4. from gamma1 it slides on F_net = towards b until V = 0 (eq. 50)."""
    n = len(idx)
    towards = np.broadcast_to(np.asarray(towards, float), (n,))
    pl = pl.take(idx)
    q, b = pl.q, pl.b_n
    z0 = pl.z_ref_m - towards * e_in
    x = np.stack([z0, np.zeros(n), -towards * phi_in + q * z0], axis=-1)
    e_out, phi_out = np.full(n, np.inf), np.full(n, np.nan)
    alive = np.isfinite(e_in)
    fnet = lambda st, w: st[..., 2] - q[w][:, None] * st[..., 0] if st.ndim == 3 else st[..., 2] - q[w] * st[..., 0]  # noqa: E731

    pre = alive & (phi_in < b * (1 - 1e-12))
    if pre.any():
        w = np.flatnonzero(pre)
        def ev(st, j):  # the surface reached, or the band entered first (the brake then takes over)
            ww = w[j]
            into_band = towards[ww][:, None] * (st[..., 0] - pl.z_ref_m[ww][:, None]) + pl.a_m[ww][:, None]
            return np.maximum(-towards[ww][:, None] * fnet(st, ww) - b[ww][:, None], into_band)

        t, st = _first_event(forms, idx[w], x[w], -towards[w], ev, np.full(len(w), 1.0))
        x[w] = st
        alive[w[~np.isfinite(t)]] = False
    w = np.flatnonzero(alive)
    if len(w) == 0:
        return e_out, phi_out
    xb = _brake_to_edge(forms, idx[w], x[w], pl.z_ref_m[w] + towards[w] * pl.a_m[w], towards[w])
    tw = towards[w]
    rg_k1a = pl.r[w]
    eta = rg_k1a * (pl.u_switch_v[w] - tw * pl.kz[w] * xb[:, 0]) - q[w] * np.abs(xb[:, 1])
    force = tw * fnet(xb, w) + b[w]
    with np.errstate(divide="ignore", invalid="ignore"):
        guess = np.where(eta > 0, np.abs(force) / eta, np.nan)

    def ev(st, j):
        ww = w[j]
        return np.maximum(towards[ww][:, None] * fnet(st, ww) - b[ww][:, None], -towards[ww][:, None] * st[..., 1])

    t, st = _first_event(forms, idx[w], xb, tw, ev, guess)
    made = np.isfinite(t)
    v_end = tw * st[:, 1]
    e_end = tw * (st[:, 0] - pl.z_ref_m[w])
    on_surface = made & (v_end > 0)
    with np.errstate(invalid="ignore"):
        slide = _slide_m(np.where(on_surface, v_end, 1.0), pl, w)
    e_out[w] = np.where(made, e_end + np.where(on_surface, slide, 0.0), np.inf)
    phi_out[w] = np.where(on_surface, b[w], np.clip(tw * fnet(st, w), 0.0, b[w]))
    return e_out, phi_out


def _slide_m(v, pl, w):
    """Delta E(V) of eq. 50 (the slide on F_net = +-b from speed V to rest) with the plant of runs ``w``."""
    c = pl.k[w] * pl.t2[w] * pl.b_n[w]  # K2 b / (rho g)
    return pl.t2[w] * (v - c * np.log1p(v / c))


def _settings(u_switch_v, a_m, b_n, z_ref_m, p, *extra):
    """The distinct settings among broadcast (U_switch, a, b, Z_ref, plant, ``extra`` columns):
    ``(closed loop of each, the extra columns of each, the index of each input's setting)``."""
    from ..engine.continuous import Plant

    cols = np.broadcast_arrays(*(np.asarray(x, float) for x in (u_switch_v, a_m, b_n, z_ref_m)),
                               *(np.asarray(getattr(p, k), float) for k in PLANT_ATTRS),
                               *(np.asarray(x, float) for x in extra))
    shape = cols[0].shape
    table = np.stack([c.ravel() for c in cols], axis=1)
    uniq, inverse = np.unique(table, axis=0, return_inverse=True)
    plant = SimpleNamespace(**{k: uniq[:, 4 + i] for i, k in enumerate(PLANT_ATTRS)})
    pl = Plant.of_setting(plant, uniq[:, 0], uniq[:, 1], uniq[:, 2], uniq[:, 3])
    return pl, uniq[:, 4 + len(PLANT_ATTRS):].T, inverse.reshape(shape)


def half_cycle_m(e_in, u_switch_v, a_m, b_n, z_ref_m, towards: int, p=None):
    """|E| at the next turning point from a turning point with |E| = ``e_in`` at the end of a slide
    (V = 0, F_net = -towards b), region 2 crossed exactly (:func:`_half_cycle_exact`); ``towards`` as
    in :func:`half_cycle_linear_m`.  inf where the crossing is not made."""
    p = plant_or_default(p)
    pl, _, inv = _settings(u_switch_v, a_m, b_n, z_ref_m, p)
    e_in = np.broadcast_to(np.asarray(e_in, float), np.broadcast_shapes(np.shape(e_in), inv.shape))
    runs = np.broadcast_to(inv, e_in.shape).ravel()
    e, _ = _half_cycle_exact(ClosedForms(pl), pl, runs, e_in.ravel(), pl.b_n[runs], towards)
    return e.reshape(e_in.shape)


def predicted_limit_cycle_m(u_switch_v, a_m, b_n, z_ref_m, p=None, crossing: str = "exact",
                            iterations: int = 400):
    """The fixed point of the proof's return map: ``(L_above, L_below)``, the predicted |E| of the
    limit cycle's turning points above the band (E > a) and below it (E < -a) [m]; inf where a
    crossing cannot be made (the motor does not beat the pressure load).  ``crossing``: ``"exact"``
    (region 2 in the motor mode's closed form, :func:`half_cycle_m`) or ``"linear"`` (as the proof
    takes it, :func:`half_cycle_linear_m`)."""
    p = plant_or_default(p)
    if crossing == "linear":
        return _fixed_point_linear(u_switch_v, a_m, b_n, z_ref_m, p, iterations)
    if crossing != "exact":
        raise ValueError(f"crossing: {crossing!r} is not one of 'exact', 'linear'")
    pl, _, inv = _settings(u_switch_v, a_m, b_n, z_ref_m, p)
    forms = ClosedForms(pl)
    n = len(pl.b_n)
    # from a turning point just outside the band: the return map is increasing, so the orbit climbs
    # to the cycle nearest the band (a start farther out, 2a, can lie outside that cycle's basin)
    e, phi = pl.a_m * (1.0 + START_OUTSIDE_BAND), pl.b_n.copy()
    below, above = np.full(n, np.inf), np.full(n, np.inf)
    active = np.arange(n)
    for _ in range(iterations):
        lo, phi_lo = _half_cycle_exact(forms, pl, active, e[active], phi[active], +1.0)
        hi, phi_hi = _half_cycle_exact(forms, pl, active, lo, phi_lo, -1.0)
        below[active], above[active] = lo, hi
        with np.errstate(invalid="ignore"):
            settled = ~np.isfinite(hi) | (np.abs(hi - e[active]) <= 1e-12 * np.maximum(1.0, hi))
        e[active], phi[active] = hi, np.where(np.isfinite(hi), phi_hi, phi[active])
        active = active[~settled]
        if len(active) == 0:
            break
    below = np.where(np.isfinite(above), below, np.inf)
    return above[inv], below[inv]


def predicted_turns_m(e0_m, u_switch_v, a_m, b_n, z_ref_m, p=None, count: int = 3):
    """The first ``count`` turning points (signed E [m], in order) of a run started at rest at E0
    with F_net = 0 (the trimmed start), by the exact half-cycle map (:func:`half_cycle_m`; the start
    is a turn with the motor still to bring F_net to the surface): known before the run.  NaN for a
    start inside the band (it stays at rest); inf once a crossing is not made.  Shape
    ``broadcast + (count,)``."""
    p = plant_or_default(p)
    pl, _, inv = _settings(u_switch_v, a_m, b_n, z_ref_m, p)
    e0 = np.broadcast_to(np.asarray(e0_m, float), np.broadcast_shapes(np.shape(e0_m), inv.shape))
    runs = np.broadcast_to(inv, e0.shape).ravel()
    e = np.abs(e0.ravel())
    towards = np.sign(e0.ravel())  # the first turn is on the other side
    moves = e > pl.a_m[runs]
    phi = np.zeros(len(e))
    out = np.full((len(e), count), np.nan)
    forms = ClosedForms(pl)
    for k in range(count):
        live = np.flatnonzero(moves & np.isfinite(e))
        if len(live) == 0:
            break
        e_next, phi_next = _half_cycle_exact(forms, pl, runs[live], e[live], phi[live], towards[live])
        out[live, k] = -towards[live] * e_next
        e[live], phi[live] = e_next, phi_next
        towards = -towards
    out[moves[:, None] & ~np.isfinite(out)] = np.inf
    return out.reshape(e0.shape + (count,))


def _fixed_point_linear(u_switch_v, a_m, b_n, z_ref_m, p, iterations):
    e = 2.0 * np.asarray(a_m, float) * np.ones(np.broadcast(u_switch_v, a_m, b_n, z_ref_m).shape)
    for _ in range(iterations):
        below = half_cycle_linear_m(e, u_switch_v, a_m, b_n, z_ref_m, +1, p)  # from above the band to below it
        above = half_cycle_linear_m(below, u_switch_v, a_m, b_n, z_ref_m, -1, p)
        with np.errstate(invalid="ignore"):
            done = np.all(~np.isfinite(above) | (np.abs(above - e) < 1e-12))
        if done:
            e = above
            break
        e = np.where(np.isfinite(above), above, np.inf)
    return e, half_cycle_linear_m(e, u_switch_v, a_m, b_n, z_ref_m, +1, p)


# ----- the repaired variant: checkable before the run --------------------------------------------

def overshoot_bound_m(e_in, u_switch_v, a_m, b_n, z_ref_m, towards: int, p=None):
    """A proven upper bound on the next turning point's |E| from a turning point at ``e_in``.

    No speed of the half-cycle exceeds the eq. 92 bound v = K2 psi (a + E_in) + K2 b/(rho g), the
    steady sink speed of the largest |F_net| (reached at beta; F_net then rises monotonically to
    the surface).  So after t s of the crossing the vehicle is at most v t past the band edge, where
    the motor's rate is at least eta0 - r (kz/ku) v t (eta0 = r (U_switch -+ (kz/ku) Z_edge) - psi
    rho g v, r = rho g K1 A), and F_net has gained at least eta0 t - r (kz/ku) v t^2 / 2: the crossing
    of 2 b + psi rho g (a + E_in) is made by the first root t* of that quadratic, and the turning
    point lies within a + v t* + Delta E(v) (eq. 50, increasing in V).  inf where no root exists
    (the motor cannot be shown to beat the load before the vehicle has sunk too far)."""
    from .bounds import v_gamma1_mps

    p = plant_or_default(p)
    rg = _rg(p)
    q, r = p.psi * rg, rg * p.K1 * p.A_m2
    e_in, a, b = (np.asarray(x, float) for x in (e_in, a_m, b_n))
    v = v_gamma1_mps(e_in, b, a, p)
    force = 2 * b + q * (a + e_in)
    z_edge = np.asarray(z_ref_m, float) + towards * a
    with np.errstate(divide="ignore", invalid="ignore"):  # e_in = inf: a crossing not made before
        eta0 = r * (np.asarray(u_switch_v, float) - towards * p.kz_ku * z_edge) - q * v
        disc = eta0 ** 2 - 2.0 * r * p.kz_ku * v * force
        t = np.where((eta0 > 0) & (disc >= 0), 2.0 * force / (eta0 + np.sqrt(np.maximum(disc, 0.0))), np.inf)
        return np.where(np.isfinite(t), a + v * t + delta_e_m(v, b, p), np.inf)


def a_priori_peaks_m(e0_m, u_switch_v, a_m, b_n, z_ref_m, p=None, half_cycles: int = 80):
    """The largest |E| a run can reach above and below the band, bounded before the run: the start
    |E0| and the turning points :func:`overshoot_bound_m` allows in turn from it, over
    ``half_cycles`` half-cycles (the bound map contracts onto its own fixed point, so its maximum is
    reached early).  ``(above_max, below_max)`` [m]; inf where some crossing cannot be made."""
    e0 = np.asarray(e0_m, float)
    shape = np.broadcast(e0, u_switch_v, a_m, b_n, z_ref_m).shape
    above = np.where(e0 > 0, np.abs(e0), 0.0) * np.ones(shape)
    below = np.where(e0 < 0, np.abs(e0), 0.0) * np.ones(shape)
    cur = np.abs(e0) * np.ones(shape)
    side = np.sign(e0) * np.ones(shape)  # the side the current turning point is on
    for _ in range(half_cycles):
        nxt = np.where(side > 0, overshoot_bound_m(cur, u_switch_v, a_m, b_n, z_ref_m, 1, p),
                       overshoot_bound_m(cur, u_switch_v, a_m, b_n, z_ref_m, -1, p))
        side = -side
        above = np.where(side > 0, np.maximum(above, nxt), above)
        below = np.where(side < 0, np.maximum(below, nxt), below)
        cur = nxt
    return above, below


def admissible_repaired(u_switch_v, e0_m, a_m, b_n, z_ref_m, p=None):
    """The repaired variant's condition, checked before the run from the mission alone: U_switch
    beats the pressure load at the a-priori deepest point Z_max = Z_ref + (largest |E| below the
    band, :func:`a_priori_peaks_m`) with the eq. 113 terms of the motion (eq. 113 at eta -> 0+:
    U_switch > (kz/ku) Z_max + K2 psi b/(rho g K1 A) + K2 psi^2 (a + E_max)/(K1 A)), so every
    region-2 crossing and every slide of the cycle can be made; and the a-priori shallowest point,
    Z_ref - (largest |E| above the band), stays below the surface.  ``(admissible, z_max_m, lower_v)``."""
    from .bounds import lower_113_v

    p = plant_or_default(p)
    above, below = a_priori_peaks_m(e0_m, u_switch_v, a_m, b_n, z_ref_m, p)
    e_max = np.maximum(above, below)
    z_max = np.asarray(z_ref_m, float) + below
    with np.errstate(invalid="ignore"):
        lower = np.where(np.isfinite(e_max), lower_113_v(0.0, e_max, b_n, a_m, z_max, p), np.inf)
    submerged = np.asarray(z_ref_m, float) - above > 0  # a run that surfaces has left the envelope
    return (np.asarray(u_switch_v, float) > lower) & submerged, z_max, lower


def repaired_growths(peaks, exits, alpha_e_m, u_switch_v, a_m, b_n, z_ref_m, p=None, e0_m=None):
    """The repaired conclusions' margins per run (> 0: broken) from its turning points ``peaks``
    (signed, in order, NaN-padded rows; the first, the start's excursion, precedes alpha) and the
    |F_net| of its band exits after alpha ``exits``.  The caps are known before the run: L (the
    predicted limit cycle, :func:`predicted_limit_cycle_m`) and the first turning points the exact
    map predicts from the start at E0 (:func:`predicted_turns_m`; ``e0_m`` defaults to the first
    peak, the start itself):

    - 3(a)': every later turning point on alpha's side has |E| <= E_cap_a = max(|E(alpha)|, L on
      that side, the predicted first turning points on that side): the run contracts onto the
      cycle from wherever its start puts it (a start beyond the cycle returns from above it, with
      |E(alpha)| below it); ``max |peak| - E_cap_a``;
    - 3(b)': every band exit has |F_net| <= b + psi rho g (a + E_cap), E_cap = the largest of
      |E(alpha)|, L on both sides, the half-cycle from |E(alpha)| and the predicted first turning
      points: the exit force of a turning point no farther out (eq. 38).

    NaN where there is nothing to compare."""
    p = plant_or_default(p)
    q = p.psi * _rg(p)
    peaks = np.atleast_2d(np.asarray(peaks, float))
    exits = np.atleast_2d(np.asarray(exits, float))
    ea = np.abs(np.asarray(alpha_e_m, float))
    s = np.sign(np.asarray(alpha_e_m, float))
    shape = np.shape(ea)
    e0 = peaks[:, 0] if e0_m is None else np.broadcast_to(np.asarray(e0_m, float), shape)
    l_above, l_below = predicted_limit_cycle_m(u_switch_v, a_m, b_n, z_ref_m, p)
    l_above, l_below = (np.broadcast_to(x, shape) for x in (l_above, l_below))
    l_side = np.where(s > 0, l_above, l_below)
    later = peaks[:, 1:] if peaks.shape[1] > 1 else np.full((len(peaks), 0), np.nan)
    mine = np.where(np.sign(later) == s[:, None], np.abs(later), np.nan)
    turns = np.full(shape + (START_TURNS,), np.nan)
    other = np.full(shape, np.nan)
    live = np.flatnonzero(np.isfinite(ea) & np.isfinite(e0))
    pick = lambda x, rows: np.broadcast_to(np.asarray(x, float), shape)[rows]  # noqa: E731
    if len(live):
        turns[live] = predicted_turns_m(e0[live], pick(u_switch_v, live), pick(a_m, live), pick(b_n, live),
                                        pick(z_ref_m, live), _rows_of(p, live, shape), START_TURNS)
    turns = np.where(np.isfinite(turns), turns, np.nan)  # a turn the map misses raises no cap
    with np.errstate(invalid="ignore"), np.errstate(all="ignore"):
        same = np.where(np.sign(turns) == s[:, None], np.abs(turns), np.nan)
        cap_a = np.fmax(np.maximum(ea, l_side), np.nanmax(np.where(np.isnan(same), -np.inf, same), axis=1))
        g3a = np.nanmax(np.where(np.isfinite(mine), mine - cap_a[:, None], -np.inf), axis=1, initial=-np.inf)
        for side in (1, -1):  # the half-cycle from alpha's turning point, to the other side
            rows = np.flatnonzero((s == side) & np.isfinite(ea))
            if len(rows):
                other[rows] = half_cycle_m(ea[rows], pick(u_switch_v, rows), pick(a_m, rows), pick(b_n, rows),
                                           pick(z_ref_m, rows), side, _rows_of(p, rows, shape))
        e_cap = np.nanmax(np.column_stack([ea, l_above, l_below, np.where(np.isfinite(other), other, np.nan),
                                           np.abs(turns)]), axis=1)
        f_cap = np.asarray(b_n, float) + q * (np.asarray(a_m, float) + e_cap)
        g3b = np.nanmax(np.where(np.isfinite(exits), exits - f_cap[:, None], -np.inf), axis=1, initial=-np.inf)
    return np.where(np.isfinite(g3a), g3a, np.nan), np.where(np.isfinite(g3b), g3b, np.nan)


def _rows_of(p, rows, shape):
    """The plant of ``rows`` only (per-row plant arrays of ``shape`` taken; scalars kept)."""
    return SimpleNamespace(**{k: (np.broadcast_to(np.asarray(getattr(p, k), float), shape)[rows]
                                  if np.ndim(getattr(p, k)) else getattr(p, k)) for k in PLANT_ATTRS})
