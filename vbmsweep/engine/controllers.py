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


def pid_voltage(obs: Observation, integral_m_s, p: RunParams):
    """PID-based baseline: ``(U, integral')``.

    ``U_raw = -(kp E + ki int E dt + kd dE/dt + kf F_net)`` with dE/dt = -V (derivative on the
    measurement, no kick on reference steps) and the sign of Table 1 (E > 0 needs U < 0 to sink;
    kf > 0 is the F_net-feedback variant).  U is saturated at the battery voltage; the integrator
    is frozen while saturated in the direction of the error (conditional-integration anti-windup)
    and inside the dead band.  The brake is engaged (U = 0) while |U| < pid_u_min_v or |E| < a."""
    e = obs.e_m
    raw = -(p.pid_kp * e + p.pid_ki * integral_m_s + p.pid_kd * (-obs.v_mps) + p.pid_kf * obs.f_net_n)
    u_sat = jnp.clip(raw, -p.battery_v, p.battery_v)
    saturated_same_way = (raw != u_sat) & (jnp.sign(raw) == -jnp.sign(e))
    in_band = jnp.abs(e) < p.a_m
    integral_next = jnp.where(saturated_same_way | in_band, integral_m_s, integral_m_s + e * p.ts_s)
    brake = (jnp.abs(u_sat) < p.pid_u_min_v) | in_band
    return jnp.where(brake, jnp.zeros_like(u_sat), u_sat), integral_next


def _pid_init(p: RunParams):
    return jnp.zeros_like(p.K2)


def _pid_step(obs: Observation, integral, p: RunParams):
    return pid_voltage(obs, integral, p)


PID = Controller("pid", _pid_init, _pid_step)
"""PID-based baseline (with optional F_net feedback through ``pid_kf``)."""


def _switch_step(obs: Observation, integral, p: RunParams):
    u_pid, integral_next = pid_voltage(obs, integral, p)
    use_pid = p.controller_id > 0.5
    return jnp.where(use_pid, u_pid, vsc_voltage(obs, p)), jnp.where(use_pid, integral_next, integral)


SWITCH = Controller("switch", _pid_init, _switch_step)
"""Both laws, chosen per run by the traced ``controller_id`` (0 VSC, 1 PID): a sweep axis."""

CONTROLLER_IDS = {"vsc": 0, "pid": 1}


def for_batch(controller_id) -> Controller:
    """The cheapest controller that serves a batch's ``controller_id`` values."""
    import numpy as np

    ids = np.unique(np.asarray(controller_id))
    if ids.size == 1:
        return VSC if ids[0] == 0 else PID
    return SWITCH
