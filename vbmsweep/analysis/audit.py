"""Proof-step audit: the paper's cycle points on a simulated trajectory, each intermediate quantity
of the proof (§4.3-4.5) beside what the trajectory shows.

Paper: Bravo Pinto et al., Actuators 2025, 14(7), 340, §4; signs as in ``docs/MODEL.md``
(the printed text lost its minus signs).  The proof follows one cycle

    alpha (leaves region 2 at F_net = -b, E = E_alpha)  -> beta (E = -a)  -> gamma1 (leaves region
    2 at F_net = +b) -> gamma2 (turning point) -> delta (E = +a) -> eps1 (F_net = -b) -> eps2
    (turning point, the next alpha)

and bounds U_switch so that |E(eps2)| <= |E(alpha)| (condition 3(a)).  Its steps, each audited here:

- eq. 38: F_net(beta) = -b - psi rho g (a + E_alpha) (brake on, F frozen from alpha to beta);
- eq. 43 / 64: E(gamma1), E(eps1) from the F_net balance over the region-2 crossing;
- eq. 49 / 50 (and 70 / 71): sliding along F_net = +-b from gamma1 to gamma2 (eps1 to eps2):
  E(gamma2) = E(gamma1) - Delta E(V(gamma1)), Delta E(V) = T2 (V - c ln(1 + V/c)), c = K2 b/(rho g),
  reached after T2 ln(1 + V/c) (``bounds.delta_e_m``; the paper's Delta E_gamma = -Delta E);
- eq. 82 / 84: the exact conditions (i) |E(gamma2)| <= E_alpha and (ii) |E(eps2)| <= |E(gamma2)|;
- assumption 1, eq. 92 (and 100): V(gamma1) <= V_gamma1 = K2 psi (a + E_alpha) + c;
- assumption 2: integral of Z over beta -> gamma1 taken as 0 (eq. 95); assumption 5: Z = Z_max
  over delta -> eps1 (eq. 107);
- assumption 3, eqs. 93-94 (and 6, eqs. 103-104): the crossing takes (b + psi rho g (a + E_alpha))/eta
  ("paper"; F_net from F_net(beta) to 0), or (2b + psi rho g (a + E_alpha))/eta ("consistent"; to +b,
  where region 2 is actually left);
- eqs. 95 / 107 / 113: the resulting bounds, and the eta interval they admit (``bounds.admissible``).

Conditions (i) and (ii) are written here as margins in metres: condition (i) holds iff
``margin_i_m = |E_alpha| - |E(gamma2)| >= 0``.  Multiplying eq. 82 by K1 A/psi turns its margin
[V s] into exactly this margin [m] (when F_net is exactly -b at alpha and +b at gamma1), and turns
eq. 95's margin ``(upper_95(eta) - U_switch) * t_cross`` into the margin the bound *predicts*.  The
difference between the two is split into one term per assumption (``step_*_m`` columns; > 0: the
assumption makes the bound optimistic, < 0: conservative), so the columns add up:

    margin_i_eq95_<variant>_m = margin_i_eq82_m + step_i_v_eq92_m + step_i_intz_m + step_i_tcross_<variant>_m
    margin_i_eq82_m           = margin_i_measured_m + step_i_endpoints_m

(``step_i_endpoints_m``: F_net(alpha) and F_net(gamma1) differ from -b and +b by up to one sample's
change on the sampled system; divided by psi rho g = 3.3e-3 N/m this is metres.)  The same for
condition (ii) with eqs. 84 / 107.

Everything works on the folded coordinates e' = s E, F' = s F_net with s = sign(E_alpha), so a start
with E < -a is the mirror image of one with E > a.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from . import bounds

POINTS = ("alpha", "beta", "gamma1", "gamma2", "delta", "eps1", "eps2")


class CyclePoints(NamedTuple):
    """Sample indices of the paper's cycle points (None where the trajectory does not reach one).

    ``side`` is s = sign(E(alpha)) (+1: alpha on the E > a side); ``beta_end`` and ``delta_end`` are
    the last samples of the excursions (|E| > a, one sign) that begin at beta and at delta."""

    side: int | None
    alpha: int | None
    beta: int | None
    gamma1: int | None
    gamma2: int | None
    beta_end: int | None
    delta: int | None
    eps1: int | None
    eps2: int | None
    delta_end: int | None


_NONE = CyclePoints(*([None] * 10))


def _get(traj: Any, name: str):
    if isinstance(traj, Mapping):
        return traj[name] if name in traj else None
    return getattr(traj, name, None)


def _arr(traj: Any, name: str) -> np.ndarray:
    x = _get(traj, name)
    if x is None:
        raise KeyError(f"trajectory has no field {name!r}")
    return np.asarray(x, dtype=float)


def _excursion_end(e: np.ndarray, k0: int, sign: int, a_m: float) -> int | None:
    """Last index of the run of samples from ``k0`` with sign*E > a; None if it lasts to the end."""
    out = np.nonzero(sign * e[k0:] <= a_m)[0]
    return None if out.size == 0 else k0 + int(out[0]) - 1


def _first(mask: np.ndarray, k0: int, k1: int | None = None) -> int | None:
    """First index k in [k0, k1] (k1 inclusive; None: to the end) where ``mask`` is true."""
    stop = mask.size if k1 is None else min(mask.size, k1 + 1)
    if k0 >= stop:
        return None
    hit = np.nonzero(mask[k0:stop])[0]
    return None if hit.size == 0 else k0 + int(hit[0])


def cycle_points(traj: Any, a_m: float, b_n: float) -> CyclePoints:
    """The cycle points of docs/MODEL.md ("The paper's result and the quantities we measure") on a sampled trajectory.

    ``traj``: anything with (or a mapping of) per-sample arrays ``e_m``, ``u_v`` and ``f_net_n``
    (``f_net_hat_n`` is used instead when present: it is what the controller switched on).

    - alpha: first sample k where U returns to 0 (u[k-1] != 0, u[k] = 0) with |E| > a, and F_net on
      the far side of the band (sign(E) F_net < -b: region 1a / 1b of Table 1); s = sign(E(alpha));
    - beta: first sample after alpha with s E < -a (band exit on the other side, eq. 39);
    - gamma1: first sample of beta's excursion where U returns to 0 (region 2 left at F_net = s b, eq. 44);
    - gamma2: sample of peak |E| of beta's excursion (the turning point, V changes sign; eq. 55);
    - delta: first sample after that excursion with |E| > a; it must be on alpha's side (s E > a, eq. 60);
    - eps1, eps2: as gamma1, gamma2 on delta's excursion (eqs. 65, 76).

    An excursion still running at the last sample has no turning point (gamma2 / eps2 None)."""
    e = _arr(traj, "e_m")
    u = _arr(traj, "u_v")
    fn = _get(traj, "f_net_hat_n")
    fn = _arr(traj, "f_net_n") if fn is None else np.asarray(fn, dtype=float)
    n = e.size
    if n < 2:
        return _NONE
    off = np.zeros(n, dtype=bool)
    off[1:] = (u[1:] == 0) & (u[:-1] != 0)
    exit2 = off & (np.abs(e) > a_m) & (np.sign(e) * fn < -b_n)
    alpha = _first(exit2, 1)
    if alpha is None:
        return _NONE
    s = int(np.sign(e[alpha]))
    beta = _first(s * e < -a_m, alpha + 1)
    pts = dict(side=s, alpha=alpha, beta=beta)
    if beta is None:
        return _NONE._replace(**pts)
    beta_end = _excursion_end(-e, beta, s, a_m)  # run of s*E < -a
    pts["beta_end"] = beta_end
    pts["gamma1"] = _first(exit2, beta + 1, beta_end)
    if beta_end is None:
        return _NONE._replace(**pts)
    pts["gamma2"] = beta + int(np.argmax(-s * e[beta:beta_end + 1]))
    delta = _first(np.abs(e) > a_m, beta_end + 1)
    if delta is None or s * e[delta] < 0:
        return _NONE._replace(**pts)
    pts["delta"] = delta
    delta_end = _excursion_end(e, delta, s, a_m)
    pts["delta_end"] = delta_end
    pts["eps1"] = _first(exit2, delta + 1, delta_end)
    if delta_end is not None:
        pts["eps2"] = delta + int(np.argmax(s * e[delta:delta_end + 1]))
    return _NONE._replace(**pts)


# ----- pure pieces of the proof --------------------------------------------------------------------

def region2_rates_n_per_s(f_net_n, u_v, ts_s: float, k0: int, k1: int, t_s=None) -> np.ndarray:
    """Rate of F_net in the commanded direction, sign(U) * (F_net[k+1] - F_net[k]) / ts [N/s], for
    every region-2 period k in [k0, k1) (U != 0: brake released).  Condition 2 (eq. 12) asks for
    this to be >= eta > 0; U > 0 raises the buoyancy, so sign(U) is the commanded direction.
    ``t_s``: the sample times, for a trajectory not sampled every ``ts_s`` (the continuous one)."""
    f = np.asarray(f_net_n, dtype=float)
    u = np.asarray(u_v, dtype=float)
    k = np.arange(max(k0, 0), min(k1, f.size - 1))
    k = k[u[k] != 0]
    step = ts_s if t_s is None else np.asarray(t_s, float)[k + 1] - np.asarray(t_s, float)[k]
    return np.sign(u[k]) * (f[k + 1] - f[k]) / step


def crossing_time_s(crossing_force_n, eta_n_per_s):
    """Time to sweep ``crossing_force_n`` at rate eta (eqs. 93-94 / 103-104) [s]; NaN for eta <= 0."""
    eta = np.asarray(eta_n_per_s, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(eta > 0, np.asarray(crossing_force_n) / eta, np.nan)


def sliding_time_s(v_away_mps, f_slide_n, p=None):
    """Eq. 49 / 70: time from gamma1 to gamma2 sliding at |F_net| = f_slide, T2 ln(1 + V/c) with
    c = K2 f_slide/(rho g) [s]; 0 when V <= 0 (lambda = 0, no sliding)."""
    p = bounds.plant_or_default(p)
    c = p.K2 * np.asarray(f_slide_n) / (p.rho * p.g)
    v = np.maximum(np.asarray(v_away_mps, dtype=float), 0.0)
    return p.T2_s * np.log1p(v / c)


def eq50_abs_e_gamma2_m(abs_e_gamma1_m, v_away_mps, f_slide_n, p=None):
    """Eq. 50 (= eqs. 51-53; eq. 71-74 on the eps side): |E(gamma2)| = |E(gamma1)| + lambda Delta E(V),
    V the speed away from the target at gamma1, lambda = 1 for V >= 0 else 0 (eq. 54), Delta E the
    closed form of eq. 88 with the sliding force f_slide (the paper: b) [m]."""
    v = np.asarray(v_away_mps, dtype=float)
    de = bounds.delta_e_m(np.maximum(v, 0.0), f_slide_n, bounds.plant_or_default(p))
    return np.asarray(abs_e_gamma1_m) + np.where(v >= 0, de, 0.0)


def eq38_f_net_beta_n(e_alpha_m, b_n, a_m, p=None):
    """Eq. 38, folded: s F_net(beta) = -b - psi rho g (a + |E_alpha|) [N]."""
    p = bounds.plant_or_default(p)
    return -np.asarray(b_n) - p.psi * p.rho * p.g * (np.asarray(a_m) + np.abs(np.asarray(e_alpha_m)))


def min_u_switch_v(e_alpha_m, b_n, a_m, z_ref_m, z_max_m, p=None, variant: str = "paper",
                   keep_intz: bool = False, rate_2a: bool = False) -> float:
    """Least U_switch [V] with some eta > 0 such that lower_113(eta) < min(upper_95, upper_107)
    (inf if none); ``keep_intz=False, rate_2a=False`` is ``bounds.min_admissible_u_switch_v``.

    What-if variants (E_alpha > 0 side; each replaces one of the paper's steps by a bound that
    still holds in its own continuous-time setting):

    - ``keep_intz``: assumption 2 (int Z dt = 0 over beta -> gamma1, eq. 95) replaced by
      int Z dt >= (Z_ref + a) t: region 2b lies below the band, so eq. 82 gives
      U < eta*slope + (kz/ku)(Z_ref + a);
    - ``rate_2a``: the delta -> eps1 crossing (assumption 6, eqs. 103-107) at the plant's region-2a
      rate.  Eq. 12 on each side: the 2a rate exceeds the 2b rate by rho g K1 A (kz/ku)(Z_2a + Z_2b)
      >= 2 rho g K1 A (kz/ku)(Z_ref - a), so eq. 107 uses eta + that instead of eta.

    All bounds are affine in eta, so each inequality lower < upper_i is a half-line in eta."""
    p = bounds.plant_or_default(p)
    r = float(p.rho * p.g * p.K1 * p.A_m2)
    kz = float(p.kz_ku)
    slope = float(bounds.upper_slope_v_s_per_n(e_alpha_m, b_n, a_m, p, variant))
    low0 = float(bounds.lower_113_v(0.0, e_alpha_m, b_n, a_m, z_max_m, p))
    c95 = kz * (float(z_ref_m) + float(a_m)) if keep_intz else 0.0
    c107 = (2.0 * r * kz * (float(z_ref_m) - float(a_m)) * slope if rate_2a else 0.0) - kz * float(z_max_m)
    lo, hi = 0.0, np.inf  # feasible eta: low0 + eta/r < eta*slope + c  <=>  eta*(slope - 1/r) > low0 - c
    d = slope - 1.0 / r
    for c in (c95, c107):
        if d > 0:
            lo = max(lo, (low0 - c) / d)
        elif d < 0:
            hi = min(hi, (low0 - c) / d)
        elif low0 >= c:
            return np.inf
    if lo >= hi:
        return np.inf
    return low0 + lo / r


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t))) if y.size > 1 else 0.0


def _phase(t, z, fn, u, ts, k_in, k_out, uneven=False):
    """Measured quantities of one region-2 crossing from band exit k_in to region-2 exit k_out."""
    rates = region2_rates_n_per_s(fn, u, ts, k_in, k_out, t if uneven else None)
    dt = float(t[k_out] - t[k_in])
    return dict(
        t_s=dt,
        int_z=_trapz(z[k_in:k_out + 1], t[k_in:k_out + 1]),
        eta_mean=abs(float(fn[k_out] - fn[k_in])) / dt if dt > 0 else np.nan,
        eta_min=float(np.min(rates)) if rates.size else np.nan,
    )


def _crossing_columns(row: dict, tag: str, ph: dict, force_measured: dict, force_bound: dict, adm: dict) -> None:
    """Columns of one region-2 crossing (``tag`` "" for beta -> gamma1, "_eps" for delta -> eps1):
    what the trajectory shows, and the eq. 93/94 (103/104) time per variant at the achieved rate
    (crossing force at the measured point) and at the ends of the admissible eta interval (crossing
    force of the bound)."""
    row[f"t_cross{tag}_measured_s"] = ph["t_s"]
    row[f"eta_cross{tag}_mean_n_per_s"] = ph["eta_mean"]
    row[f"eta_cross{tag}_min_n_per_s"] = ph["eta_min"]
    row[f"int_z_cross{tag}_m_s"] = ph["int_z"]
    for var in bounds.VARIANTS:
        row[f"t_cross{tag}_{var}_s"] = float(crossing_time_s(force_measured[var], ph["eta_mean"]))
        row[f"t_cross{tag}_{var}_at_eta_min_s"] = float(crossing_time_s(force_bound[var], adm[var].eta_min))
        row[f"t_cross{tag}_{var}_at_eta_max_s"] = float(crossing_time_s(force_bound[var], adm[var].eta_max))


def _sliding_columns(row: dict, names: tuple, arrays: tuple, k1: int, k2: int, s_side: float, e_abs_start: float,
                     v_away: float, b: float, p: Any) -> None:
    """Columns of one sliding phase along F_net = +-b, gamma1 -> gamma2 (eqs. 45-55) or eps1 -> eps2
    (eqs. 66-76): ``names`` = (phase, end point, equation of E at the end, equation of the time);
    ``s_side`` folds F_net onto +b; the end point's E has the sign -s_side."""
    phase, end, eq_e, eq_t = names
    t, e, fn, u = arrays
    f_slide = _slide_force(fn, s_side, k1, k2)
    row[f"f_slide_{phase}_n"] = f_slide
    row[f"e_{end}_measured_m"] = float(e[k2])
    row[f"e_{end}_eq{eq_e}_m"] = -s_side * float(eq50_abs_e_gamma2_m(e_abs_start, v_away, b, p))
    row[f"e_{end}_eq{eq_e}_fslide_m"] = -s_side * float(eq50_abs_e_gamma2_m(e_abs_start, v_away, f_slide, p))
    row[f"t_slide_{phase}_measured_s"] = float(t[k2] - t[k1])
    row[f"t_slide_{phase}_eq{eq_t}_s"] = float(sliding_time_s(v_away, b, p))
    row[f"n_on_{phase}"] = float(np.count_nonzero(u[k1:k2] != 0))
    row[f"delta_e_{phase}_measured_m"] = abs(float(e[k2])) - e_abs_start
    row[f"delta_e_{phase}_eq50_m"] = float(bounds.delta_e_m(max(v_away, 0.0), b, p)) if v_away >= 0 else 0.0


