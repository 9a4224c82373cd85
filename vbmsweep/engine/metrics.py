"""On-the-fly run metrics: an accumulator carried through the time loop, then finalised.

Metric names (SI) are an interface that datasets and scripts rely on:

``diverged`` (bool), ``diverged_at_s`` (NaN if not diverged), ``final_error_m`` (signed
E = Z_ref - Z at the end, or at divergence), ``max_abs_error_m``, ``rms_error_m`` (over the sample
instants up to the end or divergence), ``cycle_amplitude_m`` (max |E| over the last quarter of the
horizon; for a run diverged before that window, |E| at divergence), ``alpha_errors_m`` (|E| at the
first ``N_ALPHA`` instants where U returns to 0 from region 2 while |E| > a; NaN-padded),
``on_time_s``, ``brake_releases`` (changes of U from 0 to non-zero), ``switch_count`` (changes of
U), ``volt_seconds`` (integral of |U| dt), ``energy_j`` (electrical energy drawn from the battery, brake
releases included), ``regen_j`` (energy the pressure pushes back into the driver, not counted in
``energy_j``), ``hydraulic_work_out_j`` (integral of p dV while water is pumped out against the
pressure, raising buoyancy: rho g Z dV = Z dF with dF > 0), ``hydraulic_work_in_j`` (the same while
the pressure pushes water in, dF < 0), ``hydraulic_work_j`` (their sum).

The paper's cycle on the sampled trajectory (docs/MODEL.md, "The paper's result and the quantities
we measure"; paper §4.3-4.5).  A
*sample* is an instant t_k = k ts at which the controller decides U_k; the true state (Z, V, F) and
the true F_net are used, also when the controller sees an observer's estimate.  Samples from 0 up
to the last one before the run left the envelope count.

- ``alpha_e_m``, ``alpha_f_net_n``: signed E and F_net at **alpha**, the first sample where U
  returns to 0 from region 2 (U_{k-1} != 0, U_k = 0) with |E_k| > a; NaN if there is none.
- an *excursion* is a maximal stretch of samples with |E| > a and one sign of E; its *peak* is the
  sample of largest |E| (the sampled turning point gamma2 or eps2, where V changes sign).
  ``peak_errors_m``: the signed peaks of the first ``N_CYCLE`` completed excursions (NaN-padded).
- ``growth_3a_m``: condition 3(a), |E(eps2)| <= |E(alpha)| (paper §4.5): the largest
  |peak_j| - |previous| over the excursions on alpha's side that start after alpha, where
  "previous" is |E(alpha)| for the first of them and the previous such peak after that.  The
  excursion still in progress at the end (or at divergence) counts with its peak so far, a lower
  bound of its turning point.  NaN where no excursion on alpha's side follows alpha.
- ``exit_f_net_n``: |F_net| at the first ``N_CYCLE`` band exits after alpha (samples where an
  excursion starts: E crosses -a or +a outwards; beta, delta, zeta, ...), NaN-padded.
- ``growth_3b_n``: condition 3(b), |F_net(zeta)| <= |F_net(beta)|: the largest growth of |F_net|
  between successive band exits on the same side (both sides), NaN where there is no such pair.
- ``eta_measured_n_per_s``: condition 2 (eq. 12): the smallest rate of F_net in the commanded
  direction over all region-2 periods, sign(U_k) (F_net_{k+1} - F_net_k) / ts (positive when F_net
  moves the way U pushes it); NaN if U was never non-zero.
- ``z_deepest_m``: the deepest sampled Z.
- ``limit_cycle_m``: the mean |peak| of the last four completed excursions (NaN with fewer than 4).
- ``alpha_errors_m`` is |E| at every exit from region 2 with |E| > a (both sides of the cycle
  alternate in it), the first ``N_ALPHA``.  It is *not* the alpha sequence of
  condition 3(a); use ``peak_errors_m`` and ``growth_3a_m``.

Energy model (an assumption; docs/energy.md): a DC motor (resistance R, no-load current i0) drives
the pump through a gear of efficiency eta = ``drive_efficiency``.  The reduced model's piston speed
K1 (U - (kz/ku) Z) fixes the motor: its back-EMF constant is D/(K1 A) (D: displaced volume per
radian), and the pressure-load current p D/(eta k) must drop (kz/ku) Z across R, so
R = eta (kz/ku) / (rho g K1 A) and the load current is rho g K1 A Z / eta.  While the piston moves,
``i = i0 sign(U) + rho g K1 A Z / eta`` and ``P = U i``; then the hydraulic power out,
rho g Z K1 A (U - (kz/ku) Z), is at most eta (P - U i0 sign U) <= P: no parameter set makes energy.
A motor held against a volume stop is stalled: ``P = U^2 / R``.  With the brake on no power is drawn;
each brake release costs ``brake_release_j``.  When sinking (U < 0) the pressure back-drives the
motor and ``P`` can be negative: the driver does not recover it (``energy_j`` integrates
``max(P, 0)``), and ``regen_j`` reports what a recovering driver could get, ``max(-P, 0)`` capped at
eta times the hydraulic work coming in.  ``motor_r_ohm > 0`` overrides R (then eta = R rho g K1 A /
(kz/ku), validated to be <= 1).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import lax

N_ALPHA = 8
N_CYCLE = 16
"""Slots of the per-cycle list columns ``peak_errors_m`` and ``exit_f_net_n``."""

METRIC_NAMES = (
    "diverged", "diverged_at_s", "final_error_m", "max_abs_error_m", "rms_error_m",
    "cycle_amplitude_m", "alpha_errors_m", "on_time_s", "brake_releases", "switch_count",
    "volt_seconds", "energy_j", "regen_j", "hydraulic_work_out_j", "hydraulic_work_in_j", "hydraulic_work_j",
    "energy_per_hour_j", "alpha_e_m", "alpha_f_net_n", "peak_errors_m", "growth_3a_m", "exit_f_net_n", "growth_3b_n",
    "eta_measured_n_per_s", "z_deepest_m", "limit_cycle_m",
)

METRIC_DOCS = {
    # name: (unit, definition); docs/metrics.md is generated from this table (module docstring: the why)
    "diverged": ("bool", "the run left the envelope (deeper than div_depth_m, |E| above div_error_m, or above the surface where div_surface); it is frozen there"),
    "diverged_at_s": ("s", "when it left the envelope; NaN if it never did"),
    "final_error_m": ("m", "signed E = Z_ref - Z at the end, or at divergence"),
    "max_abs_error_m": ("m", "the largest sampled |E|"),
    "rms_error_m": ("m", "the RMS of E over the sample instants up to the end or divergence"),
    "cycle_amplitude_m": ("m", "the largest sampled |E| over the last quarter of the horizon (the limit cycle a run settles into); for a run that diverged before that window, |E| at divergence"),
    "alpha_errors_m": ("m", f"|E| at each exit from region 2 with |E| > a, the first {N_ALPHA} (NaN-padded; both sides alternate: not the alpha sequence of 3(a))"),
    "on_time_s": ("s", "the time U was non-zero (the motor driven, the brake released)"),
    "brake_releases": ("count", "how many times U went from 0 to non-zero (each releases the brake)"),
    "switch_count": ("count", "how many times the commanded U changed"),
    "volt_seconds": ("V s", "the integral of |U| dt"),
    "energy_j": ("J", "electrical energy the driver draws over the whole horizon, the start transient included: the integral of max(P, 0) plus brake_release_j per release"),
    "regen_j": ("J", "what a recovering driver could get back while the pressure back-drives the motor (not subtracted from energy_j)"),
    "hydraulic_work_out_j": ("J", "the integral of rho g Z dV while water is pumped out against the pressure (Z dF with dF > 0)"),
    "hydraulic_work_in_j": ("J", "the same while the pressure pushes water in (dF < 0)"),
    "hydraulic_work_j": ("J", "hydraulic_work_out_j + hydraulic_work_in_j"),
    "energy_per_hour_j": ("J/h", "the settled cost: energy_j drawn over the last quarter of the horizon (cycle_amplitude_m's window, after the start transient), per hour; NaN for a run that diverged"),
    "alpha_e_m": ("m", "signed E at alpha, the first sample where U returns to 0 from region 2 with |E| > a; NaN if there is none"),
    "alpha_f_net_n": ("N", "signed F_net at alpha; NaN if there is none"),
    "peak_errors_m": ("m", f"the signed peaks (sampled turning points) of the first {N_CYCLE} completed excursions outside the band (NaN-padded)"),
    "growth_3a_m": ("m", "condition 3(a): the largest growth of |E| from one same-side turning point to the next, from |E(alpha)| on alpha's side; NaN where no pair"),
    "exit_f_net_n": ("N", f"|F_net| at the first {N_CYCLE} band exits after alpha (NaN-padded)"),
    "growth_3b_n": ("N", "condition 3(b): the largest growth of |F_net| between successive same-side band exits; NaN where no pair"),
    "eta_measured_n_per_s": ("N/s", "condition 2 (eq. 12): the smallest rate of F_net in the commanded direction over the region-2 periods; NaN if U was never non-zero"),
    "z_deepest_m": ("m", "the deepest sampled Z"),
    "limit_cycle_m": ("m", "the mean |peak| of the last four completed excursions; NaN with fewer than four"),
}
"""Unit and definition of every metric column (:data:`METRIC_NAMES`)."""

LIST_METRICS = ("alpha_errors_m", "peak_errors_m", "exit_f_net_n")
"""Metrics stored as NaN-padded list columns."""


class MetricsCarry(NamedTuple):
    diverged_at_s: Any  # -1 while not diverged (one carried array instead of a flag and a time)
    sum_e2: Any
    max_abs_e: Any
    cycle_max_abs_e: Any
    alpha: Any  # (N_ALPHA,)
    n_alpha: Any
    on_time_s: Any
    brake_releases: Any
    switch_count: Any
    volt_seconds: Any
    energy_j: Any
    regen_j: Any
    hydraulic_work_out_j: Any
    hydraulic_work_in_j: Any
    cycle_energy_j: Any  # energy_j over the periods ending in the cycle window (last quarter)
    cy: Any  # CycleCarry


class CycleCarry(NamedTuple):
    """The paper's cycle points tracked sample by sample (see the module docstring)."""

    alpha_e: Any  # NaN until alpha
    alpha_f: Any
    exc_sign: Any  # sign of the excursion the last sample is in (0: inside the band)
    exc_peak: Any  # its signed peak so far
    exc_after_alpha: Any  # it started after alpha
    ref_3a: Any  # |E(alpha)|, then the last completed same-side peak after alpha
    growth_3a: Any  # -inf until a pair exists
    peaks: Any  # (N_CYCLE,)
    n_peaks: Any
    last4: Any  # (4,) ring of |peak| of completed excursions
    exits: Any  # (N_CYCLE,)
    n_exits: Any
    exit_prev_pos: Any  # |F_net| at the last band exit on the E > 0 side (NaN: none yet)
    exit_prev_neg: Any
    growth_3b: Any
    eta_min: Any  # +inf until a region-2 period
    z_deepest: Any


