"""Exact finite-horizon DP over alpha vectors (incremental pruning), and the brute-force
evaluation oracle that the tests check every evaluator against."""

from __future__ import annotations

import itertools

import numpy as np

from inference.planning.prune import prune
from inference.planning.trees import _check_convention, _check_tree, _np_arrays
from models.pomdp import POMDP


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


def evaluate_policy_bruteforce(pomdp: POMDP, acts, *, discount: float = 1.0,
                               convention: str = "observe_first") -> float:
    """Test oracle: `V = sum_rho p(rho) R_c(rho)` over every state-observation sequence.

    Float64, exponential in H; it shares no code with the backward recursions it checks.
    """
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
