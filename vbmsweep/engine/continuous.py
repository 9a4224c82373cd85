"""The continuous-time reference: the plant of ``docs/MODEL.md`` under the continuous VSC of Table 1,
the setting the paper's proof (§4) is written in, event-driven and in closed form per mode.

The sampled engines (:mod:`vbmsweep.engine.integrate`, :mod:`vbmsweep.engine.leap`) hold U over each
control period; here U switches the instant the state crosses a surface of Table 1 (E = +-a,
F_net = +-b).  Between events the closed loop is one of four linear modes (x = (Z, V, F), constant
F_dist, eqs. 1-3 with the signs of MODEL.md):

- **brake** (regions 1a, 1b, 1c): F frozen; (Z, V) is a sum of the brake mode's two exponentials,
  lambda = (-1/T2 +- sqrt(1/T2^2 + 4 k psi rho g)) / 2 with k = K2 / (T2 rho g);
- **motor** (regions 2a, 2b): U = -U_switch sign(E), dF/dt = rho g K1 A (U - (kz/ku) Z); the 3-D
  affine system is solved through the eigen-decomposition of its augmented 4x4 matrix (a
  matrix exponential where that is ill-conditioned);
- **slide**: on a surface F_net = -+b where both neighbouring modes push F_net towards it (the
  sampled controller chatters there), the Filippov solution keeps F_net = d b exactly:
  dV/dt = -V/T2 - k d b, dF/dt = psi rho g V, in closed form.  It ends where V changes sign (the
  turning points gamma2, epsilon2 of the paper) or where the motor can no longer hold the surface;
- **held**: the piston at a volume stop with the motor pushing into it: F frozen, as in brake.

Each iteration advances every active run (NumPy arrays over runs) to its next event: the event
functions are evaluated on a grid (their first sign change brackets the event; V = 0 is an event,
so E and F_net are monotone between grid points in brake mode), and bisection to the last bit
brackets the crossing.  On the measured quantities the bookkeeping is that of
:mod:`vbmsweep.engine.metrics` with exact event times: the point alpha (the first switch from a
driven mode to the brake with |E| > a), the turning points (V = 0 outside the band), the band exits
and their F_net, conditions 3(a) and 3(b), the cycle amplitude over the last quarter of the
horizon, the deepest point and the smallest F_net rate in the commanded direction (condition 2).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

BRAKE, MOTOR, SLIDE, HELD = 0, 1, 2, 3
MODE_NAMES = ("brake", "motor", "slide", "held")
GRID_POINTS = 32
"""Grid points per iteration and run (the event functions are evaluated there)."""
GRID_STEP_S = {BRAKE: 2.0, MOTOR: 0.02, SLIDE: 0.5, HELD: 2.0}
"""Grid step per mode [s].  In the brake (and held) mode every event function is monotone until V
turns, and V, a sum of two exponentials, turns at most once: a crossing that a V turn would hide
in a bracket is found by checking the functions at the turn (:func:`simulate`).  A motor stretch
moves F_net by b in about 0.1 s; on a slide V and Z are monotone until its end."""
REFINE_STEPS = 60
"""At most this many Illinois (regula falsi) steps refine an event's bracket."""
REFINED = 1e-14
"""An event is located once its function is past zero by at most this (in m, N, m/s or N/s:
far inside BOUNDARY_M and BOUNDARY_N, at the rounding of the closed forms)."""
BOUNDARY_M = 1e-9
BOUNDARY_N = 1e-12
"""A state this close to E = +-a [m] or F_net = +-b [N] is on that surface (the side is decided
by the direction of motion, as Filippov's rule does)."""
N_EXITS = 64
"""Band exits after alpha kept per run (3(b) compares each with the previous one on its side)."""


_PLANT_NAMES = ("rho", "g", "K1", "A_m2", "psi", "K2", "T2_s", "kz_ku")


