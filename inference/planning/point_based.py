"""Point-based solver: finite-horizon HSVI over per-depth belief sets, with the fast informed
bound refined by sawtooth interpolation as the upper bound.

Seed: jitted PBVI backups over a set of b0, the first-observation posteriors (observe-first),
the corner of every state reachable from b0 within the horizon, and beliefs of simulated
episodes (no two closer than `DEDUP_TOL` in L1), which give every level (k steps to go) its
first plans and sawtooth points. Search (search=True), as in HSVI (Smith & Simmons,
"Heuristic search value iteration for POMDPs", UAI 2004; "Point-based POMDP algorithms:
improved analysis and implementation", UAI 2005), with one level per depth: each trial
descends from b0 along the action greedy for the upper bound and the observation with the
largest P(o) (gap - threshold), successors of probability zero skipped, then backs up only
the beliefs of its path, deepest first: a new plan at that depth's level for the lower bound
and a new sawtooth point for the upper one. A belief's successor bounds (one jitted kernel
call per belief) are updated incrementally on the way up. After each round of trials, while
it pays off, a refresh runs the jitted backups over the corners and the round's beliefs at
every level and merges the results into the levels (beliefs of one depth then help at
others; worth it where observations branch widely, as in the driver model). Rounds stop when
the relative gap at b0 is at most `gap_tol` or a budget is spent. The kernels run in float64
(under `jax.enable_x64`); sawtooth points with a small support are kept by their support.

Every stored upper value is a valid bound (a backup of valid bounds, capped by the fast
informed bound), so every interpolation is one too. The plans carry actions and child
pointers (children at the level below), so the returned policy's value is exact (a lower
bound on the optimum, `evaluate_graph`). Host-side belief simulation draws from named numpy
streams of the key (`models.rng.streams`): "beliefs" for the belief set, "expansion" for the
policy's visits (search=False); the search itself is deterministic.
"""
from __future__ import annotations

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
_EPS_SHARE = 0.5  # a trial's gap target at b0: this share of gap_tol |upper|
_REFRESH_SIZE = 512  # most beliefs in a refresh (all of them at every level)
_REFRESH_GAIN = 0.5  # refresh again while one gains this share of the round's trials
_SPARSE_SHARE = 3  # sparse sawtooth points when S >= this times their support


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




def _roots(b0, E1, convention):
    """Unnormalised beliefs at the first decision: P(o_1) b(.|o_1) (observe-first) or b0."""
    if convention == "act_first":
        return b0[None]
    joint = (b0[:, None] * E1).T
    return joint[joint.sum(axis=1) > 0]


@jax.jit
def _best_plans(X, G, num_alphas):
    """(value, index) of the best of the first `num_alphas` plans (rows of G) at each row of
    the unnormalised beliefs X `[q, S]`."""
    scores = jnp.where(jnp.arange(G.shape[0])[None] < num_alphas, X @ G.T, -jnp.inf)
    idx = scores.argmax(axis=1)
    return jnp.take_along_axis(scores, idx[:, None], axis=1)[:, 0], idx


@jax.jit
def _sawtooth_drop(X, big, inv, gain):
    """min over sawtooth points of phi gain at X `[q, S]` (<= 0; the sawtooth is X . corners
    plus it), phi the largest c with c b <= x and `gain` = min(U - b . corners, 0) (0 on
    unused rows). Dense points: `inv` = 1 / b where b > 0, else 0, and `big` = 0 where b > 0,
    else inf (unused rows all zero). Sparse points (`big` integer `[m, K]`): their support's
    states `big` and 1 / b there `inv` (padding: state S, a column of inf, with inv 1; unused
    rows: state 0 with inv 0)."""
    if jnp.issubdtype(big.dtype, jnp.integer):
        Xp = jnp.concatenate([X, jnp.full((X.shape[0], 1), jnp.inf, X.dtype)], axis=1)
        phi = jnp.full((X.shape[0], big.shape[0]), jnp.inf, X.dtype)
        for j in range(big.shape[1]):  # K gathers of [q, m]
            phi = jnp.minimum(phi, Xp[:, big[:, j]] * inv[None, :, j])
    else:
        phi = (X[:, None, :] * inv[None] + big[None]).min(axis=-1)
    return jnp.minimum(0.0, (phi * gain[None]).min(axis=1))


