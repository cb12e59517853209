"""Policy trees: shapes, counts, enumeration, validation and the alpha vectors of trees.

A policy tree is a tuple of H integer arrays. observe_first (the paper's): `acts[t]` of shape
`(O,) * (t + 1)`, the action after observing `o_1..o_{t+1}`. act_first (Cassandra /
pomdp-solve): `acts[t]` of shape `(O,) * t` (`acts[0]` is 0-d). An observe-first tree is one
act-first tree per first observation, so both share one backward recursion.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from models.pomdp import POMDP

CONVENTIONS = ("observe_first", "act_first")


def _check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    return convention


def _level_shape(num_obs: int, t: int, convention: str) -> tuple:
    return (num_obs,) * (t + 1 if convention == "observe_first" else t)


def _num_nodes(num_obs: int, horizon: int, convention: str) -> int:
    off = 1 if convention == "observe_first" else 0
    return sum(num_obs ** (t + off) for t in range(horizon))


def _arrays(pomdp: POMDP):
    """(T, E3, E1, R, b0) as jax arrays (default dtype)."""
    return (jnp.asarray(pomdp.T), jnp.asarray(pomdp.observation_tensor()),
            jnp.asarray(pomdp.first_observation_matrix()), jnp.asarray(pomdp.R),
            jnp.asarray(pomdp.b0))


def _np_arrays(pomdp: POMDP):
    """(T, E3, E1, R, b0) as float64 numpy arrays (host-side solvers and checks)."""
    return tuple(np.asarray(x, dtype=np.float64) for x in
                 (pomdp.T, pomdp.observation_tensor(), pomdp.first_observation_matrix(),
                  pomdp.R, pomdp.b0))


def num_policies(num_actions: int, num_obs: int, horizon: int, *,
                 convention: str = "observe_first") -> int:
    """Number of deterministic policy trees.

    act_first: `A ** ((O**H - 1) / (O - 1))` (one action per node of the O-ary tree of depth H);
    observe_first: `A ** (O (O**H - 1) / (O - 1))` (one act-first tree per first observation).
    """
    _check_convention(convention)
    return num_actions ** _num_nodes(num_obs, horizon, convention)


def enumerate_policies(num_actions: int, num_obs: int, horizon: int, *,
                       convention: str = "observe_first", max_policies: int = 2**20) -> tuple:
    """All policy trees, stacked: a tuple of H arrays, `acts[t]` of shape `(P,) + level shape`.

    Tree `p` has the base-A digits of `p` as its node actions, level by level (so tree 0 always
    plays action 0). Raises if `P > max_policies`.
    """
    _check_convention(convention)
    if min(num_actions, num_obs, horizon) < 1:
        raise ValueError("num_actions, num_obs and horizon must be >= 1")
    count = num_policies(num_actions, num_obs, horizon, convention=convention)
    if count > max_policies:
        raise ValueError(
            f"{count} policy trees for A={num_actions}, O={num_obs}, H={horizon} ({convention}) "
            f"exceed max_policies={max_policies}; use method='exact' or 'point_based'"
        )
    index = np.arange(count, dtype=np.int64)[:, None]
    acts, start = [], 0
    for t in range(horizon):
        shape = _level_shape(num_obs, t, convention)
        size = int(np.prod(shape, dtype=np.int64))
        place = num_actions ** np.arange(start, start + size, dtype=np.int64)[None, :]
        digits = ((index // place) % num_actions).astype(np.int32)  # one level at a time
        acts.append(digits.reshape((count,) + shape))
        start += size
    return tuple(acts)


def _check_tree(acts, num_actions: int, num_obs: int, convention: str, batched: bool) -> tuple:
    if not isinstance(acts, (tuple, list)) or len(acts) == 0:
        raise (TypeError if not isinstance(acts, (tuple, list)) else ValueError)(
            "acts must be a non-empty tuple of integer arrays (one per step)")
    out, lead = [], None
    for t, level in enumerate(acts):
        level = np.asarray(level)
        want = _level_shape(num_obs, t, convention)
        shape = level.shape[1:] if batched else level.shape
        if shape != want:
            raise ValueError(f"acts[{t}] must have shape {('P',) if batched else ()}{want} "
                             f"({convention}), got {level.shape}")
        if batched:
            if lead is None:
                lead = level.shape[0]
            elif level.shape[0] != lead:
                raise ValueError(f"acts[{t}] has {level.shape[0]} trees, acts[0] has {lead}")
        if not np.issubdtype(level.dtype, np.integer):
            raise TypeError(f"acts[{t}] must hold integers, got dtype {level.dtype}")
        if level.size and (level.min() < 0 or level.max() >= num_actions):
            raise ValueError(f"acts[{t}] holds actions outside [0, {num_actions})")
        out.append(jnp.asarray(level, dtype=jnp.int32))
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# Alpha vectors of stacked trees (pure jax core: differentiable in T, E, R)
# ---------------------------------------------------------------------------------------------
def _tree_alpha(T, E3, R, acts, discount):
    """Alpha vectors of the root nodes of one tree: `[n0, S]`.

    `acts[t]` is any array whose C-order flattening lists the nodes of level t, the children of
    node h being `h * O + o` at level t + 1; `n0 = acts[0].size`.
    """
    S, O = T.shape[1], E3.shape[-1]
    alpha = None
    for level in reversed(acts):
        a = level.reshape(-1)
        new = R.T[a]  # [n_t, S]
        if alpha is not None:
            nxt = alpha.reshape(a.shape[0], O, S)
            # expected continuation at s' = sum_o E(o|s', a) alpha_child(o)(s')
            w = jnp.einsum("nso,nos->ns", E3[a], nxt)
            new = new + discount * jnp.einsum("nst,nt->ns", T[a], w)
        alpha = new
    return alpha


@partial(jax.jit, static_argnames=("convention",))
def _trees_alpha(T, E3, R, acts, discount, convention):
    alpha = jax.vmap(lambda tr: _tree_alpha(T, E3, R, tr, discount))(acts)
    return alpha[:, 0] if convention == "act_first" else alpha


def tree_alphas(T, E3, R, acts, discount=1.0, convention="act_first"):
    """Pure core (jit / grad friendly, no validation): alpha vectors of stacked trees.

    `acts[t]` of shape `(P,) + level shape`, `E3[A, S, O]`; returns `[P, S]` (act_first) or
    `[P, O, S]` (observe_first).
    """
    return _trees_alpha(T, E3, R, tuple(acts), discount, convention)


def policy_alpha_vectors(pomdp: POMDP, acts, *, discount: float = 1.0,
                         convention: str = "act_first", chunk_size: int = 4096):
    """Alpha vectors of a batch of trees (`acts[t]` of shape `(P,) + level shape`).

    act_first: `[P, S]`, `V = b . alpha`; observe_first: `[P, O, S]`, one vector per first
    observation, `V = sum_o (b0 * E1[:, o]) . alpha[o]`. Evaluated in chunks of `chunk_size`.
    """
    _check_convention(convention)
    acts = _check_tree(acts, pomdp.num_actions, pomdp.num_obs, convention, batched=True)
    T, E3, _, R, _ = _arrays(pomdp)
    P = acts[0].shape[0]
    out = [_trees_alpha(T, E3, R, tuple(a[i:i + chunk_size] for a in acts), discount, convention)
           for i in range(0, P, chunk_size)]
    return jnp.concatenate(out, axis=0)


def evaluate_policies(pomdp: POMDP, acts, *, discount: float = 1.0,
                      convention: str = "observe_first", chunk_size: int = 4096):
    """Exact values `[P]` of a batch of trees (`acts[t]` of shape `(P,) + level shape`)."""
    alpha = policy_alpha_vectors(pomdp, acts, discount=discount, convention=convention,
                                 chunk_size=chunk_size)
    b0 = jnp.asarray(pomdp.b0)
    if convention == "act_first":
        return alpha @ b0
    return jnp.einsum("s,so,pos->p", b0, pomdp.first_observation_matrix(), alpha)
