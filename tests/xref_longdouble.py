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


COMPACT_EVERY = 1000
"""Periods between compactions of simulate_ref's working set."""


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
    rg = P["rho"] * P["g"]
    z0 = P["z_ref_m"] - P["e0_m"]
    fd0 = P["f_dist_n"] + np.sum(np.where(0.0 >= P["step_times_s"], P["step_n"], 0.0), axis=1)
    # per-run arrays: the constants, then the state; every COMPACT_EVERY periods the finished runs
    # are written out and dropped (the loop runs to the longest run: most are done long before)
    r = dict(idx=np.arange(n), n_run=n_run, ts=P["ts_s"], f_dist=P["f_dist_n"], st=P["step_times_s"],
             sn=P["step_n"], m1=m1, m0=m0, rg_d=rg.astype(dtype), psi=P["psi"].astype(dtype),
             zref=P["z_ref_m"].astype(dtype), a=P["a_m"].astype(dtype), b=P["b_n"].astype(dtype),
             u_sw=np.minimum(P["u_switch_v"], P["battery_v"]).astype(dtype),
             f_lim=(P["rho"] * P["g"] * P["vbm_volume_m3"]).astype(dtype),
             kf=rg.astype(dtype) * P["K1"].astype(dtype) * P["A_m2"].astype(dtype), kz=P["kz_ku"].astype(dtype),
             div_depth=P["div_depth_m"].astype(dtype), div_err=P["div_error_m"].astype(dtype),
             surf=P["div_surface"] > 0.5,
             z=z0.astype(dtype), v=np.zeros(n, dtype), f=(P["psi"] * rg * z0 - fd0).astype(dtype),
             live=np.ones(n, bool), u_prev=np.zeros(n, dtype), switches=np.zeros(n, np.int64),
             releases=np.zeros(n, np.int64), div_at=np.full(n, np.nan))
    out = dict(final_error_m=np.zeros(n), switch_count=np.zeros(n, np.int64), brake_releases=np.zeros(n, np.int64),
               diverged_at_s=np.full(n, np.nan))

    def write(rows):
        i = r["idx"][rows]
        out["final_error_m"][i] = (r["zref"] - r["z"])[rows].astype(np.float64)
        out["switch_count"][i], out["brake_releases"][i] = r["switches"][rows], r["releases"][rows]
        out["diverged_at_s"][i] = r["div_at"][rows]

    def fdist(k, half):
        t = k * r["ts"] + (0.5 * r["ts"] if half else 0.0)
        return (r["f_dist"] + np.sum(np.where(t[:, None] >= r["st"], r["sn"], 0.0), axis=1)).astype(dtype)

    for k in range(int(n_run.max())):
        r["live"] &= k < r["n_run"]
        if k % COMPACT_EVERY == 0:
            write(~r["live"])
            r = {name: x[r["live"]] for name, x in r.items()}
        if not r["live"].any():
            break
        z, v, f, live, u_prev = r["z"], r["v"], r["f"], r["live"], r["u_prev"]
        zref, a, b, u_sw, f_lim = r["zref"], r["a"], r["b"], r["u_sw"], r["f_lim"]
        kk = np.full(len(z), float(k))
        fd = fdist(kk, False)
        f_net = f + fd - r["psi"] * r["rg_d"] * z
        e = zref - z
        u = np.where((e > a) & (f_net >= -b), -u_sw, np.where((e < -a) & (f_net <= b), u_sw, 0.0)).astype(dtype)
        rate = r["kf"] * (u - r["kz"] * z)
        blocked = ((f >= f_lim) & (rate > 0)) | ((f <= -f_lim) & (rate < 0))
        released = (u != 0) & ~blocked
        m = np.where(released[:, None, None], r["m1"], r["m0"])
        xn = np.einsum("nij,nj->ni", m[:, :3, :], np.stack([z, v, f, u, fdist(kk, True)], axis=1))
        if displacement:  # mats are [Phi - I | Gamma] (the engine's form)
            xn = np.stack([z, v, f], axis=1) + xn
        zn, vn, fn = xn[:, 0], xn[:, 1], np.clip(np.where(released, xn[:, 2], f), -f_lim, f_lim)
        r["switches"] += (live & (u != u_prev)).astype(np.int64)
        r["releases"] += (live & (u_prev == 0) & (u != 0)).astype(np.int64)
        z, v, f = np.where(live, zn, z), np.where(live, vn, v), np.where(live, fn, f)
        r["z"], r["v"], r["f"], r["u_prev"] = z, v, f, np.where(live, u, u_prev)
        gone = ((z < 0) & r["surf"]) | (z > r["div_depth"]) | (np.abs(zref - z) > r["div_err"]) | ~np.isfinite(z)
        r["div_at"] = np.where(live & gone, (k + 1) * r["ts"], r["div_at"])
        r["live"] = live & ~gone
    write(np.ones(len(r["z"]), bool))
    out["diverged"] = np.isfinite(out["diverged_at_s"])
    return out
