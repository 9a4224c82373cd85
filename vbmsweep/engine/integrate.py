"""The per-period engine and the batch front door.

:func:`simulate_local` scans :func:`vbmsweep.engine.period.period_step` over control periods,
vmapped over a batch; :func:`simulate_batch` jits that (and splits the batch over devices with
``shard_map``); :func:`simulate` chunks any number of runs through this engine or the leap
(:mod:`vbmsweep.engine.leap`) with one compilation per chunk shape.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import leap as lp
from . import metrics as mx
from .controllers import VSC, Controller
from .disturbances import DisturbanceTerms
from .params import RunParams, check_representable
from .period import (
    CPU_COMPILER_OPTIONS,
    DTYPES,
    PLANT_FIELDS,
    RUN_RANK,
    SimConfig,
    Trajectory,
    abstract,
    finalize,
    init_carry,
    period_step,
    step_matrices,
)
from .stored import PendingProgram, StoredProgram


def simulate_local(p: RunParams, cfg: SimConfig, axes: RunParams, n: int):
    """A batch of ``n`` runs on one device: ``lax.scan`` over periods of a ``vmap`` over runs.

    Leaves whose ``axes`` entry is 0 vary per run, the others are shared constants.  The time loop
    runs at batch level so that the event buffers (region-2 exits, turning points, band exits) are
    written (``lax.cond``) only on steps where some run of this batch has an event.  Returns ``(metrics, trajectory_or_None)``."""
    mats_axes = 0 if any(getattr(axes, f) == 0 for f in PLANT_FIELDS) else None
    mats = jax.vmap(step_matrices, in_axes=(axes, None), out_axes=mats_axes, axis_size=n)(p, cfg)
    carry0 = jax.vmap(init_carry, in_axes=(axes, None), axis_size=n)(p, cfg)
    period = jax.vmap(period_step, in_axes=(0, None, axes, mats_axes, None), axis_size=n)

    def body(ck, _):
        carry, k = ck
        carry, events, out = period(carry, k, p, mats, cfg)
        if cfg.progress_every:
            lax.cond(k % cfg.progress_every == 0, lambda: jax.debug.callback(_progress_tick, k), lambda: None)
        return (carry._replace(m=mx.record_batch_events(carry.m, events)), k + 1), out

    # the period index is carried, not scanned over: an index array of n_periods would be
    # materialised, 4 bytes a period, and memory would grow with the horizon (benchmarks/MEMORY.md)
    (carry_f, _), traj = lax.scan(body, (carry0, jnp.int32(0)), None, length=cfg.n_periods)
    m, events, final_e, horizon, last = jax.vmap(finalize, in_axes=(0, axes, None), axis_size=n)(
        carry_f, p, cfg)
    m = mx.record_batch_events(m, events)
    metrics = jax.vmap(mx.finalize, axis_size=n)(m, final_e, horizon, jnp.broadcast_to(p.ts_s, (n,)))
    if cfg.record:  # scan stacks time first: (T, N) -> (N, T + 1) with the final state appended
        traj = Trajectory(*(jnp.concatenate([a.T, b[:, None]], axis=1) for a, b in zip(traj, last)))
    return metrics, traj


@functools.lru_cache(maxsize=8)  # compiled programs: bounded, a long-lived worker sees many layouts
def _batched(in_axes: RunParams, axis_size: int, cfg: SimConfig, mesh):
    opts = CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    if mesh is None:
        fn = functools.partial(simulate_local, cfg=cfg, axes=in_axes, n=axis_size)
    else:
        from jax.sharding import PartitionSpec

        n_dev = mesh.devices.size
        specs = RunParams(*(PartitionSpec("runs") if a == 0 else PartitionSpec() for a in in_axes))
        fn = jax.shard_map(functools.partial(simulate_local, cfg=cfg, axes=in_axes, n=axis_size // n_dev),
                           mesh=mesh, in_specs=(specs,), out_specs=PartitionSpec("runs"), check_vma=False)
    devices = None if mesh is None else [d.id for d in mesh.devices.flat]
    return StoredProgram(lambda: jax.jit(fn, compiler_options=opts), "per-period", (in_axes, axis_size, cfg, mesh, devices))


def _batch_program(p: RunParams, cfg: SimConfig, n_runs: int | None, mesh):
    axes = RunParams(*(0 if jnp.ndim(x) > RUN_RANK[i] else None for i, x in enumerate(p)))
    sizes = {int(jnp.shape(x)[0]) for x, a in zip(p, axes) if a == 0}
    if n_runs is None:
        if len(sizes) != 1:
            raise ValueError("simulate_batch: pass n_runs when no leaf is batched")
        n_runs = sizes.pop()
    if mesh is not None and not any(a == 0 for a in axes):
        mesh = None  # nothing to split
    return _batched(axes, int(n_runs), cfg, mesh)


def simulate_batch(p: RunParams, cfg: SimConfig, n_runs: int | None = None, mesh=None):
    """The per-period engine on a device batch: ``(metrics, trajectory_or_None)``.  Leaves with a
    leading axis N vary per run, the others (0-d, or the per-run rank) are shared by the whole
    batch and enter the loop as constants.  With a ``mesh`` (see :func:`batch_sharding`) the batch
    is split over its devices with ``shard_map``, one local batch per device.  One compilation per
    (shapes, which leaves vary, ``cfg``, mesh)."""
    return _batch_program(p, cfg, n_runs, mesh)(p)


def lower_batch(p: RunParams, cfg: SimConfig, n_runs: int | None = None, mesh=None) -> list:
    """The program :func:`simulate_batch` runs for this batch, lowered for its shapes (nothing is
    simulated), as a one-element list (see :func:`compile_share`)."""
    return [PendingProgram(_batch_program(p, cfg, n_runs, mesh), (abstract(p),))]


def compile_share(programs: list, rank: int = 0, count: int = 1) -> int:
    """Compile this process's share of ``programs`` (:class:`vbmsweep.engine.stored.PendingProgram`), where
    ``count`` processes share them by a longest-first greedy split of their size (so the cost of
    one cluster-wide compile is spread evenly), each distinct program once.  With a compilation
    cache configured, every process then loads all of them from its store of executables
    (:mod:`vbmsweep.engine.stored`).  Returns how many it compiled."""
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
    # cast and one device_put per leaf would cost milliseconds per chunk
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
    ``dtype`` as :func:`vbmsweep.engine.period.run_length` rounds it on the device (at least 1)."""
    real = np.float32 if dtype == "float32" else np.float64
    return max(1, int(np.max(np.round(np.asarray(horizon_s, real) / np.asarray(ts_s, real)))))


