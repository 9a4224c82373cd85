"""Disturbance observer and depth sensor (the same authors' vehicle runs the VSC on estimated F_net).

A discrete Luenberger observer in current-estimator form on x = (Z, V, F_dist), with F known from
the piston position and a constant-disturbance model.  Prediction over a period uses the plant's
own exact mode step (with the observer's model psi = ``obs_psi_scale`` * psi and F_dist = d_hat);
correction uses the sampled depth measurement ``y``.  The gain L places the eigenvalues of the
brake-mode error matrix (I - L C) A_d at exp(-p_i ts) (Ackermann's formula), so with the brake on
and the model right the estimation error obeys e_{k+1} = (I - L C) A_d e_k exactly.  A wrong psi
shows up as a depth-proportional bias of F_dist_hat: (psi_model - psi) rho g Z at rest.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .model import exact_step_matrices
from .params import RunParams, rho_g


class ObserverState(NamedTuple):
    """Predicted estimate at the next sample (before its correction)."""

    z_m: Any
    v_mps: Any
    f_dist_n: Any


def model_params(p: RunParams) -> RunParams:
    """The observer's plant model: psi scaled by ``obs_psi_scale``."""
    return p._replace(psi=p.psi * p.obs_psi_scale)


def augmented_brake_matrix(p: RunParams):
    """A_d of (Z, V, F_dist) over one period with the brake on (F held), from the exact step."""
    phi, gam = exact_step_matrices(model_params(p), False, p.ts_s)
    zero = jnp.zeros_like(p.K2)
    return jnp.stack([
        jnp.stack([phi[0, 0], phi[0, 1], gam[0, 1]]),
        jnp.stack([phi[1, 0], phi[1, 1], gam[1, 1]]),
        jnp.stack([zero, zero, zero + 1.0]),
    ])


def gain(p: RunParams):
    """L (3,) such that eig((I - L C) A_d) = exp(-p_i ts), C = [1, 0, 0] (Ackermann, for the pair
    (A_d, C A_d))."""
    a = augmented_brake_matrix(p)
    c = jnp.array([1.0, 0.0, 0.0], dtype=a.dtype)
    h = c @ a
    obs = jnp.stack([h, h @ a, h @ a @ a])
    zs = jnp.exp(-jnp.stack([p.obs_p1_rad_s, p.obs_p2_rad_s, p.obs_p3_rad_s]) * p.ts_s)
    eye = jnp.eye(3, dtype=a.dtype)
    phi_a = (a - zs[0] * eye) @ (a - zs[1] * eye) @ (a - zs[2] * eye)
    # obs x = e3 solved as x = (h x hA) / (hA^2 . (h x hA)): no LAPACK call (model.expm says why)
    w = jnp.cross(obs[0], obs[1])
    return phi_a @ (w / jnp.dot(obs[2], w))


def measure_depth_m(z_m, k, p: RunParams, noise: bool, quant: bool):
    """The sampled depth sensor: Z + N(0, sigma^2) (seeded by noise_seed and the sample index),
    rounded to ``depth_quant_m``."""
    y = z_m
    if noise:
        key = jax.random.fold_in(jax.random.PRNGKey(p.noise_seed.astype(jnp.uint32)), k)
        y = y + p.depth_noise_m * jax.random.normal(key, dtype=z_m.dtype)
    if quant:
        q = jnp.where(p.depth_quant_m > 0, p.depth_quant_m, 1.0)
        y = jnp.where(p.depth_quant_m > 0, jnp.round(y / q) * q, y)
    return y


def correct(pred: ObserverState, y_m, l_gain) -> ObserverState:
    """Current estimate from the prediction and the measurement."""
    nu = y_m - pred.z_m
    return ObserverState(pred.z_m + l_gain[0] * nu, pred.v_mps + l_gain[1] * nu, pred.f_dist_n + l_gain[2] * nu)


def predict(est: ObserverState, f_vbm_n, u_v, released, p: RunParams, mats) -> ObserverState:
    """Advance the estimate one period with the plant's exact mode step (F_dist_hat held)."""
    (phi1, gam1), (phi0, gam0) = mats
    xs = (est.z_m, est.v_mps, f_vbm_n)
    rows = []
    for i in range(2):
        r1 = sum(phi1[i, j] * xs[j] for j in range(3)) + gam1[i, 0] * u_v + gam1[i, 1] * est.f_dist_n
        r0 = sum(phi0[i, j] * xs[j] for j in range(3)) + gam0[i, 1] * est.f_dist_n
        rows.append(jnp.where(released, r1, r0))
    return ObserverState(rows[0], rows[1], est.f_dist_n)


def net_force_hat_n(est: ObserverState, f_vbm_n, p: RunParams):
    """F_net as the controller estimates it: F + F_dist_hat - psi_model rho g Z_hat."""
    return f_vbm_n + est.f_dist_n - p.psi * p.obs_psi_scale * rho_g(p) * est.z_m


def observer_mats(p: RunParams):
    """Both modes' exact step matrices of the observer's model."""
    q = model_params(p)
    return (exact_step_matrices(q, True, p.ts_s), exact_step_matrices(q, False, p.ts_s))
