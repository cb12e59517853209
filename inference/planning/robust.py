"""Robust certificates: bracket a policy's value over interval confidence sets of T and E.

The paper's certificate inverts Theorem 2 (alpha = eps / (2 H^2 |S| Rmax) entrywise), which at 60
states is vacuous for any realistic amount of data. Here the learned model's uncertainty is kept
as intervals instead:

- every transition row T(.|s, a) lies in a box [T_lo, T_hi] intersected with the simplex (from
  the PAC half-widths, with a union bound so that all rows hold at once with confidence delta);
- every observation row E(.|s) lies in a box [E_lo, E_hi] (the Monte Carlo intervals of the
  confusion matrix, simultaneous over the matrix).

A policy is a `PolicyGraph` (`inference.planning.policy`, observe-first here): at each stage a
finite set of nodes, each with an action and, for every observation, the node to move to. Its
value on any model is a backward recursion over (stage, node, state), so it is exact and
polynomial, unlike a sum over observation histories.

`robust_policy_value` runs that recursion taking, at every (stage, node, state), the worst (or
best) row inside each box. The adversary may pick a different row at every step, a superset of
the single true model, so the result brackets the value on every model in the confidence set:
if the true (T, E) lies in the set (probability >= delta), V_lower <= V^f_M <= V_upper. The
bracket holds for every policy graph at once on that event, so a graph may be chosen from the
sets themselves: `complete_branches` rewires the branches that the learned model never reaches
to maximise V_lower. `optimistic_value_bound` bounds the optimal value of every model in the set
from above (the optimistic fully observed MDP, and with the observation set also a robust fast
informed bound), so V*_M - V_lower bounds the loss of the policy.

Both evaluators compute in float64 and round outward by a bound on their floating-point error
stated in their docstrings (`_LP_ERR`), so the bracket holds for the computed numbers too.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from inference.planning.policy import (
    PolicyGraph,
    _graph_value,
    check_graph,
    policy_graph_from_alpha_policy,
    policy_graph_from_tree,
)
from models.validation import format_index, is_concrete

__all__ = [
    "PolicyGraph",
    "complete_branches",
    "interval_extreme",
    "optimistic_value_bound",
    "policy_graph_from_alpha_policy",
    "policy_graph_from_tree",
    "policy_graph_value",
    "robust_policy_value",
]

# Rounding bound of one `interval_extreme` call over n entries: |computed - exact| <=
# _LP_ERR * n * eps * C * max|v|, eps the dtype's machine epsilon and C = max(1, sum(upper)).
# The greedy weights are a cumulative sum of the capacities, each within (n + 2) eps / 2 * C
# of the exact one; since the capacities tile [0, sum(cap)], the weight vector moves by at most
# about 5 times that in l1 (only the intervals next to the cut point move by more than their
# own rounding), so the weighted sum moves by that times max|v|; the n-term dot product adds
# n eps / 2 max|v| and `lo + extra` eps / 2: (3 n + 6) eps C max|v| <= 9 n eps C max|v| in all.
# The sort is on the computed values, and the LP's value is 1-Lipschitz in them (weights >= 0
# summing to 1), so errors already in `values` pass through unamplified.
_LP_ERR = 10


@jax.jit(static_argnames="maximise")
def interval_extreme(lower, upper, values, *, maximise: bool = False):
    """min (or max) of sum_i x_i v_i over {lower <= x <= upper, sum x = 1}, batched (last axis).

    The LP's solution is greedy: start from `lower` and pour the remaining mass into the cheapest
    (dearest) entries first, each up to its upper bound. Requires sum(lower) <= 1 <= sum(upper).
    The three arrays broadcast; `values` is sorted before broadcasting, so many boxes against
    one value row sort it once.
    """
    shape = jnp.broadcast_shapes(lower.shape, upper.shape, values.shape)
    order = jnp.broadcast_to(jnp.argsort(-values if maximise else values, axis=-1), shape)
    lower, upper, values = (jnp.broadcast_to(x, shape) for x in (lower, upper, values))
    lo = jnp.take_along_axis(lower, order, axis=-1)
    cap = jnp.take_along_axis(upper, order, axis=-1) - lo
    remaining = 1.0 - jnp.sum(lower, axis=-1, keepdims=True)
    before = jnp.cumsum(cap, axis=-1) - cap
    extra = jnp.clip(remaining - before, 0.0, cap)
    v = jnp.take_along_axis(values, order, axis=-1)
    return jnp.sum((lo + extra) * v, axis=-1)


def _row_mass(upper):
    """C = max(1, the largest row sum of `upper`): the mass scale in the rounding bound."""
    return jnp.maximum(1.0, jnp.max(jnp.sum(upper, axis=-1)))


def _stage_values(next_values, succ, acts, T_lo, T_hi, E_lo, E_hi, R, maximise):
    """V_t[q, s] from V_{t+1}[q', s'] for one stage (worst or best rows)."""
    # W[q, s', o] = V_{t+1}(succ[q, o], s'): the continuation after entering s' and seeing o.
    W = jnp.transpose(next_values[succ], (0, 2, 1))
    U = interval_extreme(E_lo[None], E_hi[None], W, maximise=maximise)  # [n_t, S]
    lo = T_lo[acts]  # [n_t, S, S]
    hi = T_hi[acts]
    cont = interval_extreme(lo, hi, U[:, None, :], maximise=maximise)  # one sort per node
    return R[:, acts].T + cont


def _robust_value(graph: PolicyGraph, T_lo, T_hi, E_lo, E_hi, R, b0, maximise):
    """Pure core (jit friendly, no validation) of `robust_policy_value`: a jax scalar, rounded
    outward by the bound in `robust_policy_value`'s docstring."""
    S, O = E_lo.shape
    eps = jnp.finfo(jnp.result_type(T_lo, E_lo, R, b0, float)).eps
    r_max = jnp.max(jnp.abs(R))
    per_stage = eps * (_LP_ERR * (S * _row_mass(T_hi) + O * _row_mass(E_hi)) + 1)
    values = R[:, jnp.asarray(graph.actions[-1])].T  # [n_{H-1}, S]
    err = 0.0
    for t in range(graph.horizon - 2, -1, -1):
        err = err + per_stage * (jnp.max(jnp.abs(values)) + r_max)
        values = _stage_values(
            values, jnp.asarray(graph.successors[t]), jnp.asarray(graph.actions[t]),
            T_lo, T_hi, E_lo, E_hi, R, maximise,
        )
    # First step: observe o_1 ~ E(.|s_1), then enter start[o_1].
    first = values[jnp.asarray(graph.start)].T  # [S, O]
    per_state = interval_extreme(E_lo, E_hi, first, maximise=maximise)
    mass = jnp.maximum(1.0, jnp.sum(jnp.abs(b0)))
    err = mass * (err + eps * (_LP_ERR * O * _row_mass(E_hi) + S) * jnp.max(jnp.abs(values)))
    value = jnp.dot(b0, per_state)
    return value + err if maximise else value - err


