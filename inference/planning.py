"""Finite-horizon POMDP planning: policy trees, exact values, exact and point-based solvers.

Conventions (DESIGN.md, "Stage 4").

*observe_first* (the paper's): observe `o_t ~ E(.|s_t)` (the first observation from
`POMDP.first_observation_matrix()`, later ones from `E[a_{t-1}]`), act `a_t = f(o_1..o_t)`, earn
`R(s_t, a_t)`, move `s_{t+1} ~ T(.|s_t, a_t)`; `V^f = E[sum_{t=1..H} discount^(t-1) R(s_t, a_t)]`,
`s_1 ~ b0`. A policy tree is a tuple of H integer arrays, `acts[t]` of shape `(O,) * (t + 1)`,
the action after observing `o_1..o_{t+1}`.

*act_first* (Cassandra / pomdp-solve): act `a_1` at `b0`, earn, move, observe the state entered
under `E[a_1]`, act `a_2 = f(o_1)`, ... A tree is `acts[t]` of shape `(O,) * t` (`acts[0]` is a
0-d array).

An observe-first tree is one act-first tree per first observation, so both conventions share
one backward recursion (and one alpha-vector DP): the observe-first value is
`sum_{o1} (b0 * E1[:, o1]) . alpha_{tree[o1]}`.

Solvers (`optimal_policy`): `"enumerate"` (every tree, vectorised; tiny problems), `"exact"`
(alpha-vector DP with incremental pruning: pointwise dominance then Lark's LP filter) and
`"point_based"` (PBVI-style backups over a simulated belief set; the returned policy's exact
value is a lower bound, the fast informed bound refined by sawtooth interpolation an upper
bound). The alpha vectors of the DP and of the point-based solver carry actions and child
pointers, so each vector *is* a conditional plan and its value is exact.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linprog

from models.pomdp import POMDP

CONVENTIONS = ("observe_first", "act_first")
METHODS = ("enumerate", "exact", "point_based")

__all__ = [
    "CONVENTIONS",
    "METHODS",
    "AlphaPolicy",
    "Plan",
    "RolloutResult",
    "belief_update",
    "enumerate_policies",
    "evaluate_controller",
    "evaluate_policies",
    "evaluate_policy",
    "evaluate_policy_bruteforce",
    "exact_alpha_sets",
    "fast_informed_bound",
    "num_policies",
    "optimal_policy",
    "optimal_value",
    "policy_alpha_vectors",
    "prune",
    "rollout",
    "tree_alphas",
]


# ---------------------------------------------------------------------------------------------
# Trees: shapes, counts, enumeration, validation
# ---------------------------------------------------------------------------------------------
def _check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    return convention


def _level_shape(num_obs: int, t: int, convention: str) -> tuple:
    return (num_obs,) * (t + 1 if convention == "observe_first" else t)


def _num_nodes(num_obs: int, horizon: int, convention: str) -> int:
    off = 1 if convention == "observe_first" else 0
    return sum(num_obs ** (t + off) for t in range(horizon))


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
        raise ValueError("acts must be a non-empty tuple of integer arrays (one per step)")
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
            raise ValueError(f"acts[{t}] must hold integers, got dtype {level.dtype}")
        if level.size and (level.min() < 0 or level.max() >= num_actions):
            raise ValueError(f"acts[{t}] holds actions outside [0, {num_actions})")
        out.append(jnp.asarray(level, dtype=jnp.int32))
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# Exact evaluation of trees (pure jax core: differentiable in T, E, R, b0)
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
def _tree_value(T, E3, E1, R, b0, acts, discount, convention):
    alpha = _tree_alpha(T, E3, R, acts, discount)
    if convention == "act_first":
        return b0 @ alpha[0]
    return jnp.einsum("s,so,os->", b0, E1, alpha)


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


def _choice(rng, p):
    return rng.choice(p.shape[0], p=p / p.sum())  # renormalise float32 rounding


def evaluate_policy(pomdp: POMDP, acts, *, discount: float = 1.0,
                    convention: str = "observe_first"):
    """Exact value `V^f` of the policy tree `acts` at `b0`, by a backward recursion.

    Returns a jax scalar; differentiable (jax.grad) with respect to the POMDP's arrays, e.g.
    `jax.grad(lambda T: evaluate_policy(dataclasses.replace(m, T=T), acts))(m.T)`.
    """
    _check_convention(convention)
    acts = _check_tree(acts, pomdp.num_actions, pomdp.num_obs, convention, batched=False)
    T, E3, E1, R, b0 = _arrays(pomdp)
    return _tree_value(T, E3, E1, R, b0, acts, discount, convention)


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


def evaluate_policy_bruteforce(pomdp: POMDP, acts, *, discount: float = 1.0,
                               convention: str = "observe_first") -> float:
    """`V = sum_rho p(rho) R_c(rho)` over every state-observation sequence (float64, for tests)."""
    _check_convention(convention)
    acts = [np.asarray(a) for a in
            _check_tree(acts, pomdp.num_actions, pomdp.num_obs, convention, batched=False)]
    T, E3, E1, R, b0 = _np_arrays(pomdp)
    S, O, H = pomdp.num_states, pomdp.num_obs, len(acts)
    n_obs = H if convention == "observe_first" else H - 1
    total = 0.0
    for states in itertools.product(range(S), repeat=H):
        for obs in itertools.product(range(O), repeat=n_obs):
            p, ret, prev_a = b0[states[0]], 0.0, None
            for t in range(H):
                s = states[t]
                if t > 0:
                    p *= T[prev_a, states[t - 1], s]
                if convention == "observe_first":
                    p *= E1[s, obs[0]] if t == 0 else E3[prev_a, s, obs[t]]
                    a = acts[t][tuple(obs[:t + 1])]
                else:
                    if t > 0:
                        p *= E3[prev_a, s, obs[t - 1]]
                    a = acts[t][tuple(obs[:t])]
                ret += discount**t * R[s, a]
                prev_a = a
            total += p * ret
    return float(total)


# ---------------------------------------------------------------------------------------------
# Alpha-vector policies (exact DP and point-based solvers return these)
# ---------------------------------------------------------------------------------------------
class AlphaPolicy(NamedTuple):
    """A layered controller whose nodes are conditional plans.

    Level t (0-based step) holds `alphas[t]` `[K_t, S]` (value of each plan with H - t steps to
    go), `actions[t]` `[K_t]` and `children[t]` `[K_t, O]` (the plan followed at level t + 1
    after each observation; `[K_{H-1}, 0]` at the last level). `root` is the level-0 plan: a
    0-d index (act_first) or `[O]` indexed by the first observation (observe_first).
    """

    alphas: tuple
    actions: tuple
    children: tuple
    root: np.ndarray
    convention: str

    @property
    def horizon(self) -> int:
        return len(self.actions)

    def act(self, history: Sequence[int]) -> int:
        """Action after the observations `history` (length t+1 observe_first, t act_first)."""
        history = list(history)
        if self.convention == "observe_first":
            if not history:
                raise ValueError("observe_first policies act after at least one observation")
            node, rest = int(self.root[history[0]]), history[1:]
        else:
            node, rest = int(self.root), history
        if len(rest) >= self.horizon:
            raise ValueError(f"history of length {len(history)} is past the horizon")
        for t, o in enumerate(rest):
            node = int(self.children[t][node, o])
        return int(self.actions[len(rest)][node])

    def to_tree(self, *, max_nodes: int = 2**20) -> tuple:
        """The equivalent policy tree (`acts[t]` of the policy's convention)."""
        num_obs = self.children[0].shape[1] if self.horizon > 1 else None
        if num_obs is None:  # horizon 1: no children to read the observation count from
            num_obs = int(np.size(self.root)) if self.convention == "observe_first" else 1
        if _num_nodes(num_obs, self.horizon, self.convention) > max_nodes:
            raise ValueError("tree too large; use act() or the controller directly")
        node = np.atleast_1d(np.asarray(self.root))
        acts = []
        for t in range(self.horizon):
            shape = _level_shape(num_obs, t, self.convention)
            acts.append(np.asarray(self.actions[t])[node].reshape(shape).astype(np.int32))
            if t + 1 < self.horizon:
                node = np.asarray(self.children[t])[node].reshape(-1)
        return tuple(acts)


class Plan(NamedTuple):
    """Result of `optimal_policy`.

    value: exact value at b0 of the returned policy (a lower bound on the optimum; equal to it
      for "enumerate" and "exact"). upper: an upper bound on the optimal value (== value for
      the exact methods). tree: the policy tree when small enough (else None). policy: the
      alpha-vector controller (None for "enumerate"). info: solver statistics.
    """

    value: float
    upper: float
    tree: tuple | None
    policy: AlphaPolicy | None
    method: str
    convention: str
    horizon: int
    discount: float
    info: dict

    def act(self, history: Sequence[int]) -> int:
        if self.tree is not None:
            history = tuple(history)
            t = len(history) - 1 if self.convention == "observe_first" else len(history)
            return int(self.tree[t][history])
        return self.policy.act(history)


def evaluate_controller(pomdp: POMDP, policy: AlphaPolicy, *, discount: float = 1.0) -> float:
    """Exact value at b0 of an AlphaPolicy, recomputed in float64 from its actions and children.

    Independent of the (possibly float32) vectors stored in the policy.
    """
    T, E3, E1, R, b0 = _np_arrays(pomdp)
    alpha = None
    for t in reversed(range(policy.horizon)):
        a = np.asarray(policy.actions[t])
        new = R.T[a]
        if alpha is not None:
            kids = np.asarray(policy.children[t])  # [K, O]
            w = np.einsum("kso,kos->ks", E3[a], alpha[kids])
            new = new + discount * np.einsum("kst,kt->ks", T[a], w)
        alpha = new
    if policy.convention == "act_first":
        return float(b0 @ alpha[int(policy.root)])
    return float(np.einsum("s,so,os->", b0, E1, alpha[np.asarray(policy.root)]))


# ---------------------------------------------------------------------------------------------
# Pruning
# ---------------------------------------------------------------------------------------------
def _pointwise_undominated(V: np.ndarray, tol: float) -> np.ndarray:
    """Indices of vectors not weakly dominated by another (one kept among near-duplicates)."""
    K = V.shape[0]
    keep = np.ones(K, dtype=bool)
    for start in range(0, K, 256):  # chunked: K^2 S booleans can be large
        block = V[start:start + 256]
        dom = np.all(V[None, :, :] >= block[:, None, :] - tol, axis=-1)  # [b, K]: j dominates i
        strict = np.any(V[None, :, :] > block[:, None, :] + tol, axis=-1)
        idx = np.arange(start, start + block.shape[0])
        # i is removed by j != i if j dominates it strictly, or j is a near-duplicate before i
        tie_before = dom & ~strict & (np.arange(K)[None, :] < idx[:, None])
        dom_strict = dom & strict
        dom_strict[np.arange(block.shape[0]), idx] = False
        keep[idx] = ~(np.any(dom_strict, axis=1) | np.any(tie_before, axis=1))
    return np.flatnonzero(keep)


def _best_at(b: np.ndarray, V: np.ndarray, cand: list, tol: float) -> int:
    """The candidate maximising b . v, ties broken lexicographically (so it is on the surface)."""
    vals = V[cand] @ b
    near = [c for c, v in zip(cand, vals) if v >= vals.max() - tol]
    return max(near, key=lambda c: tuple(V[c]))


def _witness(v: np.ndarray, W: np.ndarray, tol: float):
    """A belief where v beats every row of W by more than tol, or None (LP, scipy HiGHS)."""
    S = v.shape[0]
    c = np.zeros(S + 1)
    c[-1] = -1.0  # maximise delta
    A_ub = np.hstack([W - v[None, :], np.ones((W.shape[0], 1))])  # (w - v).b + delta <= 0
    A_eq = np.hstack([np.ones((1, S)), np.zeros((1, 1))])
    res = linprog(c, A_ub=A_ub, b_ub=np.zeros(W.shape[0]), A_eq=A_eq, b_eq=[1.0],
                  bounds=[(0, None)] * S + [(None, None)], method="highs")
    if res.status != 0:
        return _KEEP  # numerical trouble: keep the vector (safe: never loses value)
    return res.x[:S] if -res.fun > tol else None


_KEEP = "keep"


def prune(V, *, method: str = "lp", tol: float | None = None) -> np.ndarray:
    """Indices of a parsimonious subset of the vectors `V[K, S]` with the same upper surface.

    method: "lp" (pointwise dominance, then Lark's filter with one LP per candidate),
    "pointwise" (dominance only) or "none".
    """
    V = np.asarray(V, dtype=np.float64)
    if method == "none" or V.shape[0] <= 1:
        return np.arange(V.shape[0])
    if tol is None:
        tol = 1e-9 * max(1.0, float(np.abs(V).max()))
    idx = _pointwise_undominated(V, tol)
    if method == "pointwise":
        return idx
    if method != "lp":
        raise ValueError(f"prune method must be 'lp', 'pointwise' or 'none', got {method!r}")
    S = V.shape[1]
    remaining = [int(i) for i in idx]
    kept: list[int] = []
    for s in range(S):  # corners give surface vectors for free
        if not remaining:
            break
        j = _best_at(np.eye(S)[s], V, remaining, tol)
        if j not in kept:
            kept.append(j)
            remaining.remove(j)
    while remaining:
        i = remaining[-1]
        b = _witness(V[i], V[kept], tol)
        if b is None:
            remaining.pop()
        else:
            j = i if isinstance(b, str) else _best_at(b, V, remaining, tol)
            kept.append(j)
            remaining.remove(j)
    return np.array(sorted(kept))


# ---------------------------------------------------------------------------------------------
# Exact DP over alpha vectors (incremental pruning)
# ---------------------------------------------------------------------------------------------
def exact_alpha_sets(pomdp: POMDP, horizon: int, *, discount: float = 1.0,
                     prune_method: str = "lp") -> list:
    """`[Gamma_1, ..., Gamma_H]`, each `(vectors[K, S], actions[K], children[K, O])`.

    `Gamma_k` is the parsimonious set of k-step act-first conditional plans;
    `children` index into `Gamma_{k-1}` (zero columns for k = 1). Float64 numpy throughout.
    """
    T, E3, _, R, _ = _np_arrays(pomdp)
    A, S, O = pomdp.num_actions, pomdp.num_states, pomdp.num_obs
    V0 = R.T.copy()
    keep = prune(V0, method=prune_method)
    sets = [(V0[keep], keep.astype(np.int64), np.zeros((keep.size, 0), dtype=np.int64))]
    for _ in range(1, horizon):
        prev = sets[-1][0]
        cand_V, cand_a, cand_c = [], [], []
        for a in range(A):
            # back-projections g_o(alpha)(s) = discount sum_s' T(s'|s,a) E(o|s',a) alpha(s')
            proj = discount * np.einsum("st,to,kt->oks", T[a], E3[a], prev)
            W = np.zeros((1, S))
            C = np.zeros((1, 0), dtype=np.int64)
            for o in range(O):
                keep_o = prune(proj[o], method=prune_method)
                G = proj[o][keep_o]
                W = (W[:, None, :] + G[None, :, :]).reshape(-1, S)
                C = np.concatenate([np.repeat(C, keep_o.size, axis=0),
                                    np.tile(keep_o, C.shape[0])[:, None]], axis=1)
                keep = prune(W, method=prune_method)
                W, C = W[keep], C[keep]
            cand_V.append(W + R[:, a][None, :])
            cand_a.append(np.full(W.shape[0], a, dtype=np.int64))
            cand_c.append(C)
        V, acts, C = (np.concatenate(x) for x in (cand_V, cand_a, cand_c))
        keep = prune(V, method=prune_method)
        sets.append((V[keep], acts[keep], C[keep]))
    return sets


def _policy_from_sets(sets: list, b0: np.ndarray, E1: np.ndarray, convention: str):
    """Choose root plans at b0 and order the levels forward; return (policy, value)."""
    top = sets[-1][0]
    if convention == "act_first":
        scores = top @ b0
        root = np.asarray(int(np.argmax(scores)))
        value = float(scores.max())
    else:
        scores = top @ (b0[:, None] * E1)  # [K, O]
        root = np.argmax(scores, axis=0)
        value = float(scores.max(axis=0).sum())
    levels = sets[::-1]
    policy = AlphaPolicy(
        alphas=tuple(v for v, _, _ in levels),
        actions=tuple(a for _, a, _ in levels),
        children=tuple(c for _, _, c in levels),
        root=root,
        convention=convention,
    )
    return policy, value


# ---------------------------------------------------------------------------------------------
# Upper bounds and the point-based solver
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


def _sawtooth(query, points, values, corners):
    """Sawtooth interpolation (homogeneous of degree 1, so `query` may be unnormalised).

    query [n, S], points [m, S] (normalised beliefs), values [m] (upper bounds at the points),
    corners [S] (upper bounds at the simplex corners).
    """
    base = query @ corners
    gain = jnp.minimum(values - points @ corners, 0.0)  # <= 0 when the point improves
    ratio = jnp.where(points[None] > 0, query[:, None, :] / jnp.where(points > 0, points, 1.0)[None],
                      jnp.inf)
    phi = ratio.min(axis=-1)  # [n, m], largest c with c * b_i <= query
    return base + jnp.minimum(0.0, (phi * gain[None]).min(axis=1))


@partial(jax.jit, static_argnames=("horizon", "sawtooth"))
def _point_based_core(T, E3, R, B, Qfib, discount, horizon, sawtooth):
    """PBVI backups and sawtooth upper bounds over the belief set B `[n, S]`.

    Returns per k = 1..H (steps to go): alphas [H, n, S], actions [H, n], children [H, n, O]
    (into level k-1), upper values at B [H, n].
    """
    A, S, _ = T.shape
    O = E3.shape[-1]
    n = B.shape[0]
    # P[a, o, s, s'] = T(s'|s,a) E(o|s',a): unnormalised belief updates and back-projections
    P = jnp.einsum("ast,ato->aost", T, E3)

    def backup(carry, k):
        Gam, U = carry  # Gam [n, S] plans with k-1 steps to go, U [n] upper values
        G = discount * jnp.einsum("aost,jt->aojs", P, Gam)  # [A, O, n, S]
        scores = jnp.einsum("bs,aojs->baoj", B, G)
        best = scores.argmax(axis=-1)  # [n_b, A, O]
        chosen = G[jnp.arange(A)[None, :, None], jnp.arange(O)[None, None, :], best]  # [n,A,O,S]
        alpha_ba = R.T[None] + chosen.sum(axis=2)  # [n, A, S]
        val = jnp.einsum("bs,bas->ba", B, alpha_ba)
        a_star = val.argmax(axis=1)
        new = jnp.take_along_axis(alpha_ba, a_star[:, None, None], axis=1)[:, 0]
        kids = jnp.take_along_axis(best, a_star[:, None, None], axis=1)[:, 0]  # [n, O]
        # upper bound: one backup of the sawtooth interpolation of the k-1 step bound
        Qk = Qfib[k]
        fib = (B @ Qk).max(axis=1)
        if sawtooth:
            corners = Qfib[k - 1].max(axis=1)
            tau = jnp.einsum("bs,aost->aobt", B, P)  # unnormalised successors [A, O, n, S]
            succ = jax.lax.map(lambda q: _sawtooth(q, B, U, corners), tau.reshape(A * O, n, S))
            succ = jnp.minimum(succ, jnp.einsum("qbs,sc->qbc", tau.reshape(A * O, n, S),
                                                Qfib[k - 1]).max(axis=-1))
            up = (B @ R) + discount * succ.reshape(A, O, n).sum(axis=1).T
            Unew = jnp.minimum(fib, up.max(axis=1))
        else:
            Unew = fib
        return (new, Unew), (new, a_star, kids, Unew)

    Gam1 = R.T[(B @ R).argmax(axis=1)]
    U1 = (B @ R).max(axis=1)
    a1 = (B @ R).argmax(axis=1)
    if horizon == 1:
        return Gam1[None], a1[None], jnp.zeros((1, n, O), jnp.int32), U1[None]
    _, (Gs, As, Cs, Us) = jax.lax.scan(backup, (Gam1, U1), jnp.arange(1, horizon))
    return (jnp.concatenate([Gam1[None], Gs]), jnp.concatenate([a1[None], As]),
            jnp.concatenate([jnp.zeros((1, n, O), Cs.dtype), Cs]),
            jnp.concatenate([U1[None], Us]))


def _gather_beliefs(key, pomdp: POMDP, horizon: int, num_beliefs: int, convention: str,
                    Qfib, extra=None):
    """Belief set: b0, the first-observation posteriors, simulated beliefs and random ones.

    Trajectories mix uniformly random actions with actions greedy for the fast informed bound.
    """
    T, E3, E1, _, b0 = _np_arrays(pomdp)
    S, O, A = pomdp.num_states, pomdp.num_obs, pomdp.num_actions
    # host-side simulation: a numpy generator seeded from the key (same key, same beliefs)
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    fixed = [b0]
    start = [b0]
    if convention == "observe_first":
        joint = b0[:, None] * E1
        po = joint.sum(axis=0)
        start = [joint[:, o] / po[o] for o in range(O) if po[o] > 0]
        fixed += start
    sims = [] if extra is None else list(extra)
    Qf = np.asarray(Qfib)
    num_traj = max(1, 2 * num_beliefs // max(horizon, 1))
    for i in range(num_traj):
        b = start[rng.integers(len(start))]
        s = _choice(rng, b)  # the true state of the simulated episode
        for t in range(horizon - 1):
            a = int(rng.integers(A)) if i % 2 else int(np.argmax(b @ Qf[horizon - 1 - t]))
            s = _choice(rng, T[a, s])
            o = _choice(rng, E3[a, s])
            b = (b @ T[a]) * E3[a, :, o]
            b = b / b.sum()
            sims.append(b)
    # a fixed size (num_beliefs, or the fixed beliefs if more) keeps one compilation per problem
    size = max(num_beliefs, len(fixed))
    num_random = min(max(1, num_beliefs // 10), size - len(fixed))
    pool = np.array(sims) if sims else np.zeros((0, S))
    room = size - len(fixed) - num_random
    if pool.shape[0] > room:
        pool = pool[np.sort(rng.choice(pool.shape[0], room, replace=False))]
    num_random = size - len(fixed) - pool.shape[0]
    rand = rng.dirichlet(np.ones(S), num_random)
    return np.concatenate([np.array(fixed), pool.reshape(-1, S), rand.reshape(-1, S)])


def _point_based(key, pomdp: POMDP, horizon: int, discount: float, convention: str, *,
                 num_beliefs: int, sawtooth: bool, rounds: int):
    T, E3, E1, R, b0 = _arrays(pomdp)
    dtype = T.dtype
    Qfib = _fib_q(T, E3, R, discount, horizon)
    extra = None
    for r in range(rounds):
        key, k_b = jax.random.split(key)
        B = _gather_beliefs(k_b, pomdp, horizon, num_beliefs, convention, Qfib, extra)
        Gs, As, Cs, Us = _point_based_core(T, E3, R, jnp.asarray(B, dtype), Qfib, discount,
                                           horizon, sawtooth)
        sets = [(np.asarray(Gs[k], np.float64), np.asarray(As[k]), np.asarray(Cs[k]))
                for k in range(horizon)]
        sets[0] = (sets[0][0], sets[0][1], np.zeros((B.shape[0], 0), np.int64))
        policy, value = _policy_from_sets(sets, np.asarray(b0, np.float64),
                                          np.asarray(E1, np.float64), convention)
        if r + 1 < rounds:  # next round: add beliefs visited by the current policy
            extra = _policy_beliefs(pomdp, policy, k_b, num_beliefs // 2)
    value = evaluate_controller(pomdp, policy, discount=discount)  # exact, float64
    # upper bound at b0 from the last round's bound on B (sawtooth is homogeneous)
    Qk = Qfib[-1]
    Bj = jnp.asarray(B, dtype)
    if convention == "act_first":
        queries = jnp.asarray(b0)[None]
    else:
        queries = (jnp.asarray(b0)[:, None] * E1).T  # [O, S] unnormalised
    fib = (queries @ Qk).max(axis=1)
    if sawtooth and horizon > 1:
        corners = Qk.max(axis=1)
        saw = _sawtooth(queries, Bj, Us[-1], corners)
        upper = float(jnp.minimum(fib, saw).sum())
    else:
        upper = float(fib.sum())
    info = {"num_beliefs": int(B.shape[0]),
            "num_distinct_plans": [int(np.unique(np.column_stack([a, c]), axis=0).shape[0])
                                   for _, a, c in sets],
            "fast_informed_bound": float(fib.sum())}
    return policy, value, max(upper, value), info


def _policy_beliefs(pomdp: POMDP, policy: AlphaPolicy, key, count: int) -> np.ndarray:
    """Beliefs visited when running `policy` on `pomdp` (for belief-set expansion)."""
    T, E3, E1, _, b0 = _np_arrays(pomdp)
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    out = []
    for _ in range(count):  # each episode adds H - 1 beliefs (none at H = 1)
        if len(out) >= count:
            break
        s = _choice(rng, b0)
        b = b0
        if policy.convention == "observe_first":
            o = _choice(rng, E1[s])
            b = b0 * E1[:, o]
            b = b / b.sum()
            node = int(policy.root[o])
        else:
            node = int(policy.root)
        for t in range(policy.horizon - 1):
            a = int(policy.actions[t][node])
            s = _choice(rng, T[a, s])
            o = _choice(rng, E3[a, s])
            b = (b @ T[a]) * E3[a, :, o]
            b = b / b.sum()
            out.append(b)
            node = int(policy.children[t][node, o])
    return np.array(out[:count]).reshape(-1, pomdp.num_states)


# ---------------------------------------------------------------------------------------------
# Public solvers
# ---------------------------------------------------------------------------------------------
def optimal_policy(pomdp: POMDP, horizon: int, method: str = "exact", *,
                   discount: float = 1.0, convention: str = "observe_first",
                   prune_method: str = "lp", max_policies: int = 2**20,
                   max_tree_nodes: int = 2**16, key=None, num_beliefs: int = 256,
                   sawtooth: bool = True, rounds: int = 2) -> Plan:
    """Optimal (or, for "point_based", a good) horizon-H policy at b0.

    Args:
      method: "enumerate" (every tree), "exact" (alpha-vector DP, `prune_method` "lp" /
        "pointwise" / "none") or "point_based" (`num_beliefs` beliefs, `rounds` rounds of
        belief-set expansion, `sawtooth` refinement of the fast informed upper bound; `key`
        seeds the belief set, default PRNGKey(0)).
      max_tree_nodes: a tree is returned when it has at most this many nodes.
    Returns:
      Plan with the exact value of the returned policy (`value`) and an upper bound on the
      optimum (`upper`, equal to `value` for the exact methods).
    """
    _check_convention(convention)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    A, O = pomdp.num_actions, pomdp.num_obs
    small = _num_nodes(O, horizon, convention) <= max_tree_nodes
    if method == "enumerate":
        trees = enumerate_policies(A, O, horizon, convention=convention,
                                   max_policies=max_policies)
        values = np.asarray(evaluate_policies(pomdp, trees, discount=discount,
                                              convention=convention))
        best = int(np.argmax(values))
        tree = tuple(np.asarray(a[best]) for a in trees)
        return Plan(float(values[best]), float(values[best]), tree, None, method, convention,
                    horizon, discount, {"num_policies": int(values.size)})
    if method == "exact":
        sets = exact_alpha_sets(pomdp, horizon, discount=discount, prune_method=prune_method)
        policy, value = _policy_from_sets(sets, np.asarray(pomdp.b0, np.float64),
                                          np.asarray(pomdp.first_observation_matrix(),
                                                     np.float64), convention)
        tree = policy.to_tree() if small else None
        return Plan(value, value, tree, policy, method, convention, horizon, discount,
                    {"num_alpha": [int(v.shape[0]) for v, _, _ in sets]})
    key = jax.random.PRNGKey(0) if key is None else key
    policy, value, upper, info = _point_based(key, pomdp, horizon, discount, convention,
                                              num_beliefs=num_beliefs, sawtooth=sawtooth,
                                              rounds=rounds)
    tree = policy.to_tree() if small else None
    return Plan(value, upper, tree, policy, method, convention, horizon, discount, info)


def optimal_value(pomdp: POMDP, horizon: int, discount: float = 1.0,
                  convention: str = "observe_first", method: str = "exact", **kwargs) -> float:
    """Optimal H-step value at b0 (for "point_based": the value of the returned policy, a lower
    bound; use `optimal_policy` for the upper bound too)."""
    return optimal_policy(pomdp, horizon, method, discount=discount, convention=convention,
                          **kwargs).value


# ---------------------------------------------------------------------------------------------
# Beliefs and Monte Carlo rollouts
# ---------------------------------------------------------------------------------------------
def belief_update(pomdp: POMDP, b, a, o):
    """Posterior over the current state after acting `a` in belief `b` and observing `o`.

    `a=None` conditions `b` on a first observation (`E1`) without a transition (observe-first
    start). Raises if `o` has probability zero.
    """
    b = jnp.asarray(b)
    if a is None:
        unnorm = b * pomdp.first_observation_matrix()[:, o]
    else:
        unnorm = (b @ jnp.asarray(pomdp.T)[a]) * pomdp.observation_tensor()[a, :, o]
    total = unnorm.sum()
    if _concrete(total) and float(total) <= 0.0:
        raise ValueError(f"observation {o} has probability 0 after action {a} in this belief")
    return unnorm / total


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class RolloutResult(NamedTuple):
    mean: float
    stderr: float
    returns: jax.Array


def _as_controller(policy, num_obs: int, convention: str | None):
    """(convention, start(o1) or root, acts per level, next(t, node, o)) for trees and plans."""
    if isinstance(policy, Plan):
        policy = policy.policy if policy.policy is not None else (policy.tree, policy.convention)
    if isinstance(policy, tuple) and len(policy) == 2 and isinstance(policy[1], str):
        policy, convention = policy
    if isinstance(policy, AlphaPolicy):
        acts = [jnp.asarray(a) for a in policy.actions]
        kids = [jnp.asarray(c) for c in policy.children]
        return (policy.convention, jnp.asarray(policy.root), acts,
                lambda t, node, o: kids[t][node, o])
    convention = _check_convention(convention or "observe_first")
    acts = [jnp.asarray(a).reshape(-1) for a in policy]
    root = jnp.arange(num_obs) if convention == "observe_first" else jnp.asarray(0)
    return convention, root, acts, lambda t, node, o: node * num_obs + o


def rollout(key, true_pomdp: POMDP, policy, horizon: int, num_episodes: int, *,
            observe: Callable | None = None, discount: float = 1.0,
            convention: str | None = None) -> RolloutResult:
    """Monte Carlo return of `policy` on `true_pomdp` (which may differ from the planning model).

    Args:
      policy: a tree (`convention` says which, default observe_first), an AlphaPolicy or a Plan.
      horizon: steps to simulate (at most the policy's horizon).
      observe: optional `observe(key, states[n]) -> obs[n]` replacing draws from the true
        model's E (e.g. decoding simulated sensor data).
    Returns:
      RolloutResult(mean, stderr = std / sqrt(n), returns[n]).
    """
    conv, root, acts, nxt = _as_controller(policy, true_pomdp.num_obs, convention)
    if horizon > len(acts):
        raise ValueError(f"horizon {horizon} exceeds the policy's horizon {len(acts)}")
    T, E3, E1, R, b0 = _arrays(true_pomdp)
    k_s, k_o1, k_steps = jax.random.split(key, 3)
    step_keys = jax.random.split(k_steps, max(horizon, 1))

    def draw_obs(k, s, probs):
        if observe is not None:
            return jnp.asarray(observe(k, s))
        return jax.random.categorical(k, jnp.log(probs))

    s = jax.random.categorical(k_s, jnp.log(b0), shape=(num_episodes,))
    if conv == "observe_first":
        node = root[draw_obs(k_o1, s, E1[s])]
    else:
        node = jnp.zeros(num_episodes, dtype=jnp.int32) + root
    ret = jnp.zeros(num_episodes, dtype=R.dtype)
    for t in range(horizon):
        a = acts[t][node]
        ret = ret + discount**t * R[s, a]
        if t + 1 < horizon:
            k_t, k_o = jax.random.split(step_keys[t])
            s = jax.random.categorical(k_t, jnp.log(T[a, s]))
            o = draw_obs(k_o, s, E3[a, s])
            node = nxt(t, node, o)
    mean = float(ret.mean())
    stderr = float(ret.std(ddof=1) / math.sqrt(num_episodes)) if num_episodes > 1 else float("nan")
    return RolloutResult(mean, stderr, ret)