@dataclass(frozen=True)
class Plant:
    """The per-run constants of the closed loop (arrays over runs, SI)."""

    u_switch_v: np.ndarray
    a_m: np.ndarray
    b_n: np.ndarray
    z_ref_m: np.ndarray
    f_dist_n: np.ndarray
    horizon_s: np.ndarray
    r: np.ndarray  # rho g K1 A [N / (V s)]
    q: np.ndarray  # psi rho g [N / m]
    k: np.ndarray  # K2 / (T2 rho g) [m / (N s^2)]
    t2: np.ndarray
    kz: np.ndarray  # kz/ku [V / m]
    f_max: np.ndarray  # volume-stop force [N]
    div_depth_m: np.ndarray
    div_error_m: np.ndarray
    div_surface: np.ndarray

    @staticmethod
    def of(p) -> "Plant":
        """From :class:`vbmsweep.engine.params.RunParams` with numpy leaves of shape (n,)."""
        n = max(np.size(p.e0_m), np.size(p.u_switch_v), np.size(p.z_ref_m), np.size(p.K2))
        if np.any(np.asarray(p.psi) <= 0):
            raise ValueError("psi: the continuous-time reference needs psi > 0 (the brake mode's exponentials)")
        return Plant.of_setting(p, p.u_switch_v, p.a_m, p.b_n, p.z_ref_m, n=n, f_dist_n=p.f_dist_n,
                                horizon_s=p.horizon_s, div_depth_m=p.div_depth_m, div_error_m=p.div_error_m,
                                div_surface=p.div_surface)

    @staticmethod
    def of_setting(p, u_switch_v, a_m, b_n, z_ref_m, n: int | None = None, f_dist_n=0.0, horizon_s=np.inf,
                   div_depth_m=np.inf, div_error_m=np.inf, div_surface=0.0) -> "Plant":
        """The closed loop of the settings (U_switch, a, b, Z_ref) with the plant ``p`` (anything with
        :class:`vbmsweep.engine.params.RunParams`' plant attribute names), by default without a
        disturbance, a horizon or a divergence limit; ``n`` runs (default: the broadcast size)."""
        if n is None:
            n = np.broadcast(u_switch_v, a_m, b_n, z_ref_m, *(getattr(p, k) for k in _PLANT_NAMES)).size
        a = lambda x: np.broadcast_to(np.asarray(x, dtype=float), (n,)).copy()  # noqa: E731
        rg = a(p.rho) * a(p.g)
        return Plant(u_switch_v=a(u_switch_v), a_m=a(a_m), b_n=a(b_n), z_ref_m=a(z_ref_m), f_dist_n=a(f_dist_n),
                     horizon_s=a(horizon_s), r=rg * a(p.K1) * a(p.A_m2), q=a(p.psi) * rg,
                     k=a(p.K2) / (a(p.T2_s) * rg), t2=a(p.T2_s), kz=a(p.kz_ku),
                     f_max=rg * a(getattr(p, "vbm_volume_m3", np.inf)), div_depth_m=a(div_depth_m),
                     div_error_m=a(div_error_m), div_surface=a(div_surface))

    def take(self, idx) -> "Plant":
        return Plant(**{k: v[idx] for k, v in self.__dict__.items()})


def initial_state(pl: Plant, e0_m, start: str = "trimmed") -> np.ndarray:
    """At rest at Z(0) = Z_ref - E0; F(0) as :func:`vbmsweep.engine.period.initial_state`."""
    z0 = pl.z_ref_m - np.asarray(e0_m, float)
    f0 = pl.q * z0 - (pl.f_dist_n if start == "trimmed" else 0.0)
    return np.stack([z0, np.zeros_like(z0), f0], axis=-1)


def _f_net(pl: Plant, idx, x):
    """F_net = F + F_dist - psi rho g Z (eq. 1) of states ``x`` (..., 3) of runs ``idx``."""
    return x[..., 2] + pl.f_dist_n[idx] - pl.q[idx] * x[..., 0]


def _b(v, x):
    """Broadcast a per-run array ``v`` (m,) against states ``x`` (m, ..., 3)."""
    v = np.asarray(v)
    return v.reshape(v.shape + (1,) * (x.ndim - 1 - v.ndim))


# ----- closed forms of the modes ---------------------------------------------------------------