ENGINES = ("auto", "leap", "per-period")
"""The engines :func:`simulate` can be asked for: ``"leap"`` (exact period skipping,
:mod:`vbmsweep.engine.leap`), ``"per-period"`` (``lax.scan`` over every control period), or
``"auto"``, the leap wherever it applies (:func:`engine_for`) and the per-period engine elsewhere.
Both give the same verdicts up to rounding (tests/test_leap.py, benchmarks/GRID_VERDICTS.md)."""


def _config(p: RunParams, n_periods, substeps, method, controller, terms, observer, sensor, start) -> SimConfig:
    noise, quant = sensor_flags(p) if sensor is None else sensor
    return SimConfig(n_periods=int(n_periods), substeps=int(substeps), method=method, controller=controller,
                     terms=DisturbanceTerms.of(p) if terms is None else terms, observer=bool(observer),
                     noise=noise, quant=quant, start=start)


def _leap_refusal(p: RunParams, cfg: SimConfig, dtype: str) -> str | None:
    """Why the leap cannot run this batch, or None where it can."""
    if not lp.applies(cfg):
        return ("the leap serves the VSC with exact stepping, constant or step disturbances, no observer "
                "and no sensor noise or quantisation")
    if int(cfg.n_periods) < periods_needed(p.horizon_s, p.ts_s, dtype):
        # the lane engine runs every run to its own horizon; the per-period engine stops at n_periods
        return "n_periods is shorter than some run's horizon / ts, and the leap runs every run to its horizon"
    return None


