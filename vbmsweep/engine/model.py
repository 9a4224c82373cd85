"""Plant right-hand side per brake mode and the exact per-period step of each linear mode.

State x = (Z, V, F) (docs/MODEL.md; paper eqs. 1, 4, 22-25):

    F_net = F + F_dist - psi*rho*g*Z
    dZ/dt = V
    dV/dt = -V/T2 - K2/(T2*rho*g) * F_net
    dF/dt = rho*g*K1*A * (U - (kz/ku)*Z)   brake released (U != 0, not at a volume stop)
    dF/dt = 0                              brake engaged (U = 0) or piston at a stop
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from .params import PlantState, RunParams, f_vbm_limit_n, rho_g


def net_force_n(state: PlantState, f_dist_n, p: RunParams):
    """Net upward force F_net = F + F_dist - psi*rho*g*Z [N] (eq. 1/22)."""
    return state.f_vbm_n + f_dist_n - p.psi * rho_g(p) * state.z_m


def piston_rate_n_per_s(state: PlantState, u_v, p: RunParams):
    """dF/dt with the brake released: rho*g*K1*A*(U - (kz/ku)*Z) [N/s] (eq. 25, i = 2)."""
    return rho_g(p) * p.K1 * p.A_m2 * (u_v - p.kz_ku * state.z_m)


def actuator_released(state: PlantState, u_v, p: RunParams):
    """True where the piston moves during the coming period: U != 0 (brake released) and the
    piston is not pressed against a volume stop in the direction it would move."""
    rate = piston_rate_n_per_s(state, u_v, p)
    f_lim = f_vbm_limit_n(p)
    blocked = ((state.f_vbm_n >= f_lim) & (rate > 0)) | ((state.f_vbm_n <= -f_lim) & (rate < 0))
    return (u_v != 0) & ~blocked


def rhs(state: PlantState, u_v, f_dist_n, released, p: RunParams) -> PlantState:
    """Time derivative of the plant state for a held U and a given brake mode."""
    f_net = net_force_n(state, f_dist_n, p)
    dz = state.v_mps
    dv = -state.v_mps / p.T2_s - p.K2 / (p.T2_s * rho_g(p)) * f_net
    df = jnp.where(released, piston_rate_n_per_s(state, u_v, p), jnp.zeros_like(state.f_vbm_n))
    return PlantState(dz, dv, df)


def clip_to_stops(state: PlantState, p: RunParams) -> PlantState:
    """Project F onto the VBM volume stops |F| <= rho*g*vbm_volume_m3."""
    f_lim = f_vbm_limit_n(p)
    return state._replace(f_vbm_n=jnp.clip(state.f_vbm_n, -f_lim, f_lim))


def mode_matrices(p: RunParams, released: bool):
    """Continuous-time (A, B) of one brake mode: dx/dt = A x + B [U, F_dist], x = (Z, V, F)."""
    rg = rho_g(p)
    k = p.K2 / (p.T2_s * rg)
    zero = jnp.zeros_like(p.K2)
    one_if = 1.0 if released else 0.0
    kf = one_if * rg * p.K1 * p.A_m2
    a = jnp.stack([
        jnp.stack([zero, zero + 1.0, zero]),
        jnp.stack([k * p.psi * rg, -1.0 / p.T2_s, -k]),
        jnp.stack([-kf * p.kz_ku, zero, zero]),
    ])
    b = jnp.stack([
        jnp.stack([zero, zero]),
        jnp.stack([zero, -k]),
        jnp.stack([kf + zero, zero]),
    ])
    return a, b


def small_matmul(a, b):
    """a @ b of small matrices written as n broadcast multiply-adds, summed over k in order.  The
    matrix axes come first, any batch axes after them: (r, n, ...) @ (n, c, ...) -> (r, c, ...).
    On a batch of runs with the run axis last (:func:`vbmsweep.engine.leap_step.leap_tables`) every
    multiply-add is elementwise over contiguous runs and vectorises; vmapped over runs it sees one
    matrix and does the same arithmetic.  A batched dot of 3x3 or 5x5 matrices runs one small
    product at a time on the CPU, about three times slower than these multiply-adds
    (docs/engine.md); computing only the top rows (:func:`expm_minus_identity_top`) saves
    more."""
    out = a[:, 0, None] * b[None, 0, :]
    for k in range(1, a.shape[1]):
        out = out + a[:, k, None] * b[None, k, :]
    return out


def eye_like(a):
    """The identity of ``a``'s (leading) matrix axes, broadcastable over its batch axes."""
    return jnp.eye(a.shape[0], dtype=a.dtype).reshape(a.shape[:2] + (1,) * (a.ndim - 2))


EXPM_TAYLOR_DEGREE = 18
EXPM_MAX_SQUARINGS = 64


def _scaled(a):
    """The scaling of :func:`expm`: ``(a / 2^s, s)`` with ||a / 2^s||_1 <= 1/2 (2^-s is exact)."""
    norm = jnp.max(jnp.sum(jnp.abs(a), axis=0), axis=0)
    s = jnp.clip(jnp.ceil(jnp.log2(norm / 0.5)), 0, EXPM_MAX_SQUARINGS)
    s = jnp.where(jnp.isfinite(s), s, EXPM_MAX_SQUARINGS).astype(jnp.int32)
    return a * jnp.exp2(-s.astype(a.dtype)), s


