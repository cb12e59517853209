"""Pruning of alpha-vector sets: pointwise dominance, then Lark's LP filter (`prune`)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog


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


_KEEP = "keep"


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
