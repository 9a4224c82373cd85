"""Sampled controllers: ``step(obs, ctrl_state, params) -> (u_v, ctrl_state)``.

A controller is a :class:`Controller` (hashable, static under ``jit``): ``init`` makes the state
carried through the time loop, ``step`` maps a sample's observation to the held voltage.  Adding a
control law is one new ``Controller`` value; the integrator does not change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from .params import RunParams


class Observation(NamedTuple):
    """What the controller sees at a sample instant (SI units)."""

    t_s: Any
    z_m: Any
    v_mps: Any
    f_vbm_n: Any
    f_net_n: Any
    e_m: Any  # E = Z_ref - Z


@dataclass(frozen=True)
class Controller:
    """A sampled control law.  ``name`` identifies it in datasets."""

    name: str
    init: Callable[[RunParams], Any]
    step: Callable[[Observation, Any, RunParams], tuple[Any, Any]]


def vsc_region(obs: Observation, p: RunParams):
    """Region code of Table 1 for each sample: 0 = 1c, 1 = 2a, 2 = 1a, 3 = 1b, 4 = 2b."""
    e, fn, a, b = obs.e_m, obs.f_net_n, p.a_m, p.b_n
    return jnp.where(
        e > a,
        jnp.where(fn >= -b, 1, 2),
        jnp.where(e < -a, jnp.where(fn <= b, 4, 3), 0),
    )


def vsc_voltage(obs: Observation, p: RunParams):
    """VSC control action of Table 1 / eq. 3: U = -U_switch*sign(E) in regions 2, else 0 [V].

    Region 2a (E > a, F_net >= -b): U = -U_switch (sink); 2b (E < -a, F_net <= b): U = +U_switch
    (rise); 1a, 1b, 1c: U = 0 (brake on)."""
    e, fn, a, b = obs.e_m, obs.f_net_n, p.a_m, p.b_n
    sink = (e > a) & (fn >= -b)
    rise = (e < -a) & (fn <= b)
    zero = jnp.zeros_like(e)
    return jnp.where(sink, -p.u_switch_v + zero, jnp.where(rise, p.u_switch_v + zero, zero))


def _vsc_init(p: RunParams):
    return ()


def _vsc_step(obs: Observation, state, p: RunParams):
    return vsc_voltage(obs, p), state


VSC = Controller("vsc", _vsc_init, _vsc_step)
"""The variable-structure controller of the paper (§3, Table 1); memoryless."""

CONTROLLERS = {VSC.name: VSC}