def _grown(arr, size):
    """`arr` with room for `size` rows (capacity doubled from `_PAD` * 2, rows past the old
    ones zero)."""
    if size <= arr.shape[0]:
        return arr
    cap = max(2 * _PAD, arr.shape[0])
    while cap < size:
        cap *= 2
    out = np.zeros((cap,) + arr.shape[1:], arr.dtype)
    out[:arr.shape[0]] = arr
    return out


class _Points:
    """Sawtooth points (beliefs `P[:m]`, upper values `U[:m]`) in the kernel's layout."""

    def __init__(self, S, width):
        self.m, self.S, self.width = 0, S, width  # width: states per row, S if dense
        self.P, self.U, self.gain = np.zeros((0, S)), np.zeros(0), np.zeros(0)
        dtype = np.float64 if width == S else np.int32
        self.inv, self.big = np.zeros((0, width)), np.zeros((0, width), dtype)

    def add(self, b, u, gain):
        m, S = self.m, self.S
        for name in ("P", "U", "gain", "inv", "big"):
            setattr(self, name, _grown(getattr(self, name), m + 1))
        self.P[m], self.U[m], self.gain[m] = b, u, gain
        pos = b > 0
        if self.width == S:
            self.inv[m] = np.where(pos, 1.0 / np.where(pos, b, 1.0), 0.0)
            self.big[m] = np.where(pos, 0.0, np.inf)
        else:
            sup = np.flatnonzero(pos)
            if sup.size > self.width:  # wider rows; the used ones padded with state S, inv 1
                width = self.width
                while width < sup.size:
                    width *= 2
                inv, big = np.zeros((self.P.shape[0], width)), np.zeros((self.P.shape[0], width),
                                                                         np.int32)
                inv[:m], big[:m] = 1.0, S
                inv[:m, :self.width], big[:m, :self.width] = self.inv[:m], self.big[:m]
                self.width, self.inv, self.big = width, inv, big
            self.inv[m], self.big[m] = 1.0, S
            self.inv[m, :sup.size], self.big[m, :sup.size] = 1.0 / b[sup], sup
        self.m = m + 1

    def drop(self, X):
        """min over the points of phi gain at X `[q, S]` (host side, through the P rows)."""
        if not self.m:
            return np.zeros(X.shape[0])
        P = self.P[:self.m]
        ratio = np.where(P[None] > 0, X[:, None, :] / np.where(P > 0, P, 1.0)[None], np.inf)
        return (ratio.min(axis=-1) * self.gain[:self.m]).min(axis=1)

    def device(self):
        cap = max(self.P.shape[0], 1)
        return tuple(jnp.asarray(_grown(x, cap)) for x in (self.big, self.inv, self.gain))


