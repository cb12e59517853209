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
from models.validation import check_int, check_probability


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


GRID_MOVES = {"N": (-1, 0), "E": (0, 1), "S": (1, 0), "W": (0, -1)}


def grid_pomdp(rows: int = 6, cols: int = 10, *, goal=(1, 6),
               penalties=((1, 3), (3, 4), (4, 6), (2, 8)), slip: float = 0.1,
               sensor_noise: float = 0.1) -> POMDP:
    """Grid navigation with a noisy wall sensor, in the style of the POMDP literature's maze
    and hallway problems (Littman, Cassandra & Kaelbling, ICML 1995).

    States: the `rows x cols` cells, row-major (`s = r cols + c`). Actions N, E, S, W: the
    move succeeds with probability 1 - slip, else goes to either perpendicular side (slip / 2
    each); a move into the outer wall stays put; the goal is absorbing. Observations: 4 bits
    (wall to the N, E, S, W), each read wrongly with probability `sensor_noise` (16
    observations), plus one exact "goal" observation at the goal. Rewards (per step, on the
    current state): +1 at the goal, -1 on a penalty cell, 0 elsewhere. b0: uniform on the
    left column. Float64 numpy arrays.
    """
    rows, cols = check_int("rows", rows, 1), check_int("cols", cols, 2)
    for name, p in (("slip", slip), ("sensor_noise", sensor_noise)):
        check_probability(name, p)
    for name, (r, c) in [("goal", goal)] + [(f"penalties[{i}]", rc)
                                             for i, rc in enumerate(penalties)]:
        if not (0 <= r < rows and 0 <= c < cols):
            raise ValueError(f"{name} = {(r, c)} is outside the {rows} x {cols} grid")
    if tuple(goal) in {tuple(p) for p in penalties}:
        raise ValueError(f"goal {tuple(goal)} is also a penalty cell")
    S, dirs = rows * cols, list(GRID_MOVES.values())
    g = goal[0] * cols + goal[1]

    def cell(r, c):
        return min(max(r, 0), rows - 1) * cols + min(max(c, 0), cols - 1)

    T = np.zeros((4, S, S))
    for a, (dr, dc) in enumerate(dirs):
        side = [(dc, dr), (-dc, -dr)]  # the two perpendicular directions
        for r in range(rows):
            for c in range(cols):
                s = r * cols + c
                T[a, s, cell(r + dr, c + dc)] += 1.0 - slip
                for sr, sc in side:
                    T[a, s, cell(r + sr, c + sc)] += slip / 2
    T[:, g] = np.eye(S)[g]
    E = np.zeros((S, 17))
    for r in range(rows):
        for c in range(cols):
            walls = [r == 0, c == cols - 1, r == rows - 1, c == 0]  # N, E, S, W
            for o in range(16):
                bits = [(o >> (3 - i)) & 1 for i in range(4)]
                E[r * cols + c, o] = np.prod([1.0 - sensor_noise if b == w else sensor_noise
                                              for b, w in zip(bits, walls)])
    E[g] = np.eye(17)[16]
    R = np.zeros((S, 4))
    R[g] = 1.0
    for r, c in penalties:
        R[r * cols + c] = -1.0
    b0 = np.zeros(S)
    b0[np.arange(rows) * cols] = 1.0 / rows
    obs = tuple(f"walls{o:04b}" for o in range(16)) + ("goal",)
    return POMDP(T=T, E=E, R=R, b0=b0, action_names=tuple(GRID_MOVES), obs_names=obs,
                 state_names=tuple(f"r{r}c{c}" for r in range(rows) for c in range(cols)))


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
