"""Exact period skipping ("leap") for VSC runs with piecewise-constant disturbances.

With the brake on (U = 0) F is frozen, and with F_dist constant the plant is the 2-D linear system
(MODEL.md; paper eqs. 22-25, brake engaged), written here in e = Z_ref - Z and the frozen
n0 = F + F_dist - psi rho g Z_ref (F_net at e = 0):

    de/dt = -V
    dV/dt = -V/T2 - K2/(T2 rho g) (n0 + psi rho g e),      dn0/dt = 0.

Its characteristic polynomial s^2 + s/T2 - K2 psi / T2 has real roots for K2 psi >= 0, so V is a
sum of two real exponentials (or a constant plus one, psi = 0) and changes sign at most once: where
V has one sign at both ends of a stretch, Z is monotone on it.  Table 1's decision with U = 0 held
is U = 0 exactly on an interval of Z (sink: E > a and F_net >= -b, both true below a depth; rise:
E < -a and F_net <= b, both true beyond one; F_net is affine and non-increasing in Z, also in
floating point), and the band of the cycle points (|E| > a, sign E) and the envelope of the
divergence test are intervals of Z too.  So over a monotone stretch whose two end samples keep
U = 0, lie on the same side of the band and inside the envelope, every sample between does.  The
brake's interval on a side and the band meet at |E| = a, so a stretch may also start outside the
band and end inside it (the excursion's end, a crossing of |E| = a inwards): every sample between
keeps U = 0 on that side or in the band.

A leap advances such a run by 2^i whole periods at once with the exact brake-mode matrix
Phi^(2^i), applied as its displacement x + (Phi^(2^i) - I) x (one table per plant,
:func:`leap_tables`) to the leap's last sample only, and folds the skipped samples into the
metrics in closed form: sum E^2 through the quadratic form Q_i = sum_{1 <= l <= 2^i} (Phi^l)' e1 e1' Phi^l
(E^2 at the 2^i samples after the one it is applied to);
max |E|, the cycle-window max, the excursion peak and the deepest Z from the end samples (Z is
monotone); on-time, volt-seconds, energy, hydraulic work, switches, alpha events and band exits
are unchanged (none happen inside a leap).  An excursion's end inside a leap is recorded by the
next period, at the leap's last sample (the carry keeps the excursion's side): no other event lies
between and |E| falls towards the band, so it is the same event with the same peak.  The start of
the cycle window, the horizon and a load-step time are barriers a leap does not cross, and so are
a band exit (its event records F_net at its own sample), a switch-on and a turn of V.  Every iteration a lane
leaps as far as a greedy descent over i = 10..0 allows, takes 4 ordinary periods, leaps again
(i = 8..0) and takes 4 more (``SCHEDULE``; the periods are :func:`vbmsweep.integrate._period`, the
same code as the per-period engine), so both engines share every metric's definition.

Lanes: a chunk of N runs is served by K lanes (:func:`simulate_lanes`).  Every ``refill_every``
iterations, finished lanes write their run's metrics and take the next pending run, so the cost
follows the mean work per run, not the slowest run of a batch.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import integrate as ig
from . import metrics as mx
from .controllers import VSC, Observation, vsc_voltage
from .disturbances import f_dist_n
from .model import expm_minus_identity, eye_like, net_force_n, small_matmul
from .params import N_STEPS_MAX, PlantState, RunParams, rho_g

J_LEVELS = 14
"""Largest leap 2^J_LEVELS periods (27 min at ts = 0.1 s)."""

TABLE_LIMIT = 1e12
"""A table level whose entries exceed this (a fast unstable brake mode) is not used."""

V_REST = 1e-13
"""[m/s] A run at rest (the dead band's equilibrium) has |V| at rounding level, of either sign: with
|V| below this at both ends of a leap, Z moves by less than ~1e-9 m between them (the two-exponential
form bounds the excursion by a few V_REST/lambda), so the monotone-Z test is waived there."""

DEFAULT_LANES = 128
"""Lanes per CPU device.  With one kernel per loop (``vbmsweep.LOOP_KERNEL_FLAG``) fewer lanes keep
the loop's arrays closer to the core.  2026-12-23 (2-core AMD EPYC, in-process, interleaved, paired
median of 5-7, rows identical for every lane count), 128 against 512: uncertainty 1.09x, quickstart
1.05x, a 65 536-run sample of the 1e6 grid 1.05x, paper-fig9 0.99x (256: uncertainty 1.07x,
quickstart 1.02x; 64: 1.07x and 1.03x).  512 lanes of uncertainty's per-run plants hold 1.2 MB
(carry 0.31, leap tables 0.74, step matrices 0.12), of the quickstart's shared plant 0.34 MB;
keeping only the table levels the schedule reaches (11 of 15, :meth:`_Chunk.tables`) takes 0.2 MB
off and measured 1.04x more at 128 lanes (1.03x at 512).  2026-12-22, before the per-run tables
got cheaper: 512 against 1 024 and 2 048, quickstart 0.275 / 0.288 / 0.356 s, uncertainty
0.228 / 0.253 / 0.313, paper-fig9 1.60 / 1.70 / 1.95; 256 lanes measured no faster."""

ACCELERATOR_LANES = 512
"""Lanes per device on another backend (a GPU wants many more threads than a CPU core has lanes
in cache; never tuned there: the lane engine's CPU choice before 2026-12-23)."""


def default_lanes() -> int:
    """:data:`DEFAULT_LANES` on the CPU, :data:`ACCELERATOR_LANES` elsewhere."""
    return DEFAULT_LANES if jax.default_backend() == "cpu" else ACCELERATOR_LANES


DEFAULT_REFILL_EVERY = 8
REFILL_SLOTS = 32
"""Lanes a refill serves at most (:meth:`_Chunk._refill`), or a quarter of the lanes where that is
more: a finished lane then waits at most 4 refills.  2026-12-23 (uncertainty, 128 lanes, in-process
A/B, rows identical): 16 slots measured the same as 32."""
SCHEDULE = ((10, 4), (8, 4))
"""One lane iteration (:meth:`_Chunk._iteration`): for each ``(top, periods)``, a greedy descent
over levels i = top..0 (a leap of at most 2^(top+1) - 1 periods), then ``periods`` ordinary
periods.  A leap stops before a barrier (a switch-on, a band exit, a turn of V; since 2026-12-24
it crosses into the band, and before, a crossing of |E| = a either way stopped it), and
the next can start two periods later (the carry's previous sample and voltages must have crossed
it too), so a second, shorter descent in the same iteration saves most of an iteration per
barrier; a lane whose motor runs cannot leap and advances by the periods.  A one-hour grid run
has about 158 barriers, and from the start samples of 200 traced runs a leap could go a median of
156 periods (90th percentile 373; benchmarks/leap_schedule_model.py), so levels above 10 rarely
take (a longer stretch takes more iterations).

Four periods before the second descent, not two: most barriers a first descent stops at are
switch-ons, and the motor's short run plus the two brake periods after it then end before the
second descent more often (on uncertainty's runs, ((10, 2), (8, 6)) started its second descent
within two periods of the motor in 57 % of its attempts).  Iterations per run, 256 runs of each
experiment, one lane each (``benchmarks/leap_schedule.py``; the quickstart from a trace of another
sample): uncertainty 105.1 -> 100.2, a 1e6-grid sample 101.8 -> 97.2, paper-fig9 92.5 -> 88.8,
quickstart 100.9 -> 96.1, at the same cost per iteration (the same 20 levels and 8 periods).
In-process, interleaved (2-core AMD EPYC, 2026-12-23): uncertainty 1.049x faster than
((10, 2), (8, 6)) (41 pairs), a 32 768-run grid sample 1.074x (15 pairs); ((10, 6), (8, 6)), 12
periods, measured the same as this (1.005x).  ``python benchmarks/leap_schedule.py`` ->
LEAP_SCHEDULE.md compares schedules with their iterations per run; earlier measurements in
benchmarks/RESULTS.md, "The leap schedule".  Three descents of 3 periods, ((8, 3), (8, 3), (8, 3)),
take 22-23 % fewer iterations and measured 4-6 % faster on uncertainty, but 8-11 % slower at
ts = 0.01 s (2026-12-24; RESULTS.md, "The stages as one loop")."""


def checked_schedule(schedule) -> tuple[tuple[int, int], ...]:
    """``schedule`` as a tuple of int ``(top, periods)`` pairs (:data:`SCHEDULE`), or a ValueError
    naming it and the allowed ranges."""
    schedule = tuple((int(t), int(n)) for t, n in schedule)
    if any(not 0 <= t <= J_LEVELS or n < 0 for t, n in schedule) or sum(n for _, n in schedule) < 1:
        raise ValueError(f"schedule: (top, periods) pairs with top in 0..{J_LEVELS}, periods >= 0 and at least "
                         f"one period in all (a lane whose motor runs advances only by periods); got {schedule}")
    return schedule


def applies(cfg: ig.SimConfig) -> bool:
    """The leap serves VSC runs, exact stepping, exact state, constant or step disturbances."""
    return (cfg.controller is VSC and cfg.method == "exact" and not cfg.terms.sine and not cfg.terms.ramp
            and not cfg.observer and not cfg.noise and not cfg.quant and not cfg.record)


Q_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
"""The entries of the symmetric Q_i that :class:`LeapTables` keeps (a per-run level's entries are
copied out once per level and lane: 6 of them, not 9)."""


class LeapTables(NamedTuple):
    """Brake-mode powers of one plant for levels i = 0..L (:func:`leap_tables`' ``levels``): rows
    (e, V) of D_i = Phi^(2^i) - I on (e, V, n0), shape (L+1, 2, 3); the quadratic forms Q_i by their
    6 distinct entries (L+1, 6), in the order of :data:`Q_ENTRIES`; and which levels are usable
    (L+1,)."""

    d: Any
    q: Any
    ok: Any


def brake_matrix(p: RunParams):
    """Continuous-time brake-mode matrix on (e, V, n0) (module docstring)."""
    rg = rho_g(p)
    k = p.K2 / (p.T2_s * rg)
    zero = jnp.zeros_like(p.K2)
    return jnp.stack([
        jnp.stack([zero, zero - 1.0, zero]),
        jnp.stack([-k * p.psi * rg, -1.0 / p.T2_s, -k]),
        jnp.stack([zero, zero, zero]),
    ])


def leap_tables(p: RunParams, levels: int = J_LEVELS) -> LeapTables:
    """D_i = Phi^(2^i) - I and Q_i for i = 0..``levels`` (default J) by repeated squaring:
    D_{i+1} = D_i^2 + 2 D_i, Q_{i+1} = Q_i + Phi_i' Q_i Phi_i (Q_0 = r' r, r = e1' Phi).  A leap
    adds D x to x (the displacement, not the whole new state), so a run at rest, where the per-period step rounds to
    no change, stays put to rounding of its displacement instead of moving by the rounding of
    entries near 1 (a start at rest on the band edge then leaps as far as any other run).

    One plant (0-d leaves), or a batch of plants with the run axis last on every table (leaves of
    shape (n,); :meth:`_Chunk.tables`)."""
    d = expm_minus_identity(brake_matrix(p) * p.ts_s)
    d = d.at[2].set(0.0)  # n0 frozen exactly
    eye = eye_like(d)
    row_e = d[0] + eye[0]  # E one period on: Q_0 = r' r, r the first row of Phi
    q = row_e[:, None] * row_e[None, :]

    def square(dq, _):
        d, q = dq
        phi = d + eye
        dq = small_matmul(d, d) + 2.0 * d, q + small_matmul(small_matmul(jnp.swapaxes(phi, 0, 1), q), phi)
        return dq, dq

    # a loop, not unrolled: unrolled, the compiler fused the levels' chain into the stacked outputs
    # and took 31.8 ms for 2 176 runs where this takes 1.3 ms
    _, (ds, qs) = lax.scan(square, (d, q), None, length=levels)
    ds, qs = jnp.concatenate([d[None], ds]), jnp.concatenate([q[None], qs])
    ok = jnp.all(jnp.isfinite(ds) & (jnp.abs(ds) < TABLE_LIMIT), axis=(1, 2)) & jnp.all(
        jnp.isfinite(qs) & (jnp.abs(qs) < TABLE_LIMIT), axis=(1, 2))
    ok = jnp.cumprod(ok.astype(jnp.int32), axis=0).astype(bool)  # a level is usable only if all below are
    # unusable levels are zeroed, and so are entries below 1e-200 (a decayed mode): denormal and
    # non-finite operands would slow every lane that shares their vector registers tenfold
    def clean(x):
        x = jnp.where(ok[:, None, None], x, 0.0)
        return jnp.where(jnp.abs(x) < 1e-200, 0.0, x)

    qs = clean(qs)
    return LeapTables(clean(ds[:, :2, :]), jnp.stack([qs[:, r, c] for r, c in Q_ENTRIES], axis=1), ok)


def _sigma(e, a):
    return jnp.where(jnp.abs(e) > a, jnp.sign(e), 0.0)


def _in_band(e, a):
    """|E| <= a, written as Table 1's test is (region 1c: not |E| > a)."""
    return ~(jnp.abs(e) > a)


def _holds_brake(x: PlantState, t, fd, p: RunParams):
    """Table 1 decides U = 0 at this sample (computed exactly as the controller does)."""
    obs = Observation(t, x.z_m, x.v_mps, x.f_vbm_n, net_force_n(x, fd, p), p.z_ref_m - x.z_m)
    return vsc_voltage(obs, p) == 0


def _brake_on_side(x: PlantState, fd, p: RunParams, side):
    """``_holds_brake`` and ``_sigma(E) == side`` at the sample ``x`` with the brake on
    (side -1, 0 or 1: the excursion's band side), in fewer operations.  Side 1 is E > a, where
    Table 1 keeps U = 0 unless F_net >= -b (region 2a); side -1 is E < -a, where it keeps U = 0
    unless F_net <= b (2b); side 0 is |E| <= a, where U = 0 always.  These are the controller's
    comparisons of the same E and F_net (:func:`vsc_voltage`), its commanded voltage included: a
    U_switch that rounds to 0 in the run's dtype (or is flushed as a denormal) commands U = 0 in
    region 2 too."""
    e = p.z_ref_m - x.z_m
    fn = net_force_n(x, fd, p)
    zero = jnp.zeros_like(e)
    sink_off = (-p.u_switch_v + zero) == 0  # vsc_voltage's U in region 2a is 0
    rise_off = (p.u_switch_v + zero) == 0
    return jnp.where(side > 0, (e > p.a_m) & (~(fn >= -p.b_n) | sink_off),
                     jnp.where(side < 0, (e < -p.a_m) & (~(fn <= p.b_n) | rise_off), _in_band(e, p.a_m)))


def _first_true(pred, k_hat):
    """The first sample index k with ``pred(k)``, for a ``pred`` that is False, then True, as k
    grows, searched within one of the estimate ``k_hat``: ``(k, found)``."""
    p_m2, p_m1, p_0, p_1 = (pred(k_hat + d) for d in (-2, -1, 0, 1))
    k = jnp.where(p_m1, k_hat - 1, jnp.where(p_0, k_hat, k_hat + 1))
    found = jnp.where(p_m1, ~p_m2, p_0 | p_1)
    return k, found


def _estimate(threshold_s, p: RunParams, lo, hi):
    """ceil(threshold / ts) as a sample index, clipped to [lo, hi]."""
    x = jnp.ceil(threshold_s / p.ts_s)
    x = jnp.where(jnp.isfinite(x), x, hi)
    return jnp.clip(x, lo.astype(x.dtype), hi.astype(x.dtype)).astype(jnp.int32)


def _last_sample(k, p: RunParams, cfg: ig.SimConfig):
    """The last sample index a leap from iteration ``k`` may end on (x_{s+L} of the descent), and
    whether it was found exactly: the horizon; before the cycle window's first sample where x_k is
    outside it; before the first sample at which a load step not yet active at t_{k-1} is.  Each
    first sample is located with the engine's own test on ``k * ts`` (``in_cycle_window``,
    ``f_dist_n``'s ``t >= step_time``), so the per-level check is one integer comparison.  Where the
    estimate misses by more than one sample (float32 beyond a few million periods) nothing is found
    and the lane steps period by period: exact, only slower."""
    dtype = p.K2.dtype
    n_run, horizon = ig._n_run(p)

    def at(j):
        return j.astype(dtype) * p.ts_s

    last = n_run
    in_window = ig.in_cycle_window(at(k), horizon)
    k_w, found_w = _first_true(lambda j: ig.in_cycle_window(at(j), horizon),
                               _estimate(0.75 * horizon - 1e-9 * horizon, p, k, n_run + 1))
    last = jnp.where(in_window, last, jnp.minimum(last, k_w - 1))
    found = in_window | found_w
    if cfg.terms.steps:
        for j in range(N_STEPS_MAX):
            t_j, n_j = p.step_times_s[..., j], p.step_n[..., j]

            def active(i, t_j=t_j, n_j=n_j):
                return (at(i) >= t_j) & (n_j != 0)

            ahead = ~active(k - 1) & active(n_run)  # switches on inside the leap's reach
            k_j, found_j = _first_true(active, _estimate(t_j, p, k, n_run + 1))
            last = jnp.where(ahead, jnp.minimum(last, k_j - 1), last)
            found = found & (~ahead | found_j)
    return last, found


class _Span(NamedTuple):
    """A leap in progress: its last sample x_{s-1} in e-coordinates (the samples up to it are
    skipped, their decisions U = 0) and the folded sum of E^2 over them (the extremes are folded
    once, from the leap's end samples: Z is monotone over the whole leap)."""

    k: Any  # x_{s-1} is the sample of iteration k - 1 (the carry's ``x_prev`` once the leap ends)
    e_prev: Any
    v_prev: Any
    sum_e2: Any


def leap(c: ig._Carry, k, p: RunParams, tab: LeapTables, cfg: ig.SimConfig, top=J_LEVELS,
         highest: int | None = None):
    """Advance one run (carry before iteration ``k``) by as many whole brake periods as provably
    keep U = 0 and cross no barrier: ``(carry, k')``; the carry is unchanged where none does.
    The descent tries levels i = ``top``..0, so a leap is at most 2^(top+1) - 1 periods.  ``top``
    may be traced (a loop over the schedule's stages); ``highest`` is then the largest value it
    takes (default ``top``), which the tables must hold.

    The carry before iteration k holds x_{k-1} (``x_prev``), x_k (``x``), U_{k-1}, U_{k-2}; a leap of
    L replaces iterations k..k+L-1: periods k-1..k+L-2 accounted (E at x_k..x_{k+L-1}), sample
    events at x_{k-1}..x_{k+L-2} (an excursion's end among them is left to the next period, which
    sees the side change at x_{k+L-1}), decisions at x_k..x_{k+L-1}.  Each level advances the span's last
    sample only (x_{s-1} -> x_{s+L-1}, one product with D_i) and checks it: with V of one sign at
    x_{s-1} and x_{s+L-1}, Z is monotone between, so every decision from x_s to x_{s+L-1} lies between
    two known brake decisions (on the band side, or from it into the band); x_{k+L}, whose decision
    is the next period's, is computed once, after the descent."""
    highest = top if highest is None else highest
    if tab.ok.shape[0] <= highest:  # a dynamic index past the last level would clamp to it silently
        raise ValueError(f"leap: top level {highest} needs tables of at least {highest + 1} levels, "
                         f"got {tab.ok.shape[0]}")
    dtype = p.K2.dtype
    _, horizon = ig._n_run(p)
    cy = c.m.cy
    t_prev = (k - 1).astype(dtype) * p.ts_s
    t_cur = k.astype(dtype) * p.ts_s
    fd = f_dist_n(t_prev, p, cfg.terms)
    n0 = c.x.f_vbm_n + fd - p.psi * rho_g(p) * p.z_ref_m
    k_last, barriers_found = _last_sample(k, p, cfg)
    # x_{k-1} was decided U = 0 on the excursion's band side, and x_k (as the engine computed it)
    # holds the brake: the ends every level's monotone stretch starts from
    start_ok = ((c.u_prev == 0) & (c.u_prev2 == 0) & c.live_prev & (k >= 1) & ~mx.diverged(c.m)
                & (_sigma(p.z_ref_m - c.x_prev.z_m, p.a_m) == cy.exc_sign)
                & (f_dist_n(t_cur, p, cfg.terms) == fd)
                & _holds_brake(c.x, t_cur, fd, p) & ~ig.diverged_at(c.x.z_m, p) & barriers_found)
    sp = _Span(k, p.z_ref_m - c.x_prev.z_m, c.x_prev.v_mps, c.m.sum_e2)
    # a leap from outside the band may end inside it (module docstring); a band exit stays a
    # barrier, its event recording F_net at its own sample
    may_enter = cy.exc_sign != 0

    def advance(d, e, v):  # x + (Phi^L - I) x
        return (e + (d[0, 0] * e + d[0, 1] * v + d[0, 2] * n0),
                v + (d[1, 0] * e + d[1, 1] * v + d[1, 2] * n0))

    def table(i):
        if jnp.ndim(tab.ok) > 1:
            # per-run tables: level i's entries are sliced out once, behind an optimisation barrier;
            # a plain dynamic slice is fused into each of the level's consumers, and there it loads
            # slowly (a micro-benchmark at 1 024 lanes, per level: dynamic slice 5.6 us, a switch
            # over static slices 4.1 us, static slice 2.4 us).  The barrier against the switch, with
            # one kernel per loop: uncertainty 1.05x and 1.21x faster in-process, rows identical
            return lax.optimization_barrier(
                tuple(lax.dynamic_index_in_dim(x, i, 0, keepdims=False) for x in (tab.d, tab.q, tab.ok)))
        return tab.d[i], tab.q[i], tab.ok[i]

    def propose(j, sp: _Span):
        # Checked at the far end x_{s+L-1} only: with Z monotone over x_{s-1}..x_{s+L-1} every sample
        # between lies in the same intervals (brake decision, band side, envelope) as the two ends.
        # The new end is checked as the engine will see it (E from the rounded Z): at rest, or within
        # rounding of a boundary, the monotone-Z argument alone does not settle it
        i = J_LEVELS - j
        length = jnp.left_shift(jnp.int32(1), jnp.asarray(i, jnp.int32))
        d, q, ok_i = table(i)
        e_np, v_np = advance(d, sp.e_prev, sp.v_prev)  # x_{s+L-1}
        z_np = p.z_ref_m - e_np
        k_end = sp.k + length  # the leap would end before iteration k_end
        ok = (start_ok & ok_i & (k_end <= k_last)
              & ((sp.v_prev * v_np >= 0) | ((jnp.abs(sp.v_prev) < V_REST) & (jnp.abs(v_np) < V_REST)))
              & (_brake_on_side(PlantState(z_np, v_np, c.x.f_vbm_n), fd, p, cy.exc_sign)
                 | (may_enter & _in_band(p.z_ref_m - z_np, p.a_m)))
              & ~ig.diverged_at(z_np, p) & jnp.isfinite(v_np))
        e, v = sp.e_prev, sp.v_prev  # Q_i at x_{s-1}: E^2 at x_s..x_{s+L-1}
        e2 = q[0] * e * e + q[1] * v * v + q[2] * n0 * n0 + 2.0 * (
            q[3] * e * v + q[4] * e * n0 + q[5] * v * n0)  # Q_ENTRIES
        return ok, _Span(k_end, e_np, v_np, sp.sum_e2 + e2)

    def accept(ok, taken: _Span, sp: _Span) -> _Span:
        return jax.tree.map(lambda a, b: jnp.where(ok, a, b), taken, sp)

    # A level's verdict ``ok`` feeds a select of every field of the span.  Applied in the same loop
    # body, the compiler fuses the whole verdict into each of those selects (recomputing it a dozen
    # times); carried to the next iteration, it is computed once and read from memory.
    def level(j, carry):
        sp = accept(*carry)
        ok, taken = propose(j, sp)
        return ok, taken, sp

    # rolled for shared and per-run tables alike: unrolled per-run levels measured 25 % slower
    sp = accept(*lax.fori_loop(J_LEVELS - top, J_LEVELS + 1, level, (jnp.zeros_like(start_ok), sp, sp)))

    moved = sp.k != k
    # Z is monotone from x_{s-1} to the last sample: the skipped samples' extremes are at its ends
    # (E at x_s..x_{s+L-1} for max |E|, the cycle-window max and the deepest Z; x_{s-1}..x_{s+L-1}
    # for the excursion's peak, as a sample event).  A run at rest (the V_REST waiver) is monotone
    # only up to rounding: there the fold can miss an intermediate sample by ~1e-14 m (the review
    # measured at most 1.1e-14 on 4 000 runs against folding every level's end)
    e_first, e_last = p.z_ref_m - c.x.z_m, sp.e_prev
    ends = jnp.maximum(jnp.abs(e_first), jnp.abs(e_last))
    outside = cy.exc_sign != 0
    e_before = p.z_ref_m - c.x_prev.z_m
    peak = jnp.where(outside & (jnp.abs(e_before) > jnp.abs(cy.exc_peak)), e_before, cy.exc_peak)
    peak = jnp.where(outside & (jnp.abs(e_last) > jnp.abs(peak)), e_last, peak)
    x_prev = PlantState(p.z_ref_m - sp.e_prev, sp.v_prev, c.x_prev.f_vbm_n)
    # x_{k+L}, one brake period on from x_{k+L-1} as the carry holds it (E from the rounded Z): a
    # run at rest then keeps its Z, and with it the decision checked at x_{k+L-1}, where the
    # unrounded e of the span could drift across a band edge that Z lies within rounding of
    e_cur, v_cur = advance(tab.d[0], p.z_ref_m - x_prev.z_m, sp.v_prev)  # level 0: a static slice
    x = PlantState(p.z_ref_m - e_cur, v_cur, c.x.f_vbm_n)
    t_new_prev = (sp.k - 1).astype(dtype) * p.ts_s
    m = c.m._replace(sum_e2=sp.sum_e2, max_abs_e=jnp.maximum(c.m.max_abs_e, ends),
                     cycle_max_abs_e=jnp.where(ig.in_cycle_window(t_cur, horizon),
                                               jnp.maximum(c.m.cycle_max_abs_e, ends), c.m.cycle_max_abs_e),
                     cy=cy._replace(exc_peak=peak, z_deepest=jnp.maximum(cy.z_deepest,
                                                                         p.z_ref_m - jnp.minimum(e_first, e_last))))
    # Where the excursion ended inside the leap (x_{k+L-1} in the band), its event is left to the
    # next period: the carry keeps the excursion's side, so metrics.track_cycle sees the side change
    # at x_{k+L-1} and records the end with the folded peak, as the per-period engine does at the
    # first sample inside (at most L - 1 samples earlier: no other event lies between, and |E| only
    # falls towards the band, so the peak is the same)
    leaped = c._replace(x=x, x_prev=x_prev, f_net_prev=net_force_n(x_prev, f_dist_n(t_new_prev, p, cfg.terms), p),
                        m=m)
    return _select(moved, leaped, c), sp.k


class _Lanes(NamedTuple):
    run: Any  # (K,) index of the lane's run in the chunk, -1: idle
    k: Any  # (K,) the lane's next iteration
    c: Any  # _Carry of K runs
    p: Any  # RunParams of the lanes (per-run leaves (K,), shared leaves as they are)
    setup: Any  # per-lane exact step matrices (or shared)
    tab: Any  # per-lane leap tables (or shared)


class _State(NamedTuple):
    lanes: _Lanes
    out: Any  # metrics of the chunk's runs, (n, ...) each
    next_run: Any  # (1,) the next pending run
    n_real: Any  # (1,) runs 0..n_real-1 of this device are real; the rest pad the chunk and are never run
    iterations: Any  # (1,) iterations taken (a diagnostic)


def _select(mask, new, old):
    def sel(a, b):
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(a) - 1))
        return jnp.where(m, a, b)
    return jax.tree.map(sel, new, old)