def _slide_force(fn, s_side, k1, k2):
    """Mean of s_side * F_net over the sliding samples [k1, k2] (eq. 45's b)."""
    if k1 is None or k2 is None or k2 < k1:
        return np.nan
    return float(np.mean(s_side * fn[k1:k2 + 1]))


def audit_trajectory(traj: Any, p: Any, uneven: bool = False) -> dict[str, float]:
    """One row of the proof-step audit from a recorded trajectory and its run's parameters ``p``
    (scalar :class:`~vbmsweep.engine.params.RunParams`, or anything with its attribute names).  Pure: no
    simulation.  Columns (SI units in the names; NaN where the trajectory lacks the points):

    cycle: ``t_<point>_s``, ``e_<point>_m`` (signed E), ``side``, ``z_max_reached_m``;
    eq. 38: ``f_net_beta_measured_n`` / ``f_net_beta_eq38_n`` (signed);
    eqs. 93-94, beta -> gamma1: ``t_cross_measured_s``, ``t_cross_paper_s``, ``t_cross_consistent_s``
      (at the achieved mean rate ``eta_cross_mean_n_per_s``), ``t_cross_<variant>_at_eta_min_s`` /
      ``_at_eta_max_s`` (at the ends of that variant's admissible eta interval);
    eqs. 103-104, delta -> eps1: the same with ``t_cross_eps_*`` (crossing force with the measured
      |E(gamma2)|, eq. 104; the interval-end times use E_alpha as eq. 107 does);
    condition 2: ``eta_achieved_min_n_per_s`` (min over all region-2 periods alpha -> eps2),
      ``eta_cross_min_n_per_s`` / ``eta_cross_eps_min_n_per_s``, and per variant
      ``admissible_<variant>``, ``eta_min_<variant>_n_per_s``, ``eta_max_<variant>_n_per_s``,
      ``eta_realised_<variant>`` (admissible and the achieved rate >= eta_min: condition 2 holds for
      an admissible eta), ``u_switch_min_<variant>_v`` (least admissible U_switch at this E_alpha)
      and its what-ifs ``u_switch_min_<variant>_{keep_intz,rate_2a,corrected}_v`` (:func:`min_u_switch_v`);
    eq. 92: ``v_gamma1_measured_mps`` (speed away from the target) / ``v_gamma1_eq92_mps``; eq. 100:
      ``v_eps1_measured_mps`` / ``v_eps1_eq100_mps`` (with measured |E(gamma2)|) / the bound's
      ``v_eps1_eq107_mps`` (E(gamma2) = E_alpha);
    eq. 50: ``e_gamma2_measured_m`` / ``e_gamma2_eq50_m`` (measured E(gamma1), V(gamma1), F_net = b) /
      ``e_gamma2_eq50_fslide_m`` (F_net = the measured mean sliding force ``f_slide_gamma_n``);
      eq. 49: ``t_slide_gamma_measured_s`` / ``t_slide_gamma_eq49_s``; the same ``*_eps*`` (eqs. 70-71);
    eqs. 88 / 97: ``delta_e_gamma_measured_m`` = |E(gamma2)| - |E(gamma1)| / ``delta_e_gamma_eq50_m``
      (Delta E at measured V) / ``delta_e_gamma_eq88_m`` (at the eq. 92 bound); same ``delta_e_eps_*``
      (``delta_e_eps_eq97_m`` at the eq. 107 bound);
    conditions (i), (ii) and 3(a): ``cond_i_m`` = |E(gamma2)| - |E_alpha|, ``cond_ii_m`` = |E(eps2)| -
      |E(gamma2)|, ``outcome_3a_m`` = |E(eps2)| - |E_alpha| (> 0: the cycle grew);
    margin decomposition (module docstring): ``margin_i_*_m``, ``step_i_*_m``, ``margin_ii_*_m``,
      ``step_ii_*_m``; ``margin_i_eq95_<variant>_keep_intz_m``: eq. 95 without assumption 2
      (int Z dt = Z(beta) t); eq. 95 / 107 margins in volts ``margin_eq95_<variant>_v`` /
      ``margin_eq107_<variant>_v`` at the achieved rate.

    ``uneven``: the samples are not every ts apart (the continuous-time trajectory of
    :func:`vbmsweep.engine.continuous.trajectory`, its events included exactly): rates use the
    samples' own spacing."""
    t = _arr(traj, "t_s")
    e = _arr(traj, "e_m")
    z = _arr(traj, "z_m")
    v = _arr(traj, "v_mps")
    u = _arr(traj, "u_v")
    fn = _arr(traj, "f_net_n")
    traj_arrays = (t, e, fn, u)
    f = lambda name: float(np.asarray(getattr(p, name)))  # noqa: E731
    a, b, U, ts = f("a_m"), f("b_n"), f("u_switch_v"), f("ts_s")
    k_over = f("K1") * f("A_m2") / f("psi")  # K1 A / psi [m per V s]: eq. 82's [V s] -> metres
    kz = f("kz_ku")
    pts = cycle_points(traj, a, b)
    row: dict[str, float] = dict(u_switch_v=U, a_m=a, b_n=b, ts_s=ts, z_ref_m=f("z_ref_m"), e0_m=f("e0_m"),
                                 side=np.nan if pts.side is None else float(pts.side),
                                 z_max_reached_m=float(np.max(z)))
    for name in POINTS:
        k = getattr(pts, name)
        row[f"t_{name}_s"] = np.nan if k is None else float(t[k])
        row[f"e_{name}_m"] = np.nan if k is None else float(e[k])
    if pts.alpha is None:
        return row
    s = pts.side
    ea = abs(float(e[pts.alpha]))
    row["e_alpha_abs_m"] = ea
    row["f_net_alpha_n"] = float(fn[pts.alpha])
    zmax = row["z_max_reached_m"]

    # --- eta interval of the bounds (eqs. 95, 107, 113), and the bound's speeds (eqs. 92, 107)
    adm = {}
    for var in bounds.VARIANTS:
        r = bounds.admissible(U, ea, b, a, zmax, p, var)
        adm[var] = r
        row[f"admissible_{var}"] = bool(r.admissible)
        row[f"eta_min_{var}_n_per_s"] = float(r.eta_min)
        row[f"eta_max_{var}_n_per_s"] = float(r.eta_max)
        row[f"u_switch_min_{var}_v"] = float(bounds.min_admissible_u_switch_v(ea, b, a, zmax, p, var))
        for tag, kw in (("keep_intz", dict(keep_intz=True)), ("rate_2a", dict(rate_2a=True)),
                        ("corrected", dict(keep_intz=True, rate_2a=True))):
            row[f"u_switch_min_{var}_{tag}_v"] = min_u_switch_v(ea, b, a, row["z_ref_m"], zmax, p, var, **kw)
    v92 = float(bounds.v_gamma1_mps(ea, b, a, p))
    row["v_gamma1_eq92_mps"] = v92
    row["v_eps1_eq107_mps"] = v92  # eq. 100 with E(gamma2) = E_alpha (eq. 107's worst case)
    de88 = float(bounds.delta_e_m(v92, b, p))
    row["delta_e_gamma_eq88_m"] = de88
    row["delta_e_eps_eq97_m"] = de88
    cf = {var: float(bounds.crossing_force_n(ea, b, a, p, var)) for var in bounds.VARIANTS}

    # --- alpha -> beta (eq. 38)
    row["f_net_beta_eq38_n"] = s * float(eq38_f_net_beta_n(ea, b, a, p))
    if pts.beta is None:
        return row
    row["f_net_beta_measured_n"] = float(fn[pts.beta])
    row["v_beta_away_mps"] = s * float(v[pts.beta])

    # --- beta -> gamma1: the region-2 crossing (eqs. 39-44, 93-94)
    if pts.gamma1 is None:
        return row
    ph = _phase(t, z, fn, u, ts, pts.beta, pts.gamma1, uneven)
    _crossing_columns(row, "", ph, cf, cf, adm)
    row["f_net_gamma1_n"] = float(fn[pts.gamma1])
    for var in bounds.VARIANTS:
        row[f"margin_eq95_{var}_v"] = float(bounds.upper_95_v(ph["eta_mean"], ea, b, a, p, var) - U)
    v_g1 = s * float(v[pts.gamma1])  # speed away from the target on the beta side (V > 0 for s = +1)
    row["v_gamma1_measured_mps"] = v_g1
    eg1 = abs(float(e[pts.gamma1]))

    # --- gamma1 -> gamma2: sliding along F_net = s b (eqs. 45-55)
    if pts.gamma2 is None:
        return row
    eg2 = abs(float(e[pts.gamma2]))
    # beta side: F' = s F_net = +b
    _sliding_columns(row, ("gamma", "gamma2", "50", "49"), traj_arrays, pts.gamma1, pts.gamma2, s, eg1, v_g1, b, p)
    row["cond_i_m"] = eg2 - ea
    # condition (i) as margins in metres (module docstring)
    m_meas = ea - eg2
    m82 = k_over * float(bounds.eq82_margin_vs(U, ph["t_s"], s * ph["int_z"], ea, -(eg2 - eg1), b, p))
    row["margin_i_measured_m"] = m_meas
    row["margin_i_eq82_m"] = m82
    row["step_i_endpoints_m"] = m82 - m_meas
    row["step_i_v_eq92_m"] = -(de88 - (eg2 - eg1))  # eq. 88 at the eq. 92 speed instead of measured
    row["step_i_intz_m"] = -k_over * kz * s * ph["int_z"]  # assumption 2: int Z dt = 0
    for var in bounds.VARIANTS:
        t_var = float(crossing_time_s(cf[var], ph["eta_mean"]))
        row[f"step_i_tcross_{var}_m"] = k_over * U * (ph["t_s"] - t_var)  # assumption 3 / eq. 94
        row[f"margin_i_eq95_{var}_m"] = k_over * t_var * row[f"margin_eq95_{var}_v"]
        # the same bound without assumption 2: int Z dt = Z(beta) * t over the assumed crossing time
        row[f"margin_i_eq95_{var}_keep_intz_m"] = (row[f"margin_i_eq95_{var}_m"]
                                                   + k_over * kz * s * float(z[pts.beta]) * t_var)

    # --- gamma2 -> delta -> eps1 -> eps2 (eqs. 56-76, 84, 96-107)
    if pts.delta is None:
        return row
    row["f_net_delta_measured_n"] = float(fn[pts.delta])
    row["f_net_delta_eq59_n"] = -s * float(eq38_f_net_beta_n(eg2, b, a, p))
    if pts.eps1 is None:
        return row
    ph2 = _phase(t, z, fn, u, ts, pts.delta, pts.eps1, uneven)
    cf2 = {var: float(bounds.crossing_force_n(eg2, b, a, p, var)) for var in bounds.VARIANTS}
    _crossing_columns(row, "_eps", ph2, cf2, cf, adm)
    for var in bounds.VARIANTS:
        row[f"margin_eq107_{var}_v"] = float(bounds.upper_107_v(ph2["eta_mean"], ea, b, a, zmax, p, var) - U)
    v_e1 = -s * float(v[pts.eps1])  # speed away from the target on alpha's side
    row["v_eps1_measured_mps"] = v_e1
    row["v_eps1_eq100_mps"] = float(bounds.v_gamma1_mps(eg2, b, a, p))
    ee1 = abs(float(e[pts.eps1]))
    if pts.eps2 is None:
        return row
    ee2 = abs(float(e[pts.eps2]))
    # alpha's side: F' = s F_net = -b
    _sliding_columns(row, ("eps", "eps2", "71", "70"), traj_arrays, pts.eps1, pts.eps2, -s, ee1, v_e1, b, p)
    row["cond_ii_m"] = ee2 - eg2
    row["outcome_3a_m"] = ee2 - ea
    # condition (ii) as margins in metres: eq. 84 exact, eq. 107 the bound (E(gamma2) -> E_alpha,
    # Z -> Z_max, t -> eq. 104 with E_alpha, Delta E_eps at the eq. 107 speed)
    m2_meas = eg2 - ee2
    m84 = k_over * float(bounds.eq84_margin_vs(U, ph2["t_s"], s * ph2["int_z"], eg2, ee2 - ee1, b, p))
    row["margin_ii_measured_m"] = m2_meas
    row["margin_ii_eq84_m"] = m84
    row["step_ii_endpoints_m"] = m84 - m2_meas
    row["step_ii_e_gamma2_eq107_m"] = 2.0 * (ea - eg2)  # E(gamma2) := E_alpha in the bracket
    row["step_ii_v_eq107_m"] = -(de88 - (ee2 - ee1))
    t2 = {var: float(crossing_time_s(cf[var], ph2["eta_mean"])) for var in bounds.VARIANTS}
    for var in bounds.VARIANTS:
        # assumption 5 (Z = Z_max over the crossing) and assumption 6 (crossing time) at E_alpha
        row[f"step_ii_zmax_{var}_m"] = -k_over * kz * (zmax * t2[var] - s * ph2["int_z"])
        row[f"step_ii_tcross_{var}_m"] = k_over * U * (ph2["t_s"] - t2[var])
        row[f"margin_ii_eq107_{var}_m"] = k_over * t2[var] * row[f"margin_eq107_{var}_v"]

    rates = region2_rates_n_per_s(fn, u, ts, pts.alpha, pts.eps2, t if uneven else None)
    row["eta_achieved_min_n_per_s"] = float(np.min(rates)) if rates.size else np.nan
    for var in bounds.VARIANTS:  # condition 2 holds for some admissible eta: achieved >= eta_min
        row[f"eta_realised_{var}"] = bool(row[f"admissible_{var}"]
                                          and row["eta_achieved_min_n_per_s"] >= row[f"eta_min_{var}_n_per_s"])
    return row


