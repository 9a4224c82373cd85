"""An independent reference of the sampled plant + VSC, written from shared/MODEL.md with numpy and
scipy only (it shares no code with vbmsweep): scipy solve_ivp integrates each control period with
U held, the controller decides at each sample from Table 1."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

TABLE2 = dict(A_m2=7.7e-3, g=9.81, K1=4.44e-4, K2=7.9355e3, kz_ku=3.31e-2, T2_s=36.3, rho=1e3, psi=3.4e-7)


def vsc_u(e, f_net, u_switch, a, b):
    if e > a:
        return -u_switch if f_net >= -b else 0.0
    if e < -a:
        return u_switch if f_net <= b else 0.0
    return 0.0


def reference_run(u_switch=14.0, a=0.5, b=0.035, z_ref=50.0, e0=1.0, f_dist=0.0, ts=0.1, horizon=600.0,
                  rtol=1e-10, atol=1e-12, method="DOP853", controller=None, start="trimmed", **plant):
    p = {**TABLE2, **plant}
    rg = p["rho"] * p["g"]

    def rhs(t, x, u):
        z, v, f = x
        f_net = f + f_dist - p["psi"] * rg * z
        dv = -v / p["T2_s"] - p["K2"] / (p["T2_s"] * rg) * f_net
        df = rg * p["K1"] * p["A_m2"] * (u - p["kz_ku"] * z) if u != 0 else 0.0
        return [v, dv, df]

    z0 = z_ref - e0
    # trimmed: F_net(0) = 0 with the disturbance; neutral: F(0) = psi rho g Z(0), F_net(0) = F_dist
    x = np.array([z0, 0.0, p["psi"] * rg * z0 - (f_dist if start == "trimmed" else 0.0)])
    n = int(round(horizon / ts))
    us, zs = [], [x[0]]
    for k in range(n):
        e = z_ref - x[0]
        f_net = x[2] + f_dist - p["psi"] * rg * x[0]
        u = controller(k * ts, x, e, f_net) if controller else vsc_u(e, f_net, u_switch, a, b)
        sol = solve_ivp(rhs, (k * ts, (k + 1) * ts), x, args=(u,), method=method, rtol=rtol, atol=atol)
        x = sol.y[:, -1]
        us.append(u)
        zs.append(x[0])
    return np.array(us), np.array(zs), x