class CycleEvents(NamedTuple):
    """What one sample contributes to the rarely written parts of :class:`CycleCarry`."""

    alpha: Any  # an exit from region 2 with |E| > a
    e: Any  # E at the sample
    f_net: Any
    exc_end: Any  # the excursion the previous sample was in ended here
    exc_end_peak: Any
    exc_end_counts_3a: Any  # ... and it was on alpha's side, after alpha
    exit: Any  # a band exit (an excursion starts) after alpha


def init(e0_m, z0_m, a_m) -> MetricsCarry:
    """Accumulator at t = 0 (the start error counts towards max |E|, the start depth towards the
    deepest point, and a start outside the band opens the first excursion)."""
    z = jnp.zeros_like(e0_m)
    i = jnp.zeros(jnp.shape(e0_m), dtype=jnp.int32)
    return MetricsCarry(
        diverged_at_s=z - 1.0,
        sum_e2=z, max_abs_e=jnp.abs(e0_m), cycle_max_abs_e=z,
        alpha=jnp.full(jnp.shape(e0_m) + (N_ALPHA,), jnp.nan, dtype=z.dtype), n_alpha=i,
        on_time_s=z, brake_releases=i, switch_count=i, volt_seconds=z, energy_j=z, regen_j=z,
        hydraulic_work_out_j=z, hydraulic_work_in_j=z, cycle_energy_j=z, cy=init_cycle(e0_m, z0_m, a_m),
    )


