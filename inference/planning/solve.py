"""The solver entry point: `optimal_policy` picks a method and returns a `Plan`.

"enumerate" (every tree, vectorised; tiny problems), "exact" (alpha-vector DP with incremental
pruning) and "point_based" (finite-horizon HSVI over per-depth belief sets, seeded by PBVI-style
backups; exact value of the returned policy as a lower bound, fast informed bound refined by
sawtooth as an upper bound).
"""

from __future__ import annotations

import jax
import numpy as np

from inference.planning.exact import exact_alpha_sets
from inference.planning.point_based import point_based
from inference.planning.policy import Plan, _alpha_policy_from_sets
from inference.planning.trees import (
    _check_convention,
    _num_nodes,
    enumerate_policies,
    evaluate_policies,
)
from models.pomdp import POMDP
from models.validation import check_int

METHODS = ("enumerate", "exact", "point_based")
DEFAULT_SEED = 0  # the point-based belief set's seed when no key is given


def _as_key(key):
    """A jax key from a key or an int seed (None reads as DEFAULT_SEED)."""
    if key is None:
        key = DEFAULT_SEED
    if isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_)):
        return jax.random.PRNGKey(int(key))
    return key


def optimal_policy(pomdp: POMDP, horizon: int, method: str = "exact", *,
                   discount: float = 1.0, convention: str = "observe_first",
                   prune_method: str = "lp", max_policies: int = 2**20,
                   max_tree_nodes: int = 2**16, key=DEFAULT_SEED, num_beliefs: int = 256,
                   sawtooth: bool = True, rounds: int = 2, search: bool = True,
                   gap_tol: float = 0.01, max_beliefs: int = 2048,
                   search_rounds: int = 30) -> Plan:
    """Optimal (or, for "point_based", a good) horizon-H policy at b0.

    Args:
      method: "enumerate" (every tree), "exact" (alpha-vector DP, `prune_method` "lp" /
        "pointwise" / "none") or "point_based" (a belief set of at least `num_beliefs`
        beliefs that always holds every reachable corner, simulated beliefs filling the rest;
        `sawtooth` refinement of the fast informed upper bound).
      search: point-based only. True: after backups over the seed set, HSVI trials with
        local updates of per-depth bounds (Smith & Simmons 2005), `num_beliefs` trials a
        round for up to `search_rounds` rounds, until the relative gap
        (upper - value) / |upper| is at most `gap_tol` or one depth's belief set holds
        `max_beliefs` beliefs (the seed set and the beliefs its trials backed up). False:
        `rounds` rounds over a simulated set, each adding the beliefs the previous round's
        policy visits (the solver's former behaviour).
      key: a jax key or an int seed for the point-based belief set (default: seed 0, i.e.
        `PRNGKey(0)`; same key, same plan). The other methods are deterministic and ignore it.
      max_tree_nodes: a tree is returned when it has at most this many nodes.

    Returns:
      Plan with the exact value of the returned policy (`value`) and an upper bound on the
      optimum (`upper`, equal to `value` for the exact methods). Point-based `info` holds the
      belief set (`"beliefs"`, `[n, S]`, no duplicates; with search, the union over the
      depths, whose sizes are `"beliefs_per_depth"`), `"relative_gap"` and the per-round
      `"history"` of (lower, upper, number of beliefs; with search, of the largest depth).
    """
    _check_convention(convention)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    horizon = check_int("horizon", horizon, 1)
    for name, value in (("num_beliefs", num_beliefs), ("rounds", rounds),
                        ("max_beliefs", max_beliefs), ("search_rounds", search_rounds),
                        ("max_policies", max_policies), ("max_tree_nodes", max_tree_nodes)):
        check_int(name, value, 1)
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    A, O = pomdp.num_actions, pomdp.num_obs
    small = _num_nodes(O, horizon, convention) <= max_tree_nodes
    if method == "enumerate":
        trees = enumerate_policies(A, O, horizon, convention=convention,
                                   max_policies=max_policies)
        values = np.asarray(evaluate_policies(pomdp, trees, discount=discount,
                                              convention=convention))
        best = int(np.argmax(values))
        tree = tuple(np.asarray(a[best]) for a in trees)
        return Plan(float(values[best]), float(values[best]), tree, None, method, convention,
                    horizon, discount, {"num_policies": int(values.size)})
    if method == "exact":
        sets = exact_alpha_sets(pomdp, horizon, discount=discount, prune_method=prune_method)
        policy, value = _alpha_policy_from_sets(sets, np.asarray(pomdp.b0, np.float64),
                                                np.asarray(pomdp.first_observation_matrix(),
                                                           np.float64), convention)
        tree = policy.to_tree() if small else None
        return Plan(value, value, tree, policy, method, convention, horizon, discount,
                    {"num_alpha": [int(v.shape[0]) for v, _, _ in sets]})
    policy, value, upper, info = point_based(_as_key(key), pomdp, horizon, discount, convention,
                                             num_beliefs=num_beliefs, sawtooth=sawtooth,
                                             rounds=rounds, search=search, gap_tol=gap_tol,
                                             max_beliefs=max_beliefs,
                                             search_rounds=search_rounds)
    tree = policy.to_tree() if small else None
    return Plan(value, upper, tree, policy, method, convention, horizon, discount, info)


def optimal_value(pomdp: POMDP, horizon: int, discount: float = 1.0,
                  convention: str = "observe_first", method: str = "exact", **kwargs) -> float:
    """Optimal H-step value at b0 (for "point_based": the value of the returned policy, a lower
    bound; use `optimal_policy` for the upper bound too)."""
    return optimal_policy(pomdp, horizon, method, discount=discount, convention=convention,
                          **kwargs).value
