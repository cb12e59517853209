"""Compare BP-HMM variants on held-out testbed demonstrations (figures/model_comparison.*).

    python -m experiments.model_comparison [--scale tiny|default|paper] [--seed 0]

Variants: Gaussian emissions, VAR(1) and VAR(2) (with bias, coefficient prior centred on the
pooled fit, as the pipeline uses for the 120 Hz markers) at truncation L, and VAR(1) at a
smaller truncation. Each is fitted to the training demonstrations and scored by

* the held-out log predictive density of demonstrations not used for fitting
  (:meth:`inference.gibbs.BPHMMResult.log_predictive`), each variant's difference to the best
  with the standard error of the paired difference over blocks of 100 held-out frames (and
  the Monte Carlo error over draws beside it); every variant scores the same frames, those
  whose lags of the largest AR order are observed, each by its one-step predictive density;
* PSIS-LOO over blocks of 100 training frames (``az.compare`` on
  :meth:`~inference.gibbs.BPHMMResult.pointwise_log_likelihood`, same frames for all), with
  its standard errors and Pareto-k warnings reported as they come;
* the Hamming distance of the training segmentation and of the decoded held-out
  demonstrations (:meth:`~inference.gibbs.BPHMMResult.decode`) to the true behaviours.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from experiments.common import (
    FIGURES,
    check_scale,
    parse_args,
    save_outputs,
    use_agg_backend,
)

OUTPUTS = ("model_comparison",)

SCALE_SETTINGS = {
    "tiny": dict(num_train=2, num_test=1, num_frames=1500, num_features=(8, 4), num_warmup=10,
                 num_samples=10, num_chains=1, max_draws=10),
    "default": dict(num_train=3, num_test=2, num_frames=4000, num_features=(20, 10),
                    num_warmup=80, num_samples=40, num_chains=2, max_draws=40),
    "paper": dict(num_train=4, num_test=4, num_frames=14000, num_features=(20, 10),
                  num_warmup=300, num_samples=200, num_chains=4, max_draws=100),
}
BLOCK_FRAMES = 100


def variants(num_features: tuple[int, int]) -> dict:
    """name -> BPHMMConfig of every compared variant."""
    from models.bphmm import BPHMMConfig

    big, small = num_features
    ar = dict(emission="ar", ar_bias=True, prior_coef_from="data")
    return {
        f"Gaussian L={big}": BPHMMConfig(num_features=big),
        f"AR(1) L={big}": BPHMMConfig(num_features=big, ar_order=1, **ar),
        f"AR(2) L={big}": BPHMMConfig(num_features=big, ar_order=2, **ar),
        f"AR(1) L={small}": BPHMMConfig(num_features=small, ar_order=1, **ar),
    }


def run_comparison(*, scale: str = "default", seed: int = 0, only=None) -> dict:
    """Fit every variant (or those named in ``only``) and score it; returns the report."""
    import arviz as az
    import jax

    from inference.fitted import block_standard_error, paired_difference
    from inference.gibbs import fit_bphmm
    from inference.segmentation import normalised_hamming
    from inference.sweep import EmissionFamily
    from models import driving
    from models.bphmm import BPHMMConfig
    from models.recordings import standardise

    s = SCALE_SETTINGS[check_scale(scale)]
    configs = variants(s["num_features"])
    if only is not None:
        unknown = sorted(set(only) - set(configs))
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; choose from {sorted(configs)}")
        configs = {k: v for k, v in configs.items() if k in only}
    key_demo, key_fit = jax.random.split(jax.random.PRNGKey(seed))
    demos = driving.demonstrations(key_demo, driving.TestbedConfig(),
                                   s["num_train"] + s["num_test"], s["num_frames"])
    train, test = slice(0, s["num_train"]), slice(s["num_train"], None)
    # Standardised with the training statistics only: the held-out data stay unseen.
    y_train, standardiser = standardise(demos.y[train], demos.mask[train])
    y_test = standardiser.transform(demos.y[test])
    mask_train, mask_test = demos.mask[train], demos.mask[test]
    y_train = np.where(mask_train[..., None], y_train, 0.0)
    y_test = np.where(mask_test[..., None], y_test, 0.0)
    # Every variant scores the same frames: those whose lags of the largest AR order are
    # observed (markers drop out, so this is more than skipping the first frames).
    order = max(c.ar_order if c.emission == "ar" else 0 for c in configs.values())
    common = EmissionFamily(BPHMMConfig(emission="ar", ar_order=order)) if order else None

    def scored(mask):
        return mask if common is None else np.asarray(common.usable(jax.numpy.asarray(mask)))

    score_train, score_test = scored(mask_train), scored(mask_test)

    rows, loo_data, held_scores = {}, {}, {}
    for index, (name, config) in enumerate(configs.items()):
        t0 = time.perf_counter()
        fit = fit_bphmm(jax.random.fold_in(key_fit, index), y_train, mask_train, config,
                        s["num_warmup"], s["num_samples"], num_chains=s["num_chains"],
                        progress_bar=True)
        held = fit.log_predictive(y_test, mask_test, score_mask=score_test,
                                  block_frames=BLOCK_FRAMES, max_draws=s["max_draws"])
        held_scores[name] = held
        decoded = fit.decode(y_test, mask_test, max_draws=s["max_draws"])
        idata = fit.idata.copy()
        pointwise = fit.pointwise_log_likelihood(block_frames=BLOCK_FRAMES,
                                                 score_mask=score_train)
        idata.log_likelihood["y"] = (("chain", "draw", "sequence", "block"), pointwise)
        loo_data[name] = idata
        frames = float(held.num_frames.sum())
        rows[name] = {
            "emission": config.emission, "ar_order": config.ar_order if config.emission == "ar"
            else 0, "num_features": config.num_features,
            "heldout_log_predictive": held.total,
            # Sampling error over held-out blocks (what az.compare reports for its points),
            # and the Monte Carlo error over draws with the draws' effective number.
            "heldout_log_predictive_se": block_standard_error(held.per_block),
            "heldout_mc_se": held.total_se, "heldout_draws_ess": held.ess,
            "heldout_per_frame": held.total / frames,
            "heldout_per_sequence": held.per_sequence, "heldout_frames": held.num_frames,
            "num_states": fit.num_states,
            "hamming_train": normalised_hamming(demos.behaviour[train], fit.segmentation,
                                                mask_train),
            "hamming_heldout": normalised_hamming(demos.behaviour[test], decoded.states,
                                                  mask_test),
            "rhat_num_active_states": fit.diagnostics["rhat"]["num_active_states"],
            "seconds": time.perf_counter() - t0,
        }
        print(f"  model_comparison: {name}: held-out {rows[name]['heldout_per_frame']:.4f} "
              f"nats/frame, "
              f"{rows[name]['num_states']} states, Hamming train "
              f"{rows[name]['hamming_train']:.3f} / held-out "
              f"{rows[name]['hamming_heldout']:.3f} ({rows[name]['seconds']:.0f} s)",
              flush=True)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        table = az.compare(loo_data, ic="loo")
    for name in table.index:
        rows[name].update(loo_rank=int(table.loc[name, "rank"]),
                          elpd_loo=float(table.loc[name, "elpd_loo"]),
                          elpd_loo_se=float(table.loc[name, "se"]),
                          elpd_diff=float(table.loc[name, "elpd_diff"]),
                          elpd_diff_se=float(table.loc[name, "dse"]),
                          loo_warning=bool(table.loc[name, "warning"]))
    ranking = sorted(rows, key=lambda n: -rows[n]["heldout_log_predictive"])
    best = ranking[0]
    for name in rows:
        diff, se = (paired_difference(held_scores[name], held_scores[best]) if name != best
                    else (0.0, 0.0))
        frames = float(held_scores[name].num_frames.sum())
        rows[name].update(heldout_diff_to_best=diff, heldout_diff_se=se,
                          heldout_per_frame_diff=diff / frames,
                          heldout_per_frame_diff_se=se / frames)
    return {
        "scale": scale, "seed": seed, "num_train": s["num_train"], "num_test": s["num_test"],
        "num_frames": s["num_frames"], "sweeps": [s["num_warmup"], s["num_samples"]],
        "num_chains": s["num_chains"], "scored_frames": "lags of AR order "
        f"{order} observed", "block_frames": BLOCK_FRAMES,
        "heldout_ranking": ranking, "loo_ranking": list(table.index),
        "loo_warnings": sorted({str(w.message).split(".")[0] for w in caught
                                if issubclass(w.category, UserWarning)}),
        "predictive": "plug-in per draw: active features, pooled sticky-Dirichlet "
                      "transitions (inference/fitted.py)",
        "variants": rows,
    }


def plot(report):
    import matplotlib.pyplot as plt

    names = report["heldout_ranking"]
    rows = report["variants"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    y = np.arange(len(names))
    axes[0].errorbar([rows[n]["heldout_per_frame_diff"] for n in names], y,
                     xerr=[2 * rows[n]["heldout_per_frame_diff_se"] for n in names], fmt="o")
    axes[0].axvline(0.0, color="k", lw=0.8)
    axes[0].set(title=f"held-out log predictive minus {names[0]}\n(paired, ± 2 SE)",
                xlabel="nats per frame")
    axes[1].errorbar([rows[n]["elpd_loo"] for n in names], y,
                     xerr=[2 * rows[n]["elpd_loo_se"] for n in names], fmt="s", color="C1")
    axes[1].set(title="PSIS-LOO over 100-frame blocks (± 2 SE)", xlabel="elpd_loo (nats)")
    width = 0.38
    axes[2].barh(y - width / 2, [rows[n]["hamming_train"] for n in names], width,
                 label="training")
    axes[2].barh(y + width / 2, [rows[n]["hamming_heldout"] for n in names], width,
                 label="held-out (decoded)")
    axes[2].set(title="Hamming distance to the behaviours", xlabel="normalised Hamming")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.set_yticks(y, names if ax is axes[0] else [""] * len(names))
        ax.invert_yaxis()
        ax.grid(alpha=0.3)
    fig.suptitle(f"BP-HMM variants on the testbed ({report['num_train']} training, "
                 f"{report['num_test']} held-out demonstrations of {report['num_frames']} "
                 f"frames; best first)", fontsize=10)
    fig.tight_layout()
    return fig


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES, only=None) -> dict:
    use_agg_backend()
    report = run_comparison(scale=scale, seed=seed, only=only)
    return save_outputs(out_dir, "model_comparison", report, plot(report))


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)


if __name__ == "__main__":
    main()