class _Level:
    """The bounds with k steps to go (float64, host side, with a device copy for the kernel).

    Lower: plans `G[:n]` (their exact alpha vectors) with their actions and their children
    (plans of level k - 1, one per observation). Upper: sawtooth points with their values and
    the corner values `c`, capped by the fast informed bound `Q` `[S, A]`; every stored value
    is a valid upper bound, so any interpolation of them is one too. Points whose support has
    at most S / `_SPARSE_SHARE` states are kept by their support (the kernel's cost goes with
    the support), the others densely.
    """

    def __init__(self, Q, num_obs):
        S = Q.shape[0]
        self.Q, self.c = Q, Q.max(axis=1).copy()
        self.n = 0
        self.G, self.act = np.zeros((0, S)), np.zeros(0, np.int64)
        self.kid = np.zeros((0, num_obs), np.int64)
        self.groups = (_Points(S, min(4, S)), _Points(S, S))  # sparse, dense
        self.max_support = S // _SPARSE_SHARE
        self.visited = []  # beliefs backed up at this level by the search
        self._dev = None

    @property
    def m(self) -> int:
        return sum(g.m for g in self.groups)

    def add_plan(self, alpha, action, kids) -> int:
        n = self.n
        self.G, self.act, self.kid = (_grown(x, n + 1) for x in (self.G, self.act, self.kid))
        self.G[n], self.act[n], self.kid[n] = alpha, action, kids
        self.n, self._dev = n + 1, None
        return n

    def set_corners(self, corners):
        self.c = np.minimum(self.c, corners)
        for g in self.groups:
            g.gain[:g.m] = np.minimum(g.U[:g.m] - np.einsum("ms,s->m", g.P[:g.m], self.c), 0.0)
        self._dev = None

    def add_point(self, b, u):
        """Store the upper value u at the belief b; returns "corner" (a corner value went
        down), the group and row of a new sawtooth point, or None (no improvement)."""
        if b.max() >= 1.0 - 1e-9:  # a corner: its value enters every interpolation
            s = int(b.argmax())
            if u < self.c[s]:
                self.set_corners(np.where(np.arange(b.size) == s, u, np.inf))
                return "corner"
            return None
        gain = u - b @ self.c
        if gain >= 0 or u >= self.upper_np(b) - 1e-12 * max(1.0, abs(u)):
            return None
        g = self.groups[int(np.count_nonzero(b) > self.max_support)]
        g.add(b, u, gain)
        self._dev = None
        return g, g.m - 1

    def upper_np(self, b):
        """The upper bound at one belief (host side)."""
        base = float(b @ self.c)
        drop = min(float(g.drop(b[None])[0]) for g in self.groups)
        return min(float(np.einsum("s,sa->a", b, self.Q).max()), base + min(0.0, drop))

    def point_upper(self, X, added):
        """The sawtooth through the corners and the point `added` alone at X `[q, S]`."""
        g, i = added
        P = g.P[i]
        ratio = np.where(P > 0, X / np.where(P > 0, P, 1.0), np.inf).min(axis=1)
        return np.einsum("qs,s->q", X, self.c) + np.minimum(0.0, ratio * g.gain[i])

    def values(self, X):
        """(upper, lower, best plan index) at X `[q, S]` (jitted kernels)."""
        if self._dev is None:
            self._dev = (jnp.asarray(_grown(self.G, max(self.G.shape[0], 1))),
                         [g.device() if g.m else None for g in self.groups])
        G, groups = self._dev
        Xd = jnp.asarray(X)
        lo, idx = _best_plans(Xd, G, self.n)
        drop = np.zeros(X.shape[0])
        for dev in groups:
            if dev is not None:
                drop = np.minimum(drop, np.asarray(_sawtooth_drop(Xd, *dev)))
        up = np.minimum(np.einsum("qs,s->q", X, self.c) + drop,
                        np.einsum("qs,sa->qa", X, self.Q).max(axis=1))
        return up, np.asarray(lo), np.asarray(idx)


