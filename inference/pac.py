"""Transition counting and estimation on S = S_D x S_R x S_E, PAC bounds, Problem 1.

The paper (Sec. IV-C) estimates `T_hat(s'|s,a) = w(s'|s,a) / w(s,a)` and bounds each entry by
`P(|T_hat - T| <= alpha) >= 1 - 2 exp(-alpha^2 w / 2)`, hence
`w(s,a) >= ceil(-2 / alpha^2 ln((1 - delta) / 2))`. Here `delta` is the *confidence level*
(the paper's convention: 0.95), so the failure probability is `1 - delta`.

Errata, stated openly (also listed in the README, "Errata"):
- the paper prints 73777 for alpha = 0.01, delta = 0.95; the formula gives
  ceil(-2 / 0.01^2 ln 0.025) = ceil(73777.589) = 73778 (`PAPER_PRINTED_SAMPLES` keeps the
  printed number for side-by-side reports);
- for a frequency of 0/1 indicators Hoeffding gives `2 exp(-2 alpha^2 w)`: the paper's exponent
  is four times smaller, so it asks for four times the data (18445 instead of 73778);
- the bound is per entry. "Every entry of a row (or of the model) inside its interval at once",
  which is what the alpha-approximation of Definition 3 needs, takes a union bound over the
  entries ("hoeffding_row", "hoeffding_model") or an L1 bound on whole rows ("l1_row",
  "l1_model": Weissman et al. 2003, `P(||p_hat - p||_1 >= eps) <= (2^S - 2) exp(-n eps^2 / 2)`);
- Theorem 1 uses alpha = eps / (H^2 |S| Rmax) entrywise; the simulation lemma
  `|V^f_M - V^f_Mbar| <= Rmax H (H - 1) / 2 max_{s,a} ||T_M(.|s,a) - T_Mbar(.|s,a)||_1`
  (rewards |R| <= Rmax, observation function shared) is also valid and much tighter.

Every bound has the form `n >= C / alpha^2`, with
- "paper":           C = 2 ln(2 / (1 - delta))                      one entry, paper's constant
- "hoeffding":       C = ln(2 / (1 - delta)) / 2                     one entry
- "hoeffding_row":   C = ln(2 S / (1 - delta)) / 2                   all S entries of one row
- "hoeffding_model": C = ln(2 S P / (1 - delta)) / 2                 all entries of P rows
- "l1_row":          C = 2 ln((2^S - 2) / (1 - delta))               L1 radius of one row
- "l1_model":        C = 2 ln((2^S - 2) P / (1 - delta))             L1 radii of P rows at once
where S = `num_next_states` and P = `num_pairs` (the number of (s, a) rows covered). For the
L1 bounds `alpha` is the L1 radius, not an entrywise half-width.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Int

from models.pomdp import product_state_index, product_state_split
from models.validation import check_int, check_shape

__all__ = [
    "BOUNDS",
    "BOUND_STATEMENTS",
    "PAPER_PRINTED_SAMPLES",
    "CertifiedEpsilon",
    "Problem1Plan",
    "TransitionEstimate",
    "bound_constant",
    "certified_epsilon",
    "confidence_halfwidth",
    "count_transitions",
    "estimate_transitions",
    "plan_samples",
    "product_index",
    "required_samples",
    "split_index",
]

BOUNDS = ("paper", "hoeffding", "hoeffding_row", "hoeffding_model", "l1_row", "l1_model")
ENTRYWISE_BOUNDS = ("paper", "hoeffding", "hoeffding_row", "hoeffding_model")
L1_BOUNDS = ("l1_row", "l1_model")
# What the paper prints for alpha = 0.01, delta = 0.95 (the formula gives 73778).
PAPER_PRINTED_SAMPLES = 73777

BOUND_STATEMENTS = {
    "paper": "each entry |T_hat - T| <= alpha with probability >= delta, one entry at a time "
    "(paper's Chernoff constant, 4x looser than Hoeffding); no joint claim",
    "hoeffding": "each entry |T_hat - T| <= alpha with probability >= delta, one entry at a "
    "time (Hoeffding); no joint claim",
    "hoeffding_row": "all entries of one (s,a) row within alpha at once with probability >= "
    "delta (Hoeffding + union over the row's next states)",
    "hoeffding_model": "all entries of all covered rows within alpha at once with probability "
    ">= delta (Hoeffding + union over every entry): an alpha-approximation (Definition 3)",
    "l1_row": "||T_hat(.|s,a) - T(.|s,a)||_1 <= radius for one row with probability >= delta "
    "(Weissman et al. 2003)",
    "l1_model": "||T_hat(.|s,a) - T(.|s,a)||_1 <= radius for all covered rows at once with "
    "probability >= delta (Weissman et al. 2003 + union over rows)",
}


# ------------------------------------------------------------------------------- bounds


def _check_unit_interval(value, name):
    arr = np.asarray(value, dtype=np.float64)
    if not np.all((arr > 0.0) & (arr < 1.0)):
        raise ValueError(f"{name} must lie in the open interval (0, 1), got {value}")
    return arr


def _log_two_pow_minus_two(num_next_states):
    """ln(2^S - 2) = ln 2 + ln(2^(S-1) - 1), stable for large S."""
    x = (num_next_states - 1) * math.log(2.0)
    return math.log(2.0) + (math.log(math.expm1(x)) if x < 30 else x + math.log1p(-math.exp(-x)))


def bound_constant(delta, bound="paper", *, num_next_states=None, num_pairs=None):
    """The constant `C` of `n >= C / alpha^2` for `bound` (see the module docstring)."""
    delta = float(_check_unit_interval(delta, "delta"))
    if bound not in BOUNDS:
        raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
    log_fail = math.log(1.0 - delta)
    if bound in ("hoeffding_row", "hoeffding_model") or bound in L1_BOUNDS:
        if num_next_states is None:
            raise ValueError(f"bound={bound!r} needs num_next_states (entries per row)")
        num_next_states = check_int("num_next_states", num_next_states, 1)
    if bound in ("hoeffding_model", "l1_model"):
        if num_pairs is None:
            raise ValueError(f"bound={bound!r} needs num_pairs (rows covered by the claim)")
        num_pairs = check_int("num_pairs", num_pairs, 1)
    if bound == "paper":
        return 2.0 * (math.log(2.0) - log_fail)
    if bound == "hoeffding":
        return 0.5 * (math.log(2.0) - log_fail)
    if bound == "hoeffding_row":
        return 0.5 * (math.log(2.0 * num_next_states) - log_fail)
    if bound == "hoeffding_model":
        return 0.5 * (math.log(2.0 * num_next_states * num_pairs) - log_fail)
    if num_next_states < 2:
        raise ValueError("the L1 bound needs num_next_states >= 2 (one next state has no error)")
    log_terms = _log_two_pow_minus_two(num_next_states)
    if bound == "l1_model":
        log_terms += math.log(num_pairs)
    return 2.0 * (log_terms - log_fail)


def required_samples(alpha, delta, bound="paper", *, num_next_states=None, num_pairs=None):
    """Samples per (s, a) so that `bound`'s statement holds at accuracy `alpha`, confidence `delta`.

    `ceil(C / alpha^2)`; "paper" gives 73778 at (0.01, 0.95) (the paper prints 73777),
    "hoeffding" 18445. For "l1_row" / "l1_model", `alpha` is the L1 radius of a row.
    `num_next_states` (S) is needed by the row, model and L1 bounds, `num_pairs` (P) by the
    model bounds. Returns a Python int.
    """
    if bound in L1_BOUNDS:
        alpha_value = float(alpha)
        if not 0.0 < alpha_value < 2.0:
            raise ValueError(f"alpha (an L1 radius) must lie in (0, 2), got {alpha}")
    else:
        alpha_value = float(_check_unit_interval(alpha, "alpha"))
    const = bound_constant(delta, bound, num_next_states=num_next_states, num_pairs=num_pairs)
    return math.ceil(const / alpha_value**2)


def confidence_halfwidth(w, delta, bound="paper", *, num_next_states=None, num_pairs=None):
    """Inverse of `required_samples`: the alpha that `w` samples give, `sqrt(C / w)`.

    Vectorised over `w` (any shape of non-negative counts); `w = 0` gives `inf`. The value can
    exceed 1 (an uninformative interval); it is returned as is, not clipped.
    """
    const = bound_constant(delta, bound, num_next_states=num_next_states, num_pairs=num_pairs)
    w = _check_counts(w, "w")
    with np.errstate(divide="ignore"):
        return np.where(w > 0, np.sqrt(const / np.maximum(w, 1)), np.inf)


# -------------------------------------------------------------------- counting, estimation


def _check_counts(counts, name):
    arr = np.asarray(counts)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise TypeError(f"{name} must be numeric counts, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
        if np.any(arr != np.round(arr)):
            bad = tuple(int(i) for i in np.argwhere(arr != np.round(arr))[0])
            raise ValueError(f"{name} must be integers; {name}{list(bad)} = {arr[bad]}")
    if np.any(arr < 0):
        bad = tuple(int(i) for i in np.argwhere(arr < 0)[0])
        raise ValueError(f"{name} must be non-negative; {name}{list(bad)} = {arr[bad]}")
    return arr.astype(np.int64)


# The product-space index lives with the POMDP container (one definition for the testbed,
# the PAC module and the planner): s = (human * num_lanes + lane) * num_env + env.
product_index = product_state_index
split_index = product_state_split


@jax.jit
def _count_core(states, actions, valid, num_states_arr, num_actions_arr):
    # The sizes are static through the shapes of the two dummy arrays.
    num_states = num_states_arr.shape[0]
    num_actions = num_actions_arr.shape[0]
    src, dst, act = states[:, :-1], states[:, 1:], actions[:, : states.shape[1] - 1]
    flat = (act * num_states + src) * num_states + dst
    flat = jnp.where(valid, flat, 0)
    totals = jnp.zeros(num_actions * num_states * num_states, dtype=jnp.int32)
    totals = totals.at[flat.ravel()].add(valid.ravel().astype(jnp.int32))
    return totals.reshape(num_actions, num_states, num_states)


def count_transitions(states: Int[ArrayLike, "N T"], actions: Int[ArrayLike, "N T"],
                      num_states: int, num_actions: int,
                      mask: Bool[ArrayLike, "N T"] | None = None) -> Int[Array, "A S S"]:
    """Transition counts `w[a, s, s']` from state and action sequences.

    Args:
      states: int `[N, T]` (or `[T]`) states on S (e.g. via `product_index`).
      actions: int `[N, T]` or `[N, T-1]`: `actions[i, t]` is the action taken at step t, which
        leads from `states[i, t]` to `states[i, t+1]`; a last column is ignored.
      num_states, num_actions: sizes of S and A.
      mask: optional bool `[N, T]` (True = observed). A transition t -> t+1 is counted only if
        both frames are observed, so padding and dropouts add nothing and values at masked
        frames (imputations, fill values) are never read.

    Returns:
      int32 `[A, S, S]` counts (`counts[a, s, s']` = number of s -a-> s' transitions).
    """
    num_states = check_int("num_states", num_states, 1)
    num_actions = check_int("num_actions", num_actions, 1)
    states = np.asarray(states)
    actions = np.asarray(actions)
    if states.ndim == 1:
        states = states[None]
        actions = actions[None] if actions.ndim == 1 else actions
        mask = None if mask is None else np.asarray(mask)[None]
    if states.ndim != 2:
        raise ValueError(f"states must have shape [N, T], got {states.shape}")
    num_seq, length = states.shape
    if actions.ndim != 2 or actions.shape[0] != num_seq or actions.shape[1] not in (
        length,
        length - 1,
    ):
        raise ValueError(
            f"actions must have shape [N, T] or [N, T-1] = [{num_seq}, {length}(-1)], "
            f"got {actions.shape}"
        )
    for name, arr in (("states", states), ("actions", actions)):
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"{name} must be integers, got dtype {arr.dtype}")
    if mask is None:
        mask = np.ones((num_seq, length), dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != bool:
        raise TypeError(f"mask must be bool (True = observed), got dtype {mask.dtype}")
    check_shape("mask", mask, (num_seq, length), "N T")
    used_state = mask
    _check_range(states, used_state, num_states, "states", "num_states")
    valid = mask[:, :-1] & mask[:, 1:]
    _check_range(actions[:, : length - 1], valid, num_actions, "actions", "num_actions")
    if length < 2:
        return jnp.zeros((num_actions, num_states, num_states), dtype=jnp.int32)
    return _count_core(
        jnp.asarray(states, jnp.int32),
        jnp.asarray(actions, jnp.int32),
        jnp.asarray(valid),
        jnp.zeros((num_states, 0)),
        jnp.zeros((num_actions, 0)),
    )


def _check_range(values, used, upper, name, upper_name):
    bad = used & ((values < 0) | (values >= upper))
    if np.any(bad):
        seq, step = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}[{seq}, {step}] = {int(values[seq, step])} is out of range "
            f"[0, {upper_name}={upper}) (sequence {seq}, step {step})"
        )


class TransitionEstimate(NamedTuple):
    """`T_hat[A, S, S]` (`T_hat[a, s, s'] = T_hat(s'|s,a)`), `visits[A, S]` = w(s, a),
    `unvisited[A, S]` bool. Without a prior, unvisited rows of `T_hat` are NaN."""

    T_hat: np.ndarray
    visits: np.ndarray
    unvisited: np.ndarray


def estimate_transitions(counts: Int[ArrayLike, "A S S"], *, prior=None) -> TransitionEstimate:
    """Sample-mean transition estimate `T_hat = w(s'|s,a) / w(s,a)`.

    Args:
      counts: non-negative integer `[A, S, S]` from `count_transitions`.
      prior: optional Dirichlet pseudo-counts (scalar or broadcastable to `[A, S, S]`, >= 0):
        the posterior mean `(w + prior) / (w(s,a) + sum prior)` is returned instead. An explicit
        opt-in; `unvisited` still reports the rows no data reached.

    Returns:
      TransitionEstimate (float64 NumPy). Unvisited rows are NaN unless a positive prior fills
      them; nothing is filled silently.
    """
    counts = _check_counts(counts, "counts")
    if counts.ndim != 3 or counts.shape[1] != counts.shape[2]:
        raise ValueError(f"counts must have shape [A, S, S], got {counts.shape}")
    visits = counts.sum(axis=-1)
    unvisited = visits == 0
    pseudo = counts.astype(np.float64)
    if prior is not None:
        prior_arr = np.asarray(prior, dtype=np.float64)
        if not np.all(np.isfinite(prior_arr)) or np.any(prior_arr < 0):
            raise ValueError("prior must be finite and non-negative pseudo-counts")
        try:
            prior_arr = np.broadcast_to(prior_arr, counts.shape)
        except ValueError as err:
            raise ValueError(
                f"prior must broadcast to counts' shape {counts.shape}, got {prior_arr.shape}"
            ) from err
        pseudo = pseudo + prior_arr
    totals = pseudo.sum(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_hat = np.where(totals > 0, pseudo / np.where(totals > 0, totals, 1.0), np.nan)
    return TransitionEstimate(T_hat=t_hat, visits=visits, unvisited=unvisited)


# ------------------------------------------------------------------------------ Problem 1


def _check_problem(counts, horizon, reward_max, delta):
    counts = _check_counts(counts, "counts")
    if counts.ndim != 3 or counts.shape[1] != counts.shape[2]:
        raise ValueError(f"counts must have shape [A, S, S], got {counts.shape}")
    horizon = check_int("horizon", horizon, 1)
    reward_max = float(reward_max)
    if not (reward_max > 0 and math.isfinite(reward_max)):
        raise ValueError(f"reward_max must be positive and finite, got {reward_max}")
    _check_unit_interval(delta, "delta")
    return counts, horizon, reward_max, float(delta)


def _bound_kwargs(num_states, num_pairs):
    return {"num_next_states": num_states, "num_pairs": num_pairs}


def _as_bounds(bound):
    bounds = (bound,) if isinstance(bound, str) else tuple(bound)
    for b in bounds:
        if b not in BOUNDS:
            raise ValueError(f"bound must be one of {BOUNDS} (or a sequence of them), got {b!r}")
    return bounds


@dataclass(frozen=True)
class Problem1Plan:
    """Problem 1: samples required and still missing per (s, a), for each bound.

    `alpha = epsilon / (2 H^2 |S| Rmax)` is Theorem 2's entrywise accuracy; `l1_radius =
    epsilon / (Rmax H (H - 1))` is the row L1 radius the simulation lemma needs for the same
    optimality loss (inf at H = 1: one step never depends on T). `required[b]` samples per
    pair, `missing[b][a, s] = max(required - w(s,a), 0)`, `statements[b]` the confidence
    statement each bound gives (only "hoeffding_model" and "l1_model" certify the loss jointly).
    """

    epsilon: float
    delta: float
    horizon: int
    reward_max: float
    num_states: int
    num_actions: int
    alpha: float
    l1_radius: float
    visits: np.ndarray
    required: dict = field(default_factory=dict)
    missing: dict = field(default_factory=dict)
    total_missing: dict = field(default_factory=dict)
    statements: dict = field(default_factory=dict)


def _l1_factor(horizon, reward_max):
    """Loss of the planned policy <= 2 * (Rmax H (H-1) / 2) * max L1 = factor * max L1."""
    return reward_max * horizon * (horizon - 1)


def plan_samples(
    counts, horizon, reward_max, delta, epsilon, *, bound: str | Sequence[str] = BOUNDS
) -> Problem1Plan:
    """Problem 1 of the paper: data still needed for an epsilon-optimal policy at confidence delta.

    Args:
      counts: `[A, S, S]` transition counts in hand.
      horizon: H. reward_max: Rmax (|R| <= Rmax). delta: confidence level in (0, 1).
      epsilon: allowed optimality loss `|V^g_M - V^f_M|` (Theorem 2), > 0.
      bound: one bound name or several (default all of `BOUNDS`). Entrywise bounds use
        `alpha = epsilon / (2 H^2 |S| Rmax)`; the L1 bounds use the simulation-lemma radius.
    """
    counts, horizon, reward_max, delta = _check_problem(counts, horizon, reward_max, delta)
    epsilon = float(epsilon)
    if not (epsilon > 0 and math.isfinite(epsilon)):
        raise ValueError(f"epsilon must be positive and finite, got {epsilon}")
    num_actions, num_states, _ = counts.shape
    num_pairs = num_actions * num_states
    visits = counts.sum(axis=-1)
    alpha = epsilon / (2.0 * horizon**2 * num_states * reward_max)
    factor = _l1_factor(horizon, reward_max)
    l1_radius = epsilon / factor if factor > 0 else math.inf
    required, missing, total, statements = {}, {}, {}, {}
    for b in _as_bounds(bound):
        kwargs = _bound_kwargs(num_states, num_pairs)
        if b in L1_BOUNDS:
            if num_states < 2 or l1_radius >= 2.0:
                need = 0  # the L1 distance between two distributions never exceeds 2
            else:
                need = required_samples(l1_radius, delta, b, **kwargs)
        else:
            if alpha >= 1.0:
                need = 0  # every entry is within 1 of the truth
            else:
                need = required_samples(alpha, delta, b, **kwargs)
        required[b] = need
        missing[b] = np.maximum(need - visits, 0)
        total[b] = int(missing[b].sum())
        statements[b] = BOUND_STATEMENTS[b]
    return Problem1Plan(
        epsilon=epsilon,
        delta=delta,
        horizon=horizon,
        reward_max=reward_max,
        num_states=num_states,
        num_actions=num_actions,
        alpha=alpha,
        l1_radius=l1_radius,
        visits=visits,
        required=required,
        missing=missing,
        total_missing=total,
        statements=statements,
    )


@dataclass(frozen=True)
class CertifiedEpsilon:
    """The optimality loss the counts in hand certify at confidence delta, for each bound.

    `halfwidth[b][a, s]`: entrywise alpha (or L1 radius for the L1 bounds) of each row;
    `worst[b]`: its maximum (inf if some pair is unvisited); `worst_pair[b]`: (a, s) attaining
    it; `epsilon[b]`: Theorem 2's `2 H^2 |S| Rmax * worst` for entrywise bounds, the simulation
    lemma's `Rmax H (H - 1) * worst` for the L1 bounds (0 at H = 1). Values are not clipped: an
    epsilon above the trivial `2 H Rmax` certifies nothing useful.
    """

    delta: float
    horizon: int
    reward_max: float
    num_states: int
    halfwidth: dict = field(default_factory=dict)
    worst: dict = field(default_factory=dict)
    worst_pair: dict = field(default_factory=dict)
    epsilon: dict = field(default_factory=dict)
    statements: dict = field(default_factory=dict)


def certified_epsilon(
    counts, horizon, reward_max, delta, *, bound: str | Sequence[str] = BOUNDS
) -> CertifiedEpsilon:
    """Converse of Problem 1: the epsilon the counts in hand certify at confidence delta.

    Worst (s, a) pair decides; an unvisited pair certifies nothing (inf). Only the "_model"
    bounds make the claim hold for all pairs jointly at confidence delta; the others are the
    paper's per-entry reading, reported for comparison.
    """
    counts, horizon, reward_max, delta = _check_problem(counts, horizon, reward_max, delta)
    num_actions, num_states, _ = counts.shape
    num_pairs = num_actions * num_states
    visits = counts.sum(axis=-1)
    result = CertifiedEpsilon(delta, horizon, reward_max, num_states)
    for b in _as_bounds(bound):
        kwargs = _bound_kwargs(num_states, num_pairs)
        if b in L1_BOUNDS and num_states < 2:
            half = np.zeros(visits.shape)
        else:
            half = confidence_halfwidth(visits, delta, b, **kwargs)
        if b in L1_BOUNDS:
            factor = _l1_factor(horizon, reward_max)
        else:
            factor = 2.0 * horizon**2 * num_states * reward_max
        flat = int(np.argmax(half))
        worst = float(half.ravel()[flat])
        result.halfwidth[b] = half
        result.worst[b] = worst
        result.worst_pair[b] = tuple(int(i) for i in np.unravel_index(flat, half.shape))
        result.epsilon[b] = factor * worst
        result.statements[b] = BOUND_STATEMENTS[b]
    return result


# ------------------------------------------------------------------- joint confidence set


class TransitionConfidenceSet(NamedTuple):
    """Entrywise bounds `lower <= T <= upper` `[A, S, S]` holding for every entry of every
    visited row at once with probability >= delta; unvisited rows are `[0, 1]`."""

    lower: np.ndarray
    upper: np.ndarray
    method: str
    num_entries: int


def transition_confidence_set(counts, delta, *, method="clopper-pearson"):
    """Simultaneous confidence box for the whole transition model.

    Bonferroni over every entry of every visited (s, a) row (A * S * S' entries at most), each
    entry an exact Clopper-Pearson interval for `w(s'|s,a) ~ Binomial(w(s,a), T(s'|s,a))`
    (`method="clopper-pearson"`, much tighter than Hoeffding near 0 and 1, where most entries of
    a sparse transition model lie) or the Hoeffding half-width (`method="hoeffding"`, the same
    statement as `confidence_halfwidth(..., "hoeffding_model")`).
    """
    from scipy import stats

    counts = _check_counts(counts, "counts")
    delta = float(_check_unit_interval(delta, "delta"))
    if counts.ndim != 3 or counts.shape[1] != counts.shape[2]:
        raise ValueError(f"counts must have shape [A, S, S], got {counts.shape}")
    if method not in ("clopper-pearson", "hoeffding"):
        raise ValueError(f"method must be 'clopper-pearson' or 'hoeffding', got {method!r}")
    visits = counts.sum(axis=-1, keepdims=True).astype(np.float64)
    visited = visits > 0
    num_entries = int(visited.sum()) * counts.shape[-1]
    tail = (1.0 - delta) / max(num_entries, 1) / 2.0
    k = counts.astype(np.float64)
    n = np.broadcast_to(visits, k.shape)
    if method == "hoeffding":
        half = np.sqrt(np.log(1.0 / tail) / (2.0 * np.where(n > 0, n, 1.0)))
        p_hat = k / np.where(n > 0, n, 1.0)
        lower, upper = np.clip(p_hat - half, 0.0, 1.0), np.clip(p_hat + half, 0.0, 1.0)
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            lower = np.where(k > 0, stats.beta.ppf(tail, k, n - k + 1), 0.0)
            upper = np.where(k < n, stats.beta.ppf(1.0 - tail, k + 1, n - k), 1.0)
        lower, upper = np.nan_to_num(lower, nan=0.0), np.nan_to_num(upper, nan=1.0)
    lower = np.where(visited, lower, 0.0)
    upper = np.where(visited, upper, 1.0)
    return TransitionConfidenceSet(lower, upper, method, num_entries)