class _Chunk:
    """The pieces of the lane engine for one chunk layout: ``n`` runs on this device, ``axes`` as
    in :func:`vbmsweep.integrate.simulate_local`."""

    def __init__(self, cfg: ig.SimConfig, axes: RunParams, n: int, refill_every: int, leap_on: bool,
                 final_state: bool, schedule: tuple):
        self.cfg, self.axes, self.n, self.refill_every, self.leap_on = cfg, axes, n, refill_every, leap_on
        self.final_state, self.schedule = final_state, schedule
        self.highest = max(t for t, _ in schedule)  # the top level the tables must hold
        self.plant_varies = any(getattr(axes, f) == 0 for f in ig._PLANT_FIELDS)
        # per-run step matrices and leap tables keep the run axis last: one entry of every lane is
        # then a contiguous vector (run axis first: a strided gather in every period and level)
        self.table_axes = -1 if self.plant_varies else None
        self.lane_axes = RunParams(*(0 if a == 0 else None for a in axes))

    def tables(self, p):
        """Per-run constants and initial carries, computed once by one program: a value computed
        by two programs can differ in its last bit (the compiler fuses multiply-adds as it sees
        fit), and a run's result must not depend on the lane or phase that serves it."""
        # written with the run axis last (leaves of shape (n,)), not vmapped: every multiply-add of
        # the matrix exponentials and squarings is then elementwise over contiguous runs
        # (2026-12-23, uncertainty's first 2 176 runs on one core: 10.7 ms vmapped, 4.5 ms this way)
        plant = p if not self.plant_varies else p._replace(**{
            f: jnp.broadcast_to(getattr(p, f), (self.n,)) for f in ig._PLANT_FIELDS})
        if self.cfg.observer:  # the observer's matrices are written for one plant (the lane engine
            # never serves observer runs: :func:`applies`)
            setup = jax.vmap(ig._step_matrices, in_axes=(self.axes, None), out_axes=self.table_axes,
                             axis_size=self.n)(p, self.cfg)
        else:
            setup = ig._step_matrices(plant, self.cfg)
        # only the levels the schedule's descents reach: each lane holds a copy of its run's tables
        tab = leap_tables(plant, levels=self.highest)
        c0 = jax.vmap(ig._init, in_axes=(self.axes, None), axis_size=self.n)(p, self.cfg)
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
        _, horizon = jax.vmap(ig._n_run, in_axes=(self.lane_axes,), axis_size=k)(ls.p)
        final_e = ls.p.z_ref_m - ls.c.x.z_m
        met = jax.vmap(mx.finalize, axis_size=k)(ls.c.m, final_e, horizon, jnp.broadcast_to(ls.p.ts_s, (k,)))
        if self.final_state:
            met = {**met, "final_z_m": ls.c.x.z_m, "final_v_mps": ls.c.x.v_mps, "final_f_vbm_n": ls.c.x.f_vbm_n}
        return met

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
            c, cev, _ = ig._period(c, k, lp, setup, cfg)
            return c, cev, k + 1

        step = jax.vmap(plain_lane, in_axes=(0, 0, self.lane_axes, self.table_axes), axis_size=ls.run.shape[0])

        def period(_, ck):
            c, k = ck
            c, cev, k = step(c, k, ls.p, ls.setup)
            return c._replace(m=mx.record_batch_events(c.m, cev)), k

        # the stages as a loop, their tops and periods read from arrays: the descent and the period
        # are compiled once, not once per stage (2026-12-24, a 4 096-run grid layout on one
        # device: compile 4.85-6.09 -> 3.98-5.35 s; rows bit-identical, the run time unchanged)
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
        ig.TRACE_COUNT += 1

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
one by one, and the two paths round the leap's arithmetic differently: 5 lanes gave other rows
than 8, 16 or 64 (in the last bits, then amplified); on this 2-core AMD EPYC (AVX2) 8, 16, 32 and
64 agree.  64 leaves room for AVX-512's 8 float64 (16 float32) per register interleaved up to 4
times, so a run's rows do not depend on the lane count."""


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
def _programs(in_axes: RunParams, axis_size: int, cfg: ig.SimConfig, mesh, lanes: int, refill_every: int,
              leap_on: bool, final_state: bool, schedule: tuple):
    """The compiled programs of one chunk layout, in the order they run: ``(first, later)``.
    ``first`` computes the per-run tables (once, so that a run's matrices do not depend on which
    phase or lane serves it), starts the lanes and advances them; it returns the metrics where the
    layout has one phase (the CPU default), else ``(tables, state)`` for ``later``, a list of
    ``(shrink, advance)`` pairs, one per further phase.  One program for the first phase, not
    three: each program's launch and its state of ~150 buffers cost milliseconds (2026-12-23,
    uncertainty's 4 352 runs on 2 devices, 0bdedd5: tables 13 ms, start 3-5 ms as programs of
    their own; a layout's fixed cost, no run simulated, 16.5 ms then, 7.7 ms now)."""
    opts = ig._CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
    n_dev = 1 if mesh is None else mesh.devices.size
    n_local = axis_size // n_dev
    chunk = _Chunk(cfg, in_axes, n_local, refill_every, leap_on, final_state, schedule)
    phase_lanes = lane_schedule(n_local, lanes)
    stops = phase_lanes[1:] + [0]

    def advance_start(p, n_real):  # the compile cache names a program after its function
        tabs = chunk.tables(p)
        st = chunk.start(p, *tabs, n_real, lanes=phase_lanes[0])
        st = chunk.advance(st, p, *tabs, stop_active=stops[0])
        # with one phase only the metrics leave the program (each output buffer costs its launch)
        return (tabs, st) if len(phase_lanes) > 1 else st.out

    if mesh is not None:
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

        sspec0 = state_spec(phase_lanes[0])
        first = jax.shard_map(advance_start, mesh=mesh, in_specs=(pspec, run),
                              out_specs=(tspec, sspec0) if len(phase_lanes) > 1 else sspec0.out,
                              check_vma=False)
    else:
        first = advance_start
    later = []
    for k, stop in zip(phase_lanes[1:], stops[1:]):
        shrink = functools.partial(chunk.shrink, lanes=k)
        adv = functools.partial(chunk.advance, stop_active=stop)
        if mesh is not None:
            sspec = state_spec(k)
            # a state's shardings do not depend on its lane count
            shrink = jax.shard_map(shrink, mesh=mesh, in_specs=(sspec,), out_specs=sspec, check_vma=False)
            adv = jax.shard_map(adv, mesh=mesh, in_specs=(sspec, pspec, *tspec), out_specs=sspec, check_vma=False)
        later.append((jax.jit(shrink, compiler_options=opts), jax.jit(adv, compiler_options=opts)))
    return jax.jit(first, compiler_options=opts), later