class _HSVI:
    """Finite-horizon HSVI (Smith & Simmons 2004, 2005) with one `_Level` per number of steps
    to go and local updates along each trial.

    A trial starts at the root (b0, or the first-observation posterior with the largest
    probability-weighted excess gap) and descends, at each belief, along the action greedy
    for the upper bound and the observation with the largest P(o) (gap - threshold), while
    the gap exceeds the depth's threshold (eps / discount^t). It then backs up, in reverse
    order, each belief of the trial: a new plan for the lower bound (its children the best
    plans at the successors) and a new sawtooth point for the upper bound. Only the one plan
    and point added at the level below since the descent change a belief's successor values,
    so the ascent updates them incrementally.
    """

    def __init__(self, T, E3, R, discount, Q, sawtooth):
        self.T, self.E3, self.R, self.discount = T, E3, R, discount
        self.E3t = E3.transpose(0, 2, 1)  # [A, O, S]
        self.A, self.O = T.shape[0], E3.shape[-1]
        self.sawtooth = sawtooth
        self.levels = [None] + [_Level(Q[k], self.O) for k in range(Q.shape[0])]
        self.recent = []  # every belief backed up by a trial, in order ([1, S] rows)

    def merge(self, B, sets, Us):
        """Add the results of the backups over the belief set B: their plans (exact vectors
        recomputed in float64 from the actions and children) and their upper values."""
        R, prev, offset = self.R, None, 0
        for k, (_, acts, kids) in enumerate(sets, start=1):
            lev = self.levels[k]
            start = lev.n
            if k == 1:  # and every one-step plan: the level-1 bounds are exact
                acts = np.concatenate([acts, np.arange(self.A)])
                alphas, kids = R.T[acts], np.zeros((acts.size, self.O), np.int64)
            else:
                w = np.einsum("jso,jos->js", self.E3[acts], prev[kids])
                alphas = R.T[acts] + self.discount * np.einsum("jst,jt->js", self.T[acts], w)
                kids = kids + offset
            for alpha, a, ch in zip(alphas, acts, kids):
                lev.add_plan(alpha, a, ch)
            if k > 1 and self.sawtooth:
                lev.set_corners(_corner_values(B, Us[k - 1], lev.Q.max(axis=1), np))
                for b, u in zip(B, Us[k - 1]):
                    lev.add_point(b, u)
            prev, offset = alphas, start

    def bounds(self, roots):
        """(upper, lower) at the root: sums over the unnormalised roots."""
        up, lo, _ = self.levels[-1].values(roots)
        return float(up.sum()), float(lo.sum())

    def _node(self, b, k):
        tau = (np.einsum("s,ast->at", b, self.T)[:, None, :] * self.E3t).reshape(
            self.A * self.O, -1)
        up, lo, idx = self.levels[k - 1].values(tau)
        pr = tau.sum(axis=1)
        return {"tau": tau, "pr": pr, "live": pr > 0, "up": up.copy(), "lo": lo.copy(),
                "idx": idx.copy()}

    def _q(self, b, d):
        r = b @ self.R
        A, O, g = self.A, self.O, self.discount
        return r + g * d["up"].reshape(A, O).sum(axis=1), r + g * d["lo"].reshape(A, O).sum(1)

    def _refresh(self, d, k, added):
        """Successor values after the level below gained `added` = (kind, plan index)."""
        lev, (kind, j) = self.levels[k - 1], added
        tau, live = d["tau"], d["live"]
        if kind == "corner":
            d["up"][live] = lev.values(tau)[0][live]
        elif kind is not None:
            d["up"][live] = np.minimum(d["up"][live], lev.point_upper(tau[live], kind))
        if j is not None:
            v = np.einsum("qs,s->q", tau, lev.G[j])
            better = live & (v > d["lo"])
            d["lo"][better], d["idx"][better] = v[better], j

    def _update(self, b, k, d):
        """Back up b at level k; returns (point kind, new plan index or None)."""
        lev, below = self.levels[k], self.levels[k - 1]
        qu, ql = self._q(b, d)
        a = int(ql.argmax())
        kids = d["idx"].reshape(self.A, self.O)[a]
        w = (self.E3[a] * below.G[kids].T).sum(axis=1)
        alpha = self.R[:, a] + self.discount * np.einsum("st,t->s", self.T[a], w)
        j = None
        value = float(b @ alpha)
        if value > np.einsum("ns,s->n", lev.G[:lev.n], b).max() + 1e-12 * max(1.0, abs(value)):
            j = lev.add_plan(alpha, a, kids)
        kind = None
        if self.sawtooth:
            kind = lev.add_point(b, min(float(np.einsum("s,sa->a", b, lev.Q).max()),
                                        float(qu.max())))
        lev.visited.append(b)
        self.recent.append(b[None])
        return kind, j

    def trial(self, roots, eps) -> int:
        """One trial with gap target eps at the root; returns the number of beliefs backed up
        (0: no root belief's gap exceeds its threshold)."""
        up, lo, _ = self.levels[-1].values(roots)
        pr = roots.sum(axis=1)
        excess = (up - lo) - pr * eps
        i = int(excess.argmax())
        if excess[i] <= 0:
            return 0
        b, k, thr = roots[i] / pr[i], len(self.levels) - 1, eps
        path = []
        while k >= 2:
            d = self._node(b, k)
            a = int(self._q(b, d)[0].argmax())
            path.append((b, k, d))
            if k == 2 or self.discount == 0:  # the level-1 bounds are exact
                break
            thr = thr / self.discount
            sl = slice(a * self.O, (a + 1) * self.O)
            excess = np.where(d["live"][sl], d["up"][sl] - d["lo"][sl] - d["pr"][sl] * thr,
                              -np.inf)
            o = int(excess.argmax())
            if excess[o] <= 0:
                break
            b, k = d["tau"][sl][o] / d["pr"][sl][o], k - 1
        added = None
        for b, k, d in reversed(path):
            if added is not None:
                self._refresh(d, k, added)
            added = self._update(b, k, d)
        return len(path)

    def sets(self):
        """`[Gamma_1..Gamma_H]` as (vectors, actions, children) for `_alpha_policy_from_sets`."""
        out = []
        for k, lev in enumerate(self.levels[1:], start=1):
            kids = lev.kid[:lev.n] if k > 1 else np.zeros((lev.n, 0), np.int64)
            out.append((lev.G[:lev.n].copy(), lev.act[:lev.n].copy(), kids.copy()))
        return out


