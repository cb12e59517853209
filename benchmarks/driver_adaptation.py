"""Does adapting the counting decoder to the session's driver pay? (issue 11)

The pipeline decodes a session's log for counting with the learned Gaussians moved to the
session's driver by the first half of its annotated epochs
(``inference.pipeline.driver_adapted_gaussians``). This compares, on fresh sessions (new
drivers) and on the epochs after the annotated ones, the epoch errors (rule "end") of:

* ``none``: the learned Gaussians as they are (a new driver's: population means, wider
  covariances);
* ``mean``: the means moved to the driver, the covariances kept;
* ``both``: the means moved and the covariances shrunk towards the learned ones (the default,
  ``prior_frames=100``);
* ``both_1000``: the same with ``prior_frames=1000``.

Models (``--model``): ``coverage``, the certificate coverage study's fixed model (one Gaussian
per behaviour from population frames, ``experiments.certificate_coverage.fixed_model``; cheap),
or ``pipeline``, the pipeline's fit at ``--seed`` (``inference.pipeline.fit_states``, about 5
minutes), whose first session is the pipeline's own log.

Measured 2026-12-24 (total errors over the sessions)::

    | model                            | none | mean | both | both_1000 |
    | coverage, 16 x 1000 epochs       | 1011 | 1152 | 279  | 287       |
    | pipeline (seed 0), 8 x 4000      | 4265 | 466  | 404  | 452       |

With the coverage model the means alone are worse than none in nine sessions of sixteen: a
state whose learned covariance is wide takes a narrow neighbour's frames once its mean sits
near them.

Usage: PYTHONPATH=. python benchmarks/driver_adaptation.py [--model coverage|pipeline]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

# name -> None (the learned Gaussians) or (prior_frames, whether the covariances adapt too)
VARIANTS = {"none": None, "mean": (100.0, False), "both": (100.0, True),
            "both_1000": (1000.0, True)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("coverage", "pipeline"), default="coverage")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from experiments import certificate_coverage
    from inference import pipeline
    from inference.pipeline import testbed
    from inference.segmentation import decode_epochs
    from models import driving
    from models.recordings import standardise

    config = driving.TestbedConfig()
    if args.model == "coverage":
        s = certificate_coverage.SCALES["default"]
        standardiser, params = certificate_coverage.fixed_model(jax.random.PRNGKey(args.seed),
                                                                config, s["model_frames"])
        labels = np.arange(len(driving.BEHAVIOURS))
        annotated, num_log = 2 * s["adapt_epochs"], 1000
        keys = list(jax.random.split(jax.random.PRNGKey(7 + args.seed), 16))
    else:
        s = pipeline.scale_settings("default")
        run_keys = dict(zip(testbed.RUN_KEYS, jax.random.split(jax.random.PRNGKey(args.seed),
                                                                len(testbed.RUN_KEYS))))
        demos = driving.demonstrations(run_keys["demo"], config, s["num_sequences"],
                                       s["num_frames"])
        y, standardiser = standardise(demos.y, demos.mask)
        y = np.where(demos.mask[..., None], y, 0.0)
        s, _ = pipeline.select_sequence_effects(jax.random.fold_in(run_keys["fit"], 1), y,
                                                demos.mask, s)
        fit, bp_config, seg, num_ids, _, persistent = pipeline.fit_states(
            run_keys["fit"], y, demos.mask, s, config.epoch_frames)
        labels = testbed.hungarian_labels(seg, persistent, num_ids, demos.behaviour,
                                           demos.mask, len(driving.BEHAVIOURS))
        params = pipeline.learned_gaussians(fit, bp_config, y, demos.mask, seg, persistent,
                                            block_frames=s["block_frames"])
        annotated, num_log = 2 * s["adapt_epochs"], 4000
        keys = [run_keys["log"], *jax.random.split(jax.random.PRNGKey(123), 7)]
    half = annotated // 2
    totals = dict.fromkeys(VARIANTS, 0)
    print("| session | " + " | ".join(VARIANTS) + " |")
    for i, key in enumerate(keys):
        log = driving.interaction_log(key, config, annotated + num_log)
        x, b = standardiser.transform(log.frames), log.behaviour
        row = []
        for name, variant in VARIANTS.items():
            p = params
            if variant is not None:
                prior, covariances = variant
                p = pipeline.driver_adapted_gaussians(x[:half], log.mask[:half], b[:half],
                                                      params, labels, prior_frames=prior)
                if not covariances:
                    p = p._replace(cov=params.cov)
            d = pipeline.to_labels(decode_epochs(x, log.mask, p, rule=pipeline.EPOCH_RULE),
                                   labels)[annotated:]
            ok = d >= 0
            errors = int(np.sum(d[ok] != b[annotated:][ok]))
            totals[name] += errors
            row.append(str(errors))
        print(f"| {i} | " + " | ".join(row) + " |", flush=True)
    print("| total | " + " | ".join(str(v) for v in totals.values()) + " |")


if __name__ == "__main__":
    main()
