"""An independent numpy port of the per-period VSC recurrence (exact stepping, constant and load-step
disturbances, exact state), written by the independent review of issue 12 without the engine's
code: run in long double (80-bit) with long-double step matrices, it is a reference for the exact
discrete system against which both float64 engines' rounding error can be measured.

    simulate_ref(p)                       # long double, long-double Phi - I (displacement form)
    simulate_ref(p, np.float64, mats)     # the same port in float64 with given (Phi | Gamma) matrices
    simulate_ref(p, np.float64, mats, displacement=True)  # ... given (Phi - I | Gamma): the engine's form

Returns final_error_m, switch_count, brake_releases, diverged, diverged_at_s per run.
"""

from __future__ import annotations

import numpy as np


def expm_minus_identity_longdouble(a) -> np.ndarray:
    """exp(a) - I in long double without forming exp(a) (whose entries near 1 would hold their small
    part to 5e-20 absolute only): the Taylor series less its constant term, degree 30, on
    a / 2^s, then s doublings D(2x) = D(x)^2 + 2 D(x)."""
    a = np.asarray(a, np.longdouble)
    nrm = float(np.max(np.sum(np.abs(a), axis=0)))
    s = max(0, int(np.ceil(np.log2(nrm / 0.25)))) if nrm > 0 else 0
    x = a / np.longdouble(2.0) ** s
    eye = np.eye(a.shape[0], dtype=np.longdouble)
    tail = eye.copy()  # I + x/2! + x^2/3! + ...
    for k in range(30, 1, -1):
        tail = eye + (x @ tail) / np.longdouble(k)
    d = x @ tail
    for _ in range(s):
        d = d @ d + 2 * d
    return d


def _mode_aug(p, i, released: bool, dt) -> np.ndarray:
    """Augmented matrix of one mode (state Z, V, F; inputs U, F_dist) times dt, in long double
    (MODEL.md's signs)."""
    ld = np.longdouble
    rg = ld(p.rho[i]) * ld(p.g[i])
    k = ld(p.K2[i]) / (ld(p.T2_s[i]) * rg)
    kf = (rg * ld(p.K1[i]) * ld(p.A_m2[i])) if released else ld(0)
    a = np.zeros((5, 5), ld)
    a[0, 1] = 1
    a[1, 0] = k * ld(p.psi[i]) * rg
    a[1, 1] = -1 / ld(p.T2_s[i])
    a[1, 2] = -k
    a[2, 0] = -kf * ld(p.kz_ku[i])
    a[1, 4] = -k
    a[2, 3] = kf
    return a * ld(dt)


def simulate_ref(p, dtype=np.longdouble, mats=None, displacement: bool = False) -> dict[str, np.ndarray]:
    n = len(p.K2)
    P = {f: np.asarray(getattr(p, f), np.float64) for f in p._fields}
    if mats is None:  # long-double [Phi - I | Gamma]: Phi's small diagonal parts kept to long double
        m1 = np.stack([expm_minus_identity_longdouble(_mode_aug(p, i, True, P["ts_s"][i]))
                       for i in range(n)]).astype(dtype)
        m0 = np.stack([expm_minus_identity_longdouble(_mode_aug(p, i, False, P["ts_s"][i]))
                       for i in range(n)]).astype(dtype)
        displacement = True
    else:
        m1, m0 = (m.astype(dtype) for m in mats)
    n_run = np.round(P["horizon_s"] / P["ts_s"]).astype(np.int64)
    st, sn = P["step_times_s"], P["step_n"]

    def fdist(k, half):
        t = k * P["ts_s"] + (0.5 * P["ts_s"] if half else 0.0)
        return (P["f_dist_n"] + np.sum(np.where(t[:, None] >= st, sn, 0.0), axis=1)).astype(dtype)

    rg = P["rho"] * P["g"]
    z0 = P["z_ref_m"] - P["e0_m"]
    fd0 = P["f_dist_n"] + np.sum(np.where(0.0 >= st, sn, 0.0), axis=1)
    z, v, f = z0.astype(dtype), np.zeros(n, dtype), (P["psi"] * rg * z0 - fd0).astype(dtype)
    rg_d, psi, zref = rg.astype(dtype), P["psi"].astype(dtype), P["z_ref_m"].astype(dtype)
    a, b = P["a_m"].astype(dtype), P["b_n"].astype(dtype)
    u_sw = np.minimum(P["u_switch_v"], P["battery_v"]).astype(dtype)
    f_lim = (P["rho"] * P["g"] * P["vbm_volume_m3"]).astype(dtype)
    kf = rg_d * P["K1"].astype(dtype) * P["A_m2"].astype(dtype)
    kz = P["kz_ku"].astype(dtype)
    live, u_prev = np.ones(n, bool), np.zeros(n, dtype)
    switches, releases = np.zeros(n, np.int64), np.zeros(n, np.int64)
    div_at = np.full(n, np.nan)
    div_depth, div_err, surf = P["div_depth_m"].astype(dtype), P["div_error_m"].astype(dtype), P["div_surface"] > 0.5
    for k in range(int(n_run.max())):
        kk = np.full(n, float(k))
        live &= k < n_run
        if not live.any():
            break
        fd = fdist(kk, False)
        f_net = f + fd - psi * rg_d * z
        e = zref - z
        u = np.where((e > a) & (f_net >= -b), -u_sw, np.where((e < -a) & (f_net <= b), u_sw, 0.0)).astype(dtype)
        rate = kf * (u - kz * z)
        blocked = ((f >= f_lim) & (rate > 0)) | ((f <= -f_lim) & (rate < 0))
        released = (u != 0) & ~blocked
        m = np.where(released[:, None, None], m1, m0)
        xn = np.einsum("nij,nj->ni", m[:, :3, :], np.stack([z, v, f, u, fdist(kk, True)], axis=1))
        if displacement:  # mats are [Phi - I | Gamma] (the engine's form)
            xn = np.stack([z, v, f], axis=1) + xn
        zn, vn, fn = xn[:, 0], xn[:, 1], np.clip(np.where(released, xn[:, 2], f), -f_lim, f_lim)
        switches += (live & (u != u_prev)).astype(np.int64)
        releases += (live & (u_prev == 0) & (u != 0)).astype(np.int64)
        z, v, f = np.where(live, zn, z), np.where(live, vn, v), np.where(live, fn, f)
        u_prev = np.where(live, u, u_prev)
        out = ((z < 0) & surf) | (z > div_depth) | (np.abs(zref - z) > div_err) | ~np.isfinite(z)
        div_at = np.where(live & out, (k + 1) * P["ts_s"], div_at)
        live &= ~out
    return dict(final_error_m=(zref - z).astype(np.float64), switch_count=switches, brake_releases=releases,
                diverged=np.isfinite(div_at), diverged_at_s=div_at)
