"""One control period of one run, and what the two engines share around it.

At each sample instant t_k = k*ts the controller reads the state and F_net and picks U; the plant
is then advanced over [t_k, t_k + ts] either by ``substeps`` fixed RK4 steps (``method="rk4"``) or
by the exact discretisation of the active linear mode (``method="exact"``, with F_dist taken at the
period's midpoint: exact for disturbances constant over each period, second order otherwise).
Volume stops: a piston pressed against a stop in the direction it would move is held for the
period, and F is projected onto the stops after every step.  A run that leaves the envelope is
frozen there (state and metrics stop changing), so a diverged run is a row of finite numbers,
never an exception or a NaN.

:func:`period_step` is the period; :class:`Carry` what it carries; :func:`init_carry` and
:func:`finalize` open and close a run.  The per-period engine (:mod:`vbmsweep.engine.integrate`)
scans :func:`period_step`; the lane engine (:mod:`vbmsweep.engine.leap`) runs it between its
leaps (:mod:`vbmsweep.engine.leap_step`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from . import metrics as mx
from . import observer as obsv
from .controllers import VSC, Controller, Observation
from .disturbances import DisturbanceTerms, f_dist_n
from .model import (
    actuator_released,
    clip_to_stops,
    exact_step_displacement,
    net_force_n,
    rhs,
)
from .params import PlantState, RunParams, initial_depth_m, rho_g

METHODS = ("rk4", "exact")
DTYPES = ("float64", "float32")
STARTS = ("trimmed", "neutral")
"""How a run starts (at rest at Z(0) = Z_ref - E0 either way): ``"trimmed"``, F_net(0) = 0 with the
disturbance included, F(0) = psi rho g Z(0) - F_dist(0), so a constant disturbance is absorbed and
only its changes act; ``"neutral"``, F(0) = psi rho g Z(0) (the piston where it would be without a
disturbance), so F_net(0) = F_dist(0) and a constant disturbance acts from t = 0 (docs/experiments.md)."""

@dataclass(frozen=True)
class SimConfig:
    """Compile-time options: changing one of these compiles a new program."""

    n_periods: int
    substeps: int = 1
    method: str = "exact"
    controller: Controller = VSC
    terms: DisturbanceTerms = DisturbanceTerms()
    record: bool = False  # keep the trajectory (single runs and plots; not for sweeps)
    observer: bool = False  # controller uses the disturbance observer's estimates
    noise: bool = False  # depth-sensor noise present in the batch
    quant: bool = False  # depth-sensor quantisation present in the batch
    progress_every: int = 0  # > 0: report the period index every so many periods (single runs)
    start: str = "trimmed"  # STARTS: the initial VBM force (initial_state)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if int(self.substeps) < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if int(self.n_periods) < 1:
            raise ValueError(f"n_periods must be >= 1, got {self.n_periods!r}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}, got {self.start!r}")


class Trajectory(NamedTuple):
    """Per-sample record, each field shape ``(n_periods + 1,)`` (last row: the final state; its
    ``u_v`` repeats the last held voltage).  ``z_meas_m`` is the depth sensor's reading and
    ``f_dist_hat_n``/``f_net_hat_n`` what the controller used (the truth without an observer)."""

    t_s: Any
    z_m: Any
    v_mps: Any
    f_vbm_n: Any
    f_dist_n: Any
    f_net_n: Any
    u_v: Any
    e_m: Any
    z_meas_m: Any
    f_dist_hat_n: Any
    f_net_hat_n: Any


def initial_state(p: RunParams, terms: DisturbanceTerms, start: str = "trimmed") -> PlantState:
    """At rest at Z(0) = Z_ref - E0.  ``start`` (:data:`STARTS`):
    ``"trimmed"``, F_net(0) = 0, i.e. F(0) = psi*rho*g*Z(0) - F_dist(0); ``"neutral"``,
    F(0) = psi*rho*g*Z(0), so F_net(0) = F_dist(0) (eq. 1)."""
    z0 = initial_depth_m(p)
    f0 = p.psi * rho_g(p) * z0
    if start == "trimmed":
        f0 = f0 - f_dist_n(jnp.zeros_like(z0), p, terms)
    return PlantState(z0, jnp.zeros_like(z0), f0)


def _rk4_period(x: PlantState, u, released, t0, p: RunParams, cfg: SimConfig) -> PlantState:
    h = p.ts_s / cfg.substeps

    def one(i, x):
        t = t0 + i * h

        def f(xs, ts):
            return rhs(xs, u, f_dist_n(ts, p, cfg.terms), released, p)

        def axpy(a, k):
            return PlantState(*(xi + a * ki for xi, ki in zip(x, k)))

        k1 = f(x, t)
        k2 = f(axpy(h / 2, k1), t + h / 2)
        k3 = f(axpy(h / 2, k2), t + h / 2)
        k4 = f(axpy(h, k3), t + h)
        xn = PlantState(*(xi + h / 6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)))
        return clip_to_stops(xn, p)

    if cfg.substeps <= 4:
        for i in range(cfg.substeps):
            x = one(i, x)
        return x
    return lax.fori_loop(0, cfg.substeps, one, x)


def _exact_period(x: PlantState, u, released, fd, mats) -> PlantState:
    """x + ((Phi - I) x + Gamma [U, F_dist]) with ``mats`` from model.exact_step_displacement
    (released, engaged): the displacement is added to x last, so no entry near 1 is rounded."""
    # Written out row by row: a vmapped 3x3 matmul lowers to a batched dot that is far slower on
    # the CPU than these fused multiply-adds.
    (d1, gam1), (d0, gam0) = mats
    xs = (x.z_m, x.v_mps, x.f_vbm_n)
    rows = []
    for i in range(3):
        r1 = xs[i] + (sum(d1[i, j] * xs[j] for j in range(3)) + gam1[i, 0] * u + gam1[i, 1] * fd)
        if i == 2:  # brake engaged: F is frozen exactly, not to the rounding of expm
            r0 = xs[2]
        else:
            r0 = xs[i] + (sum(d0[i, j] * xs[j] for j in range(3)) + gam0[i, 1] * fd)
        rows.append(jnp.where(released, r1, r0))
    return PlantState(*rows)


def step_matrices(p: RunParams, cfg: SimConfig):
    """Loop invariants of one run: the exact per-period matrices of both modes (None for RK4), and
    the observer's matrices and gain (None without observer)."""
    mats = (exact_step_displacement(p, True, p.ts_s), exact_step_displacement(p, False, p.ts_s)) \
        if cfg.method == "exact" else None
    obs = (obsv.observer_mats(p), obsv.gain(p)) if cfg.observer else None
    return mats, obs