def _unique_rows(X, tol: float = DEDUP_TOL) -> np.ndarray:
    """The rows of X, in order, less those within L1 distance `tol` of a kept row (rows are
    visited in the order of a projection w . x with weights w in [1, 2], and only rows whose
    projections are within 2 tol >= |w . (x - y)| are compared)."""
    p = np.einsum("ns,s->n", X, np.linspace(1.0, 2.0, X.shape[1]))
    kept = []  # in increasing projection
    for i in np.argsort(p, kind="stable"):
        j = len(kept) - 1
        while j >= 0 and p[kept[j]] >= p[i] - 2 * tol:
            if np.abs(X[kept[j]] - X[i]).sum() < tol:
                break
            j -= 1
        else:
            kept.append(i)
    return X[np.sort(np.array(kept, np.int64))]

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


def _root_upper(Bp, Us, Qfib, roots, sawtooth: bool) -> float:
    """The upper bound at the (unnormalised) roots from the backups' values at Bp."""
    Q, U = np.asarray(Qfib[-1], np.float64), np.asarray(Us[-1], np.float64)
    up = np.einsum("ms,sa->ma", roots, Q).max(axis=1)
    if sawtooth:
        corners = _corner_values(Bp, U, Q.max(axis=1), np)
        up = np.minimum(up, _sawtooth(roots, Bp, U, corners, np))
    return float(up.sum())


def _hsvi(key, pomdp: POMDP, horizon: int, discount: float, convention: str, *,
          num_beliefs: int, sawtooth: bool, gap_tol: float, max_beliefs: int,
          search_rounds: int):
    """The search=True path of `point_based` (float64 throughout: call it under x64)."""
    T, E3, E1, R, b0 = _arrays(pomdp)
    Tn, E3n, E1n, Rn, b0n = _np_arrays(pomdp)
    Qfib = _fib_q(T, E3, R, discount, horizon)
    roots = _roots(b0n, E1n, convention)
    fib0 = float((roots @ np.asarray(Qfib[-1], np.float64)).max(axis=1).sum())
    key, k_seed = jax.random.split(key)
    rng = streams(k_seed, ("beliefs", "expansion"))  # one stream per draw, never shared
    B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib)
    n = B.shape[0]
    _, sets, _, Us = _backups(T, E3, R, B, Qfib, discount, horizon, sawtooth, T.dtype)
    search = _HSVI(Tn, E3n, Rn, discount, np.asarray(Qfib, np.float64), sawtooth)
    search.merge(B, [(G[:n], a[:n], c[:n]) for G, a, c in sets],
                np.asarray(Us, np.float64)[:, :n])
    # the roots padded with zero rows to the successors' count: one kernel shape per level size
    padded = np.zeros((max(roots.shape[0], search.A * search.O), roots.shape[1]))
    padded[:roots.shape[0]] = roots
    history, trials = [], 0

    def record():
        policy, _ = _alpha_policy_from_sets(search.sets(), b0n, E1n, convention)
        value = evaluate_graph(pomdp, policy, discount=discount)  # exact, float64
        upper = search.bounds(padded)[0]
        upper = min(upper, history[-1][1]) if history else upper  # each one is valid
        size = n + max(len(lev.visited) for lev in search.levels[1:])
        history.append((value, upper, size))
        return policy, value, upper, size

    policy, value, upper, size = record()
    corners = np.eye(pomdp.num_states)[reachable_states(pomdp, horizon)]
    refresh, pooled = sawtooth, []
    for _ in range(search_rounds if horizon > 1 else 0):
        stalled, start = False, len(search.recent)
        up, lo = search.bounds(padded)
        gap0 = up - lo
        for _ in range(num_beliefs):  # a round: up to num_beliefs trials
            up, lo = search.bounds(padded)
            if up - lo <= gap_tol * abs(up) or size >= max_beliefs:
                break
            if search.trial(padded, _EPS_SHARE * gap_tol * max(abs(up), 1e-12)) == 0:
                stalled = True  # no root belief's gap is above its threshold
                break
            trials += 1
            size = n + max(len(lev.visited) for lev in search.levels[1:])
        up, lo = search.bounds(padded)
        recent = search.recent[start:]
        if refresh and recent and not stalled and up - lo > gap_tol * abs(up):
            # one backup over the corners and this round's beliefs at every level, merged in
            pool = _unique_rows(np.concatenate([corners] + recent[::-1]))[:_REFRESH_SIZE]
            _, pool_sets, _, pool_us = _backups(T, E3, R, pool, Qfib, discount, horizon,
                                                sawtooth, T.dtype)
            p = pool.shape[0]
            search.merge(pool, [(G[:p], a[:p], c[:p]) for G, a, c in pool_sets],
                         np.asarray(pool_us, np.float64)[:, :p])
            pooled.append(pool)
            new_up, new_lo = search.bounds(padded)
            gain_trials, gain_refresh = gap0 - (up - lo), (up - lo) - (new_up - new_lo)
            refresh = gain_refresh >= _REFRESH_GAIN * gain_trials
        policy, value, upper, size = record()
        if stalled or upper - value <= gap_tol * abs(upper) or size >= max_beliefs:
            break
    if upper < value - 1e-6 * max(1.0, abs(value)):  # both are exact bounds: a bug, not noise
        raise RuntimeError(f"point-based upper bound {upper} is below the exact value {value} "
                           f"of the returned plan")
    upper = max(upper, value)  # float rounding only
    per_depth = [np.concatenate([B] + ([np.array(lev.visited)] if lev.visited else []))
                 for lev in search.levels[:0:-1]]  # depth 0 (H steps to go) first
    beliefs = _unique_rows(np.concatenate(per_depth + pooled))
    info = {"num_beliefs": int(beliefs.shape[0]), "beliefs": beliefs,
            "beliefs_per_depth": [int(x.shape[0]) for x in per_depth],
            "rounds": len(history), "trials": trials, "history": history,
            "refreshes": [int(x.shape[0]) for x in pooled],
            "relative_gap": (upper - value) / max(abs(upper), 1e-12),
            "num_distinct_plans": [int(np.unique(np.column_stack([a, c]), axis=0).shape[0])
                                   for _, a, c in search.sets()],
            "fast_informed_bound": fib0}
    return policy, value, upper, info


