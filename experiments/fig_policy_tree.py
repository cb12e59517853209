"""The paper's policy-tree figure (Section IV-D), drawn from an actual optimal policy.

Tiger in the paper's observe-first convention (the agent hears the tiger once before its first
action; later observations follow the previous action, opening a door resets the problem),
horizon H = 3, undiscounted, solved exactly by the alpha-vector DP. Nodes are actions, edges
observations, and the tree starts at a dummy root (the initial belief b0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend
from inference.planning import (
    enumerate_policies,
    evaluate_policy,
    optimal_policy,
    policy_alpha_vectors,
)
from models.pomdp import POMDP, tiger

OUTPUTS = ("policy_tree",)


def _layout(horizon: int, num_obs: int):
    """x, y of every node: level t has num_obs**(t+1) nodes spread evenly; root at the top."""
    pos = {(): (0.5, 0.0)}
    for t in range(horizon):
        n = num_obs ** (t + 1)
        for i, hist in enumerate(np.ndindex(*(num_obs,) * (t + 1))):
            pos[hist] = ((i + 0.5) / n, -(t + 1.0))
    return pos


def draw(tree, pomdp: POMDP, value: float):
    import matplotlib.pyplot as plt

    H, O = len(tree), pomdp.num_obs
    names_a, names_o = pomdp.action_names, pomdp.obs_names
    pos = _layout(H, O)
    colours = {0: "#9ecae1", 1: "#fdae6b", 2: "#a1d99b"}
    fig, ax = plt.subplots(figsize=(11, 4.8))
    for hist, (x, y) in pos.items():
        if hist:
            px, py = pos[hist[:-1]]
            ax.plot([px, x], [py, y], color="0.5", lw=1, zorder=1)
            ax.text((px + x) / 2, (py + y) / 2, names_o[hist[-1]].replace("hear-", ""),
                    fontsize=7, ha="center", va="center", color="0.3",
                    bbox={"fc": "white", "ec": "none", "pad": 0.5})
    ax.scatter([0.5], [0.0], s=500, c="white", edgecolors="k", zorder=2)
    ax.text(0.5, 0.0, "b0", ha="center", va="center", fontsize=8, zorder=3)
    for hist, (x, y) in pos.items():
        if hist:
            a = int(tree[len(hist) - 1][hist])
            ax.scatter([x], [y], s=900 if len(hist) < 3 else 500, c=colours[a % 3],
                       edgecolors="k", zorder=2)
            ax.text(x, y, names_a[a].replace("open-", "open\n"), ha="center", va="center",
                    fontsize=6.5, zorder=3)
    ax.set_axis_off()
    ax.set_title(f"Optimal horizon-{H} policy tree (Tiger, observe-then-act), "
                 f"V = {value:.4f}: nodes = actions, edges = observations, dummy root = b0")
    return fig


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES) -> dict:
    check_scale(scale)
    use_agg_backend()
    m = tiger()
    horizon = 3
    plan = optimal_policy(m, horizon, "exact", convention="observe_first")
    # cross-check by enumeration: an observe-first tree is one act-first tree per first
    # observation, so the optimum is sum_o max over the 3^7 act-first trees (3^14 in full)
    sub = enumerate_policies(m.num_actions, m.num_obs, horizon, convention="act_first")
    alpha = np.asarray(policy_alpha_vectors(m, sub, convention="act_first"), np.float64)
    weights = np.asarray(m.b0)[:, None] * np.asarray(m.first_observation_matrix())
    by_enumeration = float((alpha @ weights).max(axis=0).sum())
    value = float(evaluate_policy(m, plan.tree))
    data = {
        "problem": "tiger", "convention": "observe_first", "horizon": horizon, "discount": 1.0,
        "value": plan.value, "value_recomputed": value, "value_by_enumeration": by_enumeration,
        "num_alpha": plan.info["num_alpha"],
        "actions": list(m.action_names), "observations": list(m.obs_names),
        "tree": [np.asarray(a).tolist() for a in plan.tree],
        "tree_named": {" ".join(m.obs_names[o] for o in hist): m.action_names[int(a[hist])]
                       for a in plan.tree for hist in np.ndindex(*a.shape)},
        "seed_unused": seed,
    }
    return save_outputs(out_dir, "policy_tree", data, draw(plan.tree, m, plan.value))


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    out = run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)
    print(f"policy_tree: V = {out['value']:.6f} (enumeration {out['value_by_enumeration']:.6f})")


if __name__ == "__main__":
    main()