def init_cycle(e0_m, z0_m, a_m) -> CycleCarry:
    """Cycle tracking at t = 0: a start outside the band opens the first excursion (peak E0)."""
    z = jnp.zeros_like(e0_m)
    nan = z + jnp.nan
    i = jnp.zeros(jnp.shape(e0_m), dtype=jnp.int32)
    inside = jnp.abs(e0_m) <= a_m
    sign = jnp.where(inside, 0.0, jnp.sign(e0_m)).astype(z.dtype)
    return CycleCarry(
        alpha_e=nan, alpha_f=nan, exc_sign=sign, exc_peak=jnp.where(inside, z, e0_m),
        exc_after_alpha=jnp.zeros(jnp.shape(e0_m), dtype=bool), ref_3a=nan, growth_3a=z - jnp.inf,
        peaks=jnp.full(jnp.shape(e0_m) + (N_CYCLE,), jnp.nan, dtype=z.dtype), n_peaks=i,
        last4=jnp.full(jnp.shape(e0_m) + (4,), jnp.nan, dtype=z.dtype),
        exits=jnp.full(jnp.shape(e0_m) + (N_CYCLE,), jnp.nan, dtype=z.dtype), n_exits=i,
        exit_prev_pos=nan, exit_prev_neg=nan, growth_3b=z - jnp.inf, eta_min=z + jnp.inf,
        z_deepest=z0_m + z,
    )