class ClosedForms:
    """Closed-form propagators of the four modes for a set of runs (``brake``, ``slide``,
    ``motor_state``: states at times ``tau`` (m, G) after ``x0`` (m, 3) of the runs ``idx``)."""

    def __init__(self, pl: Plant):
        self.pl = pl
        disc = np.sqrt(1.0 / pl.t2 ** 2 + 4.0 * pl.k * pl.q)
        self.lam1 = 0.5 * (-1.0 / pl.t2 + disc)  # the psi mode (unstable, about 1/370 s)
        self.lam2 = 0.5 * (-1.0 / pl.t2 - disc)
        self.motor = {s: self._motor_modal(s) for s in (-1.0, 1.0)}

    def _motor_matrix(self, s, idx=None):
        pl = self.pl if idx is None else self.pl.take(idx)
        n = pl.r.shape[0]
        m = np.zeros((n, 4, 4))
        m[:, 0, 1] = 1.0
        m[:, 1, 0] = pl.k * pl.q
        m[:, 1, 1] = -1.0 / pl.t2
        m[:, 1, 2] = -pl.k
        m[:, 1, 3] = -pl.k * pl.f_dist_n
        m[:, 2, 0] = -pl.r * pl.kz
        m[:, 2, 3] = pl.r * s * pl.u_switch_v  # U = s U_switch
        return m

    def _motor_modal(self, s):
        m = self._motor_matrix(s)
        lam, w = np.linalg.eig(m)
        with np.errstate(all="ignore"):
            cond = np.linalg.cond(w)
        ok = np.isfinite(cond) & (cond < 1e8)
        winv = np.zeros_like(w)
        winv[ok] = np.linalg.inv(w[ok])
        return lam, w, winv, ok

    def brake(self, idx, x0, tau):
        """States at times ``tau`` (m, G) after ``x0`` (m, 3) with F frozen."""
        pl = self.pl
        q, fd = pl.q[idx], pl.f_dist_n[idx]
        l1, l2 = self.lam1[idx], self.lam2[idx]
        z_eq = (x0[:, 2] + fd) / q
        w0 = x0[:, 0] - z_eq
        c1 = (x0[:, 1] - l2 * w0) / (l1 - l2)
        c2 = w0 - c1
        e1, e2 = np.exp(l1[:, None] * tau), np.exp(l2[:, None] * tau)
        z = z_eq[:, None] + c1[:, None] * e1 + c2[:, None] * e2
        v = (c1 * l1)[:, None] * e1 + (c2 * l2)[:, None] * e2
        return np.stack([z, v, np.broadcast_to(x0[:, 2:3], z.shape)], axis=-1)

    def slide(self, idx, x0, tau, d):
        """States on the surface F_net = d b (Filippov), ``d`` = -sign(E) per run."""
        pl = self.pl
        t2 = pl.t2[idx][:, None]
        v_inf = (-pl.t2[idx] * pl.k[idx] * d * pl.b_n[idx])[:, None]
        v0 = x0[:, 1:2]
        dec = np.exp(-tau / t2)
        v = v_inf + (v0 - v_inf) * dec
        z = x0[:, 0:1] + v_inf * tau + (v0 - v_inf) * t2 * (1.0 - dec)
        f = x0[:, 2:3] + pl.q[idx][:, None] * (z - x0[:, 0:1])
        return np.stack([z, v, f], axis=-1)

    def motor_state(self, idx, x0, tau, s):
        """States under U = s U_switch (``s`` = -sign(E) per run, +-1)."""
        out = np.empty(tau.shape + (3,))
        xa = np.concatenate([x0, np.ones((x0.shape[0], 1))], axis=1)
        for sv in (-1.0, 1.0):
            sel = s == sv
            if not sel.any():
                continue
            lam, w, winv, ok = self.motor[sv]
            ii = idx[sel]
            good = ok[ii]
            if good.any():
                g = ii[good]
                coef = np.einsum("nij,nj->ni", winv[g], xa[sel][good].astype(complex))
                ex = np.exp(lam[g][:, None, :] * tau[sel][good][:, :, None])  # (m, G, 4)
                st = np.einsum("nij,ntj->nti", w[g], ex * coef[:, None, :]).real
                out[np.flatnonzero(sel)[good]] = st[..., :3]
            if (~good).any():  # defective (kz/ku = 0): the matrix exponential itself
                from scipy.linalg import expm

                b = ii[~good]
                mm = self._motor_matrix(sv, b)
                tt = tau[sel][~good]
                ph = expm(mm[:, None, :, :] * tt[:, :, None, None])
                st = np.einsum("ntij,nj->nti", ph, xa[sel][~good])
                out[np.flatnonzero(sel)[~good]] = st[..., :3]
        return out

    def states(self, mode, idx, x0, tau, d):
        """States of runs ``idx`` (each in its own ``mode``) at times ``tau`` (m, G) after ``x0``."""
        out = np.empty(tau.shape + (3,))
        for m in (BRAKE, HELD, MOTOR, SLIDE):
            sel = mode == m
            if not sel.any():
                continue
            if m in (BRAKE, HELD):
                out[sel] = self.brake(idx[sel], x0[sel], tau[sel])
            elif m == SLIDE:
                out[sel] = self.slide(idx[sel], x0[sel], tau[sel], d[sel])
            else:
                out[sel] = self.motor_state(idx[sel], x0[sel], tau[sel], d[sel])  # U = d U_switch
        return out


# ----- the closed loop --------------------------------------------------------------------------

N_TRIGGERS = 10
(T_VTURN, T_BAND, T_SURFACE, T_SLIDE_LOST, T_STOP_HI, T_STOP_LO, T_RELEASE, T_DEEP, T_SURFACED,
 T_ERROR) = range(N_TRIGGERS)
