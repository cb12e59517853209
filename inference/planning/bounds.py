"""Value bounds: the fast informed upper bound, sawtooth interpolation, and the helpers behind
the paper's Theorems 1-2 (random instances, alpha boxes around T, the simulation-lemma bound).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from inference.planning.trees import _arrays, _check_convention
from models.pomdp import POMDP


# ---------------------------------------------------------------------------------------------
# Upper bounds on the optimal value
# ---------------------------------------------------------------------------------------------
@partial(jax.jit, static_argnames=("horizon",))
def _fib_q(T, E3, R, discount, horizon):
    """Fast informed bound Q-functions `[H, S, A]` (index k-1 = k steps to go)."""

    def step(Q, _):
        # M[a, o, s, a'] = sum_s' T(s'|s,a) E(o|s',a) Q(s', a')
        M = jnp.einsum("ast,ato,tb->aosb", T, E3, Q)
        Qn = R + discount * M.max(axis=-1).sum(axis=1).T
        return Qn, Qn

    _, Qs = jax.lax.scan(step, R, None, length=horizon - 1)
    return jnp.concatenate([R[None], Qs], axis=0)


def fast_informed_bound(pomdp: POMDP, horizon: int, *, discount: float = 1.0,
                        convention: str = "observe_first") -> float:
    """Hauskrecht's fast informed bound on the optimal H-step value at b0 (an upper bound)."""
    _check_convention(convention)
    T, E3, E1, R, b0 = _arrays(pomdp)
    Q = _fib_q(T, E3, R, discount, horizon)[-1]
    if convention == "act_first":
        return float((b0 @ Q).max())
    return float(jnp.einsum("s,so,sa->oa", b0, E1, Q).max(axis=1).sum())


def _sawtooth(query, points, values, corners, xp=jnp):
    """Sawtooth interpolation (homogeneous of degree 1, so `query` may be unnormalised).

    query [n, S], points [m, S] (normalised beliefs), values [m] (upper bounds at the points),
    corners [S] (upper bounds at the simplex corners); `xp` is jax.numpy or numpy.
    """
    # einsum, not @: numpy's threaded BLAS stalls on small products beside XLA's threads
    base = xp.einsum("ns,s->n", query, corners)
    gain = xp.minimum(values - xp.einsum("ms,s->m", points, corners), 0.0)  # <= 0: improves
    safe_points = xp.where(points > 0, points, 1.0)
    ratio = xp.where(points[None] > 0, query[:, None, :] / safe_points[None], xp.inf)
    phi = ratio.min(axis=-1)  # [n, m], largest c with c * b_i <= query
    return base + xp.minimum(0.0, (phi * gain[None]).min(axis=1))


def _corner_values(points, values, corners, xp=jnp):
    """Upper bounds at the simplex corners: `corners`, lowered where a point is a corner."""
    hit = points >= 1.0 - 1e-9  # [m, S]
    return xp.minimum(corners, xp.where(hit, values[:, None], xp.inf).min(axis=0))


# ---------------------------------------------------------------------------------------------
# Theorems 1-2: instances, perturbations inside an alpha box, the simulation-lemma bound
# ---------------------------------------------------------------------------------------------
def _flat_dirichlet(key, shape):
    """Dirichlet(1, ..., 1) rows over the last axis (normalised exponentials: exact, and much
    cheaper to compile than the general gamma sampler)."""
    x = jax.random.exponential(key, shape, dtype=jnp.float64)
    return x / x.sum(axis=-1, keepdims=True)


@partial(jax.jit, static_argnames=("num_states", "num_actions", "num_obs"))
def _random_arrays(key, num_states, num_actions, num_obs):
    k_t, k_e, k_r, k_b = jax.random.split(key, 4)
    T = _flat_dirichlet(k_t, (num_actions, num_states, num_states))
    E = _flat_dirichlet(k_e, (num_states, num_obs))
    R = jax.random.uniform(k_r, (num_states, num_actions), jnp.float64, -1.0, 1.0)
    b0 = _flat_dirichlet(k_b, (num_states,))
    return T, E, R, b0


def random_pomdp(key, num_states: int, num_actions: int, num_obs: int) -> POMDP:
    """Random instance (float64; call under jax.enable_x64): Dirichlet(1) rows for T, E and b0,
    rewards uniform in [-1, 1]."""
    T, E, R, b0 = (np.asarray(x, np.float64)
                   for x in _random_arrays(key, num_states, num_actions, num_obs))
    return POMDP(T=T, E=E, R=R, b0=b0)


@partial(jax.jit, static_argnames=("iters",))
def project_box_simplex(Y, lo, hi, iters: int = 100):
    """Euclidean projection of each row of Y onto {lo <= x <= hi, sum x = 1} (bisection on the
    shift tau of x = clip(y - tau, lo, hi); the set must be non-empty)."""
    a = (Y - hi).min(axis=-1)
    b = (Y - lo).max(axis=-1)

    def body(_, ab):
        a, b = ab
        tau = 0.5 * (a + b)
        s = jnp.clip(Y - tau[..., None], lo, hi).sum(axis=-1)
        return jnp.where(s > 1.0, tau, a), jnp.where(s > 1.0, b, tau)

    a, b = jax.lax.fori_loop(0, iters, body, (a, b))
    return jnp.clip(Y - 0.5 * (a + b)[..., None], lo, hi)


def alpha_box(T, alpha):
    """The entrywise box {|Tbar - T| <= alpha} clipped to [0, 1]: (lower, upper)."""
    return jnp.maximum(T - alpha, 0.0), jnp.minimum(T + alpha, 1.0)


@partial(jax.jit, static_argnames=("kind",))
def random_perturbation(key, T, alpha, kind: str):
    """Tbar in the alpha box with stochastic rows: uniform or sign (+-alpha) noise, projected."""
    lo, hi = alpha_box(T, alpha)
    if kind == "uniform":
        noise = jax.random.uniform(key, T.shape, minval=-alpha, maxval=alpha, dtype=T.dtype)
    else:
        noise = alpha * jax.random.rademacher(key, T.shape, dtype=T.dtype)
    return project_box_simplex(T + noise, lo, hi)


def simulation_bound(T, Tbar, horizon: int, reward_max: float) -> float:
    """Simulation lemma: |V^f_M - V^f_Mbar| <= Rmax * H (H - 1) / 2 * max_{s,a} ||dT(.|s,a)||_1
    (observe-first, H steps hence H - 1 transitions)."""
    l1 = float(jnp.abs(T - Tbar).sum(axis=-1).max())
    return reward_max * horizon * (horizon - 1) / 2 * l1
