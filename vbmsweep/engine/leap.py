"""The lane engine: exact period skipping (one run's leap: :mod:`vbmsweep.engine.leap_step`)
served on lanes, for VSC runs with piecewise-constant disturbances (:func:`applies`).

Every iteration a lane leaps as far as a greedy descent over i = 10..0 allows, takes 4 ordinary
periods, leaps again (i = 8..0) and takes 4 more (:data:`SCHEDULE`; the periods are
:func:`vbmsweep.engine.period.period_step`, the same code as the per-period engine), so both
engines share every metric's definition.

Lanes: a chunk of N runs is served by K lanes (:func:`simulate_batch`, :class:`_Chunk`).  Every
``refill_every`` iterations, finished lanes write their run's metrics and take the next pending
run, so the cost follows the mean work per run, not the slowest run of a batch.  From 512 lanes
up, phases with fewer lanes serve the tail of long runs (:func:`lane_schedule`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import metrics as mx
from .controllers import VSC
from .leap_step import J_LEVELS, Q_ENTRIES, LeapTables, brake_matrix, leap, leap_tables  # noqa: F401 (re-exported)
from .leap_step import brake_on_side as _brake_on_side  # noqa: F401 (re-exported as leap._brake_on_side)
from .leap_step import holds_brake as _holds_brake  # noqa: F401 (re-exported as leap._holds_brake)
from .leap_step import last_sample as _last_sample  # noqa: F401 (re-exported as leap._last_sample)
from .leap_step import sigma as _sigma  # noqa: F401 (re-exported as leap._sigma)
from .params import N_STEPS_MAX, RunParams
from .period import (
    CPU_COMPILER_OPTIONS,
    PLANT_FIELDS,
    RUN_RANK,
    SimConfig,
    abstract,
    init_carry,
    period_step,
    run_length,
    step_matrices,
)
from .stored import PendingProgram, StoredProgram

DEFAULT_LANES = 128
"""Lanes per CPU device.  With one kernel per loop (``vbmsweep.LOOP_KERNEL_FLAG``) fewer lanes keep
the loop's arrays closer to the core: 512 lanes of per-run plants hold about 1.2 MB of lane state
(carry, leap tables, step matrices), and a lane holds only the table levels the schedule reaches
(:meth:`_Chunk.tables`).  Rows are bit-identical for every lane count; 128 is the fastest CPU
choice measured (docs/engine.md, "128 lanes per CPU device")."""

ACCELERATOR_LANES = 512
"""Lanes per device on another backend: a GPU wants many more threads than a CPU core has lanes
in cache.  Not tuned on a GPU."""


def default_lanes() -> int:
    """:data:`DEFAULT_LANES` on the CPU, :data:`ACCELERATOR_LANES` elsewhere."""
    return DEFAULT_LANES if jax.default_backend() == "cpu" else ACCELERATOR_LANES


DEFAULT_REFILL_EVERY = 8
"""Lane iterations between two refills (:meth:`_Chunk.advance`)."""

REFILL_SLOTS = 32
"""Lanes a refill serves at most (:meth:`_Chunk._refill`), or a quarter of the lanes where that is
more: a finished lane then waits at most 4 refills, and a refill gathers and scatters only the
lanes it serves."""

SCHEDULE = ((10, 4), (8, 4))
"""One lane iteration (:meth:`_Chunk._iteration`): for each ``(top, periods)``, a greedy descent
over levels i = top..0 (a leap of at most 2^(top+1) - 1 periods), then ``periods`` ordinary
periods.  A leap stops before a barrier (a switch-on, a band exit, a turn of V; it may cross into
the band), and the next can start two periods later (the carry's previous sample and voltages
must have crossed it too), so a second, shorter descent in the same iteration saves most of an
iteration per barrier; a lane whose motor runs cannot leap and advances by the periods.  From the
samples of traced grid runs a leap reaches a median of about 150 periods
(docs/engine.md, "Why the first descent starts at level 10"), so levels above 10 rarely take (a longer stretch simply takes
more iterations).

