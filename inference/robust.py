"""Data-dependent certificates: evaluate a policy over interval confidence sets of T and E.

The paper's certificate inverts Theorem 2 (alpha = eps / (2 H^2 N Rmax) entrywise), which at 60
states is vacuous for any realistic amount of data. Here the learned model's uncertainty is kept
as intervals instead:

- every transition row T(.|s, a) lies in a box [T_lo, T_hi] intersected with the simplex (from
  the PAC half-widths, with a union bound so that all rows hold at once with confidence delta);
- every observation row E(.|s) lies in a box [E_lo, E_hi] (the Monte Carlo intervals of the
  confusion matrix, simultaneous over the matrix).

A policy is a *policy graph* (`PolicyGraph`): at each stage a finite set of nodes, each with an
action and, for every observation, the node to move to. Trees, and the conditional plans behind
point-based alpha vectors, are special cases. Its value on any model is a backward recursion over
(stage, node, state), so it is exact and polynomial, unlike a sum over observation histories.

`robust_policy_value` runs that recursion taking, at every (stage, node, state), the worst (or
best) row inside each box. The adversary may pick a different row at every step, a superset of
the single true model, so the result brackets the value on every model in the confidence set:
if the true (T, E) lies in the set (probability >= delta), V_lower <= V^f_M <= V_upper.
`optimistic_value_bound` bounds the optimal value of every model in the set from above by the
fully observed MDP with optimistic rows, so V*_M - V_lower bounds the loss of the policy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class PolicyGraph(NamedTuple):
    """A finite-horizon policy in the paper's observe-then-act convention.

    start:      int[O]             node of stage 0 entered after the first observation o_1
    actions:    tuple of int[n_t]  action of each node at stage t = 0..H-1
    successors: tuple of int[n_t, O] for t = 0..H-2: node of stage t+1 after observing o
    """

    start: np.ndarray
    actions: tuple
    successors: tuple

    @property
    def horizon(self) -> int:
        return len(self.actions)


def policy_graph_from_tree(acts) -> PolicyGraph:
    """Policy tree (tuple of arrays acts[t] of shape (O,)*(t+1)) -> an equivalent graph."""
    horizon = len(acts)
    num_obs = np.asarray(acts[0]).shape[0]
    actions = tuple(np.asarray(a).reshape(-1) for a in acts)
    # Node index at stage t = the flattened (row-major) history o_1..o_{t+1}.
    successors = tuple(
        (np.arange(num_obs**(t + 1))[:, None] * num_obs + np.arange(num_obs)[None, :])
        for t in range(horizon - 1)
    )
    return PolicyGraph(np.arange(num_obs), actions, successors)


def policy_graph_from_alpha_policy(policy) -> PolicyGraph:
    """`inference.planning.AlphaPolicy` (observe-first) -> PolicyGraph (same plan, same nodes)."""
    if policy.convention != "observe_first":
        raise ValueError("policy graphs here follow the observe-first convention, got "
                         f"{policy.convention!r}")
    return PolicyGraph(np.asarray(policy.root), tuple(np.asarray(a) for a in policy.actions),
                       tuple(np.asarray(c) for c in policy.children[:-1]))


def _validate_graph(graph: PolicyGraph, num_actions: int, num_obs: int) -> None:
    if graph.horizon < 1:
        raise ValueError("policy graph has horizon 0")
    if np.asarray(graph.start).shape != (num_obs,):
        raise ValueError(f"graph.start must have shape ({num_obs},), got {np.shape(graph.start)}")
    for t, acts in enumerate(graph.actions):
        acts = np.asarray(acts)
        if acts.ndim != 1 or acts.min() < 0 or acts.max() >= num_actions:
            raise ValueError(f"graph.actions[{t}] must be a vector of actions in [0, {num_actions})")
    if len(graph.successors) != graph.horizon - 1:
        raise ValueError("graph.successors must have one entry per stage but the last")
    for t, succ in enumerate(graph.successors):
        succ = np.asarray(succ)
        n_next = len(graph.actions[t + 1])
        if succ.shape != (len(graph.actions[t]), num_obs) or succ.min() < 0 or succ.max() >= n_next:
            raise ValueError(
                f"graph.successors[{t}] must have shape ({len(graph.actions[t])}, {num_obs}) "
                f"with entries in [0, {n_next})"
            )


def interval_extreme(lower, upper, values, *, maximise: bool = False):
    """min (or max) of sum_i x_i v_i over {lower <= x <= upper, sum x = 1}, batched on the last axis.

    The LP's solution is greedy: start from `lower` and pour the remaining mass into the cheapest
    (dearest) entries first, each up to its upper bound. Requires sum(lower) <= 1 <= sum(upper).
    """
    order = jnp.argsort(-values if maximise else values, axis=-1)
    lo = jnp.take_along_axis(lower, order, axis=-1)
    cap = jnp.take_along_axis(upper, order, axis=-1) - lo
    remaining = 1.0 - jnp.sum(lower, axis=-1, keepdims=True)
    before = jnp.cumsum(cap, axis=-1) - cap
    extra = jnp.clip(remaining - before, 0.0, cap)
    v = jnp.take_along_axis(values, order, axis=-1)
    return jnp.sum((lo + extra) * v, axis=-1)


def _stage_values(next_values, succ, acts, T_lo, T_hi, E_lo, E_hi, R, maximise):
    """V_t[q, s] from V_{t+1}[q', s'] for one stage (worst or best rows)."""
    # W[q, s', o] = V_{t+1}(succ[q, o], s'): the continuation after entering s' and seeing o.
    W = jnp.transpose(next_values[succ], (0, 2, 1))
    U = interval_extreme(E_lo[None], E_hi[None], W, maximise=maximise)  # [n_t, S]
    lo = T_lo[acts]  # [n_t, S, S]
    hi = T_hi[acts]
    cont = interval_extreme(lo, hi, jnp.broadcast_to(U[:, None, :], lo.shape), maximise=maximise)
    return R[:, acts].T + cont


def robust_policy_value(graph: PolicyGraph, T_lo, T_hi, E_lo, E_hi, R, b0, *, maximise=False):
    """Worst-case (or best-case) value of `graph` over the interval sets of T and E.

    T_lo/T_hi: [A, S, S]; E_lo/E_hi: [S, O] (observation of the state entered); R: [S, A];
    b0: [S]. Returns a float. With T_lo == T_hi == T and E_lo == E_hi == E it is the exact value.
    """
    T_lo, T_hi, E_lo, E_hi, R, b0 = (jnp.asarray(x) for x in (T_lo, T_hi, E_lo, E_hi, R, b0))
    num_actions = T_lo.shape[0]
    num_obs = E_lo.shape[1]
    _validate_graph(graph, num_actions, num_obs)
    for name, lo, hi in (("T", T_lo, T_hi), ("E", E_lo, E_hi)):
        if bool(jnp.any(lo > hi + 1e-9)):
            raise ValueError(f"{name}_lo exceeds {name}_hi somewhere")
        if bool(jnp.any(jnp.sum(lo, -1) > 1 + 1e-6)) or bool(jnp.any(jnp.sum(hi, -1) < 1 - 1e-6)):
            raise ValueError(f"the {name} interval set is empty for some row (sum lo > 1 or sum hi < 1)")
    acts_last = jnp.asarray(graph.actions[-1])
    values = R[:, acts_last].T  # [n_{H-1}, S]
    for t in range(graph.horizon - 2, -1, -1):
        values = _stage_values(
            values, jnp.asarray(graph.successors[t]), jnp.asarray(graph.actions[t]),
            T_lo, T_hi, E_lo, E_hi, R, maximise,
        )
    # First step: observe o_1 ~ E(.|s_1), then enter start[o_1].
    first = values[jnp.asarray(graph.start)].T  # [S, O]
    per_state = interval_extreme(E_lo, E_hi, first, maximise=maximise)
    return float(jnp.dot(b0, per_state))


def policy_graph_value(graph: PolicyGraph, T, E, R, b0) -> float:
    """Exact value of a policy graph on one model (T[A,S,S], E[S,O], R[S,A], b0[S])."""
    return robust_policy_value(graph, T, T, E, E, R, b0)


def optimistic_value_bound(T_lo, T_hi, R, b0, horizon: int) -> float:
    """Upper bound on the H-step optimal value of every POMDP whose T lies in the interval set.

    Full observability can only help, and the optimistic row can only help: the fully observed
    MDP's value with the best row at every step bounds V* of every model in the set.
    """
    T_lo, T_hi, R, b0 = (jnp.asarray(x) for x in (T_lo, T_hi, R, b0))
    values = jnp.max(R, axis=1)
    for _ in range(horizon - 1):
        cont = interval_extreme(T_lo, T_hi, jnp.broadcast_to(values, T_lo.shape), maximise=True)
        values = jnp.max(R + cont.T, axis=1)
    return float(jnp.dot(b0, values))


interval_extreme = jax.jit(interval_extreme, static_argnames="maximise")
