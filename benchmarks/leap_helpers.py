"""Helpers of benchmarks/leap_600s.py and benchmarks/leap_xref.py: a deliberate copy of what they
need from the test suite, so that neither tree imports the other (benchmarks never put tests/ on
sys.path, and the suite does not depend on benchmarks/).

- From tests/test_leap.py: ``COUNTS``, ``random_runs``, ``phi_one_ulp_up``, ``relative``,
  ``count_differs`` and ``engine_step_matrices``, copied as they are, with one adaptation: the
  engine's step-matrix function is looked up (and, in ``phi_one_ulp_up``, replaced) in
  ``vbmsweep.engine.period``, where the per-period engine calls it, instead of
  ``vbmsweep.engine.integrate``, which no longer holds that name.
- From tests/xref_longdouble.py: the independent long-double port of the per-period recurrence
  (``simulate_ref`` and its helpers), copied as it is.

A change to the originals that should reach the benchmarks has to be copied here by hand: the
random runs' draws, above all, define the run indices that LEAP_600S.md and LEAP_XREF.md name.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np

from vbmsweep.engine import integrate, period
from vbmsweep.engine.params import N_STEPS_MAX, RunParams, make_params

# ---- from tests/test_leap.py ----

COUNTS = ("diverged", "switch_count", "brake_releases", "on_time_s", "volt_seconds")


def random_runs(n: int, seed: int, horizon_s: float = 600.0):
    """Runs over the parameter table's ranges: controller, mission, constant and step disturbances,
    ts from 0.01 to 2 s, Monte Carlo plant parameters; some diverge."""
    rng = np.random.default_rng(seed)
    ts = np.exp(rng.uniform(np.log(0.01), np.log(2.0), n))
    step_times = np.zeros((n, N_STEPS_MAX))
    step_n = np.zeros((n, N_STEPS_MAX))
    has = rng.random(n) < 0.3
    step_times[:, 0] = rng.uniform(0.0, horizon_s, n)
    step_n[:, 0] = np.where(has, rng.uniform(-0.3, 0.3, n), 0.0)
    step_times[:, 1] = rng.uniform(0.0, horizon_s, n)
    step_n[:, 1] = np.where(has, rng.uniform(-0.3, 0.3, n), 0.0)
    mc = lambda: np.exp(rng.normal(0.0, 0.1, n))  # noqa: E731
    vals = dict(
        u_switch_v=rng.uniform(0.3, 14.8, n), a_m=rng.uniform(0.05, 2.0, n), b_n=rng.uniform(0.005, 0.5, n),
        z_ref_m=rng.uniform(5.0, 140.0, n), e0_m=rng.uniform(-20.0, 20.0, n),
        f_dist_n=np.where(rng.random(n) < 0.5, rng.uniform(-1.0, 1.0, n), 0.0),
        ts_s=ts, horizon_s=np.full(n, horizon_s),
        K1=4.44e-4 * mc(), K2=7.9355e3 * mc(), T2_s=36.3 * mc(), psi=3.4e-7 * mc(),
    )
    # dead-band starts (an exact equilibrium of the brake mode) and band-edge starts
    edge = rng.random(n) < 0.1
    vals["e0_m"] = np.where(edge, vals["a_m"] * rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0], n), vals["e0_m"])
    vals["e0_m"] = np.clip(vals["e0_m"], vals["z_ref_m"] - 150.0, vals["z_ref_m"])  # start inside the envelope
    p, _ = make_params(vals)
    p = p._replace(step_times_s=step_times, step_n=step_n)
    return p, int(np.max(np.round(horizon_s / ts)))


@contextlib.contextmanager
def phi_one_ulp_up():
    """Inside the block the per-period engine steps with every entry of both modes' Phi moved up by
    Phi_ij * 2^-52, i.e. by one or two units in the last place of a float64 Phi (its displacement
    Phi - I, model.exact_step_displacement, by the same amount; Gamma unchanged): a probe of the
    engine's sensitivity to its matrices (benchmarks/leap_600s.py).  Its programs are compiled
    afresh on entry and on exit."""
    exact = period.exact_step_displacement

    def rounded(p, released, dt_s):
        d, gamma = exact(p, released, dt_s)
        return d + (d + jnp.eye(3, dtype=d.dtype)) * 2.0 ** -52, gamma

    def fresh():
        integrate._batched.cache_clear()
        jax.clear_caches()

    fresh()
    period.exact_step_displacement = rounded
    try:
        yield
    finally:
        period.exact_step_displacement = exact
        fresh()


def relative(x, y) -> np.ndarray:
    """Per run: the largest |x - y| / max(1, |x|) over a metric's entries (NaN pairs count 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    d = np.where(np.isnan(x) | np.isnan(y), 0.0, np.abs(x - y) / np.maximum(1.0, np.abs(x)))
    return d.reshape(len(d), -1).max(axis=1)


def count_differs(a: dict, b: dict, names) -> np.ndarray:
    """Per run: whether any of the count metrics ``names`` differs between ``a`` and ``b`` (NaN = NaN)."""
    out = np.zeros(len(np.asarray(a[names[0]])), bool)
    for k in names:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        out |= ~((x == y) | (np.isnan(x) & np.isnan(y)))
    return out


def engine_step_matrices(p) -> list[np.ndarray]:
    """The per-period engine's [Phi - I | Gamma] of each run, brake released then engaged, as numpy
    (the matrices tests/xref_longdouble.py's port steps with, ``displacement=True``, to reproduce
    the engine)."""
    dev = integrate.as_device_params(p, "float64", RunParams(*(True for _ in p)))
    return [np.asarray(jax.vmap(lambda r, rel=rel: jnp.concatenate(
        period.exact_step_displacement(r, rel, r.ts_s), axis=1))(dev)) for rel in (True, False)]


# ---- from tests/xref_longdouble.py: an independent numpy port of the per-period VSC recurrence (exact
# stepping, constant and load-step disturbances, exact state), written by the independent review of
# issue 12 without the engine's code; in long double with long-double step matrices it is a
# reference for the exact discrete system.  Returns final_error_m, switch_count, brake_releases,
# diverged, diverged_at_s per run. ----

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
