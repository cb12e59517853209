"""Beliefs and Monte Carlo rollouts: `belief_update`, and `rollout` of any policy (through its
`PolicyGraph`) on a true model that may differ from the planning model."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from inference.planning.policy import as_policy_graph
from inference.planning.trees import _arrays
from models.pomdp import POMDP
from models.validation import is_concrete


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
    if is_concrete(total) and float(total) <= 0.0:
        raise ValueError(f"observation {o} has probability 0 after action {a} in this belief")
    return unnorm / total


class RolloutResult(NamedTuple):
    """Monte Carlo estimate of a policy's value: mean return, its standard error, episodes."""

    mean: float
    stderr: float
    returns: jax.Array


def rollout(key, true_pomdp: POMDP, policy, horizon: int, num_episodes: int, *,
            observe: Callable | None = None, discount: float = 1.0,
            convention: str | None = None) -> RolloutResult:
    """Monte Carlo return of `policy` on `true_pomdp` (which may differ from the planning model).

    Args:
      policy: a tree (`convention` says which, default observe_first), a PolicyGraph, an
        AlphaPolicy or a Plan.
      horizon: steps to simulate (at most the policy's horizon).
      observe: optional `observe(key, states[n]) -> obs[n]` replacing draws from the true
        model's E (e.g. decoding simulated sensor data).

    Returns:
      RolloutResult(mean, stderr = std / sqrt(n), returns[n]).
    """
    graph = as_policy_graph(policy, convention)
    acts = [jnp.asarray(a) for a in graph.actions]
    succ = [jnp.asarray(s) for s in graph.successors]
    start = jnp.asarray(graph.start)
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
    if graph.convention == "observe_first":
        node = start[draw_obs(k_o1, s, E1[s])]
    else:
        node = jnp.zeros(num_episodes, dtype=jnp.int32) + start
    ret = jnp.zeros(num_episodes, dtype=R.dtype)
    for t in range(horizon):
        a = acts[t][node]
        ret = ret + discount**t * R[s, a]
        if t + 1 < horizon:
            k_t, k_o = jax.random.split(step_keys[t])
            s = jax.random.categorical(k_t, jnp.log(T[a, s]))
            o = draw_obs(k_o, s, E3[a, s])
            node = succ[t][node, o]
    mean = float(ret.mean())
    stderr = float(ret.std(ddof=1) / math.sqrt(num_episodes)) if num_episodes > 1 else float("nan")
    return RolloutResult(mean, stderr, ret)
