"""On-the-fly run metrics: an accumulator carried through the time loop, then finalised.

Metric names (SI) are an interface that datasets and scripts rely on:

``diverged`` (bool), ``diverged_at_s`` (NaN if not diverged), ``final_error_m`` (signed
E = Z_ref - Z at the end, or at divergence), ``max_abs_error_m``, ``rms_error_m`` (over the sample
instants up to the end or divergence), ``cycle_amplitude_m`` (max |E| over the last quarter of the
horizon; for a run diverged before that window, |E| at divergence), ``alpha_errors_m`` (|E| at the
first ``N_ALPHA`` instants where U returns to 0 from region 2 while |E| > a; NaN-padded),
``on_time_s``, ``brake_releases`` (changes of U from 0 to non-zero), ``switch_count`` (changes of
U), ``volt_seconds`` (integral of |U| dt), ``energy_j`` (electrical energy drawn from the battery),
``regen_j`` (energy the pressure pushes back into the driver, not counted in ``energy_j``),
``hydraulic_work_j`` (integral of p |dV| = rho g Z |dV|).

Energy model (an assumption, see RELATED.md): a DC motor consistent with the reduced model.  The
piston speed K1 (U - (kz/ku) Z) means (kz/ku) Z is the voltage dropped across the winding by the
pressure-load current, so while the piston moves the current is ``i = i0 sign(U) + (kz/ku) Z / R``
and the power ``P = U i``.  A motor held against a volume stop is stalled: ``P = U^2 / R``.  With
the brake on no power is drawn.  When sinking (U < 0) the pressure drives the motor and ``P`` can
be negative (regeneration): the driver does not recover it, so ``energy_j`` integrates ``max(P, 0)``
and ``regen_j`` reports ``max(-P, 0)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

N_ALPHA = 8

METRIC_NAMES = (
    "diverged", "diverged_at_s", "final_error_m", "max_abs_error_m", "rms_error_m",
    "cycle_amplitude_m", "alpha_errors_m", "on_time_s", "brake_releases", "switch_count",
    "volt_seconds", "energy_j", "regen_j", "hydraulic_work_j",
)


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
    hydraulic_work_j: Any


def init(e0_m) -> MetricsCarry:
    """Accumulator at t = 0 (the start error counts towards max |E|)."""
    z = jnp.zeros_like(e0_m)
    i = jnp.zeros(jnp.shape(e0_m), dtype=jnp.int32)
    return MetricsCarry(
        diverged_at_s=z - 1.0,
        sum_e2=z, max_abs_e=jnp.abs(e0_m), cycle_max_abs_e=z,
        alpha=jnp.full(jnp.shape(e0_m) + (N_ALPHA,), jnp.nan, dtype=z.dtype), n_alpha=i,
        on_time_s=z, brake_releases=i, switch_count=i, volt_seconds=z, energy_j=z, regen_j=z,
        hydraulic_work_j=z,
    )


def motor_power_w(u_v, z_m, moving, p):
    """Electrical power P = U i of the motor model [W] (module docstring); 0 with U = 0."""
    i_moving = p.motor_i0_a * jnp.sign(u_v) + p.kz_ku * z_m / p.motor_r_ohm
    return jnp.where(moving, u_v * i_moving, u_v * u_v / p.motor_r_ohm)


def update(m: MetricsCarry, *, live, ts_s, u_prev_v, u_v, e_sample_m, a_m, e_next_m, t_next_s,
           in_cycle_window, diverged_now, power_w, hydraulic_w) -> MetricsCarry:
    """Fold one control period into the accumulator (nothing changes where ``live`` is False).

    ``e_sample_m`` is E at the period's sample instant (when U was decided), ``e_next_m`` E at its
    end; ``diverged_now`` says the end state left the envelope.  Returns ``(m, alpha_event)``: the
    alpha buffer is left to :func:`record_alpha`, which the integrator calls only on steps where
    some run of the batch has an alpha event (writing it every step costs ~30 % of the loop)."""
    abs_next = jnp.abs(e_next_m)
    alpha_event = live & (u_prev_v != 0) & (u_v == 0) & (jnp.abs(e_sample_m) > a_m)
    on = (u_v != 0)
    return MetricsCarry(
        diverged_at_s=jnp.where(live & diverged_now, t_next_s, m.diverged_at_s),
        sum_e2=m.sum_e2 + jnp.where(live, e_next_m * e_next_m, 0.0),
        max_abs_e=jnp.where(live, jnp.maximum(m.max_abs_e, abs_next), m.max_abs_e),
        cycle_max_abs_e=jnp.where(live & in_cycle_window, jnp.maximum(m.cycle_max_abs_e, abs_next),
                                  m.cycle_max_abs_e),
        alpha=m.alpha,
        n_alpha=m.n_alpha,
        on_time_s=m.on_time_s + jnp.where(live & on, ts_s, 0.0),
        brake_releases=m.brake_releases + (live & (u_prev_v == 0) & on).astype(jnp.int32),
        switch_count=m.switch_count + (live & (u_prev_v != u_v)).astype(jnp.int32),
        volt_seconds=m.volt_seconds + jnp.where(live, jnp.abs(u_v) * ts_s, 0.0),
        energy_j=m.energy_j + jnp.where(live, jnp.maximum(power_w, 0.0) * ts_s, 0.0),
        regen_j=m.regen_j + jnp.where(live, jnp.maximum(-power_w, 0.0) * ts_s, 0.0),
        hydraulic_work_j=m.hydraulic_work_j + jnp.where(live, hydraulic_w, 0.0),
    ), alpha_event


def record_alpha(alpha, n_alpha, event, abs_e_m):
    """Write |E| into the next free alpha slot of each run with an event (batch arrays:
    ``alpha`` (N, N_ALPHA), the others (N,)); returns ``(alpha, n_alpha)``."""
    n = alpha.shape[0]
    # one scattered value per run (dropped where there is no event) instead of a select over all slots
    idx = jnp.where(event, jnp.arange(n, dtype=jnp.int32) * N_ALPHA + n_alpha, n * N_ALPHA)
    flat = alpha.reshape(-1).at[idx].set(abs_e_m.astype(alpha.dtype), mode="drop")
    return flat.reshape(n, N_ALPHA), n_alpha + event.astype(jnp.int32)


def diverged(m: MetricsCarry):
    """True where the run has left the envelope."""
    return m.diverged_at_s >= 0


def finalize(m: MetricsCarry, final_e_m, horizon_s, ts_s) -> dict[str, Any]:
    """Named metrics from the accumulator, the final (or frozen) error and the run's horizon."""
    div = diverged(m)
    n = jnp.round(jnp.where(div, m.diverged_at_s, horizon_s) / ts_s)
    n = jnp.maximum(n, 1.0).astype(m.sum_e2.dtype)
    cycle = jnp.where(div, jnp.maximum(m.cycle_max_abs_e, jnp.abs(final_e_m)), m.cycle_max_abs_e)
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
        "hydraulic_work_j": m.hydraulic_work_j,
    }