class Carry(NamedTuple):
    """Loop carry of one run.  Period k-1 is accounted at iteration k from these materialised
    values (x_prev -> x under u_prev), so no metric recomputes the controller or the step."""

    x: Any  # state at the current sample t_k
    x_prev: Any  # state at t_{k-1}
    cstate: Any
    u_prev: Any  # U held over period k-1
    u_prev2: Any  # U held over period k-2
    released_prev: Any  # piston moved during period k-1
    live_prev: Any  # period k-1 was simulated (inside the horizon, not diverged)
    f_net_prev: Any  # true F_net at t_{k-1}
    m: Any
    pred: Any  # observer's prediction for t_k (None without observer)


def init_carry(p: RunParams, cfg: SimConfig):
    """Carry at t = 0 for one run (observer: at the start depth, at rest, F_dist unknown = 0)."""
    x0 = initial_state(p, cfg.terms, cfg.start)
    zero = jnp.zeros_like(p.K2)
    pred = obsv.ObserverState(x0.z_m, jnp.zeros_like(x0.z_m), jnp.zeros_like(x0.z_m)) if cfg.observer else None
    f_net0 = net_force_n(x0, f_dist_n(jnp.zeros_like(x0.z_m), p, cfg.terms), p)
    return Carry(x0, x0, cfg.controller.init(p), zero, zero, jnp.zeros_like(p.K2, dtype=bool),
                  jnp.zeros_like(p.K2, dtype=bool), f_net0, mx.init(p.e0_m, x0.z_m, p.a_m), pred)