TRIGGER_NAMES = ("turn", "band", "surface", "slide_lost", "stop", "stop", "release", "deep", "surfaced", "error")


@dataclass
class _Segment:
    """What a run's current segment needs to evaluate its event functions (arrays over runs)."""

    mode: np.ndarray
    d: np.ndarray  # -sign(E) outside the band (the brake side of F_net is d F_net > b); 0 inside
    inside: np.ndarray
    sv: np.ndarray  # direction of V at the segment's start (0: V stays 0)
    stop: np.ndarray  # +-1: the stop a held piston sits at


SEGMENT_FIELDS = tuple(f.name for f in fields(_Segment))


def _trigger(pl: Plant, idx, seg: _Segment, x, c: int):
    """Event function ``c`` of runs ``idx`` at states ``x`` (m, G, 3): the event fires where it
    becomes > 0 (-inf: not armed in this segment)."""
    z, v, f = x[..., 0], x[..., 1], x[..., 2]

    def col(a):
        return _b(a[idx], x)

    def sc(name):
        return _b(getattr(seg, name), x)

    neg = -np.inf
    mode, d = sc("mode"), sc("d")
    if c == T_VTURN:
        sv = sc("sv")
        return np.where(sv != 0, -sv * v, neg)
    if c == T_BAND:  # inside: |E| - a; outside (d = -sign(E)): a - |E|
        e = col(pl.z_ref_m) - z
        return np.where(sc("inside"), np.abs(e) - col(pl.a_m), col(pl.a_m) + d * e)
    if c == T_SURFACE:
        # the brake leaves its side (d F_net > b) when d F_net falls to b; a driven piston (motor,
        # or held at a stop in the motor's region) reaches the surface from the other side
        fn = f + col(pl.f_dist_n) - col(pl.q) * z
        b = col(pl.b_n)
        return np.where(sc("inside"), neg, np.where(mode == BRAKE, b - d * fn, np.where(mode == SLIDE, neg, d * fn - b)))
    if c == T_SLIDE_LOST:
        rate_m = col(pl.r) * (d * col(pl.u_switch_v) - col(pl.kz) * z) - col(pl.q) * v
        return np.where(mode == SLIDE, -d * rate_m, neg)
    if c in (T_STOP_HI, T_STOP_LO):
        driven = (mode == MOTOR) | (mode == SLIDE)
        return np.where(driven, (f - col(pl.f_max)) if c == T_STOP_HI else (-col(pl.f_max) - f), neg)
    if c == T_RELEASE:
        return np.where(mode == HELD, -sc("stop") * (d * col(pl.u_switch_v) - col(pl.kz) * z), neg)
    if c == T_DEEP:
        return z - col(pl.div_depth_m)
    if c == T_SURFACED:
        return np.where(col(pl.div_surface) > 0.5, -z, neg)
    return np.abs(col(pl.z_ref_m) - z) - col(pl.div_error_m)


def _triggers(pl: Plant, idx, seg: _Segment, x):
    """Every event function (m, G, N_TRIGGERS) of runs ``idx`` at states ``x`` (m, G, 3)."""
    return np.stack([_trigger(pl, idx, seg, x, c) for c in range(N_TRIGGERS)], axis=-1)


def _select(pl: Plant, idx, x):
    """The mode of Table 1 at states ``x`` (m, 3) of runs ``idx``, with Filippov's rule on a
    surface: ``(_Segment, entered_held)``."""
    z, v, f = x[:, 0], x[:, 1], x[:, 2]
    e = pl.z_ref_m[idx] - z
    fn = _f_net(pl, idx, x)
    a, b = pl.a_m[idx], pl.b_n[idx]
    vdot = -v / pl.t2[idx] - pl.k[idx] * fn
    v_dir = np.where(np.abs(v) > 1e-12, np.sign(v), np.sign(vdot))
    on_band = np.abs(np.abs(e) - a) < BOUNDARY_M
    inside = (np.abs(e) < a) & ~on_band | on_band & (np.sign(e) * v_dir >= 0)  # dE/dt = -V: |E| not growing
    sigma = np.where(inside, 0.0, np.sign(e))
    d = -sigma
    u = d * pl.u_switch_v[idx]
    dfn = d * fn - b
    on_surf = np.abs(dfn) < BOUNDARY_N
    rate_b_dir = -v_dir  # sign of dF_net/dt = -psi rho g V in the brake
    rate_m = pl.r[idx] * (u - pl.kz[idx] * z) - pl.q[idx] * v
    mode = np.where(inside | (dfn > BOUNDARY_N), BRAKE, MOTOR)
    surf_brake = on_surf & (d * rate_b_dir > 0)
    surf_motor = on_surf & ~surf_brake & (d * rate_m < 0)
    mode = np.where(on_surf & ~inside, np.where(surf_brake, BRAKE, np.where(surf_motor, MOTOR, SLIDE)), mode)
    fmax = pl.f_max[idx]
    push = np.where(mode == SLIDE, np.sign(v_dir), np.sign(u - pl.kz[idx] * z))  # dF/dt's sign when driven
    at_hi = (f >= fmax - 1e-12 * np.maximum(fmax, 1.0)) & (push > 0)
    at_lo = (f <= -fmax + 1e-12 * np.maximum(fmax, 1.0)) & (push < 0)
    held = ((mode == MOTOR) | (mode == SLIDE)) & (at_hi | at_lo)
    mode = np.where(held, HELD, mode)
    stop = np.where(at_hi, 1.0, np.where(at_lo, -1.0, 0.0))
    vdot_mode = np.where(mode == SLIDE, -v / pl.t2[idx] - pl.k[idx] * d * b, vdot)
    sv = np.where(np.abs(v) > 1e-12, np.sign(v), np.sign(vdot_mode))
    return _Segment(mode=mode.astype(int), d=d, inside=inside, sv=sv, stop=stop), held


