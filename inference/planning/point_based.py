"""Point-based (PBVI-style) solver: backups over a simulated belief set, with the fast informed
bound refined by sawtooth interpolation as the upper bound.

The returned plans carry actions and child pointers, so the policy's value is exact (a lower
bound on the optimum). Host-side belief simulation draws from named numpy streams of the key
(`models.rng.streams`): "beliefs" for the belief set, "expansion" for the policy's visits.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from inference.planning.bounds import _fib_q, _sawtooth
from inference.planning.policy import (
    AlphaPolicy,
    _alpha_policy_from_sets,
    evaluate_graph,
)
from inference.planning.trees import _arrays, _np_arrays
from models.pomdp import POMDP
from models.rng import streams


def _choice(rng, p):
    return rng.choice(p.shape[0], p=p / p.sum())  # renormalise float32 rounding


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




def _gather_beliefs(rng: np.random.Generator, pomdp: POMDP, horizon: int, num_beliefs: int,
                    convention: str, Qfib, extra=None):
    """Belief set: b0, the first-observation posteriors, simulated beliefs and random ones.

    Trajectories mix uniformly random actions with actions greedy for the fast informed bound.
    """
    T, E3, E1, _, b0 = _np_arrays(pomdp)
    S, O, A = pomdp.num_states, pomdp.num_obs, pomdp.num_actions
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


def _policy_beliefs(pomdp: POMDP, policy: AlphaPolicy, rng: np.random.Generator,
                    count: int) -> np.ndarray:
    """Beliefs visited when running `policy` on `pomdp` (for belief-set expansion)."""
    T, E3, E1, _, b0 = _np_arrays(pomdp)
    graph = policy.graph
    out = []
    for _ in range(count):  # each episode adds H - 1 beliefs (none at H = 1)
        if len(out) >= count:
            break
        s = _choice(rng, b0)
        b = b0
        if graph.convention == "observe_first":
            o = _choice(rng, E1[s])
            b = b0 * E1[:, o]
            b = b / b.sum()
            node = int(graph.start[o])
        else:
            node = int(graph.start)
        for t in range(graph.horizon - 1):
            a = int(graph.actions[t][node])
            s = _choice(rng, T[a, s])
            o = _choice(rng, E3[a, s])
            b = (b @ T[a]) * E3[a, :, o]
            b = b / b.sum()
            out.append(b)
            node = int(graph.successors[t][node, o])
    return np.array(out[:count]).reshape(-1, pomdp.num_states)


def point_based(key, pomdp: POMDP, horizon: int, discount: float, convention: str, *,
                num_beliefs: int, sawtooth: bool, rounds: int):
    """`rounds` rounds of PBVI; returns (policy, exact value, upper bound at b0, info)."""
    T, E3, E1, R, b0 = _arrays(pomdp)
    dtype = T.dtype
    Qfib = _fib_q(T, E3, R, discount, horizon)
    extra = None
    for r in range(rounds):
        key, k_r = jax.random.split(key)
        rng = streams(k_r, ("beliefs", "expansion"))  # one stream per draw, never shared
        B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib, extra)
        Gs, As, Cs, Us = _point_based_core(T, E3, R, jnp.asarray(B, dtype), Qfib, discount,
                                           horizon, sawtooth)
        sets = [(np.asarray(Gs[k], np.float64), np.asarray(As[k]), np.asarray(Cs[k]))
                for k in range(horizon)]
        sets[0] = (sets[0][0], sets[0][1], np.zeros((B.shape[0], 0), np.int64))
        policy, value = _alpha_policy_from_sets(sets, np.asarray(b0, np.float64),
                                                np.asarray(E1, np.float64), convention)
        if r + 1 < rounds:  # next round: add beliefs visited by the current policy
            extra = _policy_beliefs(pomdp, policy, rng["expansion"], num_beliefs // 2)
    value = evaluate_graph(pomdp, policy, discount=discount)  # exact, float64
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