Four periods before the second descent, not two: most barriers a first descent stops at are
switch-ons, and the motor's short run plus the two brake periods after it then end before the
second descent more often, so a run takes fewer iterations at the same cost per iteration (the
same 20 levels and 8 periods; docs/engine.md, "The lane iteration's schedule")."""


def checked_schedule(schedule) -> tuple[tuple[int, int], ...]:
    """``schedule`` as a tuple of int ``(top, periods)`` pairs (:data:`SCHEDULE`), or a ValueError
    naming it and the allowed ranges."""
    schedule = tuple((int(t), int(n)) for t, n in schedule)
    if any(not 0 <= t <= J_LEVELS or n < 0 for t, n in schedule) or sum(n for _, n in schedule) < 1:
        raise ValueError(f"schedule: (top, periods) pairs with top in 0..{J_LEVELS}, periods >= 0 and at least "
                         f"one period in all (a lane whose motor runs advances only by periods); got {schedule}")
    return schedule


def applies(cfg: SimConfig) -> bool:
    """The leap serves VSC runs, exact stepping, exact state, constant or step disturbances."""
    return (cfg.controller is VSC and cfg.method == "exact" and not cfg.terms.sine and not cfg.terms.ramp
            and not cfg.observer and not cfg.noise and not cfg.quant and not cfg.record)


class _Lanes(NamedTuple):
    run: Any  # (K,) index of the lane's run in the chunk, -1: idle
    k: Any  # (K,) the lane's next iteration
    c: Any  # Carry of K runs
    p: Any  # RunParams of the lanes (per-run leaves (K,), shared leaves as they are)
    setup: Any  # per-lane exact step matrices (or shared)
    tab: Any  # per-lane leap tables (or shared)


class _State(NamedTuple):
    lanes: _Lanes
    out: Any  # metrics of the chunk's runs, (n, ...) each
    next_run: Any  # (1,) the next pending run
    n_real: Any  # (1,) runs 0..n_real-1 of this device are real; the rest pad the chunk and are never run
    iterations: Any  # (1,) iterations taken (a diagnostic)


class _Chunk:
    """The pieces of the lane engine for one chunk layout: ``n`` runs on this device, ``axes`` as
    in :func:`vbmsweep.engine.integrate.simulate_local`."""

    def __init__(self, cfg: SimConfig, axes: RunParams, n: int, refill_every: int, leap_on: bool,
                 schedule: tuple):
        self.cfg, self.axes, self.n, self.refill_every, self.leap_on = cfg, axes, n, refill_every, leap_on
        self.schedule = schedule
        self.highest = max(t for t, _ in schedule)  # the top level the tables must hold
        self.plant_varies = any(getattr(axes, f) == 0 for f in PLANT_FIELDS)
        # per-run step matrices and leap tables keep the run axis last: one entry of every lane is
        # then a contiguous vector (run axis first: a strided gather in every period and level)
        self.table_axes = -1 if self.plant_varies else None
        self.lane_axes = RunParams(*(0 if a == 0 else None for a in axes))

    def tables(self, p):
        """Per-run constants and initial carries, computed once by one program: a value computed
        by two programs can differ in its last bit (the compiler fuses multiply-adds as it sees
        fit), and a run's result must not depend on the lane or phase that serves it."""
        # written with the run axis last (leaves of shape (n,)), not vmapped: every multiply-add of
        # the matrix exponentials and squarings is then elementwise over contiguous runs, about
        # twice as fast as vmapped (docs/engine.md)
        plant = p if not self.plant_varies else p._replace(**{
            f: jnp.broadcast_to(getattr(p, f), (self.n,)) for f in PLANT_FIELDS})
        if self.cfg.observer:  # the observer's matrices are written for one plant (the lane engine
            # never serves observer runs: :func:`applies`)
            setup = jax.vmap(step_matrices, in_axes=(self.axes, None), out_axes=self.table_axes,
                             axis_size=self.n)(p, self.cfg)
        else:
            setup = step_matrices(plant, self.cfg)
        # only the levels the schedule's descents reach: each lane holds a copy of its run's tables
        tab = leap_tables(plant, levels=self.highest)
        c0 = jax.vmap(init_carry, in_axes=(self.axes, None), axis_size=self.n)(p, self.cfg)
        return setup, tab, c0

    def _take(self, tree, idx):
        """Lanes ``idx`` of per-run tables (run axis last), or shared tables as they are."""
        if not self.plant_varies:
            return tree
        return jax.tree.map(lambda x: x[..., idx], tree)

    def _lanes_at(self, ls: _Lanes, idx) -> _Lanes:
        """The lanes ``idx`` of a lane state."""
        return _Lanes(ls.run[idx], ls.k[idx], jax.tree.map(lambda x: x[idx], ls.c),
                      RunParams(*(x[idx] if a == 0 else x for x, a in zip(ls.p, self.lane_axes))),
                      self._take(ls.setup, idx), self._take(ls.tab, idx))

    def init_lanes(self, p, setup_all, tab_all, c0_all, run_idx):
        idx = jnp.clip(run_idx, 0, self.n - 1)
        lp = RunParams(*(x[idx] if a == 0 else x for x, a in zip(p, self.axes)))
        c = jax.tree.map(lambda x: x[idx], c0_all)
        return lp, c, self._take(setup_all, idx), self._take(tab_all, idx)

    def finalize_lanes(self, ls: _Lanes):
        k = ls.run.shape[0]
        _, horizon = jax.vmap(run_length, in_axes=(self.lane_axes,), axis_size=k)(ls.p)
        final_e = ls.p.z_ref_m - ls.c.x.z_m
        return jax.vmap(mx.finalize, axis_size=k)(ls.c.m, final_e, horizon, jnp.broadcast_to(ls.p.ts_s, (k,)))

    def start(self, p, setup_all, tab_all, c0_all, n_real, lanes: int) -> _State:
        run0 = jnp.arange(lanes, dtype=jnp.int32)
        n_real = jnp.clip(n_real.astype(jnp.int32), 0, self.n)
        lp, c, setup, tab = self.init_lanes(p, setup_all, tab_all, c0_all, run0)
        ls = _Lanes(jnp.where(run0 < n_real[0], run0, -1), jnp.zeros(lanes, jnp.int32), c, lp, setup, tab)
        out = jax.tree.map(lambda x: jnp.zeros((self.n,) + x.shape[1:], x.dtype),
                           jax.eval_shape(self.finalize_lanes, ls))
        return _State(ls, out, jnp.minimum(lanes, n_real), n_real, jnp.zeros((1,), jnp.int32))

    def _iteration(self, _, ls: _Lanes) -> _Lanes:
        """The leap attempts and ordinary periods of ``schedule`` (:data:`SCHEDULE`): a lane whose
        motor runs (no leap possible) advances by the periods alone."""
        cfg = self.cfg

        def plain_lane(c, k, lp, setup):
            c, cev, _ = period_step(c, k, lp, setup, cfg)
            return c, cev, k + 1

        step = jax.vmap(plain_lane, in_axes=(0, 0, self.lane_axes, self.table_axes), axis_size=ls.run.shape[0])

        def period(_, ck):
            c, k = ck
            c, cev, k = step(c, k, ls.p, ls.setup)
            return c._replace(m=mx.record_batch_events(c.m, cev)), k

        # the stages as a loop, their tops and periods read from arrays: the descent and the period
        # are compiled once, not once per stage, which shortens the compile at the same run time
        # and rows (docs/engine.md, "The stages as one loop")
        tops = jnp.asarray([t for t, _ in self.schedule], jnp.int32)
        periods = jnp.asarray([n for _, n in self.schedule], jnp.int32)

        def stage(s, ck):
            c, k = ck
            if self.leap_on:  # batch level: every operation of the leap is elementwise over lanes
                c, k = leap(c, k, ls.p, ls.tab, cfg, top=tops[s], highest=self.highest)
            return lax.fori_loop(0, periods[s], period, (c, k))

        c, k = lax.fori_loop(0, len(self.schedule), stage, (ls.c, ls.k))
        return ls._replace(c=c, k=k)

    def _refill(self, st: _State, p, setup_all, tab_all, c0_all) -> _State:
        """Finished lanes write their run's metrics and take the next pending runs.  Only the
        first :data:`REFILL_SLOTS` lanes that need it are served (a compacted list of lane
        positions: their rows are gathered from the chunk and scattered into the lanes, instead of
        gathering a run for every lane and selecting); a finished lane beyond them keeps its
        final state, unchanged by the periods it idles through, and is served at a later refill."""
        ls = st.lanes
        n_lanes = ls.run.shape[0]
        slots = min(max(REFILL_SLOTS, n_lanes // 4), n_lanes)
        done = (ls.run >= 0) & (ls.k >= 1) & ~ls.c.live_prev
        pending = st.next_run[0] < st.n_real[0]
        need = done | ((ls.run < 0) & pending)
        pos = jnp.nonzero(need, size=slots, fill_value=n_lanes)[0].astype(jnp.int32)  # lane positions
        served = pos < n_lanes
        at = jnp.minimum(pos, n_lanes - 1)
        met = self.finalize_lanes(self._lanes_at(ls, at))  # (its unused tables: dead code to XLA)
        rows = jnp.where(served & done[at], ls.run[at], self.n)
        out = jax.tree.map(lambda o, v: o.at[rows].set(v, mode="drop"), st.out, met)
        new_run = st.next_run[0] + jnp.cumsum(served.astype(jnp.int32)) - 1
        fresh = served & (new_run < st.n_real[0])
        lp, c, setup, tab = self.init_lanes(p, setup_all, tab_all, c0_all, new_run)
        into = jnp.where(fresh, pos, n_lanes)  # lanes that take a run (the others are dropped)

        def put(x, v, axis0=True):
            return x.at[into].set(v, mode="drop") if axis0 else x.at[..., into].set(v, mode="drop")

        run = ls.run.at[jnp.where(served, pos, n_lanes)].set(-1, mode="drop")
        ls = _Lanes(
            run=put(run, new_run),
            k=put(ls.k, jnp.zeros_like(new_run)),
            c=jax.tree.map(put, ls.c, c),
            p=RunParams(*(put(b, a) if ax == 0 else b for a, b, ax in zip(lp, ls.p, self.lane_axes))),
            setup=jax.tree.map(functools.partial(put, axis0=False), ls.setup, setup) if self.plant_varies
            else ls.setup,
            tab=jax.tree.map(functools.partial(put, axis0=False), ls.tab, tab) if self.plant_varies else ls.tab,
        )
        return _State(ls, out, st.next_run + jnp.sum(fresh.astype(jnp.int32)).astype(jnp.int32), st.n_real,
                      st.iterations + self.refill_every)

    def advance(self, st: _State, p, setup_all, tab_all, c0_all, stop_active: int) -> _State:
        """Iterate and refill until every run is done, or the queue is empty and at most
        ``stop_active`` lanes are still busy (the caller then moves them to fewer lanes)."""

        def body(st):
            ls = lax.fori_loop(0, self.refill_every, self._iteration, st.lanes)
            return self._refill(st._replace(lanes=ls), p, setup_all, tab_all, c0_all)

        def cond(st):
            busy = jnp.sum((st.lanes.run >= 0).astype(jnp.int32))
            return (busy > 0) & ((st.next_run[0] < st.n_real[0]) | (busy > stop_active))

        return lax.while_loop(cond, body, st)

    def shrink(self, st: _State, lanes: int) -> _State:
        """Move the busy lanes (at most ``lanes`` of them) to a state of ``lanes`` lanes."""
        order = jnp.argsort(st.lanes.run < 0, stable=True)[:lanes]
        return st._replace(lanes=self._lanes_at(st.lanes, order))


LANE_MULTIPLE = 64
"""Every phase's lane count is a multiple of this (idle lanes fill it).  With one kernel per loop
(``vbmsweep.LOOP_KERNEL_FLAG``) the compiled loop processes whole vectors of lanes and the rest
one by one, and the two paths round the leap's arithmetic differently, so a lane count that is
not a whole number of vectors changes rows in their last bits (tests/test_leap.py).  64 covers
AVX-512's 8 float64 (16 float32) per register interleaved up to 4 times, so a run's rows do not
depend on the lane count."""


def lane_schedule(n_local: int, lanes: int) -> list[int]:
    """Lane counts of the successive phases: ``lanes``, then /8 for the tail while that leaves at
    least 64 (each phase is one more compiled program), each rounded up to :data:`LANE_MULTIPLE`."""
    def whole(k):
        return -(-max(1, k) // LANE_MULTIPLE) * LANE_MULTIPLE

    out = [whole(min(int(lanes), int(n_local)))]
    while out[-1] >= 512:
        out.append(whole(out[-1] // 8))
    return out


def _table_specs(tree, plant_varies: bool):
    """Shardings of step matrices or leap tables: per-run ones split over their last axis (the
    run axis, :attr:`_Chunk.table_axes`), shared ones replicated."""
    from jax.sharding import PartitionSpec

    if not plant_varies:
        return jax.tree.map(lambda _: PartitionSpec(), tree)
    return jax.tree.map(lambda x: PartitionSpec(*([None] * (len(x.shape) - 1)), "runs"), tree)


def _state_specs(st: _State, chunk: _Chunk):
    from jax.sharding import PartitionSpec

    run, shared = PartitionSpec("runs"), PartitionSpec()
    ls = st.lanes

    def like(tree, spec):
        return jax.tree.map(lambda _: spec, tree)

    lanes = _Lanes(run, run, like(ls.c, run),
                   RunParams(*(run if a == 0 else shared for a in chunk.lane_axes)),
                   _table_specs(ls.setup, chunk.plant_varies), _table_specs(ls.tab, chunk.plant_varies))
    return _State(lanes, like(st.out, run), run, run, run)


@functools.lru_cache(maxsize=8)  # compiled programs: bounded, a long-lived worker sees many layouts
def _programs(in_axes: RunParams, axis_size: int, cfg: SimConfig, mesh, lanes: int, refill_every: int,
              leap_on: bool, schedule: tuple):
    """The compiled programs of one chunk layout, in the order they run: ``(first, later)``.
    ``first`` computes the per-run tables (once, so that a run's matrices do not depend on which
    phase or lane serves it), starts the lanes and advances them; it returns the metrics where the
    layout has one phase (the CPU default), else ``(tables, state)`` for ``later``, a list of
    ``(shrink, advance)`` pairs, one per further phase.  One program for the first phase, not
    three (tables, start, advance): each program's launch and its state of ~150 buffers cost
    milliseconds (docs/engine.md)."""
    opts = CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    n_dev = 1 if mesh is None else mesh.devices.size
    n_local = axis_size // n_dev
    chunk = _Chunk(cfg, in_axes, n_local, refill_every, leap_on, schedule)
    phase_lanes = lane_schedule(n_local, lanes)
    stops = phase_lanes[1:] + [0]

    def advance_start(p, n_real):  # the compile cache names a program after its function
        tabs = chunk.tables(p)
        st = chunk.start(p, *tabs, n_real, lanes=phase_lanes[0])
        st = chunk.advance(st, p, *tabs, stop_active=stops[0])
        # with one phase only the metrics leave the program (each output buffer costs its launch)
        return (tabs, st) if len(phase_lanes) > 1 else st.out

    @functools.cache
    def specs():
        """The shardings of the sharded programs' inputs and outputs, from their traced shapes
        (only a program that is not in the store needs them)."""
        from jax.sharding import PartitionSpec

        run, shared = PartitionSpec("runs"), PartitionSpec()
        pspec = RunParams(*(run if a == 0 else shared for a in in_axes))
        template = RunParams(*(jax.ShapeDtypeStruct(((n_local,) if a == 0 else ()) + (
            (N_STEPS_MAX,) if f in ("step_times_s", "step_n") else ()), jnp.float64)
            for f, a in zip(RunParams._fields, in_axes)))
        tab_shape = jax.eval_shape(chunk.tables, template)
        tspec = (_table_specs(tab_shape[0], chunk.plant_varies), _table_specs(tab_shape[1], chunk.plant_varies),
                 jax.tree.map(lambda _: run, tab_shape[2]))
        real_shape = jax.ShapeDtypeStruct((1,), jnp.int32)

        def state_spec(k):
            return _state_specs(jax.eval_shape(functools.partial(chunk.start, lanes=k), template, *tab_shape,
                                               real_shape), chunk)

        return run, pspec, tspec, state_spec

    def build_first():
        if mesh is None:
            return jax.jit(advance_start, compiler_options=opts)
        run, pspec, tspec, state_spec = specs()
        sspec0 = state_spec(phase_lanes[0])
        return jax.jit(jax.shard_map(advance_start, mesh=mesh, in_specs=(pspec, run),
                                     out_specs=(tspec, sspec0) if len(phase_lanes) > 1 else sspec0.out,
                                     check_vma=False), compiler_options=opts)

    def build_later(k, stop):
        shrink = functools.partial(chunk.shrink, lanes=k)
        adv = functools.partial(chunk.advance, stop_active=stop)
        if mesh is not None:
            _, pspec, tspec, state_spec = specs()
            sspec = state_spec(k)
            # a state's shardings do not depend on its lane count
            shrink = jax.shard_map(shrink, mesh=mesh, in_specs=(sspec,), out_specs=sspec, check_vma=False)
            adv = jax.shard_map(adv, mesh=mesh, in_specs=(sspec, pspec, *tspec), out_specs=sspec, check_vma=False)
        return jax.jit(shrink, compiler_options=opts), jax.jit(adv, compiler_options=opts)

    devices = None if mesh is None else [d.id for d in mesh.devices.flat]
    layout = (in_axes, axis_size, cfg, mesh, devices, lanes, refill_every, leap_on, schedule)
    later = []
    for k, stop in zip(phase_lanes[1:], stops[1:]):
        pair = functools.cache(functools.partial(build_later, k, stop))
        later.append((StoredProgram(lambda pair=pair: pair()[0], "leap-shrink", (layout, k)),
                      StoredProgram(lambda pair=pair: pair()[1], "leap-advance", (layout, k))))
    return StoredProgram(build_first, "leap-first", layout), later


def _layout(p: RunParams, cfg: SimConfig, n_runs: int, mesh, lanes, refill_every, leap_on, schedule, n_real):
    """The compiled programs of a device batch's layout and its per-device real-run counts."""
    axes = RunParams(*(0 if jnp.ndim(x) > RUN_RANK[i] else None for i, x in enumerate(p)))
    if mesh is not None and not any(a == 0 for a in axes):
        mesh = None  # one device serves the batch: the per-device prefixes do not apply
        n_real = None
    n_dev = 1 if mesh is None else mesh.devices.size
    n_real = np.full((n_dev,), int(n_runs) // n_dev, np.int32) if n_real is None else \
        np.asarray(n_real, np.int32).reshape(-1)
    schedule = checked_schedule(schedule or SCHEDULE)
    first, later = _programs(axes, int(n_runs), cfg, mesh, int(lanes or default_lanes()), int(refill_every),
                             bool(leap_on), schedule)
    return first, later, n_real


def simulate_batch(p: RunParams, cfg: SimConfig, n_runs: int, mesh=None, lanes: int | None = None,
                   refill_every: int = DEFAULT_REFILL_EVERY, leap_on: bool = True,
                   schedule: tuple | None = None, n_real=None) -> dict:
    """The lane engine on a device batch (as :func:`vbmsweep.engine.integrate.simulate_batch`): the
    metrics of every run.  From 512 lanes up, phases with 1/8 of the lanes serve the tail of long
    runs (:func:`lane_schedule`; the CPU default of 128 lanes runs one phase).  ``n_real``: per
    device, how many of its runs (a prefix of its share of the batch) are real; the others pad the
    chunk to the compiled shape, are never simulated and come back as zeros (default: all are
    real).  ``schedule``: one lane iteration's leap attempts and periods (default :data:`SCHEDULE`).
    ``leap_on=False`` runs the lane machinery without leaps (every lane advances by periods)."""
    first, later, n_real = _layout(p, cfg, n_runs, mesh, lanes, refill_every, leap_on, schedule, n_real)
    if not later:
        return first(p, n_real)
    tabs, st = first(p, n_real)
    for shrink, adv in later:
        st = adv(shrink(st), p, *tabs)
    return st.out


def lower_batch(p: RunParams, cfg: SimConfig, n_runs: int, mesh=None, lanes: int | None = None,
                refill_every: int = DEFAULT_REFILL_EVERY, leap_on: bool = True,
                schedule: tuple | None = None, n_real=None) -> list:
    """The programs :func:`simulate_batch` runs for this batch, for its arguments' shapes
    (:class:`vbmsweep.engine.stored.PendingProgram`; nothing is simulated), in the order they run; see
    :func:`vbmsweep.engine.integrate.compile_share`."""
    first, later, n_real = _layout(p, cfg, n_runs, mesh, lanes, refill_every, leap_on, schedule, n_real)
    return _lowered(first, later, abstract(p), abstract(jnp.asarray(n_real)))


def _lowered(first, later, p, n_real) -> list:
    """The programs of :func:`simulate_batch`, lowered for abstract arguments (each one's input
    shapes from the previous one's output: advancing keeps the state's shapes)."""
    out = [PendingProgram(first, (p, n_real))]
    if not later:
        return out
    tab, st = jax.eval_shape(first.jitted, p, n_real)
    for shrink, adv in later:
        out.append(PendingProgram(shrink, (st,)))
        st = jax.eval_shape(shrink.jitted, st)
        out.append(PendingProgram(adv, (st, p, *tab)))
    return out
