"""Point-based solver: backups over a belief set grown by bound-guided forward search, with the
fast informed bound refined by sawtooth interpolation as the upper bound.

The belief set always holds b0, the first-observation posteriors (observe-first), the corner
of every state reachable from b0 within the horizon, and beliefs of simulated episodes; it
holds no two beliefs closer than `DEDUP_TOL` in L1. It then grows as in HSVI (Smith & Simmons,
"Heuristic search value iteration for POMDPs", UAI 2004; "Point-based POMDP algorithms:
improved analysis and implementation", UAI 2005): from b0, act greedily for the upper bound and
follow the observations with the largest probability-weighted gap between the bounds. Here the
search is best-first over that weighted gap with the bounds of the last backups, and the
(jitted) backups are then re-run over the grown set, until the relative gap at b0 is below
`gap_tol` or a budget is spent.

The returned plans carry actions and child pointers, so the policy's value is exact (a lower
bound on the optimum). Host-side belief simulation draws from named numpy streams of the key
(`models.rng.streams`): "beliefs" for the belief set, "expansion" for the policy's visits; the
search itself is deterministic.
"""

from __future__ import annotations

import heapq
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from inference.planning.bounds import _corner_values, _fib_q, _sawtooth
from inference.planning.policy import (
    AlphaPolicy,
    _alpha_policy_from_sets,
    evaluate_graph,
)
from inference.planning.trees import _arrays, _np_arrays
from models.pomdp import POMDP
from models.rng import streams

DEDUP_TOL = 1e-9  # two beliefs closer than this in L1 are one point of the belief set
_PAD = 32  # the backups see the set padded to a multiple of this (few compilations)
_CACHE_BYTES = 2**29  # largest cache of sawtooth ratios the backups keep


def _choice(rng, p):
    return rng.choice(p.shape[0], p=p / p.sum())  # renormalise float32 rounding


@partial(jax.jit, static_argnames=("horizon", "sawtooth", "cache"))
def _point_based_core(T, E3, R, B, Qfib, discount, horizon, sawtooth, cache):
    """PBVI backups and sawtooth upper bounds over the belief set B `[n, S]`.

    Returns per k = 1..H (steps to go): alphas [H, n, S], actions [H, n], children [H, n, O]
    (into level k-1), upper values at B [H, n]. `cache`: keep the sawtooth ratios of the
    successors, which do not change with k, in an [A O, n, n] array (else recompute them).
    """
    A, S, _ = T.shape
    O = E3.shape[-1]
    n = B.shape[0]
    # P[a, o, s, s'] = T(s'|s,a) E(o|s',a): unnormalised belief updates and back-projections
    P = jnp.einsum("ast,ato->aost", T, E3)
    tau = jnp.einsum("bs,aost->aobt", B, P).reshape(A * O, n, S)  # unnormalised successors
    safe = jnp.where(B > 0, B, 1.0)

    def ratios(q):  # [n, S] -> [n, n]: largest c with c * B[i] <= q[j]
        return jnp.where(B[None] > 0, q[:, None, :] / safe[None], jnp.inf).min(axis=-1)

    phi = jax.lax.map(ratios, tau) if (sawtooth and cache) else None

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
            corners = _corner_values(B, U, Qfib[k - 1].max(axis=1))
            if cache:
                gain = jnp.minimum(U - B @ corners, 0.0)
                succ = tau @ corners + jnp.minimum(0.0, (phi * gain).min(axis=-1))
            else:
                succ = jax.lax.map(lambda q: _sawtooth(q, B, U, corners), tau)
            succ = jnp.minimum(succ, (tau @ Qfib[k - 1]).max(axis=-1))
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


def reachable_states(pomdp: POMDP, horizon: int) -> np.ndarray:
    """Sorted states reachable from b0 within `horizon` stages under some action sequence
    (s_1 in the support of b0, s_{t+1} in the support of T(.|s_t, a) for some a, t < H)."""
    T = np.asarray(pomdp.T, np.float64)
    reach = np.asarray(pomdp.b0, np.float64) > 0
    step = (T > 0).any(axis=0)  # [S, S']: some action moves s to s'
    for _ in range(horizon - 1):
        new = reach | step[reach].any(axis=0)
        if np.array_equal(new, reach):
            break
        reach = new
    return np.flatnonzero(reach)


def _add_unique(kept: list, candidates, tol: float = DEDUP_TOL) -> int:
    """Append to `kept` (a list of [S] beliefs) the candidates at L1 distance >= tol from every
    kept belief and from each other; returns how many were added."""
    added = 0
    mat = np.array(kept) if kept else np.zeros((0, np.shape(candidates)[-1]))
    for b in np.asarray(candidates, np.float64).reshape(-1, mat.shape[1]):
        if mat.shape[0] and np.abs(mat - b).sum(axis=1).min() < tol:
            continue
        kept.append(b)
        mat = np.vstack([mat, b])
        added += 1
    return added