_robust_value_jit = jax.jit(_robust_value, static_argnames="maximise")
_stage_values_jit = jax.jit(_stage_values, static_argnames="maximise")


def _padded(graph: PolicyGraph) -> PolicyGraph:
    """The same policy with each stage's nodes padded to a power of two (copies of node 0,
    never reached), so graphs of similar size share one compiled evaluator."""
    def pad(x, n):
        return np.concatenate([x, np.repeat(x[:1], n - len(x), axis=0)])

    sizes = [1 << max(0, int(len(a)) - 1).bit_length() for a in graph.actions]
    actions = tuple(pad(np.asarray(a), n) for a, n in zip(graph.actions, sizes))
    successors = tuple(pad(np.asarray(s), n) for s, n in zip(graph.successors, sizes))
    return PolicyGraph(np.asarray(graph.start), actions, successors)


def _check_intervals(name: str, lo, hi) -> None:
    """Raise naming the first entry with lo > hi, or the first row whose set is empty."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.shape != hi.shape:
        raise ValueError(f"{name}_lo has shape {lo.shape} but {name}_hi has {hi.shape}")
    bad = np.argwhere(lo > hi + 1e-9)
    if bad.size:
        raise ValueError(f"{format_index(name + '_lo', bad[0])} > "
                         f"{format_index(name + '_hi', bad[0])} ({lo[tuple(bad[0])]} > "
                         f"{hi[tuple(bad[0])]})")
    for side, sums, bad_rows in (("lo", lo.sum(-1), lo.sum(-1) > 1 + 1e-6),
                                 ("hi", hi.sum(-1), hi.sum(-1) < 1 - 1e-6)):
        rows = np.argwhere(bad_rows)
        if rows.size:
            r = ", ".join(str(int(i)) for i in rows[0])
            raise ValueError(f"the {name} interval set is empty at row {name}[{r}, :]: "
                             f"sum({name}_{side}[{r}, :]) = {sums[tuple(rows[0])]:.6g}")


def _float64(*arrays):
    """The arrays as float64 jax arrays (call inside `jax.enable_x64(True)`)."""
    return tuple(jnp.asarray(x, jnp.float64) for x in arrays)


def robust_policy_value(graph: PolicyGraph, T_lo, T_hi, E_lo, E_hi, R, b0, *, maximise=False):
    """Worst-case (or best-case) value of `graph` over the interval sets of T and E.

    T_lo/T_hi: [A, S, S]; E_lo/E_hi: [S, O] (observation of the state entered); R: [S, A];
    b0: [S]. With T_lo == T_hi == T and E_lo == E_hi == E it is the exact value, rounded
    outward. Returns a float, computed in float64 whatever the inputs' dtype; under `jax.jit`
    (`maximise` static) a jax scalar in the inputs' dtype, and the inputs are not validated.

    Rounding: the lower value is decreased (the upper increased) by
        max(1, sum|b0|) * [sum_{t<H-1} k (max|V_{t+1}| + max|R|)
                           + eps (10 O C_E + S) max|V_0|],
        k = eps (10 (S C_T + O C_E) + 1),
    eps the dtype's machine epsilon (2^-52 in float64), C_T, C_E = max(1, the largest row sum
    of T_hi, E_hi) and V_t the computed stage values. Each stage's computed values are within k
    (max|V_{t+1}| + max|R|) of the exact interval recursion applied to the computed V_{t+1}
    (two interval LPs of S and O entries, bound at `_LP_ERR`, plus the reward's addition); the
    recursion is monotone and shifts by exactly c when every V_{t+1} does, so the accumulated
    shift bounds the distance to the exact bracket. For values of order H max|R| it is about
    10 H^2 (S C_T + O C_E) eps relative: 4e-12 at S = 60, O = 6, H = 8, C_T = 4.
    """
    if graph.convention != "observe_first":
        raise ValueError("the robust certificate follows the observe-first convention")
    if not is_concrete(graph, (T_lo, T_hi, E_lo, E_hi, R, b0)):
        args = tuple(jnp.asarray(x) for x in (T_lo, T_hi, E_lo, E_hi, R, b0))
        return _robust_value(graph, *args, maximise)
    with jax.enable_x64(True):
        args = _float64(T_lo, T_hi, E_lo, E_hi, R, b0)
        check_graph(graph, args[0].shape[0], args[2].shape[1])
        _check_intervals("T", args[0], args[1])
        _check_intervals("E", args[2], args[3])
        return float(_robust_value_jit(_padded(graph), *args, maximise=maximise))


def policy_graph_value(graph: PolicyGraph, T, E, R, b0) -> float:
    """Exact value of a policy graph on one model (T[A,S,S], E[S,O], R[S,A], b0[S]), float64."""
    T, E, R, b0 = (np.asarray(x, np.float64) for x in (T, E, R, b0))
    check_graph(graph, T.shape[0], E.shape[1])
    graph = PolicyGraph(np.asarray(graph.start), tuple(np.asarray(a) for a in graph.actions),
                        tuple(np.asarray(s) for s in graph.successors))
    E3 = np.broadcast_to(E, (T.shape[0],) + E.shape)
    return float(_graph_value(np, graph, T, E3, E, R, b0, 1.0))


# ---------------------------------------------------------------------------------------------
# Branch completion
# ---------------------------------------------------------------------------------------------
def _reached(graph: PolicyGraph, T, E, b0):
    """Which branches the model (T, E, b0) reaches with positive probability: (start [O],
    [[n_t, O] for t < H-1]) booleans, by a forward pass of P(stage-t node q, state s)."""
    first = b0[:, None] * E  # [S, O]: P(s_1, o_1)
    keep_start = first.sum(axis=0) > 0
    occupancy = np.zeros((len(graph.actions[0]), len(b0)))
    np.add.at(occupancy, np.asarray(graph.start), first.T)
    keep = []
    for t, succ in enumerate(graph.successors):
        succ = np.asarray(succ)
        entered = np.einsum("qs,qst->qt", occupancy, T[np.asarray(graph.actions[t])])
        seen = entered[:, :, None] * E[None]  # [n_t, S, O]: P(node, s', o)
        keep.append(seen.sum(axis=1) > 0)
        occupancy = np.zeros((len(graph.actions[t + 1]), len(b0)))
        np.add.at(occupancy, succ.reshape(-1),
                  np.transpose(seen, (0, 2, 1)).reshape(-1, len(b0)))
    return keep_start, keep


def _possible_states(T_hi, b0, horizon: int):
    """Boolean [H, S]: states possible at each stage under some model of the sets (support of
    b0, then one step of T_hi > 0 under any action), an over-approximation for every policy."""
    out = [np.asarray(b0) > 0]
    for _ in range(horizon - 1):
        out.append((out[-1][None, :, None] & (T_hi > 0)).any(axis=(0, 1)))
    return np.stack(out)


def _rewired(successors, keep, next_values, E_hi, states_by_obs, only=None):
    """`successors` [n, O] with the unkept branches (of observation `only`, or all) sent to the
    node of least worst-case shortfall max_{s' in states_by_obs[o]} E_hi(o|s') (max_q V[q, s']
    - V[q', s']); ties and empty state sets keep the old node. `next_values` [n', S] holds the
    real nodes only."""
    out = np.array(successors)
    shortfall = next_values.max(axis=0)[None] - next_values  # [n', S] >= 0
    for o in range(out.shape[1]) if only is None else (only,):
        states, free = states_by_obs[o], ~keep[:, o]
        if not states.any() or not free.any():
            continue
        score = -(E_hi[:, o] * shortfall)[:, states].max(axis=1)
        best = int(np.argmax(score))
        old = out[free, o]
        out[free, o] = np.where(score[old] >= score[best], old, best)
    return out


def _lower_from(values, t, graph: PolicyGraph, args):
    """Robust lower value at b0 (before rounding) from the stage-t values V_t[q, s], running
    `graph`'s stages t-1..0 and its start."""
    for k in range(t - 1, -1, -1):
        values = _stage_values_jit(values, jnp.asarray(graph.successors[k]),
                                   jnp.asarray(graph.actions[k]), *args[:5], maximise=False)
    first = values[jnp.asarray(graph.start)].T  # [S, O]
    return float(jnp.dot(args[5], interval_extreme(args[2], args[3], first)))


def complete_branches(graph: PolicyGraph, T_lo, T_hi, E_lo, E_hi, R, b0, *,
                      model) -> PolicyGraph:
    """The same policy with its unreached branches rewired to raise the robust lower value.

    A planner's graph (`policy_graph_from_alpha_policy` of a point-based policy) sends the
    observations that its model gives probability zero to an arbitrary node (plan 0). Under the
    interval sets those branches are reachable, and `robust_policy_value`'s adversary steers
    into them. Here, with `model = (T_hat, E_hat)` (the learned model, with this b0): a branch
    (t, q, o), or a first observation o, is *reached* when the model sees o at stage-t node q
    with positive probability (a forward pass in float64), and keeps its successor; only the
    others may change, so the value on the learned model is exactly the same.

    A backward pass re-chooses them. At stage t, with the robust lower values V_{t+1}[q', s']
    of the completed later stages known, an unreached branch goes to the node q' minimising
    max_{s' in P} E_hi(o|s') (max_q'' V_{t+1}[q'', s'] - V_{t+1}[q', s']), P the states where o
    can be seen at stage t+1 under some model of the sets (E_hi(o|s') > 0, reachable from b0's
    support under T_hi > 0). The branch carries at most E_hi(o|s') of the mass entering s', so
    this is the least worst-case loss, against the best node at each state, over every belief
    on P; the learned model says nothing about that belief (ties, and branches with P empty,
    keep their node). It scored better than max_q' min_{s' in P} V_{t+1}[q', s'] on random
    sparse models (S = 4 and 60). A node's successor is shared by all its
    states, so this greedy choice can lower the value elsewhere: the stage's rewiring is kept
    only if it raises the robust lower value at b0 (the earlier stages as in `graph`) by more
    than 1e-9 (1 + |value|), else each observation's rewiring is tried alone. So the completed
    graph's robust lower value is at least the original's (the margin is far above the rounding
    bound of `robust_policy_value`).

    The certificate stays valid: on the event that the true model lies in the sets, the bracket
    of `robust_policy_value` holds for every policy graph at once, so the graph may be chosen
    as any function of the data and the sets, this one included; the certificate is then about
    the completed graph, which is the policy to deploy.
    """
    if graph.convention != "observe_first":
        raise ValueError("the robust certificate follows the observe-first convention")
    with jax.enable_x64(True):
        args = _float64(T_lo, T_hi, E_lo, E_hi, R, b0)
        check_graph(graph, args[0].shape[0], args[2].shape[1])
        _check_intervals("T", args[0], args[1])
        _check_intervals("E", args[2], args[3])
        T_hat, E_hat = (np.asarray(x, np.float64) for x in model)
        if T_hat.shape != args[0].shape or E_hat.shape != args[2].shape:
            raise ValueError(f"model must be (T_hat {args[0].shape}, E_hat {args[2].shape}), "
                             f"got shapes {T_hat.shape}, {E_hat.shape}")
        keep_start, keep = _reached(graph, T_hat, E_hat, np.asarray(args[5]))
        T_hi_np, E_hi_np = np.asarray(args[1]), np.asarray(args[3])
        possible = _possible_states(T_hi_np, np.asarray(args[5]), graph.horizon)
        seen = E_hi_np > 0  # [S, O]
        # Work on the padded graph (one compiled stage per padded size); padding rows are
        # kept as they are, never chosen, and cut off at the end.
        padded = _padded(graph)
        n_real = [len(a) for a in graph.actions]
        keep = [np.concatenate([k, np.ones((len(s) - len(k), k.shape[1]), bool)])
                for k, s in zip(keep, padded.successors)]
        successors = list(padded.successors)
        start = np.array(graph.start)
        values = args[4][:, jnp.asarray(padded.actions[-1])].T
        best_value = _lower_from(values, graph.horizon - 1, padded, args)
        for t in range(graph.horizon - 2, -1, -1):
            next_values = np.asarray(values)[:n_real[t + 1]]
            states = [possible[t + 1] & seen[:, o] for o in range(seen.shape[1])]
            for only in [None] + list(range(seen.shape[1])):  # the stage, then one o at a time
                candidate = _rewired(successors[t], keep[t], next_values, E_hi_np, states,
                                     only)
                if np.array_equal(candidate, successors[t]):
                    continue
                cand_values = _stage_values_jit(values, jnp.asarray(candidate),
                                                jnp.asarray(padded.actions[t]), *args[:5],
                                                maximise=False)
                # stages < t are still `graph`'s
                value = _lower_from(cand_values, t, padded._replace(start=start,
                                    successors=tuple(successors)), args)
                if value > best_value + 1e-9 * (1 + abs(best_value)):
                    successors[t], best_value = candidate, value
                    if only is None:
                        break
            values = _stage_values_jit(values, jnp.asarray(successors[t]),
                                       jnp.asarray(padded.actions[t]), *args[:5], maximise=False)
        # The first observation's node, by the same rule on the stage-0 values.
        first = np.asarray(values)[:n_real[0]]
        candidate = _rewired(start[None], keep_start[None], first, E_hi_np,
                             [possible[0] & seen[:, o] for o in range(seen.shape[1])])[0]
        if not np.array_equal(candidate, start):
            value = float(jnp.dot(args[5], interval_extreme(
                args[2], args[3], values[jnp.asarray(candidate)].T)))
            if value > best_value + 1e-9 * (1 + abs(best_value)):
                start = candidate
    successors = [np.asarray(s)[:n] for s, n in zip(successors, n_real)]
    return PolicyGraph(start, tuple(np.asarray(a) for a in graph.actions), tuple(successors))


# ---------------------------------------------------------------------------------------------
# Upper bounds on V*
# ---------------------------------------------------------------------------------------------
# The robust FIB backup enumerates the maps sigma: observation -> next action when there are at
# most this many (A^O; 729 on the driving testbed), else it takes the cheaper relaxation.
_MAX_ASSIGNMENTS = 4096


def _tight_obs_upper(E_lo, E_hi):
    """E(o|s) <= min(E_hi, 1 - sum_{o' != o} E_lo), the latter rounded up by (O + 2) eps."""
    O = E_lo.shape[-1]
    eps = jnp.finfo(E_lo.dtype).eps
    rest = 1.0 - (jnp.sum(E_lo, axis=-1, keepdims=True) - E_lo) + (O + 2) * eps
    return jnp.minimum(E_hi, jnp.maximum(rest, 0.0))


def _fib_enumerated(T_lo, T_hi, E_lo, E_hi, Q):
    """max over the sets of the FIB continuation, exactly: [S, A] and the u_sigma [N, S'].

    sum_o max_a' sum_s' T(s') E(o|s') Q(s', a') = max_sigma sum_s' T(s') sum_o E(o|s')
    Q(s', sigma(o)); for each sigma the E rows (independent per s', weighted by T >= 0) and
    then the T row are interval LPs."""
    A, S, _ = T_lo.shape
    O = E_lo.shape[1]
    sigma = np.array(list(itertools.product(range(A), repeat=O)))  # [N, O]
    u = interval_extreme(E_lo, E_hi, jnp.transpose(Q[:, sigma], (1, 0, 2)), maximise=True)
    # T-LPs for every (a, s, sigma) in chunks of sigma (one sort per sigma), padded with
    # copies of sigma 0, which leave the max unchanged.
    chunk = max(1, min(len(sigma), (1 << 22) // (A * S * S)))
    n_chunks = -(-len(sigma) // chunk)
    padded = jnp.concatenate([u, jnp.repeat(u[:1], n_chunks * chunk - len(sigma), axis=0)])

    def best(u_c):  # [chunk, S'] -> [A, S]
        lp = interval_extreme(T_lo[:, :, None, :], T_hi[:, :, None, :], u_c[None, None],
                              maximise=True)
        return lp.max(axis=-1)

    per_chunk = jax.lax.map(best, padded.reshape(n_chunks, chunk, S))
    return per_chunk.max(axis=0).T, u


def _fib_split(T_lo, T_hi, E_up, Q):
    """The relaxed FIB continuation m + sum_o max_a' max_T sum_s' T(s') Eu(o|s') (Q - m):
    [S, A], and D K (the largest it can exceed m by; D = max Q - m, K = sum_o max_s' Eu)."""
    low = Q.min()
    G = E_up.T[:, None, :] * (Q - low).T[None]  # [O, A', S'] >= 0
    lp = interval_extreme(T_lo[:, :, None, None, :], T_hi[:, :, None, None, :], G[None, None],
                          maximise=True)  # [A, S, O, A']
    return (low + lp.max(axis=-1).sum(axis=-1)).T, (Q.max() - low) * jnp.sum(E_up.max(axis=0))


def _optimistic_core(T_lo, T_hi, E_lo, E_hi, R, b0, horizon: int):
    """Pure core of `optimistic_value_bound` (E_lo None: the MDP bound only), rounded up."""
    A, S, _ = T_lo.shape
    eps = jnp.finfo(T_lo.dtype).eps
    c_t = _row_mass(T_hi)
    r_max = jnp.max(jnp.abs(R))
    mass = jnp.maximum(1.0, jnp.sum(jnp.abs(b0)))
    O = 0 if E_lo is None else E_lo.shape[1]
    enumerate_ = E_lo is not None and A**O <= _MAX_ASSIGNMENTS
    if E_lo is not None:
        c_e = _row_mass(E_hi)
        E_up = _tight_obs_upper(E_lo, E_hi)
    Q = R  # [S, A], one step to go
    for _ in range(horizon - 1):
        size = jnp.max(jnp.abs(Q)) + r_max
        cont = interval_extreme(T_lo, T_hi, Q.max(axis=1), maximise=True).T  # MDP, [S, A]
        err = eps * (_LP_ERR * S * c_t + 2) * size
        if enumerate_:
            fib, _ = _fib_enumerated(T_lo, T_hi, E_lo, E_hi, Q)
            err = eps * (_LP_ERR * (S * c_t + O * c_e) + 2) * size
        elif E_lo is not None:
            fib, spread = _fib_split(T_lo, T_hi, E_up, Q)
            err = eps * (_LP_ERR * S * c_t + O + 4) * (spread + size)
        if E_lo is not None:
            cont = jnp.minimum(cont, fib)
        Q = R + cont + err
    size = jnp.max(jnp.abs(Q))
    top = jnp.dot(b0, Q.max(axis=1))
    if E_lo is None:
        return top + eps * (S + 1) * mass * size
    # First observation: sum_o max_a sum_s b0(s) E(o|s) Q(s, a), bounded as in the backups.
    if enumerate_:
        _, u = _fib_enumerated(T_lo, T_hi, E_lo, E_hi, Q)
        fib = jnp.max(u @ b0)
        err = eps * (_LP_ERR * O * c_e + S + 1) * mass * size
    else:
        low = Q.min()
        fib = low + jnp.einsum("s,so,sa->oa", b0, E_up, Q - low).max(axis=1).sum()
        err = eps * (S + O + 4) * mass * ((Q.max() - low) * jnp.sum(E_up.max(axis=0)) + size)
    return jnp.minimum(top, fib) + err


_optimistic_jit = jax.jit(_optimistic_core, static_argnames="horizon")


def optimistic_value_bound(T_lo, T_hi, R, b0, horizon: int, *, E_lo=None, E_hi=None) -> float:
    """Upper bound on the H-step optimal value V*_M of every POMDP M whose T lies in the set
    (and, given `E_lo`/`E_hi` [S, O], whose E lies in that set), float64, rounded upward.

    Without E: full observability can only help, and the optimistic row can only help: the fully
    observed MDP's value with the best row at every step bounds V*_M of every model in the set.

    With E: at every backward step the continuation of each (s, a) is the smaller of that MDP
    continuation and a robust fast informed bound (FIB; Hauskrecht 2000, JAIR 13, as in
    `inference.planning.bounds.fast_informed_bound`). For one model M the FIB backup is
    Q_t(s,a) = R(s,a) + F_M Q_{t+1}(s,a), F_M Q(s,a) = sum_o max_a' sum_s' T(s'|s,a) E(o|s')
    Q(s',a'); F_M is monotone in Q and V*_M <= the FIB value. Any F with F(Q) >= F_M Q for every
    M in the sets, at every Q, gives a valid bound: by induction on the computed Q_{t+1} (no
    monotonicity of F needed), Q_t = R + F(Q_{t+1}) >= R + F_M Q_{t+1} >= M's FIB Q-function,
    and the minimum of two such F is another. Three are used:
      - MDP: max_T sum_s' T(s') max_a' Q(s',a') >= F_M Q (the max over a' moved inside);
      - enumerated, when A^O <= `_MAX_ASSIGNMENTS`: F_M Q(s,a) = max over sigma: O -> A of
        sum_s' T(s') sum_o E(o|s') Q(s', sigma(o)); its max over the sets takes each E row
        (independent per s', weighted by T >= 0) and then the T row at its interval LP, so F is
        the exact maximum over the sets of F_M Q, the tightest of the three;
      - split, for larger A^O: with m = min Q, (1) F_M (Q - m) = F_M Q - m exactly (sum_o E = 1,
        sum_s' T = 1), so Q - m >= 0 may be used; (2) E(o|s') <= Eu(o|s') = min(E_hi,
        1 - sum_{o' != o} E_lo) only increases a sum of nonnegative terms; (3) max_T sum_o
        max_a' (...) <= sum_o max_a' max_T (...): F(Q) = m + sum_o max_a' max_T sum_s' T(s')
        Eu(o|s') (Q(s',a') - m).
    The first step, sum_o max_a sum_s b0(s) E(o|s) Q_0(s,a), is bounded the same way (or by
    b0 . max_a Q_0). With E_lo == E_hi == E and T_lo == T_hi == T it is M's FIB value.

    Rounding: since the induction runs on the computed Q_{t+1}, each backup adds a bound on its
    own local error (LPs as at `_LP_ERR`, C_T, C_E as in `robust_policy_value`, z = max|Q_{t+1}|
    + max|R|): eps (10 S C_T + 2) z for the MDP alone, eps (10 (S C_T + O C_E) + 2) z with the
    enumerated FIB, eps (10 S C_T + O + 4) (D K + z) with the split one (D = max Q_{t+1} -
    min Q_{t+1}, K = sum_o max_s' Eu(o|s')); the first step adds eps (10 O C_E + S + 1) w max|Q_0|
    (split: eps (S + O + 4) w (D K + max|Q_0|)), w = max(1, sum|b0|).
    """
    if (E_lo is None) != (E_hi is None):
        raise ValueError("give both E_lo and E_hi, or neither")
    with jax.enable_x64(True):
        T_lo, T_hi, R, b0 = _float64(T_lo, T_hi, R, b0)
        if E_lo is not None:
            E_lo, E_hi = _float64(E_lo, E_hi)
            if E_lo.ndim != 2 or E_lo.shape[0] != T_lo.shape[1]:
                raise ValueError(f"E_lo must have shape ({T_lo.shape[1]}, O), got {E_lo.shape}")
            _check_intervals("E", E_lo, E_hi)
        mdp = _optimistic_jit(T_lo, T_hi, None, None, R, b0, horizon)
        if E_lo is None:
            return float(mdp)
        # Both are valid; the min keeps the result <= the MDP bound through the rounding terms.
        return float(jnp.minimum(mdp, _optimistic_jit(T_lo, T_hi, E_lo, E_hi, R, b0, horizon)))