R_FLOOR_OHM = 1e-6
"""Winding resistance used for a stalled motor when kz/ku = 0 makes the derived R vanish."""


def drive_efficiency(p):
    """The drive's efficiency eta: ``drive_efficiency``, or R rho g K1 A / (kz/ku) when R is given."""
    k1a_rg = p.rho * p.g * p.K1 * p.A_m2
    implied = p.motor_r_ohm * k1a_rg / jnp.where(p.kz_ku > 0, p.kz_ku, 1.0)
    return jnp.where(p.motor_r_ohm > 0, implied, p.drive_efficiency)


def motor_r_ohm(p):
    """Winding resistance R = eta (kz/ku) / (rho g K1 A) [ohm], or the override ``motor_r_ohm``."""
    derived = p.drive_efficiency * p.kz_ku / (p.rho * p.g * p.K1 * p.A_m2)
    return jnp.where(p.motor_r_ohm > 0, p.motor_r_ohm, derived)


def motor_power_w(u_v, z_m, moving, p):
    """Electrical power P = U i of the drive model [W] (module docstring); 0 with U = 0.  The load
    current (kz/ku) Z / R is written rho g K1 A Z / eta, which stays finite for kz/ku = 0."""
    i_load = p.rho * p.g * p.K1 * p.A_m2 * z_m / drive_efficiency(p)
    i_moving = p.motor_i0_a * jnp.sign(u_v) + i_load
    return jnp.where(moving, u_v * i_moving, u_v * u_v / jnp.maximum(motor_r_ohm(p), R_FLOOR_OHM))