SAMPLED_KEYS = ("t_cross_measured_s", "t_cross_eps_measured_s", "e_gamma2_measured_m", "e_eps2_measured_m",
                "v_gamma1_measured_mps", "v_eps1_measured_mps", "delta_e_gamma_measured_m", "delta_e_eps_measured_m",
                "t_slide_gamma_measured_s", "t_slide_eps_measured_s", "f_net_beta_measured_n", "eta_achieved_min_n_per_s",
                "outcome_3a_m", "cond_i_m", "cond_ii_m", "e_alpha_abs_m")
"""Measured quantities a continuous-time audit also reports as sampled (``<name>_sampled``)."""
CT_SAMPLE_S = 0.001
"""Spacing of the continuous-time trajectory between its events (integrals and rates; every event
instant is a sample of its own)."""


def audit_run(ts_sampled: bool = False, **params: Any) -> dict[str, float]:
    """One run's audit row (``make_params`` names).  By default the measured column is the
    continuous-time trajectory's (:func:`vbmsweep.engine.continuous.trajectory`: the proof's own
    setting, every cycle point at its exact instant), with the sampled run at ``ts_s`` beside it as
    ``<name>_sampled`` (:data:`SAMPLED_KEYS`); ``ts_sampled``: the sampled run's row alone
    (float64, exact per-period step), as a device with that ts would show it.  ``measured`` says
    which."""
    from ..engine import continuous
    from ..engine.integrate import simulate_trajectory
    from ..engine.params import make_params, n_periods

    p, static = make_params(params)
    n = n_periods(float(p.horizon_s), float(p.ts_s))
    _, traj = simulate_trajectory(p, n_periods=n, substeps=static["substeps"])
    sampled = audit_trajectory(traj, p)
    if ts_sampled:
        return {**sampled, "measured": f"sampled at ts = {float(p.ts_s):g} s"}
    row = audit_trajectory(continuous.trajectory(p, dt_s=CT_SAMPLE_S), p, uneven=True)
    row.update({f"{k}_sampled": sampled.get(k, np.nan) for k in SAMPLED_KEYS}, measured="continuous time")
    row["ts_s"] = float(p.ts_s)
    return row


