"""The paper's Fig. 1 (framework) and Fig. 3 (BP-AR-HMM graphical model), drawn from the code.

`framework` draws `inference.pipeline.STAGES`, the stages the pipeline actually runs, with the
function that implements each. `graphical_model` draws the plate diagram of the NumPyro model
`models.bphmm` from numpyro's own dependency analysis (`get_model_relations`), so the picture
changes when the model does.
"""

from __future__ import annotations

from pathlib import Path

from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend

OUTPUTS = ("framework", "graphical_model")


def draw_framework(stages):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 1.1 * len(stages) + 0.5))
    ax.set_axis_off()
    n = len(stages)
    for i, stage in enumerate(stages):
        y = n - 1 - i
        ax.add_patch(
            plt.Rectangle((0.05, y + 0.12), 0.9, 0.76, facecolor="#e8f0fb", edgecolor="#2b5d9c")
        )
        ax.text(0.5, y + 0.62, stage["title"], ha="center", va="center", fontsize=10, weight="bold")
        ax.text(0.5, y + 0.36, f"{stage['function']}  ->  {stage['output']}", ha="center",
                va="center", fontsize=8, family="monospace")
        if i < n - 1:
            ax.annotate("", xy=(0.5, y + 0.1), xytext=(0.5, y - 0.1),
                        arrowprops=dict(arrowstyle="<-", color="#2b5d9c"))
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.05, n)
    ax.set_title("Framework: learning a POMDP of the human from demonstrations (paper Fig. 1)")
    return fig


def model_relations(emission: str = "ar"):
    """numpyro's relations of the BP-(AR-)HMM on a tiny dataset."""
    import jax.numpy as jnp
    from numpyro.infer.inspect import get_model_relations

    from models.bphmm import BPHMMConfig, bphmm_model

    config = BPHMMConfig(num_features=3, emission=emission, prior_cov_from="fixed",
                         prior_coef_from="zero")
    y = jnp.zeros((2, 6, 2))
    mask = jnp.ones((2, 6), dtype=bool)
    return get_model_relations(bphmm_model, model_args=(y, mask), model_kwargs={"config": config})


def _layers(dependencies: dict) -> dict:
    """Depth of each site in the DAG (longest path from a root)."""
    depth = {}

    def visit(site):
        if site not in depth:
            parents = [p for p in dependencies.get(site, []) if p != site]
            depth[site] = 1 + max((visit(p) for p in parents), default=-1)
        return depth[site]

    for site in dependencies:
        visit(site)
    return depth


def draw_graphical_model(relations):
    import matplotlib.pyplot as plt

    deps = relations["sample_sample"]
    observed = set(relations.get("observed", []))
    depth = _layers(deps)
    by_layer: dict = {}
    for site, d in sorted(depth.items(), key=lambda kv: kv[1]):
        by_layer.setdefault(d, []).append(site)
    pos = {}
    for d, sites in by_layer.items():
        for j, site in enumerate(sites):
            pos[site] = (j - (len(sites) - 1) / 2, -d)
    fig, ax = plt.subplots(figsize=(8, 1.4 * (len(by_layer) + 1)))
    ax.set_axis_off()
    for site, parents in deps.items():
        for parent in parents:
            if parent != site:
                ax.annotate("", xy=pos[site], xytext=pos[parent],
                            arrowprops=dict(arrowstyle="-|>", color="0.3", shrinkA=22, shrinkB=22))
    for site, (x, y) in pos.items():
        ax.add_patch(plt.Circle((x, y), 0.28, facecolor="0.8" if site in observed else "white",
                                edgecolor="black", zorder=3))
        ax.text(x, y, site.replace("_", "\n"), ha="center", va="center", fontsize=7, zorder=4)
    plates = relations.get("plate_sample", {})
    ax.text(0.0, 0.6, "plates: " + "; ".join(f"{p}: {', '.join(s)}" for p, s in plates.items())
            if plates else "", ha="center", fontsize=7)
    xs = [p[0] for p in pos.values()]
    ax.set_xlim(min(xs) - 1, max(xs) + 1)
    ax.set_ylim(-len(by_layer), 1)
    ax.set_aspect("equal")
    ax.set_title("BP-AR-HMM as declared in models/bphmm.py (shaded: observed)")
    return fig


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES) -> dict:
    check_scale(scale)
    use_agg_backend()
    from inference.pipeline import STAGES

    framework = save_outputs(out_dir, "framework", {"stages": list(STAGES)}, draw_framework(STAGES))
    relations = model_relations("ar")
    deps = {k: list(v) for k, v in relations["sample_sample"].items()}
    graph = save_outputs(
        out_dir, "graphical_model",
        {"sites": sorted(deps), "dependencies": deps,
         "observed": list(relations.get("observed", [])),
         "plates": {k: list(v) for k, v in relations.get("plate_sample", {}).items()}},
        draw_graphical_model(relations),
    )
    return {"framework": framework, "graphical_model": graph, "num_sites": len(deps)}


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)


if __name__ == "__main__":
    main()