def track_cycle(cy: CycleCarry, *, live, e_m, f_net_n, f_net_next_n, u_before_v, u_v, a_m, ts_s,
                z_next_m) -> tuple[CycleCarry, CycleEvents]:
    """Fold sample j into the cycle tracking: ``e_m``, ``f_net_n`` at t_j, U_{j-1} = ``u_before_v``
    (what was held before), U_j = ``u_v`` (decided at t_j), F_net at t_{j+1} and Z at t_{j+1}
    (``f_net_next_n``, ``z_next_m``: the end of period j).  Updates the per-sample fields and returns
    the events that :func:`record_cycle` folds in (batch level, only when some run has one)."""
    outside = live & (jnp.abs(e_m) > a_m)
    sigma = jnp.where(outside, jnp.sign(e_m), 0.0).astype(cy.exc_sign.dtype)
    changed = live & (sigma != cy.exc_sign)
    exc_end = changed & (cy.exc_sign != 0)
    exc_start = changed & (sigma != 0)
    alpha_found = jnp.isfinite(cy.alpha_e)
    ev = CycleEvents(
        alpha=live & (u_before_v != 0) & (u_v == 0) & (jnp.abs(e_m) > a_m),
        e=e_m, f_net=f_net_n, exc_end=exc_end, exc_end_peak=cy.exc_peak,
        exc_end_counts_3a=exc_end & cy.exc_after_alpha & (cy.exc_sign == jnp.sign(cy.alpha_e)),
        exit=exc_start & alpha_found,
    )
    grows = outside & (jnp.abs(e_m) > jnp.abs(cy.exc_peak))
    rate = jnp.sign(u_v) * (f_net_next_n - f_net_n) / ts_s
    cy = cy._replace(
        exc_sign=jnp.where(live, sigma, cy.exc_sign),
        exc_peak=jnp.where(exc_start | grows, e_m, cy.exc_peak),
        exc_after_alpha=jnp.where(exc_start, alpha_found, cy.exc_after_alpha),
        eta_min=jnp.where(live & (u_v != 0), jnp.minimum(cy.eta_min, rate), cy.eta_min),
        z_deepest=jnp.where(live, jnp.maximum(cy.z_deepest, z_next_m), cy.z_deepest),
    )
    return cy, ev


def _write_slot(buf, n_written, event, value):
    """Write ``value`` into slot ``n_written`` of each row of ``buf`` (N, S) that has an event (and a
    free slot).  A select over the slots, not a scatter: XLA's CPU backend compiles a loop into one
    kernel (``vbmsweep.LOOP_KERNEL_FLAG``) only when the loop holds no scatter."""
    hit = event[:, None] & (n_written[:, None] == jnp.arange(buf.shape[1], dtype=jnp.int32))
    return jnp.where(hit, value.astype(buf.dtype)[:, None], buf)


def record_cycle(cy: CycleCarry, ev: CycleEvents) -> CycleCarry:
    """Fold a batch's events of one sample into the cycle tracking (batch arrays)."""
    first = ev.alpha & jnp.isnan(cy.alpha_e)
    ref = jnp.where(first, jnp.abs(ev.e), cy.ref_3a)
    peak_abs = jnp.abs(ev.exc_end_peak)
    counts = ev.exc_end_counts_3a
    growth_3a = jnp.where(counts, jnp.maximum(cy.growth_3a, peak_abs - ref), cy.growth_3a)
    ref = jnp.where(counts, peak_abs, ref)
    slot4 = (cy.n_peaks % 4)[:, None] == jnp.arange(4, dtype=jnp.int32)
    f_abs = jnp.abs(ev.f_net)
    pos = ev.e > 0
    prev = jnp.where(pos, cy.exit_prev_pos, cy.exit_prev_neg)
    growth_3b = jnp.where(ev.exit & jnp.isfinite(prev), jnp.maximum(cy.growth_3b, f_abs - prev), cy.growth_3b)
    return cy._replace(
        alpha_e=jnp.where(first, ev.e, cy.alpha_e), alpha_f=jnp.where(first, ev.f_net, cy.alpha_f),
        ref_3a=ref, growth_3a=growth_3a,
        peaks=_write_slot(cy.peaks, cy.n_peaks, ev.exc_end, ev.exc_end_peak),
        n_peaks=cy.n_peaks + ev.exc_end.astype(jnp.int32),
        last4=jnp.where(ev.exc_end[:, None] & slot4, peak_abs[:, None], cy.last4),
        exits=_write_slot(cy.exits, cy.n_exits, ev.exit, f_abs), n_exits=cy.n_exits + ev.exit.astype(jnp.int32),
        exit_prev_pos=jnp.where(ev.exit & pos, f_abs, cy.exit_prev_pos),
        exit_prev_neg=jnp.where(ev.exit & ~pos, f_abs, cy.exit_prev_neg),
        growth_3b=growth_3b,
    )


