"""One leap of one run: exact period skipping ("leap") for VSC runs with piecewise-constant
disturbances.

With the brake on (U = 0) F is frozen, and with F_dist constant the plant is the 2-D linear system
(docs/MODEL.md; paper eqs. 22-25, brake engaged), written here in e = Z_ref - Z and the frozen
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
a band exit (its event records F_net at its own sample), a switch-on and a turn of V.

Here: the tables (:func:`leap_tables`), Table 1's decision with the brake held (:func:`holds_brake`,
:func:`brake_on_side`), the barriers (:func:`last_sample`) and the descent (:func:`leap`).  The
lane engine (:mod:`vbmsweep.engine.leap`) runs these leaps between ordinary periods.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from . import metrics as mx
from .controllers import Observation, vsc_voltage
from .disturbances import f_dist_n
from .model import expm_minus_identity, eye_like, net_force_n, small_matmul
from .params import N_STEPS_MAX, PlantState, RunParams, rho_g
from .period import Carry, SimConfig, diverged_at, in_cycle_window, run_length

J_LEVELS = 14
"""Highest table level: one step of level J_LEVELS leaps 2^J_LEVELS periods (27 min at ts = 0.1 s)."""

TABLE_LIMIT = 1e12
"""A table level whose entries exceed this (a fast unstable brake mode) is not used."""

V_REST = 1e-13
"""[m/s] A run at rest (the dead band's equilibrium) has |V| at rounding level, of either sign: with
|V| below this at both ends of a leap, Z moves by less than ~1e-9 m between them (the two-exponential
form bounds the excursion by a few V_REST/lambda), so the monotone-Z test is waived there."""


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
    shape (n,); :meth:`vbmsweep.engine.leap._Chunk.tables`)."""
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

    # a loop, not unrolled: unrolled, the compiler fuses the levels' chain into the stacked outputs
    # and is many times slower (docs/engine.md)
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


def sigma(e, a):
    """The band side of a sample: sign(E) where |E| > a, 0 inside the band (as
    :func:`vbmsweep.engine.metrics.track_cycle` computes it)."""
    return jnp.where(jnp.abs(e) > a, jnp.sign(e), 0.0)


def _in_band(e, a):
    """|E| <= a, written as Table 1's test is (region 1c: not |E| > a)."""
    return ~(jnp.abs(e) > a)


def holds_brake(x: PlantState, t, fd, p: RunParams):
    """Table 1 decides U = 0 at this sample (computed exactly as the controller does)."""
    obs = Observation(t, x.z_m, x.v_mps, x.f_vbm_n, net_force_n(x, fd, p), p.z_ref_m - x.z_m)
    return vsc_voltage(obs, p) == 0


def brake_on_side(x: PlantState, fd, p: RunParams, side):
    """``holds_brake`` and ``sigma(E) == side`` at the sample ``x`` with the brake on
    (side -1, 0 or 1: the excursion's band side), in fewer operations.  Side 1 is E > a, where
    Table 1 keeps U = 0 unless F_net >= -b (region 2a); side -1 is E < -a, where it keeps U = 0
    unless F_net <= b (2b); side 0 is |E| <= a, where U = 0 always.  These are the controller's
    comparisons of the same E and F_net (:func:`vbmsweep.engine.controllers.vsc_voltage`), its
    commanded voltage included: a U_switch that rounds to 0 in the run's dtype (or is flushed as a
    denormal) commands U = 0 in region 2 too."""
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


def last_sample(k, p: RunParams, cfg: SimConfig):
    """The last sample index a leap from iteration ``k`` may end on (x_{s+L} of the descent), and
    whether it was found exactly: the horizon; before the cycle window's first sample where x_k is
    outside it; before the first sample at which a load step not yet active at t_{k-1} is.  Each
    first sample is located with the engine's own test on ``k * ts`` (``in_cycle_window``,
    ``f_dist_n``'s ``t >= step_time``), so the per-level check is one integer comparison.  Where the
    estimate misses by more than one sample (float32 beyond a few million periods) nothing is found
    and the lane steps period by period: exact, only slower."""
    dtype = p.K2.dtype
    n_run, horizon = run_length(p)

    def at(j):
        return j.astype(dtype) * p.ts_s

    last = n_run
    in_window = in_cycle_window(at(k), horizon)
    k_w, found_w = _first_true(lambda j: in_cycle_window(at(j), horizon),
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


def leap(c: Carry, k, p: RunParams, tab: LeapTables, cfg: SimConfig, top=J_LEVELS,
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
    _, horizon = run_length(p)
    cy = c.m.cy
    t_prev = (k - 1).astype(dtype) * p.ts_s
    t_cur = k.astype(dtype) * p.ts_s
    fd = f_dist_n(t_prev, p, cfg.terms)
    n0 = c.x.f_vbm_n + fd - p.psi * rho_g(p) * p.z_ref_m
    k_last, barriers_found = last_sample(k, p, cfg)
    # x_{k-1} was decided U = 0 on the excursion's band side, and x_k (as the engine computed it)
    # holds the brake: the ends every level's monotone stretch starts from
    start_ok = ((c.u_prev == 0) & (c.u_prev2 == 0) & c.live_prev & (k >= 1) & ~mx.diverged(c.m)
                & (sigma(p.z_ref_m - c.x_prev.z_m, p.a_m) == cy.exc_sign)
                & (f_dist_n(t_cur, p, cfg.terms) == fd)
                & holds_brake(c.x, t_cur, fd, p) & ~diverged_at(c.x.z_m, p) & barriers_found)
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
            # slowly.  The barrier is also faster than a switch over static slices, with the same
            # rows (docs/engine.md)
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
              & (brake_on_side(PlantState(z_np, v_np, c.x.f_vbm_n), fd, p, cy.exc_sign)
                 | (may_enter & _in_band(p.z_ref_m - z_np, p.a_m)))
              & ~diverged_at(z_np, p) & jnp.isfinite(v_np))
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

    # rolled for shared and per-run tables alike: unrolled per-run levels are slower
    # (docs/engine.md)
    sp = accept(*lax.fori_loop(J_LEVELS - top, J_LEVELS + 1, level, (jnp.zeros_like(start_ok), sp, sp)))

    moved = sp.k != k
    # Z is monotone from x_{s-1} to the last sample: the skipped samples' extremes are at its ends
    # (E at x_s..x_{s+L-1} for max |E|, the cycle-window max and the deepest Z; x_{s-1}..x_{s+L-1}
    # for the excursion's peak, as a sample event).  A run at rest (the V_REST waiver) is monotone
    # only up to rounding: there the fold can miss an intermediate sample by ~1e-14 m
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
                     cycle_max_abs_e=jnp.where(in_cycle_window(t_cur, horizon),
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


def _select(mask, new, old):
    def sel(a, b):
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(a) - 1))
        return jnp.where(m, a, b)
    return jax.tree.map(sel, new, old)
