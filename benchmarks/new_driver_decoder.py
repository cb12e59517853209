"""The robot's decoder for a new driver, given the true segmentation of the demonstrations.

Builds one Gaussian per behaviour from the testbed's demonstrations at their TRUE labels (no
BP-HMM, so only the decoder's construction is compared) in three ways, and measures each:

* ``pooled``: the sample mean and covariance of each behaviour's frames
  (``experiments.pipeline.state_gaussians``);
* ``new driver``: ``experiments.pipeline.new_driver_gaussians`` (means averaged over the
  demonstrations, within-demonstration covariance plus one shared between-driver covariance),
  what the pipeline uses with sequence offsets;
* ``adapted``: the new-driver covariances with the means of the session log's own driver,
  estimated from the annotated calibration epochs (their last 12 frames). Not used by the
  pipeline: a probe of what adapting the decoder to the driver would give.

For each: the diagonal of the confusion matrix on population frames (a fresh driver per frame,
``experiments.pipeline.measured_confusion``, the truth's E) and the epoch decoding accuracy on
the session log after its annotated epochs (``decode_epochs(rule="end")``, as the pipeline).

Measured (seed 0, default scale, 2026-12-24; behaviours in ``models.driving.BEHAVIOURS``
order)::

    | decoder    | true E diagonal (min)                       | epoch accuracy (log) |
    | pooled     | 0.871 0.189 0.140 0.845 0.358 0.724 (0.140) | 0.6098               |
    | new driver | 0.902 0.804 0.714 0.995 0.675 0.956 (0.675) | 0.8856               |
    | adapted    | 0.295 0.902 0.939 0.991 0.791 0.903 (0.295) | 0.9768               |

The adapted decoder is tuned to the log's driver, so its confusion on population frames is not
its measure; on that driver's epochs it makes 2.3% errors against 11.4%. With the pipeline's
learned segmentation the new-driver decoder gives 0.9323 epoch accuracy and a true-E minimum
of 0.542 (``figures/pipeline.json``).

Usage: PYTHONPATH=. python benchmarks/new_driver_decoder.py [--seed 0] [--scale default]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", default="default")
    parser.add_argument("--truth-samples", type=int, default=100_000)
    args = parser.parse_args(argv)

    from experiments import pipeline
    from inference.segmentation import decode_epochs
    from models import driving
    from models.emissions import GaussianParams
    from models.recordings import standardise

    config = driving.TestbedConfig()
    s = pipeline.scale_settings(args.scale)
    keys = dict(zip(pipeline.RUN_KEYS, jax.random.split(jax.random.PRNGKey(args.seed),
                                                        len(pipeline.RUN_KEYS))))
    demos = driving.demonstrations(keys["demo"], config, s["num_sequences"], s["num_frames"])
    y, standardiser = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    nb = len(driving.BEHAVIOURS)
    m = s["calibration_epochs"]
    log = driving.interaction_log(keys["log"], config, m + s["num_epochs"])
    frames = standardiser.transform(log.frames)

    def epoch_accuracy(params):
        decoded = decode_epochs(frames, log.mask, params, rule=pipeline.EPOCH_RULE)
        return float(np.mean(decoded[m:] == log.behaviour[m:]))

    pooled = pipeline.state_gaussians(y, demos.mask, demos.behaviour, range(nb))
    new = pipeline.new_driver_gaussians(y, demos.mask, demos.behaviour, range(nb))
    last = 12  # frames at each annotated epoch's end: the pose held (travel is over)
    settled = frames[:m, -last:][log.mask[:m, -last:]]
    labels = np.repeat(log.behaviour[:m, None], last, 1)[log.mask[:m, -last:]]
    adapted = GaussianParams(np.stack([settled[labels == b].mean(0) for b in range(nb)]),
                             new.cov)
    print(f"seed {args.seed}, scale {args.scale}; behaviours {driving.BEHAVIOURS}")
    print("| decoder | true E diagonal (min) | epoch accuracy (log) |")
    for name, params in (("pooled", pooled), ("new driver", new), ("adapted", adapted)):
        C = pipeline.measured_confusion(keys["truth"], params, standardiser, nb,
                                        args.truth_samples, config)
        diag = np.diag(C)
        print(f"| {name} | {' '.join(f'{v:.3f}' for v in diag)} ({diag.min():.3f}) | "
              f"{epoch_accuracy(params):.4f} |")


if __name__ == "__main__":
    main()