def finalize_cycle(cy: CycleCarry) -> dict[str, Any]:
    """Named per-cycle metrics (one run): the excursion in progress counts towards 3(a)."""
    open_counts = (cy.exc_sign != 0) & cy.exc_after_alpha & (cy.exc_sign == jnp.sign(cy.alpha_e))
    g3a = jnp.where(open_counts, jnp.maximum(cy.growth_3a, jnp.abs(cy.exc_peak) - cy.ref_3a), cy.growth_3a)
    nan = jnp.nan
    return {
        "alpha_e_m": cy.alpha_e,
        "alpha_f_net_n": cy.alpha_f,
        "peak_errors_m": cy.peaks,
        "growth_3a_m": jnp.where(jnp.isfinite(g3a), g3a, nan),
        "exit_f_net_n": cy.exits,
        "growth_3b_n": jnp.where(jnp.isfinite(cy.growth_3b), cy.growth_3b, nan),
        "eta_measured_n_per_s": jnp.where(jnp.isfinite(cy.eta_min), cy.eta_min, nan),
        "z_deepest_m": cy.z_deepest,
        "limit_cycle_m": jnp.where(cy.n_peaks >= 4, jnp.mean(cy.last4), nan),
    }


def update(m: MetricsCarry, *, live, ts_s, u_prev_v, u_v, e_next_m, t_next_s,
           in_cycle_window, diverged_now, power_w, work_out_j, work_in_j, eta, brake_release_j) -> MetricsCarry:
    """Fold one control period into the accumulator (nothing changes where ``live`` is False).

    ``e_next_m`` is E at the period's end; ``diverged_now`` says the end state left the envelope;
    ``work_out_j``/``work_in_j`` the period's hydraulic work each way, ``eta`` the drive efficiency.
    The per-sample events (the alpha buffer, the cycle points) are :func:`track_cycle`'s and
    :func:`record_events`'s."""
    abs_next = jnp.abs(e_next_m)
    on = (u_v != 0)
    release = live & (u_prev_v == 0) & on
    regen = jnp.maximum(jnp.minimum(jnp.maximum(-power_w, 0.0) * ts_s, eta * work_in_j), 0.0)
    drawn = jnp.where(live, jnp.maximum(power_w, 0.0) * ts_s, 0.0)
    released = jnp.where(release, brake_release_j, 0.0)
    return MetricsCarry(
        diverged_at_s=jnp.where(live & diverged_now, t_next_s, m.diverged_at_s),
        sum_e2=m.sum_e2 + jnp.where(live, e_next_m * e_next_m, 0.0),
        max_abs_e=jnp.where(live, jnp.maximum(m.max_abs_e, abs_next), m.max_abs_e),
        cycle_max_abs_e=jnp.where(live & in_cycle_window, jnp.maximum(m.cycle_max_abs_e, abs_next),
                                  m.cycle_max_abs_e),
        alpha=m.alpha,
        n_alpha=m.n_alpha,
        on_time_s=m.on_time_s + jnp.where(live & on, ts_s, 0.0),
        brake_releases=m.brake_releases + release.astype(jnp.int32),
        switch_count=m.switch_count + (live & (u_prev_v != u_v)).astype(jnp.int32),
        volt_seconds=m.volt_seconds + jnp.where(live, jnp.abs(u_v) * ts_s, 0.0),
        energy_j=m.energy_j + drawn + released,  # summed in this order: the rows' last bits depend on it
        regen_j=m.regen_j + jnp.where(live, regen, 0.0),
        hydraulic_work_out_j=m.hydraulic_work_out_j + jnp.where(live, work_out_j, 0.0),
        hydraulic_work_in_j=m.hydraulic_work_in_j + jnp.where(live, work_in_j, 0.0),
        cycle_energy_j=m.cycle_energy_j + jnp.where(in_cycle_window, drawn + released, 0.0),
        cy=m.cy,
    )