def run_length(p: RunParams):
    n_run = jnp.round(p.horizon_s / p.ts_s).astype(jnp.int32)
    return n_run, n_run.astype(p.K2.dtype) * p.ts_s


def diverged_at(z_m, p: RunParams):
    """The envelope test at a sample: surfaced (where div_surface), beyond div_depth_m, |E| beyond
    div_error_m, or not finite."""
    return ((z_m < 0) & (p.div_surface > 0.5)) | (z_m > p.div_depth_m) | (
        jnp.abs(p.z_ref_m - z_m) > p.div_error_m) | ~jnp.isfinite(z_m)


def in_cycle_window(t_s, horizon_s):
    """The sample lies in the last quarter of the horizon (cycle_amplitude_m's window)."""
    return t_s >= 0.75 * horizon_s - 1e-9 * horizon_s


def account(c: Carry, k, f_net_k, p: RunParams):
    """Fold period k-1 (from x_prev to x under u_prev) and sample k-1 into the metrics:
    ``(m, cycle_events)`` with the events at sample k-1.  ``f_net_k``: the true F_net at t_k."""
    _, horizon = run_length(p)
    t_next = k.astype(p.K2.dtype) * p.ts_s
    e_sample = p.z_ref_m - c.x_prev.z_m
    e_next = p.z_ref_m - c.x.z_m
    diverged_now = diverged_at(c.x.z_m, p)
    # mean depth over the period (Z is smooth on the 0.1 s scale): power and hydraulic work; above
    # the surface the gauge pressure is 0, not negative (a surfacing run's last period)
    z_mid = jnp.maximum(0.5 * (c.x_prev.z_m + c.x.z_m), 0.0)
    power = jnp.where(c.u_prev != 0, mx.motor_power_w(c.u_prev, z_mid, c.released_prev, p), 0.0)
    df = c.x.f_vbm_n - c.x_prev.f_vbm_n  # p dV = rho g Z dF / (rho g) = Z dF
    work_out, work_in = z_mid * jnp.maximum(df, 0.0), z_mid * jnp.maximum(-df, 0.0)
    m = mx.update(
        c.m, live=c.live_prev, ts_s=p.ts_s, u_prev_v=c.u_prev2, u_v=c.u_prev,
        e_next_m=e_next, t_next_s=t_next, in_cycle_window=in_cycle_window(t_next, horizon),
        diverged_now=diverged_now, power_w=power, work_out_j=work_out, work_in_j=work_in,
        eta=mx.drive_efficiency(p), brake_release_j=p.brake_release_j,
    )
    cy, cev = mx.track_cycle(m.cy, live=c.live_prev, e_m=e_sample, f_net_n=c.f_net_prev, f_net_next_n=f_net_k,
                             u_before_v=c.u_prev2, u_v=c.u_prev, a_m=p.a_m, ts_s=p.ts_s, z_next_m=c.x.z_m)
    return m._replace(cy=cy), cev


