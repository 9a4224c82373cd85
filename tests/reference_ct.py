"""An independent continuous-time reference of the plant + VSC, written from shared/MODEL.md with
scipy only (it shares no code with vbmsweep): scipy's DOP853 at rtol 1e-12 integrates each mode,
with terminal events at the surfaces E = +-a and F_net = +-b, and sliding along F_net = +-b as a mode
of its own (the Filippov solution: F_net held, dF/dt = psi rho g V).  Mode changes follow from the
event that fired, not from tolerances on the state."""

from __future__ import annotations

import numpy as np
from reference import TABLE2
from scipy.integrate import solve_ivp


def ct_run(u_switch=14.0, a=0.5, b=0.035, z_ref=50.0, e0=1.0, f_dist=0.0, horizon=600.0, neutral=False, **plant):
    """Turning points, alpha, band exits and the growths of 3(a) and 3(b) of one run."""
    p = {**TABLE2, **plant}
    rg = p["rho"] * p["g"]
    q, k, r, kz, t2 = p["psi"] * rg, p["K2"] / (p["T2_s"] * rg), rg * p["K1"] * p["A_m2"], p["kz_ku"], p["T2_s"]

    def fnet(x):
        return x[2] + f_dist - q * x[0]

    def rhs(mode, side):
        def f(t, x):
            z, v, ff = x
            if mode == "slide":
                fn = -side * b  # on the surface F_net = d b, d = -side
                return [v, -v / t2 - k * fn, q * v]
            fn = ff + f_dist - q * z
            df = r * (-side * u_switch - kz * z) if mode == "motor" else 0.0
            return [v, -v / t2 - k * fn, df]
        return f

    z0 = z_ref - e0
    x = np.array([z0, 0.0, q * z0 - (0.0 if neutral else f_dist)])
    t = 0.0
    e = z_ref - z0
    side = np.sign(e) if abs(e) > a else 0.0  # the side of the band the run is on (0: inside)
    mode = "brake" if side == 0 or -side * fnet(x) > b else "motor"
    turns, exits, alpha = [], [], None
    # excursions outside the band: [side, peak |E|, begun after alpha]
    excursions = [[side, abs(e), False]] if side != 0 else []
    while t < horizon - 1e-9:
        evs = []

        def ev(fun, terminal=True, direction=0, name=""):
            fun.terminal, fun.direction, fun.name = terminal, direction, name
            evs.append(fun)

        ev(lambda t, x: x[1], terminal=(mode == "slide"), name="turn")
        if side == 0:
            ev(lambda t, x: (z_ref - x[0]) - a, direction=1, name="out")
            ev(lambda t, x: (z_ref - x[0]) + a, direction=-1, name="out")
        else:
            ev(lambda t, x: abs(z_ref - x[0]) - a, direction=-1, name="in")
            d = -side
            if mode == "brake":
                ev(lambda t, x: d * fnet(x) - b, direction=-1, name="surface")
            elif mode == "motor":
                ev(lambda t, x: d * fnet(x) - b, direction=1, name="surface")
            else:
                ev(lambda t, x: d * (r * (d * u_switch - kz * x[0]) - q * x[1]), direction=-1, name="lost")
        sol = solve_ivp(rhs(mode, side), (t, horizon), x, method="DOP853", rtol=1e-12, atol=1e-14,
                        events=evs)
        for i, fun in enumerate(evs):
            if fun.name == "turn":
                for tt, xx in zip(sol.t_events[i], sol.y_events[i]):
                    if abs(z_ref - xx[0]) > a and (sol.status != 1 or tt <= sol.t[-1]):
                        turns.append((tt, z_ref - xx[0]))
                        excursions[-1][1] = max(excursions[-1][1], abs(z_ref - xx[0]))
        if sol.status != 1:
            break
        t, x = sol.t[-1], sol.y[:, -1].copy()
        fired = [fun.name for i, fun in enumerate(evs) if fun.terminal and len(sol.t_events[i]) and
                 abs(sol.t_events[i][-1] - t) < 1e-12]
        e = z_ref - x[0]
        old = mode
        if "out" in fired:
            side = np.sign(e)
            excursions.append([side, a, alpha is not None])
            if alpha is not None:
                exits.append((t, side, abs(fnet(x))))
            mode = "motor" if -side * fnet(x) <= b else "brake"
        elif "in" in fired:
            side, mode = 0.0, "brake"
        elif "surface" in fired:
            d = -side
            rate_m = r * (d * u_switch - kz * x[0]) - q * x[1]
            if old == "brake":
                mode = "motor" if d * rate_m < 0 else "slide"
            else:
                mode = "brake" if d * (-q * x[1]) > 0 else "slide"
            if mode == "slide":
                x[2] = d * b - f_dist + q * x[0]
        elif "turn" in fired:  # end of a slide
            mode = "brake"
        elif "lost" in fired:
            mode = "motor"
        if old != "brake" and mode == "brake" and abs(e) > a and alpha is None:
            alpha = e
    out = {"turns": turns, "exits": exits, "alpha_e_m": alpha}
    # 3(a): the peaks of the excursions begun after alpha on alpha's side, each against the one
    # before, the first against |E(alpha)|
    g3a = np.nan
    if alpha is not None:
        ref, best = abs(alpha), -np.inf
        for s_, peak, after in excursions:
            if after and s_ == np.sign(alpha):
                best = max(best, peak - ref)
                ref = peak
        g3a = best if np.isfinite(best) else np.nan
    g3b, prev = -np.inf, {}
    for _, s, f in exits:
        if s in prev:
            g3b = max(g3b, f - prev[s])
        prev[s] = f
    out.update(growth_3a_m=g3a, growth_3b_n=g3b if np.isfinite(g3b) else np.nan)
    return out