def record_events(m: MetricsCarry, ev: CycleEvents) -> MetricsCarry:
    """Fold one sample's rare events of a batch into ``m``: |E| of a region-2 exit with |E| > a into
    the ``alpha_errors_m`` buffer, and the cycle points.  The integrator calls this only on samples
    where some run of the batch has an event (writing the buffers every step would cost about 30 %
    of the loop)."""
    return m._replace(alpha=_write_slot(m.alpha, m.n_alpha, ev.alpha, jnp.abs(ev.e)),
                      n_alpha=m.n_alpha + ev.alpha.astype(jnp.int32),
                      cy=record_cycle(m.cy, ev))


def any_event(ev: CycleEvents):
    """True where a sample has something for :func:`record_events`."""
    return ev.alpha | ev.exc_end | ev.exit


def record_batch_events(m: MetricsCarry, ev: CycleEvents) -> MetricsCarry:
    """:func:`record_events` of a batch, under a ``lax.cond``: skipped on the (most) samples where
    no run of the batch has an event."""
    return lax.cond(jnp.any(any_event(ev)), lambda m: record_events(m, ev), lambda m: m, m)


def diverged(m: MetricsCarry):
    """True where the run has left the envelope."""
    return m.diverged_at_s >= 0


def finalize(m: MetricsCarry, final_e_m, horizon_s, ts_s) -> dict[str, Any]:
    """Named metrics from the accumulator, the final (or frozen) error and the run's horizon."""
    div = diverged(m)
    n = jnp.round(jnp.where(div, m.diverged_at_s, horizon_s) / ts_s)
    n = jnp.maximum(n, 1.0).astype(m.sum_e2.dtype)
    cycle = jnp.where(div, jnp.maximum(m.cycle_max_abs_e, jnp.abs(final_e_m)), m.cycle_max_abs_e)
    # the window's periods: those ending at k ts with 0.75 horizon <= k ts <= horizon (in_cycle_window)
    n_run = jnp.round(horizon_s / ts_s)
    k0 = jnp.ceil((0.75 * horizon_s - 1e-9 * horizon_s) / ts_s)
    window_s = jnp.maximum(n_run - k0 + 1.0, 1.0) * ts_s
    return {
        "diverged": div,
        "diverged_at_s": jnp.where(div, m.diverged_at_s, jnp.nan),
        "final_error_m": final_e_m,
        "max_abs_error_m": m.max_abs_e,
        "rms_error_m": jnp.sqrt(m.sum_e2 / n),
        "cycle_amplitude_m": cycle,
        "alpha_errors_m": m.alpha,
        "on_time_s": m.on_time_s,
        "brake_releases": m.brake_releases,
        "switch_count": m.switch_count,
        "volt_seconds": m.volt_seconds,
        "energy_j": m.energy_j,
        "regen_j": m.regen_j,
        "hydraulic_work_out_j": m.hydraulic_work_out_j,
        "hydraulic_work_in_j": m.hydraulic_work_in_j,
        "hydraulic_work_j": m.hydraulic_work_out_j + m.hydraulic_work_in_j,
        "energy_per_hour_j": jnp.where(div, jnp.nan, m.cycle_energy_j * (3600.0 / window_s)),
        **finalize_cycle(m.cy),
    }