def _gather_beliefs(rng: np.random.Generator, pomdp: POMDP, horizon: int, num_beliefs: int,
                    convention: str, Qfib, extra=None):
    """Belief set: b0, the first-observation posteriors, the reachable corners, simulated
    beliefs and random ones, without duplicates.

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
    fixed += list(np.eye(S)[reachable_states(pomdp, horizon)])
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
    kept = []
    _add_unique(kept, fixed)
    room = max(num_beliefs - len(kept), 0)
    num_random = min(max(1, num_beliefs // 10), room)
    pool = np.array(sims).reshape(-1, S)
    if pool.shape[0] > room - num_random:
        pool = pool[np.sort(rng.choice(pool.shape[0], room - num_random, replace=False))]
    _add_unique(kept, pool)
    _add_unique(kept, rng.dirichlet(np.ones(S), max(num_beliefs - len(kept), 0)))
    return np.array(kept)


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




class _Bounds:
    """Host-side (float64 numpy) bounds from one run of the backups: `lower(k, x)` and
    `upper(k, x)` at unnormalised beliefs x [m, S] with k steps to go (both homogeneous)."""

    def __init__(self, B, Gs, Us, Qfib):
        self.B, self.Gs, self.Us = B, np.asarray(Gs, np.float64), np.asarray(Us, np.float64)
        self.Q = np.asarray(Qfib, np.float64)
        self.corners = [_corner_values(B, self.Us[k], self.Q[k].max(axis=1), np)
                        for k in range(self.Q.shape[0])]

    # einsum, not @: numpy's threaded BLAS stalls on small products beside XLA's threads
    def lower(self, k, x):
        return np.einsum("ms,ns->mn", x, self.Gs[k - 1]).max(axis=1)

    def upper(self, k, x, sawtooth=True):
        fib = np.einsum("ms,sa->ma", x, self.Q[k - 1]).max(axis=1)
        if not sawtooth:
            return fib
        chunk = max(1, 2**22 // (self.B.size + 1))  # bounds the [m, n, S] ratio array
        saw = np.concatenate([_sawtooth(x[i:i + chunk], self.B, self.Us[k - 1],
                                        self.corners[k - 1], np)
                              for i in range(0, x.shape[0], chunk)])
        return np.minimum(fib, saw)


def _roots(b0, E1, convention):
    """Unnormalised beliefs at the first decision: P(o_1) b(.|o_1) (observe-first) or b0."""
    if convention == "act_first":
        return b0[None]
    joint = (b0[:, None] * E1).T
    return joint[joint.sum(axis=1) > 0]


def _search(bounds: _Bounds, T, E3, R, roots, horizon, discount, kept, *, budget: int,
            sawtooth: bool, min_gap: float) -> int:
    """Best-first forward search over the probability-weighted bound gap; adds up to `budget`
    new beliefs to `kept` and returns how many it added.

    A node is x = P(history) b (unnormalised), so its gap U(x) - L(x) is already weighted. Its
    children follow the action maximising the upper bound (Smith & Simmons 2004) and every
    observation of positive probability.
    """
    heap, count, added = [], 0, 0
    for x in roots:
        heapq.heappush(heap, (-float(bounds.upper(horizon, x[None], sawtooth)[0]
                                     - bounds.lower(horizon, x[None])[0]), count, horizon, x))
        count += 1
    expansions = 0
    while heap and added < budget and expansions < 20 * budget:
        neg_gap, _, k, x = heapq.heappop(heap)
        if -neg_gap <= min_gap:
            break
        added += _add_unique(kept, [x / x.sum()])
        expansions += 1
        if k == 1:
            continue
        # [A, O, S] unnormalised successors
        tau = np.einsum("s,ast->at", x, T)[:, None, :] * E3.transpose(0, 2, 1)
        live = tau.sum(axis=-1) > 0
        up = np.zeros(live.shape)
        up[live] = bounds.upper(k - 1, tau[live], sawtooth)
        a = int(np.argmax(np.einsum("s,sa->a", x, R) + discount * up.sum(axis=1)))
        kids = discount * tau[a][live[a]]
        gaps = discount * up[a][live[a]] - bounds.lower(k - 1, kids)
        for g, y in zip(gaps, kids):
            if g > min_gap:
                heapq.heappush(heap, (-float(g), count, k - 1, y))
                count += 1
    return added


def _backups(T, E3, R, B, Qfib, discount, horizon, sawtooth, dtype):
    """The jitted backups over B padded (with copies of B[0]) to a multiple of `_PAD` rows."""
    n = B.shape[0]
    Bp = np.concatenate([B, np.repeat(B[:1], -n % _PAD, axis=0)])
    A, O = E3.shape[0], E3.shape[-1]
    cache = A * O * Bp.shape[0] ** 2 * jnp.dtype(dtype).itemsize <= _CACHE_BYTES
    Gs, As, Cs, Us = _point_based_core(T, E3, R, jnp.asarray(Bp, dtype), Qfib, discount,
                                       horizon, sawtooth, bool(cache))
    sets = [(np.asarray(Gs[k], np.float64), np.asarray(As[k]), np.asarray(Cs[k]))
            for k in range(horizon)]
    sets[0] = (sets[0][0], sets[0][1], np.zeros((Bp.shape[0], 0), np.int64))
    return Bp, sets, Gs, Us


def point_based(key, pomdp: POMDP, horizon: int, discount: float, convention: str, *,
                num_beliefs: int, sawtooth: bool, rounds: int, search: bool = True,
                gap_tol: float = 0.01, max_beliefs: int = 2048, search_rounds: int = 30):
    """Point-based planning; returns (policy, exact value, upper bound at b0, info).

    search=True: seed the set with `num_beliefs` beliefs, then up to `search_rounds` rounds of
    forward search and backups until the relative gap at b0 is below `gap_tol` or the set holds
    `max_beliefs` beliefs. search=False: `rounds` rounds of PBVI over a simulated set, each
    round adding beliefs visited by the previous round's policy. `info["beliefs"]` is the final
    belief set `[n, S]` (float64, no duplicates).
    """
    T, E3, E1, R, b0 = _arrays(pomdp)
    Tn, E3n, E1n, Rn, b0n = _np_arrays(pomdp)
    dtype = T.dtype
    Qfib = _fib_q(T, E3, R, discount, horizon)
    roots = _roots(b0n, E1n, convention)
    fib0 = float((roots @ np.asarray(Qfib[-1], np.float64)).max(axis=1).sum())
    best, extra, history = None, None, []
    key, k_seed = jax.random.split(key)
    rng = streams(k_seed, ("beliefs", "expansion"))  # one stream per draw, never shared
    B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib)
    num_runs = search_rounds + 1 if search else rounds
    for r in range(num_runs):
        if not search and r > 0:  # a fresh simulated set plus the last policy's visits
            key, k_r = jax.random.split(key)
            rng = streams(k_r, ("beliefs", "expansion"))
            B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib,
                                extra)
        Bp, sets, Gs, Us = _backups(T, E3, R, B, Qfib, discount, horizon, sawtooth, dtype)
        policy, _ = _alpha_policy_from_sets(sets, b0n, E1n, convention)
        value = evaluate_graph(pomdp, policy, discount=discount)  # exact, float64
        bounds = _Bounds(Bp, Gs, Us, Qfib)
        upper = float(bounds.upper(horizon, roots, sawtooth and horizon > 1).sum())
        if best is None or value > best[1]:
            best = (policy, value, sets)
        upper = min(upper, history[-1][1]) if history else upper  # each round's is valid
        history.append((best[1], upper, B.shape[0]))
        gap = (upper - best[1]) / max(abs(upper), 1e-12)
        if r + 1 == num_runs or (search and (gap <= gap_tol or B.shape[0] >= max_beliefs)):
            break
        if search:
            kept = list(B)
            added = _search(bounds, Tn, E3n, Rn, roots, horizon, discount, kept,
                            budget=min(max(num_beliefs, B.shape[0]) // 2, max_beliefs - B.shape[0]),
                            sawtooth=sawtooth, min_gap=1e-12 * max(abs(upper), 1.0))
            if added == 0:
                break
            B = np.array(kept)
        else:
            extra = _policy_beliefs(pomdp, policy, rng["expansion"], num_beliefs // 2)
    policy, value, sets = best
    upper = history[-1][1]
    if upper < value - 1e-6 * max(1.0, abs(value)):  # both are exact bounds: a bug, not noise
        raise RuntimeError(f"point-based upper bound {upper} is below the exact value {value} "
                           f"of the returned plan")
    upper = max(upper, value)  # float rounding only
    info = {"num_beliefs": int(B.shape[0]), "beliefs": B, "rounds": len(history),
            "history": history, "relative_gap": (upper - value) / max(abs(upper), 1e-12),
            "num_distinct_plans": [int(np.unique(np.column_stack([a, c]), axis=0).shape[0])
                                   for _, a, c in sets],
            "fast_informed_bound": fib0}
    return policy, value, upper, info
