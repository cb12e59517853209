"""Finite-horizon POMDP planning: policy trees and graphs, exact values, exact and point-based
solvers, bounds, beliefs and rollouts.

Conventions: *observe_first* (the paper's): observe `o_t ~ E(.|s_t)` (the first observation
from `POMDP.first_observation_matrix()`, later ones from `E[a_{t-1}]`), act `a_t = f(o_1..o_t)`,
earn `R(s_t, a_t)`, move `s_{t+1} ~ T(.|s_t, a_t)`; `V^f = E[sum_{t=1..H} discount^(t-1)
R(s_t, a_t)]`, `s_1 ~ b0`. *act_first* (Cassandra / pomdp-solve): act `a_1` at `b0`, earn,
move, observe the state entered under `E[a_1]`, act `a_2 = f(o_1)`, ...

Modules, one job each: `trees` (tree shapes, enumeration, tree alpha vectors), `policy` (the
`PolicyGraph` type, converters, the exact evaluator), `prune`, `exact` (alpha-vector DP and the
brute-force oracle), `point_based`, `bounds`, `robust` (interval certificates), `simulate`
(beliefs, rollouts) and `solve` (`optimal_policy`).
"""

from inference.planning.bounds import (
    alpha_box,
    fast_informed_bound,
    grid_pomdp,
    project_box_simplex,
    random_perturbation,
    random_pomdp,
    simulation_bound,
)
from inference.planning.exact import evaluate_policy_bruteforce, exact_alpha_sets
from inference.planning.policy import (
    AlphaPolicy,
    Plan,
    PolicyGraph,
    as_policy_graph,
    evaluate_controller,
    evaluate_graph,
    evaluate_policy,
    graph_value,
    policy_graph_from_alpha_policy,
    policy_graph_from_tree,
)
from inference.planning.prune import prune
from inference.planning.simulate import RolloutResult, belief_update, rollout
from inference.planning.solve import DEFAULT_SEED, METHODS, optimal_policy, optimal_value
from inference.planning.trees import (
    CONVENTIONS,
    enumerate_policies,
    evaluate_policies,
    num_policies,
    policy_alpha_vectors,
    tree_alphas,
)

__all__ = [
    "CONVENTIONS",
    "DEFAULT_SEED",
    "METHODS",
    "AlphaPolicy",
    "Plan",
    "PolicyGraph",
    "RolloutResult",
    "alpha_box",
    "as_policy_graph",
    "belief_update",
    "enumerate_policies",
    "evaluate_controller",
    "evaluate_graph",
    "evaluate_policies",
    "evaluate_policy",
    "evaluate_policy_bruteforce",
    "exact_alpha_sets",
    "fast_informed_bound",
    "graph_value",
    "grid_pomdp",
    "num_policies",
    "optimal_policy",
    "optimal_value",
    "policy_alpha_vectors",
    "policy_graph_from_alpha_policy",
    "policy_graph_from_tree",
    "project_box_simplex",
    "prune",
    "random_perturbation",
    "random_pomdp",
    "rollout",
    "simulation_bound",
    "tree_alphas",
]