def _taylor_tail(x, eye=None, times=small_matmul):
    """I + x/2! + x^2/3! + ... (degree EXPM_TAYLOR_DEGREE - 1), so exp(x) = I + x @ this; with
    ``eye`` and ``times`` (the identity's and the product's top rows), the tail's top rows."""
    eye = eye_like(x) if eye is None else eye
    p = eye
    for k in range(EXPM_TAYLOR_DEGREE, 1, -1):
        p = eye + times(x, p) / k
    return p


def _square_s_times(p, s, step):
    # s squarings, each matrix stopping at its own count (as JAX batches a vmapped while loop: up to
    # the batch's largest s under a select), not a fixed EXPM_MAX_SQUARINGS for every matrix
    def body(ip):
        return ip[0] + 1, jnp.where(ip[0] < s, step(ip[1]), ip[1])

    return lax.while_loop(lambda ip: ip[0] < jnp.max(s), body, (jnp.zeros((), jnp.int32), p))[1]


def expm(a):
    """exp(a) of small square matrices (matrix axes first, any batch axes after them): scaling and
    squaring with a degree-18 Taylor polynomial.

    Written in array arithmetic on purpose: ``jax.scipy.linalg.expm`` solves with LAPACK's getrf,
    and a vmapped batch of those (one plant per run, a few thousand runs) splits over XLA's CPU
    thread pool from inside that pool and deadlocks there (jaxlib 0.10.2, 2 threads: every thread
    waits in ParallelBatchMap).  With ||a / 2^s||_1 <= 1/2 the truncation error is below
    0.5^19/19! ~ 2e-23 relative, so the result is exp(a) to rounding (tests/test_engine.py checks
    it against scipy).  The squarings are a while loop (each matrix stops at its own count), so
    expm is not reverse-mode differentiable; nothing in vbmsweep differentiates it."""
    x, s = _scaled(a)
    return _square_s_times(eye_like(a) + small_matmul(x, _taylor_tail(x)), s, lambda p: small_matmul(p, p))


def expm_minus_identity(a):
    """exp(a) - I, without forming exp(a) (which would round its entries near 1 and lose the small
    ones): the same scaling and Taylor polynomial less its constant term, squared as
    D(2x) = D(x)^2 + 2 D(x) (:func:`expm_minus_identity_top` with no b columns)."""
    return expm_minus_identity_top(a, a[:, :0])


def _augmented(p: RunParams, released: bool, dt_s):
    """[[A, B], [0, 0]] * dt of one mode: its exponential is [[Phi, Gamma], [0, I]]."""
    a, b = mode_matrices(p, released)
    aug = jnp.zeros((5, 5) + a.shape[2:], dtype=a.dtype)
    return aug.at[:3, :3].set(a).at[:3, 3:].set(b) * dt_s


def exact_step_matrices(p: RunParams, released: bool, dt_s):
    """Exact zero-order-hold discretisation over ``dt_s`` of one linear mode.

    Returns ``(Phi, Gamma)`` with x(t+dt) = Phi x(t) + Gamma [U, F_dist] for U and F_dist held
    constant over the period, from the matrix exponential of the augmented system."""
    e = expm(_augmented(p, released, dt_s))
    return e[:3, :3], e[:3, 3:]


def exact_step_displacement(p: RunParams, released: bool, dt_s):
    """The same discretisation as its displacement: ``(Phi - I, Gamma)`` with
    x(t+dt) = x(t) + ((Phi - I) x(t) + Gamma [U, F_dist]), from :func:`expm_minus_identity`.

    This is the form the engines step with.  Phi's diagonal is 1 + O(ts/T2, K2 psi ts^2), and a
    float64 Phi holds that 1 + delta to 1.1e-16 absolute: up to 1.4e-5 relative in the smallest delta
    (ts = 0.01 s; tests/test_leap.py), the same error in every period, which the unstable brake mode
    (psi > 0) accumulates over a run.  Phi - I holds every entry to its own rounding, and its
    final_error_m against a long-double reference (benchmarks/LEAP_XREF.md) is about a hundred
    times smaller than Phi's (docs/engine.md)."""
    a, b = mode_matrices(p, released)
    d = expm_minus_identity_top(a * dt_s, b * dt_s)
    return d[:, :3], d[:, 3:]


def expm_minus_identity_top(a, b):
    """The top rows [exp(M) - I]_(1..n) = [Phi - I, Gamma] of M = [[a, b], [0, 0]] (a: n x n,
    b: n x m; matrix axes first): the scaling, Taylor tail and squarings of :func:`expm_minus_identity`
    on M, whose zero rows stay zero in every product, so only the top rows are computed (45
    multiply-adds a product for the 5 x 5 augmented step matrix, not 125).  The terms dropped are
    products with those zeros, so the sums keep their order and terms."""
    n = a.shape[0]
    top = jnp.concatenate([a, b], axis=1)
    x, s = _scaled(top)  # M's column sums are top's: its other rows are zero

    def times(d, p):  # the top rows of [[d_a, d_b], [0, 0]] @ [[p_a, p_b], [0, I]]
        return small_matmul(d[:, :n], p).at[:, n:].add(d[:, n:])

    eye = jnp.zeros_like(x).at[:, :n].set(eye_like(a))
    d = times(x, _taylor_tail(x, eye, times))  # the tail's other rows: [0, I]
    # D(2x) = D^2 + 2 D, D's other rows zero
    return _square_s_times(d, s, lambda d: small_matmul(d[:, :n], d) + 2.0 * d)