def audit_table(runs: list[dict[str, Any]], ts_sampled: bool = False):
    """:func:`audit_run` for each parameter dict: a pandas DataFrame, one row per run."""
    import pandas as pd

    return pd.DataFrame([audit_run(ts_sampled, **r) for r in runs])


SUMMARY_COLUMNS = {
    "u_switch_v": "U [V]",
    "e_alpha_abs_m": "\\|E_α\\| [m]",
    "t_cross_measured_s": "t β→γ1 meas [s]",
    "t_cross_paper_s": "eq.94 paper [s]",
    "t_cross_consistent_s": "eq.94 cons. [s]",
    "t_cross_eps_measured_s": "t δ→ε1 meas [s]",
    "t_cross_eps_paper_s": "eq.104 paper [s]",
    "eta_achieved_min_n_per_s": "η achieved [N/s]",
    "eta_min_paper_n_per_s": "η_min paper",
    "eta_max_paper_n_per_s": "η_max paper",
    "admissible_consistent": "cons. admits U",
    "v_gamma1_measured_mps": "V(γ1) meas [m/s]",
    "v_gamma1_eq92_mps": "V_γ1 eq.92",
    "e_gamma2_measured_m": "E(γ2) meas [m]",
    "e_gamma2_eq50_m": "E(γ2) eq.50",
    "delta_e_gamma_measured_m": "ΔE_γ meas [m]",
    "delta_e_gamma_eq88_m": "ΔE eq.88",
    "delta_e_eps_measured_m": "ΔE_ε meas [m]",
    "e_eps2_measured_m": "E(ε2) meas [m]",
    "outcome_3a_m": "\\|E(ε2)\\|−\\|E_α\\| [m]",
}
"""Default columns of :func:`markdown_table`: crossing times, rates, speeds, sliding, outcome."""

