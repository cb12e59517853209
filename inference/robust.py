"""Robust certificates; moved to `inference.planning.robust`, re-exported here so that
`from inference.robust import ...` keeps working."""

from inference.planning.robust import (
    PolicyGraph,
    interval_extreme,
    optimistic_value_bound,
    policy_graph_from_alpha_policy,
    policy_graph_from_tree,
    policy_graph_value,
    robust_policy_value,
)

__all__ = [
    "PolicyGraph",
    "interval_extreme",
    "optimistic_value_bound",
    "policy_graph_from_alpha_policy",
    "policy_graph_from_tree",
    "policy_graph_value",
    "robust_policy_value",
]
