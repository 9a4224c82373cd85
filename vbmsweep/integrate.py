"""The sampled hybrid loop: ``lax.scan`` over control periods, U held between samples.

At each sample instant t_k = k*ts the controller reads the state and F_net and picks U; the plant
is then advanced over [t_k, t_k + ts] either by ``substeps`` fixed RK4 steps (``method="rk4"``) or
by the exact discretisation of the active linear mode (``method="exact"``, with F_dist taken at the
period's midpoint: exact for disturbances constant over each period, second order otherwise).  Volume stops: a piston pressed against a stop in the
direction it would move is held for the period, and F is projected onto the stops after every
step.  A run that leaves the envelope is frozen there (state and metrics stop changing), so a
diverged run is a row of finite numbers, never an exception or a NaN.

``_period`` is one control period of one run; ``simulate_local`` scans it, vmapped over a batch;
``simulate_batch`` jits that (and splits the batch over devices with ``shard_map``); ``simulate``
chunks any number of runs through it with one compilation per chunk shape.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import metrics as mx
from . import observer as obsv
from .controllers import VSC, Controller, Observation
from .disturbances import DisturbanceTerms, f_dist_n
from .model import (actuator_released, clip_to_stops, exact_step_displacement, net_force_n, rhs)
from .params import PlantState, RunParams, check_representable, initial_depth_m, rho_g

METHODS = ("rk4", "exact")
DTYPES = ("float64", "float32")

TRACE_COUNT = 0
"""Number of times the batched kernel has been traced (a test checks one trace per batch shape)."""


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

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if int(self.substeps) < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if int(self.n_periods) < 1:
            raise ValueError(f"n_periods must be >= 1, got {self.n_periods!r}")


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


def initial_state(p: RunParams, terms: DisturbanceTerms) -> PlantState:
    """At rest at Z(0) = Z_ref - E0 with F_net(0) = 0, i.e. F(0) = psi*rho*g*Z(0) - F_dist(0)."""
    z0 = initial_depth_m(p)
    fd0 = f_dist_n(jnp.zeros_like(z0), p, terms)
    return PlantState(z0, jnp.zeros_like(z0), p.psi * rho_g(p) * z0 - fd0)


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


def _step_matrices(p: RunParams, cfg: SimConfig):
    """Loop invariants of one run: the exact per-period matrices of both modes (None for RK4), and
    the observer's matrices and gain (None without observer)."""
    mats = (exact_step_displacement(p, True, p.ts_s), exact_step_displacement(p, False, p.ts_s)) \
        if cfg.method == "exact" else None
    obs = (obsv.observer_mats(p), obsv.gain(p)) if cfg.observer else None
    return mats, obs


class _Carry(NamedTuple):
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


def _init(p: RunParams, cfg: SimConfig):
    """Carry at t = 0 for one run (observer: at the start depth, at rest, F_dist unknown = 0)."""
    x0 = initial_state(p, cfg.terms)
    zero = jnp.zeros_like(p.K2)
    pred = obsv.ObserverState(x0.z_m, jnp.zeros_like(x0.z_m), jnp.zeros_like(x0.z_m)) if cfg.observer else None
    f_net0 = net_force_n(x0, f_dist_n(jnp.zeros_like(x0.z_m), p, cfg.terms), p)
    return _Carry(x0, x0, cfg.controller.init(p), zero, zero, jnp.zeros_like(p.K2, dtype=bool),
                  jnp.zeros_like(p.K2, dtype=bool), f_net0, mx.init(p.e0_m, x0.z_m, p.a_m), pred)


def _n_run(p: RunParams):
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


def _account(c: _Carry, k, f_net_k, p: RunParams):
    """Fold period k-1 (from x_prev to x under u_prev) and sample k-1 into the metrics:
    ``(m, cycle_events)`` with the events at sample k-1.  ``f_net_k``: the true F_net at t_k."""
    _, horizon = _n_run(p)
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


def _period(c: _Carry, k, p: RunParams, setup, cfg: SimConfig):
    """Iteration k of one run: account period k-1, then decide U at t_k and advance to t_{k+1}.
    Returns ``(carry', cycle events at sample k-1, record of sample k)``."""
    mats, obs_setup = setup
    dtype = p.K2.dtype
    n_run, _ = _n_run(p)
    x = c.x
    t = k.astype(dtype) * p.ts_s
    fd = f_dist_n(t, p, cfg.terms)
    f_net = net_force_n(x, fd, p)
    m, cev = _account(c, k, f_net, p)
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

    nxt = _Carry(
        x=PlantState(*(keep(a, b) for a, b in zip(xn, x))), x_prev=x,
        cstate=jax.tree.map(keep, cstate_next, c.cstate), u_prev=keep(u, c.u_prev), u_prev2=c.u_prev,
        released_prev=released, live_prev=live, f_net_prev=f_net, m=m, pred=jax.tree.map(keep, pred_next, c.pred),
    )
    out = Trajectory(t, x.z_m, x.v_mps, x.f_vbm_n, fd, f_net, u, e, y, fd_seen, f_net_seen) if cfg.record else None
    return nxt, cev, out