def engine_for(p: RunParams, *, n_periods: int, substeps: int = 1, method: str = "exact",
               controller: Controller = VSC, dtype: str = "float64", terms: DisturbanceTerms | None = None,
               observer: bool = False, sensor: tuple[bool, bool] | None = None, start: str = "trimmed") -> str:
    """``"leap"`` or ``"per-period"``: the engine ``engine="auto"`` runs this batch on (the
    arguments as :func:`simulate` takes them)."""
    cfg = _config(p, n_periods, substeps, method, controller, terms, observer, sensor, start)
    return "per-period" if _leap_refusal(p, cfg, dtype) else "leap"


def _chunks(p: RunParams, *, n_periods, substeps, method, controller, dtype, chunk_size, terms, varying,
            n_devices, observer, sensor, engine, lanes, pad_to, start, lowering: bool):
    """The chunks of a batch, each as ``(device_params, cfg, size, mesh, n_real, idx, real, leap)``:
    the one layout :func:`simulate` and :func:`lower_programs` share (with ``lowering``, only the
    first chunk and a shorter last one: every other chunk runs the first one's programs)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    terms = DisturbanceTerms.of(p) if terms is None else terms
    varying = varying_leaves(p) if varying is None else varying
    n = int(np.shape(p.K2)[0])
    sharding = batch_sharding(n_devices)
    n_dev = 1 if sharding is None else len(sharding.device_set)
    if lowering and n_dev > 1:
        raise ValueError("lower_programs lowers the programs of one device: run it with one JAX device or "
                         "n_devices=1 (abstract shapes do not carry a sharded program's intermediate shardings)")
    size = max(1, min(int(chunk_size), n))
    size = -(-size // n_dev) * n_dev
    cfg = _config(p, n_periods, substeps, method, controller, terms, observer, sensor, start)
    refusal = _leap_refusal(p, cfg, dtype) if engine != "per-period" else None
    if engine == "leap" and refusal:
        raise ValueError(f"engine='leap' cannot run this batch: {refusal}; use engine='auto' or 'per-period'")
    leap = engine != "per-period" and refusal is None
    step = size  # runs per chunk; ``size``, the compiled chunk's slots, may hold padding as well
    if pad_to and leap:
        size = max(size, -(-min(int(pad_to), int(chunk_size)) // n_dev) * n_dev)
    if leap:  # at least lp.LANE_MULTIPLE slots per device (padding is never simulated): XLA compiles
        # a one-run chunk's programs differently, and its rows would differ in the last bits
        size = max(size, lp.LANE_MULTIPLE * n_dev)
    firsts = range(0, n, step)
    if lowering:
        firsts = sorted({0, firsts[-1]})
    mesh = None if sharding is None else sharding.mesh
    for first in firsts:
        # the lane engine's cost varies from run to run and a design groups similar runs: dealt
        # round-robin, every device gets a like share of the expensive ones
        idx, real, n_real = chunk_slots(first, min(n, first + step), size, n_dev, interleave=leap)
        # a shared leaf keeps only its value at the chunk's first slot (as_device_params reads that)
        chunk = RunParams(*(np.asarray(x)[idx if v else idx[:1]] for x, v in zip(p, varying)))
        yield as_device_params(chunk, dtype, varying, sharding), cfg, size, mesh, n_real, idx, real, leap


def simulate(p: RunParams, *, n_periods: int, substeps: int = 1, method: str = "exact",
             controller: Controller = VSC, dtype: str = "float64", chunk_size: int = 16384,
             terms: DisturbanceTerms | None = None, varying: RunParams | None = None,
             n_devices: int | None = None, observer: bool = False,
             sensor: tuple[bool, bool] | None = None, engine: str = "auto",
             lanes: int | None = None, pad_to: int | None = None, start: str = "trimmed") -> dict[str, np.ndarray]:
    """Metrics of every run of a (numpy) batch, computed ``chunk_size`` runs at a time: a dict of
    arrays named :data:`vbmsweep.engine.metrics.METRIC_NAMES`, one row per run, in run order.

    Memory is bounded by the chunk whatever the horizon (no trajectory is kept).  Every chunk is
    padded to the same shape (a multiple of the device count), so one compiled program serves all
    of them; ``terms`` and ``varying`` default to those of the whole batch for the same reason.

    ``engine`` (:data:`ENGINES`): ``"auto"`` runs the leap where it applies and the per-period
    engine elsewhere (:func:`engine_for` says which); ``"leap"`` refuses a batch the leap cannot
    run with a ValueError that says why; ``"per-period"`` forces the per-period engine, which stops
    every run after ``n_periods``.  ``lanes``: lanes per device of the lane engine (default
    :func:`vbmsweep.engine.leap.default_lanes`).  ``pad_to``: on the lane engine, a batch smaller
    than this is padded up to it (padding is never simulated there), so a sweep's short last chunk
    reuses the program compiled for the others instead of compiling its own.  ``start``
    (:data:`vbmsweep.engine.period.STARTS`): the initial VBM force, trimmed (F_net(0) = 0, the
    default) or neutral (F(0) = psi rho g Z(0), so a constant disturbance acts from t = 0)."""
    parts: list[dict[str, np.ndarray]] = []
    for dev, cfg, size, mesh, n_real, idx, real, leap in _chunks(
            p, n_periods=n_periods, substeps=substeps, method=method, controller=controller, dtype=dtype,
            chunk_size=chunk_size, terms=terms, varying=varying, n_devices=n_devices, observer=observer,
            sensor=sensor, engine=engine, lanes=lanes, pad_to=pad_to, start=start, lowering=False):
        if leap:
            out = lp.simulate_batch(dev, cfg, size, mesh, lanes=lanes, n_real=n_real)
        else:
            out = simulate_batch(dev, cfg, size, mesh)[0]
        slots = np.flatnonzero(real)[np.argsort(idx[real], kind="stable")]  # in run order
        host = jax.device_get([out[k] for k in mx.METRIC_NAMES])  # one transfer, not one per metric
        parts.append({k: v[slots] for k, v in zip(mx.METRIC_NAMES, host)})
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([q[k] for q in parts]) for k in mx.METRIC_NAMES}


def lower_programs(p: RunParams, *, n_periods: int, substeps: int = 1, method: str = "exact",
                   controller: Controller = VSC, dtype: str = "float64", chunk_size: int = 16384,
                   terms: DisturbanceTerms | None = None, varying: RunParams | None = None,
                   n_devices: int | None = None, observer: bool = False,
                   sensor: tuple[bool, bool] | None = None, engine: str = "auto",
                   lanes: int | None = None, pad_to: int | None = None, start: str = "trimmed") -> list:
    """The programs :func:`simulate` would run for this batch (the same arguments), lowered and not
    run: those of the first chunk and of a shorter last one (every other chunk runs the first
    one's), for :func:`compile_share`.  One device only."""
    programs: list = []
    for dev, cfg, size, mesh, n_real, _, _, leap in _chunks(
            p, n_periods=n_periods, substeps=substeps, method=method, controller=controller, dtype=dtype,
            chunk_size=chunk_size, terms=terms, varying=varying, n_devices=n_devices, observer=observer,
            sensor=sensor, engine=engine, lanes=lanes, pad_to=pad_to, start=start, lowering=True):
        if leap:
            programs += lp.lower_batch(dev, cfg, size, mesh, lanes=lanes, n_real=n_real)
        else:
            programs += lower_batch(dev, cfg, size, mesh)
    return programs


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
                        record: bool = True, progress=None, start: str = "trimmed"):
    """One run (scalar leaves) on the per-period engine with its trajectory: ``(metrics,
    Trajectory)`` as numpy (``record=False``: ``(metrics, None)``, memory independent of the
    horizon).  ``progress``, a callable, receives the period index about ``PROGRESS_TICKS``
    times while the run computes (a progress bar for long single runs)."""
    terms = DisturbanceTerms.of(p)
    noise, quant = sensor_flags(p)
    every = max(1, int(n_periods) // PROGRESS_TICKS) if progress is not None else 0
    cfg = SimConfig(n_periods=int(n_periods), substeps=int(substeps), method=method,
                    controller=controller, terms=terms, record=record, observer=bool(observer), noise=noise,
                    quant=quant, progress_every=every, start=start)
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
