"""The policy type, `PolicyGraph`, its converters, and the one exact evaluator of a policy.

A `PolicyGraph` is a layered controller: at stage t a set of nodes, each with an action and,
for every observation, the node entered at stage t + 1. `start` is `int[O]` (observe_first:
the stage-0 node after the first observation) or a 0-d index (act_first: the stage-0 node at
b0), so the convention is read off its shape. Trees, the exact DP's plans and point-based
alpha vectors are all converted to it; solvers, evaluators, rollouts and the robust
certificate work on it. Its value on a model is a backward recursion over (stage, node, state).

`AlphaPolicy` (a graph whose nodes carry their alpha vectors) and `Plan` (a solver's result)
are the solvers' public return types.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from inference.planning.trees import (
    _arrays,
    _check_convention,
    _check_tree,
    _level_shape,
    _np_arrays,
    _num_nodes,
)
from models.pomdp import POMDP


class PolicyGraph(NamedTuple):
    """A finite-horizon policy graph.

    start:      int[O] (observe_first: node of stage 0 after o_1) or a 0-d int (act_first)
    actions:    tuple of int[n_t]  action of each node at stage t = 0..H-1
    successors: tuple of int[n_t, O] for t = 0..H-2: node of stage t+1 after observing o
    """

    start: np.ndarray
    actions: tuple
    successors: tuple

    @property
    def horizon(self) -> int:
        """Number of decision stages H."""
        return len(self.actions)

    @property
    def convention(self) -> str:
        """"observe_first" when `start` is indexed by the first observation, else "act_first"."""
        return "act_first" if np.ndim(self.start) == 0 else "observe_first"

    def act(self, history: Sequence[int]) -> int:
        """Action after the observations `history` (length t+1 observe_first, t act_first)."""
        history = list(history)
        if self.convention == "observe_first":
            if not history:
                raise ValueError("observe_first policies act after at least one observation")
            node, rest = int(self.start[history[0]]), history[1:]
        else:
            node, rest = int(self.start), history
        if len(rest) >= self.horizon:
            raise ValueError(f"history of length {len(history)} is past the horizon")
        for t, o in enumerate(rest):
            node = int(self.successors[t][node, o])
        return int(self.actions[len(rest)][node])

    def to_tree(self, *, max_nodes: int = 2**20) -> tuple:
        """The equivalent policy tree (`acts[t]` of the graph's convention)."""
        if self.horizon > 1:
            num_obs = np.shape(self.successors[0])[1]
        else:  # horizon 1: no successors to read the observation count from
            num_obs = int(np.size(self.start)) if self.convention == "observe_first" else 1
        if _num_nodes(num_obs, self.horizon, self.convention) > max_nodes:
            raise ValueError("tree too large; use act() or the controller directly")
        node = np.atleast_1d(np.asarray(self.start))
        acts = []
        for t in range(self.horizon):
            shape = _level_shape(num_obs, t, self.convention)
            acts.append(np.asarray(self.actions[t])[node].reshape(shape).astype(np.int32))
            if t + 1 < self.horizon:
                node = np.asarray(self.successors[t])[node].reshape(-1)
        return tuple(acts)


class AlphaPolicy(NamedTuple):
    """A policy graph whose nodes are conditional plans with their alpha vectors.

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
        """Number of decision stages H."""
        return len(self.actions)

    @property
    def graph(self) -> PolicyGraph:
        """The same policy as a `PolicyGraph`."""
        return policy_graph_from_alpha_policy(self)

    def act(self, history: Sequence[int]) -> int:
        """Action after the observations `history` (length t+1 observe_first, t act_first)."""
        return self.graph.act(history)

    def to_tree(self, *, max_nodes: int = 2**20) -> tuple:
        """The equivalent policy tree (`acts[t]` of the policy's convention)."""
        return self.graph.to_tree(max_nodes=max_nodes)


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

    @property
    def graph(self) -> PolicyGraph:
        """The plan's policy as a `PolicyGraph`."""
        return as_policy_graph(self)

    def act(self, history: Sequence[int]) -> int:
        """The action after the observation history `o_1..o_t` (observe-first)."""
        if self.tree is not None:
            history = tuple(history)
            t = len(history) - 1 if self.convention == "observe_first" else len(history)
            return int(self.tree[t][history])
        return self.policy.act(history)


# ---------------------------------------------------------------------------------------------
# Converters
# ---------------------------------------------------------------------------------------------
def policy_graph_from_tree(acts, *, convention: str = "observe_first") -> PolicyGraph:
    """Policy tree (`acts[t]` of shape `(O,)*(t+1)` observe_first, `(O,)*t` act_first) -> graph.

    The node index at stage t is the flattened (row-major) observation history, so the
    successor of node h after o is `h * O + o`.
    """
    _check_convention(convention)
    horizon = len(acts)
    if convention == "observe_first":
        num_obs = np.shape(acts[0])[0]
        start, first = np.arange(num_obs), 1
    else:
        num_obs = np.shape(acts[1])[0] if horizon > 1 else 1
        start, first = np.asarray(0), 0
    actions = tuple(np.asarray(a).reshape(-1) for a in acts)
    successors = tuple(
        np.arange(num_obs ** (t + first))[:, None] * num_obs + np.arange(num_obs)[None, :]
        for t in range(horizon - 1)
    )
    return PolicyGraph(start, actions, successors)


def policy_graph_from_alpha_policy(policy: AlphaPolicy) -> PolicyGraph:
    """AlphaPolicy -> PolicyGraph (same plans, same node indices; the vectors are dropped)."""
    return PolicyGraph(np.asarray(policy.root), tuple(np.asarray(a) for a in policy.actions),
                       tuple(np.asarray(c) for c in policy.children[:-1]))


def as_policy_graph(policy, convention: str | None = None) -> PolicyGraph:
    """A PolicyGraph from a graph, an AlphaPolicy, a Plan, `(tree, convention)` or a tree
    (`convention`, default observe_first)."""
    if isinstance(policy, PolicyGraph):
        return policy
    if isinstance(policy, Plan):
        policy = policy.policy if policy.policy is not None else (policy.tree, policy.convention)
    if isinstance(policy, AlphaPolicy):
        return policy_graph_from_alpha_policy(policy)
    if isinstance(policy, tuple) and len(policy) == 2 and isinstance(policy[1], str):
        policy, convention = policy
    return policy_graph_from_tree(policy, convention=convention or "observe_first")


def check_graph(graph: PolicyGraph, num_actions: int, num_obs: int) -> None:
    """Raise a ValueError naming the field if `graph` is not a valid graph for (A, O)."""
    if graph.horizon < 1:
        raise ValueError("policy graph has horizon 0")
    start = np.asarray(graph.start)
    if start.shape not in ((num_obs,), ()):
        raise ValueError(f"graph.start must have shape ({num_obs},) (observe_first) or () "
                         f"(act_first), got {start.shape}")
    for t, acts in enumerate(graph.actions):
        acts = np.asarray(acts)
        if acts.ndim != 1 or acts.min() < 0 or acts.max() >= num_actions:
            raise ValueError(f"graph.actions[{t}] must be a vector of actions in "
                             f"[0, {num_actions})")
    if start.min() < 0 or start.max() >= len(graph.actions[0]):
        raise ValueError(f"graph.start must hold nodes in [0, {len(graph.actions[0])})")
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


# ---------------------------------------------------------------------------------------------
# The evaluator (one recursion, numpy float64 on the host or jax for jit / grad)
# ---------------------------------------------------------------------------------------------
def _graph_value(xp, graph: PolicyGraph, T, E3, E1, R, b0, discount):
    """Exact value at b0: alpha_t[k, s] = R(s, a_k) + discount sum_s' T(s'|s, a_k)
    sum_o E(o|s', a_k) alpha_{t+1}[succ_t[k, o], s']; `xp` is numpy or jax.numpy."""
    alpha = None
    for t in reversed(range(graph.horizon)):
        a = graph.actions[t]
        new = R.T[a]  # [n_t, S]
        if alpha is not None:
            w = xp.einsum("kso,kos->ks", E3[a], alpha[graph.successors[t]])
            new = new + discount * xp.einsum("kst,kt->ks", T[a], w)
        alpha = new
    if np.ndim(graph.start) == 0:  # act_first
        return b0 @ alpha[graph.start]
    return xp.einsum("s,so,os->", b0, E1, alpha[graph.start])


_graph_value_jax = jax.jit(lambda *args: _graph_value(jnp, *args))


def graph_value(graph: PolicyGraph, T, E3, E1, R, b0, discount=1.0):
    """Pure jax core (jit / grad friendly, no validation): exact value of `graph` at b0.

    T[A, S, S], E3[A, S, O] (observation of the state entered after each action), E1[S, O]
    (first observation), R[S, A], b0[S].
    """
    graph = PolicyGraph(jnp.asarray(graph.start), tuple(jnp.asarray(a) for a in graph.actions),
                        tuple(jnp.asarray(s) for s in graph.successors))
    return _graph_value_jax(graph, T, E3, E1, R, b0, discount)


def evaluate_graph(pomdp: POMDP, policy, *, discount: float = 1.0) -> float:
    """Exact value at b0 of a policy (any form `as_policy_graph` takes), in float64 numpy.

    Independent of any (possibly float32) alpha vectors stored in the policy.
    """
    graph = as_policy_graph(policy)
    check_graph(graph, pomdp.num_actions, pomdp.num_obs)
    graph = PolicyGraph(np.asarray(graph.start), tuple(np.asarray(a) for a in graph.actions),
                        tuple(np.asarray(s) for s in graph.successors))
    return float(_graph_value(np, graph, *_np_arrays(pomdp), discount))


def evaluate_controller(pomdp: POMDP, policy: AlphaPolicy, *, discount: float = 1.0) -> float:
    """Exact value at b0 of an AlphaPolicy (or any policy), recomputed in float64 from its
    actions and children (`evaluate_graph`)."""
    return evaluate_graph(pomdp, policy, discount=discount)


def evaluate_policy(pomdp: POMDP, acts, *, discount: float = 1.0,
                    convention: str = "observe_first"):
    """Exact value `V^f` of the policy tree `acts` at `b0`, by a backward recursion.

    Returns a jax scalar; differentiable (jax.grad) with respect to the POMDP's arrays, e.g.
    `jax.grad(lambda T: evaluate_policy(dataclasses.replace(m, T=T), acts))(m.T)`.
    """
    _check_convention(convention)
    acts = _check_tree(acts, pomdp.num_actions, pomdp.num_obs, convention, batched=False)
    return graph_value(policy_graph_from_tree(acts, convention=convention), *_arrays(pomdp),
                       discount)


def _alpha_policy_from_sets(sets: list, b0: np.ndarray, E1: np.ndarray, convention: str):
    """Choose root plans at b0 from `[Gamma_1..Gamma_H]` (`(vectors, actions, children)`) and
    order the levels forward; return (policy, value)."""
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