def simulate_batch(p: RunParams, cfg: ig.SimConfig, n_runs: int, mesh=None, lanes: int | None = None,
                   refill_every: int = DEFAULT_REFILL_EVERY, leap_on: bool = True, final_state: bool = False,
                   schedule: tuple | None = None, n_real=None, lowered: bool = False):
    """The lane engine on a device batch (as :func:`vbmsweep.integrate.simulate_batch`): the
    metrics of every run.  From 512 lanes up, phases with 1/8 of the lanes serve the tail of long
    runs (:func:`lane_schedule`; the CPU default of 128 lanes runs one phase).  ``final_state``
    adds each run's state at its last sample (``final_z_m``, ``final_v_mps``, ``final_f_vbm_n``;
    for analyses such as benchmarks/leap_flips.py).  ``n_real``: per device, how many of its runs
    (a prefix of its share of the batch) are real; the others pad the chunk to the compiled shape,
    are never simulated and come back as zeros (default: all are real).  ``lowered``: instead of
    simulating, return the layout's programs lowered for their arguments' shapes, in the order
    they run (see :func:`vbmsweep.integrate.compile_share`).  ``schedule``: one lane iteration's
    leap attempts and periods (default :data:`SCHEDULE`)."""
    axes = RunParams(*(0 if jnp.ndim(x) > ig._RUN_RANK[i] else None for i, x in enumerate(p)))
    if mesh is not None and not any(a == 0 for a in axes):
        mesh = None  # one device serves the batch: the per-device prefixes no longer apply
        n_real = None
    n_dev = 1 if mesh is None else mesh.devices.size
    n_real = np.full((n_dev,), int(n_runs) // n_dev, np.int32) if n_real is None else \
        np.asarray(n_real, np.int32).reshape(-1)
    schedule = checked_schedule(schedule or SCHEDULE)
    first, later = _programs(axes, int(n_runs), cfg, mesh, int(lanes or default_lanes()), int(refill_every),
                             bool(leap_on), bool(final_state), schedule)
    if lowered:
        return _lowered(first, later, ig.abstract(p), ig.abstract(jnp.asarray(n_real)))
    if not later:
        return first(p, n_real)
    tabs, st = first(p, n_real)
    for shrink, adv in later:
        st = adv(shrink(st), p, *tabs)
    return st.out


def _lowered(first, later, p, n_real) -> list:
    """The programs of :func:`simulate_batch`, lowered for abstract arguments (each one's input
    shapes from the previous one's output: advancing keeps the state's shapes)."""
    out = [first.lower(p, n_real)]
    if not later:
        return out
    tab, st = jax.eval_shape(first, p, n_real)
    for shrink, adv in later:
        out.append(shrink.lower(st))
        st = jax.eval_shape(shrink, st)
        out.append(adv.lower(st, p, *tab))
    return out
