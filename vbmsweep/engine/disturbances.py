"""External disturbance F_dist(t) [N] as a pure function of time and the run's parameters.

A run's disturbance is the sum of the terms below; a scenario is a choice of their parameters
(zero amplitude switches a term off).  Which terms are present is static (``DisturbanceTerms``) so
that a batch without waves does not pay for a sine at every step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .params import RunParams


class DisturbanceTerms(NamedTuple):
    """Static flags: which time-varying terms the compiled program evaluates."""

    steps: bool = False
    sine: bool = False
    ramp: bool = False

    @staticmethod
    def of(p: RunParams) -> "DisturbanceTerms":
        """The terms with a non-zero amplitude anywhere in the (numpy) batch ``p``."""
        return DisturbanceTerms(
            steps=bool(np.any(np.asarray(p.step_n) != 0)),
            sine=bool(np.any(np.asarray(p.sine_amp_n) != 0)),
            ramp=bool(np.any(np.asarray(p.ramp_delta_n) != 0)),
        )


def f_dist_n(t_s, p: RunParams, terms: DisturbanceTerms):
    """F_dist(t) [N]: constant + load steps + wave + ramp (upward positive).

    - constant ``f_dist_n`` (the paper's assumption, §4);
    - load steps: ``step_n[i]`` added from ``step_times_s[i]`` on (sparse changes, paper §4.1);
    - wave: ``sine_amp_n * sin(2 pi t / sine_period_s + sine_phase_rad)``;
    - ramp: ``ramp_delta_n`` reached linearly between ``ramp_start_s`` and ``ramp_end_s``
      (a salinity change)."""
    f = p.f_dist_n + jnp.zeros_like(t_s)
    if terms.steps:
        on = (t_s[..., None] >= p.step_times_s).astype(f.dtype)
        f = f + jnp.sum(p.step_n * on, axis=-1)
    if terms.sine:
        f = f + p.sine_amp_n * jnp.sin(2.0 * jnp.pi * t_s / p.sine_period_s + p.sine_phase_rad)
    if terms.ramp:
        frac = jnp.clip((t_s - p.ramp_start_s) / (p.ramp_end_s - p.ramp_start_s), 0.0, 1.0)
        f = f + p.ramp_delta_n * frac
    return f