def point_based(key, pomdp: POMDP, horizon: int, discount: float, convention: str, *,
                num_beliefs: int, sawtooth: bool, rounds: int, search: bool = True,
                gap_tol: float = 0.01, max_beliefs: int = 2048, search_rounds: int = 30):
    """Point-based planning; returns (policy, exact value, upper bound at b0, info).

    search=True: seed every level with the backups over `num_beliefs` beliefs, then up to
    `search_rounds` rounds of up to `num_beliefs` HSVI trials each (float64), until the
    relative gap at b0 is at most `gap_tol` or one depth holds `max_beliefs` beliefs (the seed
    set and the beliefs its trials backed up); `info` adds "trials", "beliefs_per_depth" and
    "refreshes" (the size of each refresh's set). search=False: `rounds` rounds of PBVI over
    a simulated set, each round adding beliefs visited by the previous round's policy.
    `info["beliefs"]` is the final belief set `[n, S]` (float64, no duplicates; with search,
    the union over the depths and refreshes).
    """
    if search:
        with jax.enable_x64(True):
            return _hsvi(key, pomdp, horizon, discount, convention, num_beliefs=num_beliefs,
                         sawtooth=sawtooth, gap_tol=gap_tol, max_beliefs=max_beliefs,
                         search_rounds=search_rounds)
    T, E3, E1, R, b0 = _arrays(pomdp)
    _, _, E1n, _, b0n = _np_arrays(pomdp)
    dtype = T.dtype
    Qfib = _fib_q(T, E3, R, discount, horizon)
    roots = _roots(b0n, E1n, convention)
    fib0 = float((roots @ np.asarray(Qfib[-1], np.float64)).max(axis=1).sum())
    best, extra, history = None, None, []
    key, k_seed = jax.random.split(key)
    rng = streams(k_seed, ("beliefs", "expansion"))  # one stream per draw, never shared
    B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib)
    for r in range(rounds):
        if r > 0:  # a fresh simulated set plus the last policy's visits
            key, k_r = jax.random.split(key)
            rng = streams(k_r, ("beliefs", "expansion"))
            B = _gather_beliefs(rng["beliefs"], pomdp, horizon, num_beliefs, convention, Qfib,
                                extra)
        Bp, sets, _, Us = _backups(T, E3, R, B, Qfib, discount, horizon, sawtooth, dtype)
        policy, _ = _alpha_policy_from_sets(sets, b0n, E1n, convention)
        value = evaluate_graph(pomdp, policy, discount=discount)  # exact, float64
        upper = _root_upper(Bp, Us, Qfib, roots, sawtooth and horizon > 1)
        if best is None or value > best[1]:
            best = (policy, value, sets)
        upper = min(upper, history[-1][1]) if history else upper  # each round's is valid
        history.append((best[1], upper, B.shape[0]))
        if r + 1 < rounds:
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