MARGIN_COLUMNS = {
    "u_switch_v": "U [V]",
    "e_alpha_abs_m": "\\|E_α\\| [m]",
    "margin_i_measured_m": "(i) margin meas [m]",
    "step_i_endpoints_m": "F_net(α,γ1)≠∓b",
    "step_i_v_eq92_m": "eq.92/88 V,ΔE",
    "step_i_intz_m": "assn.2 ∫Z=0",
    "step_i_tcross_paper_m": "eq.94 t paper",
    "step_i_tcross_consistent_m": "eq.94 t cons.",
    "margin_i_eq95_paper_m": "eq.95 paper [m]",
    "margin_i_eq95_consistent_m": "eq.95 cons. [m]",
    "margin_i_eq95_consistent_keep_intz_m": "eq.95 cons. ∫Z kept [m]",
    "margin_ii_measured_m": "(ii) margin meas [m]",
    "step_ii_e_gamma2_eq107_m": "eq.107 E_γ2:=E_α",
    "margin_ii_eq107_paper_m": "eq.107 paper [m]",
    "margin_ii_eq107_consistent_m": "eq.107 cons. [m]",
    "u_switch_min_paper_v": "U_min paper [V]",
    "u_switch_min_consistent_v": "U_min cons. [V]",
    "u_switch_min_paper_corrected_v": "U_min paper, ∫Z kept + 2a rate [V]",
    "u_switch_min_consistent_corrected_v": "U_min cons., ∫Z kept + 2a rate [V]",
}
"""Condition (i) / (ii) margins in metres and the contribution of each proof step (module docstring)."""


def markdown_table(df, columns: dict[str, str] | list[str] | None = None, digits: int = 4) -> str:
    """A GitHub Markdown table of ``df`` (``columns``: names, or {name: header}; default
    :data:`SUMMARY_COLUMNS` where present, else all).  Floats to ``digits`` significant digits."""
    if columns is None:
        columns = {k: h for k, h in SUMMARY_COLUMNS.items() if k in df.columns} or list(df.columns)
    if not isinstance(columns, dict):
        columns = {c: c for c in columns}

    def cell(x):
        if isinstance(x, (bool, np.bool_)):
            return "yes" if x else "no"
        if isinstance(x, (int, np.integer)):
            return str(int(x))
        if isinstance(x, (float, np.floating)):
            return "" if np.isnan(x) else f"{x:.{digits}g}"
        return str(x)

    lines = ["| " + " | ".join(columns.values()) + " |", "|" + "---|" * len(columns)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(cell(r[c]) if c in df.columns else "" for c in columns) + " |")
    return "\n".join(lines) + "\n"