class _Book:
    """What a run measures along its trajectory (the metrics of vbmsweep.engine.metrics, exactly)."""

    def __init__(self, pl: Plant, x0, n: int):
        e0 = pl.z_ref_m - x0[:, 0]
        out = np.abs(e0) > pl.a_m
        nan = np.full(n, np.nan)
        self.alpha_e, self.alpha_f = nan.copy(), nan.copy()
        self.exc_sign = np.where(out, np.sign(e0), 0.0)
        self.exc_peak = np.where(out, np.abs(e0), 0.0)
        self.exc_after_alpha = np.zeros(n, bool)
        self.ref_3a = nan.copy()
        self.growth_3a = np.full(n, -np.inf)
        self.growth_3b = np.full(n, -np.inf)
        self.exit_prev = {1.0: nan.copy(), -1.0: nan.copy()}
        self.exits = np.full((n, N_EXITS), np.nan)
        self.n_exits = np.zeros(n, int)
        self.peaks = [[] for _ in range(n)]
        self.eta_min = np.full(n, np.inf)
        self.z_deepest = x0[:, 0].copy()
        self.cycle_max = np.zeros(n)
        self.diverged_at = nan.copy()
        self.saturated = np.zeros(n, bool)
        self.n_events = np.zeros(n, int)

    def excursion_end(self, idx):
        counts = self.exc_after_alpha[idx] & (self.exc_sign[idx] == np.sign(self.alpha_e[idx]))
        peak = self.exc_peak[idx]
        self.growth_3a[idx] = np.where(counts, np.maximum(self.growth_3a[idx], peak - self.ref_3a[idx]), self.growth_3a[idx])
        self.ref_3a[idx] = np.where(counts, peak, self.ref_3a[idx])
        for i, pk in zip(idx, peak * self.exc_sign[idx]):
            self.peaks[i].append(pk)
        self.exc_sign[idx] = 0.0

    def excursion_start(self, idx, e, fn):
        found = np.isfinite(self.alpha_e[idx])
        self.exc_sign[idx] = np.sign(e)
        self.exc_peak[idx] = np.abs(e)
        self.exc_after_alpha[idx] = found
        for side in (1.0, -1.0):
            s = found & (np.sign(e) == side)
            ii = idx[s]
            prev = self.exit_prev[side][ii]
            fa = np.abs(fn[s])
            self.growth_3b[ii] = np.where(np.isfinite(prev), np.maximum(self.growth_3b[ii], fa - prev), self.growth_3b[ii])
            self.exit_prev[side][ii] = fa
        ii = idx[found]
        slot = self.n_exits[ii]
        keep = slot < N_EXITS
        self.exits[ii[keep], slot[keep]] = np.abs(fn[found][keep])
        self.n_exits[ii] += 1

    def finish(self, pl: Plant, e_final, diverged):
        open_counts = (self.exc_sign != 0) & self.exc_after_alpha & (self.exc_sign == np.sign(self.alpha_e))
        g3a = np.where(open_counts, np.maximum(self.growth_3a, self.exc_peak - self.ref_3a), self.growth_3a)
        last4 = np.array([np.mean(np.abs(p[-4:])) if len(p) >= 4 else np.nan for p in self.peaks])
        cycle = np.where(diverged, np.maximum(self.cycle_max, np.abs(e_final)), self.cycle_max)
        return {
            "diverged": diverged,
            "diverged_at_s": self.diverged_at,
            "final_error_m": e_final,
            "cycle_amplitude_m": cycle,
            "alpha_e_m": self.alpha_e,
            "alpha_f_net_n": self.alpha_f,
            "growth_3a_m": np.where(np.isfinite(g3a), g3a, np.nan),
            "growth_3b_n": np.where(np.isfinite(self.growth_3b), self.growth_3b, np.nan),
            "eta_measured_n_per_s": np.where(np.isfinite(self.eta_min), self.eta_min, np.nan),
            "z_deepest_m": self.z_deepest,
            "limit_cycle_m": last4,
            "exit_f_net_n": self.exits,
            "peak_errors_m": self.peaks,
            "saturated": self.saturated,
            "n_events": self.n_events,
        }