def _finalize(c: _Carry, p: RunParams, cfg: SimConfig):
    """Account the last period (its sample events are recorded by the caller), then name
    the metrics."""
    n_run, horizon = _n_run(p)
    k_end = jnp.asarray(cfg.n_periods, dtype=jnp.int32)
    t_end = k_end.astype(p.K2.dtype) * p.ts_s
    m, cev = _account(c, k_end, net_force_n(c.x, f_dist_n(t_end, p, cfg.terms), p), p)
    final_e = p.z_ref_m - c.x.z_m
    last = None
    if cfg.record:
        tf = jnp.minimum(n_run, cfg.n_periods).astype(p.K2.dtype) * p.ts_s
        fdf = f_dist_n(tf, p, cfg.terms)
        fnf = net_force_n(c.x, fdf, p)
        last = Trajectory(tf, c.x.z_m, c.x.v_mps, c.x.f_vbm_n, fdf, fnf, c.u_prev, final_e, c.x.z_m, fdf, fnf)
    return m, cev, final_e, horizon, last


_PLANT_FIELDS = ("ts_s", "A_m2", "K1", "K2", "kz_ku", "T2_s", "psi", "rho", "g", "obs_p1_rad_s", "obs_p2_rad_s",
                 "obs_p3_rad_s", "obs_psi_scale")


def simulate_local(p: RunParams, cfg: SimConfig, axes: RunParams, n: int):
    """A batch of ``n`` runs on one device: ``lax.scan`` over periods of a ``vmap`` over runs.

    Leaves whose ``axes`` entry is 0 vary per run, the others are shared constants.  The time loop
    runs at batch level so that the event buffers (region-2 exits, turning points, band exits) are
    written (``lax.cond``) only on steps where some run of this batch has an event.  Returns ``(metrics, trajectory_or_None)``."""
    global TRACE_COUNT
    TRACE_COUNT += 1
    mats_axes = 0 if any(getattr(axes, f) == 0 for f in _PLANT_FIELDS) else None
    mats = jax.vmap(_step_matrices, in_axes=(axes, None), out_axes=mats_axes, axis_size=n)(p, cfg)
    carry0 = jax.vmap(_init, in_axes=(axes, None), axis_size=n)(p, cfg)
    period = jax.vmap(_period, in_axes=(0, None, axes, mats_axes, None), axis_size=n)

    def body(ck, _):
        carry, k = ck
        carry, events, out = period(carry, k, p, mats, cfg)
        if cfg.progress_every:
            lax.cond(k % cfg.progress_every == 0, lambda: jax.debug.callback(_progress_tick, k), lambda: None)
        return (carry._replace(m=mx.record_batch_events(carry.m, events)), k + 1), out

    # the period index is carried, not scanned over: an index array of n_periods would be
    # materialised, 4 bytes a period (14 MB at 100 h and ts = 0.1 s), so memory grew with the horizon
    (carry_f, _), traj = lax.scan(body, (carry0, jnp.int32(0)), None, length=cfg.n_periods)
    m, events, final_e, horizon, last = jax.vmap(_finalize, in_axes=(0, axes, None), axis_size=n)(
        carry_f, p, cfg)
    m = mx.record_batch_events(m, events)
    metrics = jax.vmap(mx.finalize, axis_size=n)(m, final_e, horizon, jnp.broadcast_to(p.ts_s, (n,)))
    if cfg.record:  # scan stacks time first: (T, N) -> (N, T + 1) with the final state appended
        traj = Trajectory(*(jnp.concatenate([a.T, b[:, None]], axis=1) for a, b in zip(traj, last)))
    return metrics, traj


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


_CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
"""Let XLA use full AVX-512 registers on CPUs that have them (measured +8 % steps/s here)."""

_RUN_RANK = tuple(1 if f in ("step_times_s", "step_n") else 0 for f in RunParams._fields)
"""Rank of each leaf for one run (the step-disturbance leaves hold N_STEPS_MAX slots)."""