def period_step(c: Carry, k, p: RunParams, setup, cfg: SimConfig):
    """Iteration k of one run: account period k-1, then decide U at t_k and advance to t_{k+1}.
    Returns ``(carry', cycle events at sample k-1, record of sample k)``."""
    mats, obs_setup = setup
    dtype = p.K2.dtype
    n_run, _ = run_length(p)
    x = c.x
    t = k.astype(dtype) * p.ts_s
    fd = f_dist_n(t, p, cfg.terms)
    f_net = net_force_n(x, fd, p)
    m, cev = account(c, k, f_net, p)
    y = obsv.measure_depth_m(x.z_m, k, p, cfg.noise, cfg.quant) if (cfg.noise or cfg.quant) else x.z_m
    e = p.z_ref_m - x.z_m
    e_seen = p.z_ref_m - y  # the controller's E comes from the depth sensor
    if cfg.observer:
        est = obsv.correct(c.pred, y, obs_setup[1])
        f_net_seen, v_seen, fd_seen = obsv.net_force_hat_n(est, x.f_vbm_n, p), est.v_mps, est.f_dist_n
    else:
        est, f_net_seen, v_seen, fd_seen = None, f_net, x.v_mps, fd
    obs = Observation(t, y, v_seen, x.f_vbm_n, f_net_seen, e_seen)
    u, cstate_next = cfg.controller.step(obs, c.cstate, p)
    u = jnp.clip(u, -p.battery_v, p.battery_v).astype(dtype)
    released = actuator_released(x, u, p)
    pred_next = obsv.predict(est, x.f_vbm_n, u, released, p, obs_setup[0]) if cfg.observer else None
    if cfg.method == "rk4":
        xn = _rk4_period(x, u, released, t, p, cfg)
    else:
        fd_mid = f_dist_n(t + 0.5 * p.ts_s, p, cfg.terms) if any(cfg.terms) else fd
        xn = clip_to_stops(_exact_period(x, u, released, fd_mid, mats), p)
    live = (k < n_run) & ~mx.diverged(m)

    def keep(a, b):
        return jnp.where(live, a, b)

    nxt = Carry(
        x=PlantState(*(keep(a, b) for a, b in zip(xn, x))), x_prev=x,
        cstate=jax.tree.map(keep, cstate_next, c.cstate), u_prev=keep(u, c.u_prev), u_prev2=c.u_prev,
        released_prev=released, live_prev=live, f_net_prev=f_net, m=m, pred=jax.tree.map(keep, pred_next, c.pred),
    )
    out = Trajectory(t, x.z_m, x.v_mps, x.f_vbm_n, fd, f_net, u, e, y, fd_seen, f_net_seen) if cfg.record else None
    return nxt, cev, out


def finalize(c: Carry, p: RunParams, cfg: SimConfig):
    """Account the last period (its sample events are recorded by the caller), then name
    the metrics."""
    n_run, horizon = run_length(p)
    k_end = jnp.asarray(cfg.n_periods, dtype=jnp.int32)
    t_end = k_end.astype(p.K2.dtype) * p.ts_s
    m, cev = account(c, k_end, net_force_n(c.x, f_dist_n(t_end, p, cfg.terms), p), p)
    final_e = p.z_ref_m - c.x.z_m
    last = None
    if cfg.record:
        tf = jnp.minimum(n_run, cfg.n_periods).astype(p.K2.dtype) * p.ts_s
        fdf = f_dist_n(tf, p, cfg.terms)
        fnf = net_force_n(c.x, fdf, p)
        last = Trajectory(tf, c.x.z_m, c.x.v_mps, c.x.f_vbm_n, fdf, fnf, c.u_prev, final_e, c.x.z_m, fdf, fnf)
    return m, cev, final_e, horizon, last


PLANT_FIELDS = ("ts_s", "A_m2", "K1", "K2", "kz_ku", "T2_s", "psi", "rho", "g", "obs_p1_rad_s", "obs_p2_rad_s",
                 "obs_p3_rad_s", "obs_psi_scale")


@functools.lru_cache(maxsize=1)
def loop_kernels() -> bool:
    """Whether this process's CPU backend compiles a loop into one kernel
    (:data:`vbmsweep.LOOP_KERNEL_FLAG`), checked on a small compiled loop: False on other backends,
    where vbmsweep was imported after JAX's backend started, or with ``VBMSWEEP_LOOP_KERNELS=off``."""
    if jax.default_backend() != "cpu":
        return False
    # a loop over 2^16 lanes: above XLA's default threshold, far below the flag's
    probe = jax.jit(lambda x: lax.fori_loop(0, 3, lambda i, y: y * 0.5 + 1.0, x))
    return "xla_cpu_small_call" in probe.lower(jax.ShapeDtypeStruct((1 << 16,), jnp.float32)).compile().as_text()


CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
"""Let XLA use full AVX-512 registers on CPUs that have them (more steps per second there)."""

RUN_RANK = tuple(1 if f in ("step_times_s", "step_n") else 0 for f in RunParams._fields)
"""Rank of each leaf for one run (the step-disturbance leaves hold N_STEPS_MAX slots)."""


def abstract(tree):
    """Shapes and dtypes of a pytree's arrays (on one device): the arguments to lower a program
    for without computing its inputs."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