def simulate(p, start: str = "trimmed", record: bool = False, max_iterations: int = 10_000_000,
             grid_scale: float = 1.0):
    """The continuous-time closed loop of every run of ``p`` (a :class:`vbmsweep.engine.params.RunParams`
    batch with numpy leaves of shape (n,); constant F_dist only) over its horizon.

    Returns a dict of arrays over runs: ``diverged``, ``diverged_at_s``, ``final_error_m``,
    ``cycle_amplitude_m``, ``alpha_e_m``, ``alpha_f_net_n``, ``growth_3a_m``, ``growth_3b_n``,
    ``eta_measured_n_per_s``, ``z_deepest_m``, ``limit_cycle_m`` (defined as the sampled metrics of
    the same names, at the exact event instants), ``exit_f_net_n`` (|F_net| at the band exits after
    alpha), ``peak_errors_m`` (a list per run: the signed turning-point peak of each completed
    excursion), ``saturated`` (the piston reached a volume stop, outside the proof's setting) and
    ``n_events``.  ``record``: also ``events``, per run a list of ``(t_s, event, mode, Z, V, F,
    F_net, E)`` with the mode entered there.  ``grid_scale`` scales :data:`GRID_STEP_S` (another
    bracketing of the same events: a check of the result's numerical uncertainty)."""
    pl = Plant.of(p)
    n = pl.r.shape[0]
    modes = ClosedForms(pl)
    x = initial_state(pl, np.broadcast_to(np.asarray(p.e0_m, float), (n,)), start)
    t = np.zeros(n)
    book = _Book(pl, x, n)
    seg, held = _select(pl, np.arange(n), x)
    book.saturated |= held
    active = np.ones(n, bool)
    window = 0.75 * pl.horizon_s - 1e-9 * pl.horizon_s
    events = [[(0.0, "start", MODE_NAMES[seg.mode[i]], *x[i], float(_f_net(pl, i, x[i])),
                float(pl.z_ref_m[i] - x[i, 0]))] for i in range(n)] if record else None
    grid = (np.arange(1, GRID_POINTS + 1, dtype=float))[None, :]
    for _ in range(max_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        sg = _take(seg, idx)
        x0, t0 = x[idx], t[idx]
        h = grid_scale * np.vectorize(GRID_STEP_S.get)(sg.mode)
        t_fixed = np.where(t0 < window[idx], window[idx], pl.horizon_s[idx])
        span = np.minimum(h * GRID_POINTS, t_fixed - t0)
        tau = np.minimum(h[:, None] * grid, span[:, None])
        xs = modes.states(sg.mode, idx, x0, tau, sg.d)
        g = _triggers(pl, idx, sg, xs)
        fired = (g > 0).any(axis=2)
        hit = fired.any(axis=1)
        j = np.where(hit, np.argmax(fired, axis=1), GRID_POINTS - 1)
        tau_end = tau[np.arange(idx.size), j]
        # bracket the first event of each run that has one: [tau_{j-1}, tau_j], refined per function
        lo = np.where(j > 0, tau[np.arange(idx.size), np.maximum(j - 1, 0)], 0.0)
        hs = np.flatnonzero(hit)
        if hs.size:
            sub = _take(sg, hs)
            g_hi = g[hs, j[hs]]  # (h, N_TRIGGERS) at the bracket's end
            t_ev = np.full(hs.size, np.inf)

            def refine(rows, hi_rows, past):  # the earliest root of each function past zero at hi
                for c in np.flatnonzero(past.any(axis=0)):
                    w = rows[past[:, c]]
                    r = _refine(pl, modes, idx[hs][w], _take(sub, w), x0[hs][w], lo[hs][w], hi_rows[past[:, c]], c)
                    t_ev[w] = np.minimum(t_ev[w], r)
            refine(np.arange(hs.size), tau_end[hs], g_hi > 0)
            # brake-like modes: a function monotone until V turns may have crossed and come back
            # before the bracket's end; at the turn it is still past zero
            turn = np.flatnonzero((g_hi[:, T_VTURN] > 0) & ((sub.mode == BRAKE) | (sub.mode == HELD)))
            if turn.size:
                xt = modes.states(sub.mode[turn], idx[hs][turn], x0[hs][turn], t_ev[turn][:, None], sub.d[turn])
                late = _triggers(pl, idx[hs][turn], _take(sub, turn), xt)[:, 0] > 0
                late[:, T_VTURN] = False
                refine(turn, t_ev[turn].copy(), late)
            tau_end[hs] = t_ev
        x1 = modes.states(sg.mode, idx, x0, tau_end[:, None], sg.d)[:, 0]
        g1 = _triggers(pl, idx, sg, x1[:, None, :])[:, 0]
        which = np.where(hit[:, None], g1 > 0, False)
        # only the functions already past zero at the first event count (the others re-arm)
        # measurements along the segment (grid points up to the event, and the event itself)
        upto = np.arange(GRID_POINTS)[None, :] < j[:, None]
        zs = np.where(upto, xs[..., 0], -np.inf)
        book.z_deepest[idx] = np.maximum(book.z_deepest[idx], np.maximum(zs.max(axis=1), x1[:, 0]))
        driven = sg.mode != BRAKE
        if driven.any():
            d_ = sg.d[:, None]
            u_ = d_ * pl.u_switch_v[idx][:, None]
            zz = np.concatenate([x0[:, None, 0], xs[..., 0], x1[:, None, 0]], axis=1)
            vv = np.concatenate([x0[:, None, 1], xs[..., 1], x1[:, None, 1]], axis=1)
            rate = np.where((sg.mode == HELD)[:, None], -pl.q[idx][:, None] * vv,
                            pl.r[idx][:, None] * (u_ - pl.kz[idx][:, None] * zz) - pl.q[idx][:, None] * vv)
            ok = np.concatenate([np.ones((idx.size, 1), bool), upto, np.ones((idx.size, 1), bool)], axis=1)
            dr = np.where(ok, d_ * rate, np.inf).min(axis=1)
            book.eta_min[idx] = np.where(driven, np.minimum(book.eta_min[idx], dr), book.eta_min[idx])
        t1 = t0 + tau_end
        e1 = pl.z_ref_m[idx] - x1[:, 0]
        fn1 = _f_net(pl, idx, x1)
        in_window = t1 >= window[idx]
        turned = which[:, T_VTURN]
        outside = ~sg.inside
        pk = turned & outside
        book.exc_peak[idx[pk]] = np.maximum(book.exc_peak[idx[pk]], np.abs(e1[pk]))
        rec = in_window & (turned | ~hit | which.any(axis=1))
        book.cycle_max[idx[rec]] = np.maximum(book.cycle_max[idx[rec]], np.abs(e1[rec]))
        band = which[:, T_BAND]
        leave = band & sg.inside
        enter = band & ~sg.inside
        if enter.any():
            book.excursion_end(idx[enter])
        if leave.any():
            book.excursion_start(idx[leave], e1[leave], fn1[leave])
        div = which[:, T_DEEP] | which[:, T_SURFACED] | which[:, T_ERROR]
        x[idx] = x1
        t[idx] = t1
        book.n_events[idx] += hit
        done = div | (~hit & (t1 >= pl.horizon_s[idx] - 1e-12 * pl.horizon_s[idx]))
        book.diverged_at[idx[div]] = t1[div]
        # the next segment: the mode of Table 1 at the new state
        nseg, held = _select(pl, idx, x1)
        # alpha: the first switch from a driven mode to the brake with |E| > a
        to_brake = (sg.mode != BRAKE) & (nseg.mode == BRAKE) & (np.abs(e1) > pl.a_m[idx])
        first = to_brake & np.isnan(book.alpha_e[idx])
        book.alpha_e[idx[first]] = e1[first]
        book.alpha_f[idx[first]] = fn1[first]
        book.ref_3a[idx[first]] = np.abs(e1[first])  # 3(a) compares the next same-side peak with |E(alpha)|
        book.saturated[idx] |= held
        for k in SEGMENT_FIELDS:
            getattr(seg, k)[idx] = getattr(nseg, k)
        active[idx[done]] = False
        if record:
            for r in np.flatnonzero(hit | done):
                names = [TRIGGER_NAMES[c] for c in np.flatnonzero(which[r])] or ["time"]
                events[idx[r]].append((float(t1[r]), "+".join(dict.fromkeys(names)), MODE_NAMES[nseg.mode[r]],
                                       *map(float, x1[r]), float(fn1[r]), float(e1[r])))
    else:
        raise RuntimeError("continuous-time reference: max_iterations reached")
    e_final = pl.z_ref_m - x[:, 0]
    out = book.finish(pl, e_final, np.isfinite(book.diverged_at))
    if record:
        out["events"] = events
    return out


def _take(seg: _Segment, sel) -> _Segment:  # the segments of the runs ``sel`` selects
    return _Segment(*(getattr(seg, k)[sel] for k in SEGMENT_FIELDS))


def _refine(pl: Plant, modes: ClosedForms, idx, seg: _Segment, x0, lo, hi, col: int):
    """The first time in [lo, hi] where event function ``col`` becomes > 0 (it is <= 0 at ``lo`` and
    > 0 at ``hi``): Illinois steps, then the bracket's upper end, so the state returned lies just
    past the surface (its side decides the next mode)."""
    def g(tt):
        xs = modes.states(seg.mode, idx, x0, tt[:, None], seg.d)
        return _trigger(pl, idx, seg, xs, col)[:, 0]

    f_lo, f_hi = g(lo), g(hi)
    f_lo = np.minimum(f_lo, 0.0)
    side = np.zeros(lo.shape, int)
    for _ in range(REFINE_STEPS):
        width = hi - lo
        # done: the bracket at the last bit, or the function past zero by less than REFINED
        if np.all((width <= 4e-16 * np.maximum(np.abs(hi), 1.0)) | (f_hi <= REFINED)):
            break
        with np.errstate(all="ignore"):
            tt = hi - f_hi * width / (f_hi - f_lo)
        bad = ~np.isfinite(tt) | (tt <= lo) | (tt >= hi)
        tt = np.where(bad, 0.5 * (lo + hi), tt)
        ft = g(tt)
        up = ft > 0
        hi, f_hi = np.where(up, tt, hi), np.where(up, ft, f_hi)
        lo, f_lo = np.where(up, lo, tt), np.where(up, f_lo, ft)
        # Illinois: halve the retained end's value when the same end is kept twice running
        f_lo = np.where(up & (side == 1), 0.5 * f_lo, f_lo)
        f_hi = np.where(~up & (side == -1), 0.5 * f_hi, f_hi)
        side = np.where(up, 1, -1)
    return hi


def trajectory(p, start: str = "trimmed", dt_s: float = 0.01) -> dict[str, np.ndarray]:
    """One run's continuous-time trajectory (``p`` with scalar leaves) sampled every ``dt_s`` within
    each segment, every event instant included exactly: arrays ``t_s``, ``z_m``, ``v_mps``,
    ``f_vbm_n``, ``f_net_n``, ``e_m`` and ``u_v`` (the voltage of the segment that starts there:
    +-U_switch while the motor runs or holds a stop, 0 in the brake and on a slide, whose Filippov
    voltage lies between)."""
    from ..engine.params import RunParams

    batch = RunParams(*(np.asarray(x, float)[None] for x in p))
    pl = Plant.of(batch)
    modes = ClosedForms(pl)
    ev = simulate(batch, start=start, record=True)["events"][0]
    ts, zs, vs, fs, us = [], [], [], [], []
    code = {name: i for i, name in enumerate(MODE_NAMES)}
    for (t0, _, mode_name, z0, v0, f0, _, e0), nxt in zip(ev, ev[1:] + [None]):
        t1 = float(pl.horizon_s[0]) if nxt is None else nxt[0]
        if nxt is None and t0 >= t1:
            tau = np.zeros(1)
        else:
            tau = np.arange(0.0, max(t1 - t0, 0.0), dt_s)
        mode = np.array([code[mode_name]])
        d = np.array([-np.sign(e0)])
        x = modes.states(mode, np.array([0]), np.array([[z0, v0, f0]]), tau[None, :], d)[0]
        x[0] = (z0, v0, f0)  # the event's own state, not its closed form's rounding at tau = 0
        u = d[0] * float(pl.u_switch_v[0]) if mode[0] in (MOTOR, HELD) else 0.0
        ts.append(t0 + tau)
        zs.append(x[:, 0])
        vs.append(x[:, 1])
        fs.append(x[:, 2])
        us.append(np.full(tau.size, u))
    t = np.concatenate(ts)
    z, v, f, u = (np.concatenate(a) for a in (zs, vs, fs, us))
    keep = np.r_[True, np.diff(t) > 1e-12]
    t, z, v, f, u = t[keep], z[keep], v[keep], f[keep], u[keep]
    return {"t_s": t, "z_m": z, "v_mps": v, "f_vbm_n": f, "f_net_n": _f_net(pl, 0, np.stack([z, v, f], axis=-1)),
            "e_m": pl.z_ref_m[0] - z, "u_v": u}