@functools.lru_cache(maxsize=8)  # compiled programs: bounded, a long-lived worker sees many layouts
def _batched(in_axes: RunParams, axis_size: int, cfg: SimConfig, mesh):
    opts = _CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    if mesh is None:
        fn = functools.partial(simulate_local, cfg=cfg, axes=in_axes, n=axis_size)
    else:
        from jax.sharding import PartitionSpec

        n_dev = mesh.devices.size
        specs = RunParams(*(PartitionSpec("runs") if a == 0 else PartitionSpec() for a in in_axes))
        fn = jax.shard_map(functools.partial(simulate_local, cfg=cfg, axes=in_axes, n=axis_size // n_dev),
                           mesh=mesh, in_specs=(specs,), out_specs=PartitionSpec("runs"), check_vma=False)
    return jax.jit(fn, compiler_options=opts)


def simulate_batch(p: RunParams, cfg: SimConfig, n_runs: int | None = None, mesh=None,
                   lowered: bool = False):
    """The batched engine: leaves with a leading axis N vary per run, the others (0-d, or the
    per-run rank) are shared by the whole batch and enter the loop as constants.  With a ``mesh``
    (see :func:`batch_sharding`) the batch is split over its devices with ``shard_map``, one local
    batch per device.  One compilation per (shapes, which leaves vary, ``cfg``, mesh).
    ``lowered``: instead of simulating, return the list of programs the batch runs, lowered for
    its shapes (see :func:`compile_share`)."""
    axes = RunParams(*(0 if jnp.ndim(x) > _RUN_RANK[i] else None for i, x in enumerate(p)))
    sizes = {int(jnp.shape(x)[0]) for x, a in zip(p, axes) if a == 0}
    if n_runs is None:
        if len(sizes) != 1:
            raise ValueError("simulate_batch: pass n_runs when no leaf is batched")
        n_runs = sizes.pop()
    if mesh is not None and not any(a == 0 for a in axes):
        mesh = None  # nothing to split
    program = _batched(axes, int(n_runs), cfg, mesh)
    if lowered:
        return [program.lower(abstract(p))]
    return program(p)


def abstract(tree):
    """Shapes and dtypes of a pytree's arrays (on one device): the arguments to lower a program
    for without computing its inputs."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


def compile_share(programs: list, rank: int = 0, count: int = 1) -> int:
    """Compile this process's share of ``programs`` (lowered, :meth:`jax.stages.Lowered`), where
    ``count`` processes share them by a longest-first greedy split of their size (so the cost of
    one cluster-wide compile is spread evenly), each distinct program once.  With a compilation
    cache configured, every process then loads all of them from it.  Returns how many it compiled."""
    unique: dict[str, Any] = {}
    for prog in programs:
        unique.setdefault(prog.as_text(), prog)
    order = sorted(unique.items(), key=lambda kv: (-len(kv[0]), kv[0]))
    load, mine = [0] * int(count), []
    for text, prog in order:
        who = min(range(int(count)), key=lambda i: (load[i], i))
        load[who] += len(text)
        if who == rank:
            mine.append(prog)
    for prog in mine:
        prog.compile()
    return len(mine)


def varying_leaves(p: RunParams) -> RunParams:
    """For a numpy batch: True for each leaf whose values differ between runs."""
    def varies(x):
        x = np.asarray(x)
        return bool(x.shape[0] > 1 and np.any(x != x[:1]))
    return RunParams(*(varies(x) for x in p))


def _enable_x64() -> None:
    # float64 is the default precision of the engine; JAX needs the flag before arrays exist.
    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)


def as_device_params(p: RunParams, dtype: str = "float64", varying: RunParams | None = None,
                     sharding=None) -> RunParams:
    """Cast a (numpy) batch to JAX arrays of ``dtype``; leaves not ``varying`` become 0-d."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    _enable_x64()
    varying = varying_leaves(p) if varying is None else varying
    check_representable(p, dtype, varying)
    # cast by numpy (IEEE round to nearest, as XLA's convert) and sent in two transfers: one JAX
    # cast and one device_put per leaf cost ~10 ms per chunk, a few % of a quickstart chunk
    real = np.dtype(dtype)
    batch = [np.asarray(x, real) for x, v in zip(p, varying) if v]
    shared = [np.asarray(x, real)[0] for x, v in zip(p, varying) if not v]
    batch, shared = jax.device_put(batch, sharding), jax.device_put(shared)
    out = iter(batch), iter(shared)
    return RunParams(*(next(out[0]) if v else next(out[1]) for v in varying))


def batch_sharding(n_devices: int | None = None):
    """A sharding that splits the batch axis over the local devices (one per CPU core when JAX
    was configured so; see :func:`vbmsweep.use_cpu_devices`), or None for one device."""
    devices = jax.local_devices()
    if n_devices is not None:
        devices = devices[: max(1, int(n_devices))]
    if len(devices) <= 1:
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    return NamedSharding(Mesh(np.array(devices), ("runs",)), PartitionSpec("runs"))


def sensor_flags(p: RunParams) -> tuple[bool, bool]:
    """(noise, quantisation) present anywhere in a numpy batch."""
    return bool(np.any(np.asarray(p.depth_noise_m) > 0)), bool(np.any(np.asarray(p.depth_quant_m) > 0))


def periods_needed(horizon_s, ts_s, dtype: str = "float64") -> int:
    """Control periods the longest run of a (numpy) batch takes, round(horizon / ts) rounded in
    ``dtype`` as :func:`_n_run` rounds it on the device (at least 1)."""
    real = np.float32 if dtype == "float32" else np.float64
    return max(1, int(np.max(np.round(np.asarray(horizon_s, real) / np.asarray(ts_s, real)))))


def simulate(p: RunParams, *, n_periods: int, substeps: int = 1, method: str = "exact",
             controller: Controller = VSC, dtype: str = "float64", chunk_size: int = 16384,
             terms: DisturbanceTerms | None = None, varying: RunParams | None = None,
             n_devices: int | None = None, observer: bool = False,
             sensor: tuple[bool, bool] | None = None, leap: bool = True,
             lanes: int | None = None, pad_to: int | None = None,
             lowered: bool = False) -> dict[str, np.ndarray] | list:
    """Metrics of every run of a (numpy) batch, computed ``chunk_size`` runs at a time.

    Memory is bounded by the chunk whatever the horizon (no trajectory is kept).  Every chunk is
    padded to the same shape (a multiple of the device count), so one compiled program serves all
    of them; ``terms`` and ``varying`` default to those of the whole batch for the same reason.

    ``leap`` (default) serves the runs the exact period skipping applies to (:mod:`vbmsweep.leap`:
    VSC, exact stepping, exact state, constant or step disturbances) with the lane engine, the
    others with the per-period engine; ``leap=False`` forces the per-period engine, and so does an
    ``n_periods`` shorter than some run's horizon / ts (the per-period engine stops every run there;
    the lane engine would not).  ``lanes``: lanes per device of the lane engine (default
    :func:`vbmsweep.leap.default_lanes`).  ``pad_to``: on the lane engine, a batch smaller than
    this is padded up to it (padding is never simulated there), so a sweep's short last chunk reuses the
    program compiled for the others instead of compiling its own.  ``lowered``: simulate nothing
    and return the programs the batch runs, lowered (those of the first chunk and of a shorter
    last one: every other chunk runs the first one's), for :func:`compile_share`; one device only."""
    from . import leap as lp

    terms = DisturbanceTerms.of(p) if terms is None else terms
    varying = varying_leaves(p) if varying is None else varying
    n = int(np.shape(p.K2)[0])
    sharding = batch_sharding(n_devices)
    n_dev = 1 if sharding is None else len(sharding.device_set)
    size = max(1, min(int(chunk_size), n))
    size = -(-size // n_dev) * n_dev
    noise, quant = sensor_flags(p) if sensor is None else sensor
    cfg = SimConfig(n_periods=int(n_periods), substeps=int(substeps), method=method,
                    controller=controller, terms=terms, observer=bool(observer), noise=noise, quant=quant)
    # the lane engine runs every run to its own horizon: a batch cut short by n_periods goes to the
    # per-period engine, which stops there
    leap = leap and lp.applies(cfg) and int(n_periods) >= periods_needed(p.horizon_s, p.ts_s, dtype)
    step = size  # runs per chunk; ``size``, the compiled chunk's slots, may hold padding as well
    if pad_to and leap:
        size = max(size, -(-min(int(pad_to), int(chunk_size)) // n_dev) * n_dev)
    if leap:  # at least lp.LANE_MULTIPLE slots per device (padding is never simulated): XLA compiles
        # a one-run chunk's programs differently, and its rows differed in the last bits
        size = max(size, lp.LANE_MULTIPLE * n_dev)
    if lowered and n_dev > 1:
        raise ValueError("simulate(lowered=True) lowers the programs of one device: run it with one "
                         "JAX device or n_devices=1 (abstract shapes do not carry a sharded "
                         "program's intermediate shardings)")
    parts: list[dict[str, np.ndarray]] = []
    programs: list = []
    starts = range(0, n, step)
    if lowered:  # every chunk but a short last one runs the first one's programs
        starts = sorted({0, starts[-1]})
    for start in starts:
        # the lane engine's cost varies from run to run and a design groups similar runs: dealt
        # round-robin, every device gets a like share of the expensive ones
        idx, real, n_real = chunk_slots(start, min(n, start + step), size, n_dev, interleave=leap)
        # a shared leaf keeps only its value at the chunk's first slot (as_device_params reads that)
        chunk = RunParams(*(np.asarray(x)[idx if v else idx[:1]] for x, v in zip(p, varying)))
        mesh = None if sharding is None else sharding.mesh
        dev = as_device_params(chunk, dtype, varying, sharding)
        if leap:
            out = lp.simulate_batch(dev, cfg, size, mesh, lanes=lanes, n_real=n_real,
                                    lowered=lowered)
        else:
            out = simulate_batch(dev, cfg, size, mesh, lowered=lowered)
            out = out if lowered else out[0]
        if lowered:
            programs += out
            continue
        slots = np.flatnonzero(real)[np.argsort(idx[real], kind="stable")]  # in run order
        host = jax.device_get([out[k] for k in mx.METRIC_NAMES])  # one transfer, not one per metric
        parts.append({k: v[slots] for k, v in zip(mx.METRIC_NAMES, host)})
    if lowered:
        return programs
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([q[k] for q in parts]) for k in mx.METRIC_NAMES}


def chunk_slots(start: int, stop: int, size: int, n_dev: int, interleave: bool = False):
    """Where runs ``start..stop-1`` sit in a chunk of ``size`` slots split evenly over ``n_dev``
    devices: ``(idx, real, n_real)``.  Slot s holds run ``idx[s]``; the real runs are spread evenly
    over the devices, each device's share first (the lane engine never simulates the padding
    after it, so a short last chunk costs what its runs cost, on every device); padding slots
    repeat run ``stop - 1``.  ``real`` marks the real slots; ``n_real`` counts them per device.
    Device d holds runs start + d, start + d + n_dev, ... with ``interleave``, else a contiguous
    block (the real slots then are in run order)."""
    m, local = stop - start, size // n_dev
    n_real = (m // n_dev + (np.arange(n_dev) < m % n_dev)).astype(np.int32)  # differ by at most one
    first = np.concatenate([[0], np.cumsum(n_real)[:-1]])
    dev, j = np.divmod(np.arange(size), local)
    real = j < n_real[dev]
    idx = np.where(real, start + (dev + n_dev * j if interleave else first[dev] + j), stop - 1)
    return idx, real, n_real


_PROGRESS: list = [None]
"""The callable a running single-run program reports its period index to (see ``progress``)."""


def _progress_tick(k) -> None:
    hook = _PROGRESS[0]
    if hook is not None:
        hook(int(k))


PROGRESS_TICKS = 100
"""A single run with ``progress`` reports this many times over its horizon."""


def simulate_trajectory(p: RunParams, *, n_periods: int, substeps: int = 1, method: str = "exact",
                        controller: Controller = VSC, dtype: str = "float64", observer: bool = False,
                        record: bool = True, progress=None):
    """One run (scalar leaves) on the per-period engine with its trajectory: ``(metrics,
    Trajectory)`` as numpy (``record=False``: ``(metrics, None)``, memory independent of the
    horizon).  ``progress``, a callable, receives the period index about ``PROGRESS_TICKS``
    times while the run computes (a progress bar for long single runs)."""
    terms = DisturbanceTerms.of(p)
    noise, quant = sensor_flags(p)
    every = max(1, int(n_periods) // PROGRESS_TICKS) if progress is not None else 0
    cfg = SimConfig(n_periods=int(n_periods), substeps=int(substeps), method=method,
                    controller=controller, terms=terms, record=record, observer=bool(observer), noise=noise,
                    quant=quant, progress_every=every)
    batch = RunParams(*(np.asarray(x)[None] for x in p))
    ones = RunParams(*(True for _ in p))
    _PROGRESS[0] = progress
    try:
        out, traj = simulate_batch(as_device_params(batch, dtype, ones), cfg, 1)
        metrics = {k: np.asarray(out[k])[0] for k in mx.METRIC_NAMES}
        traj = Trajectory(*(np.asarray(a)[0] for a in traj)) if record else None
    finally:
        _PROGRESS[0] = None
    return metrics, traj
