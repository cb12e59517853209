"""The robot's decoder for a new driver, given the true segmentation of the demonstrations.

Builds one Gaussian per behaviour from the testbed's demonstrations at their TRUE labels (no
BP-HMM, so only the decoder's construction is compared) in three ways, and measures each:

* ``pooled``: the sample mean and covariance of each behaviour's frames
  (``inference.pipeline.state_gaussians``);
* ``new driver``: ``inference.pipeline.new_driver_gaussians`` (means averaged over the
  demonstrations, within-demonstration covariance plus one shared between-driver covariance),
  what the pipeline uses with sequence offsets;
* ``adapted``: ``new driver`` moved to the session log's own driver by the first half of its
  annotated epochs (``inference.pipeline.driver_adapted_gaussians``: each mean from the
  frames of the epochs that hold its behaviour, each covariance theirs shrunk towards the
  learned one), what the pipeline's counting decoder does since 2026-12-24
  (``session_stage``; the second half bounds its errors).

For each: the diagonal of the confusion matrix on population frames (a fresh driver per frame,
``inference.pipeline.testbed.measured_confusion``, the truth's E) and the epoch decoding accuracy on
the session log after its annotated epochs (``decode_epochs(rule="end")``, as the pipeline).

Measured (seed 0, default scale, 2026-12-24; behaviours in ``models.driving.BEHAVIOURS``
order)::

    | decoder    | true E diagonal (min)                       | epoch accuracy (log) |
    | pooled     | 0.871 0.189 0.140 0.845 0.358 0.724 (0.140) | 0.6098               |
    | new driver | 0.902 0.804 0.714 0.995 0.675 0.956 (0.675) | 0.8856               |
    | adapted    | 0.010 0.172 0.517 0.988 0.996 0.999 (0.010) | 0.9774               |

(``adapted`` measured again on 2026-12-24 with ``driver_adapted_gaussians``; before, the
means alone came from the last 12 frames of every annotated epoch: 0.9768.) The adapted
decoder is tuned to the log's driver, so its confusion on population frames is not its
measure; on that driver's epochs it makes 2.3% errors against 11.4%. That is why only the
counting decoder adapts, and the robot's observation function E stays the new driver's.

Six more sessions (``--sessions 6``, new drivers, epochs after the adapting half; 2026-12-24)::

    | session | epoch error, new driver (worst behaviour) | adapted (worst)         |
    | 0       | 0.024 (turn_left 0.16)                     | 0.024 (turn_left 0.13)  |
    | 1       | 0.049 (console 0.91)                       | 0.019 (turn_right 0.07) |
    | 2       | 0.040 (turn_right 0.25)                    | 0.022 (turn_right 0.11) |
    | 3       | 0.126 (console 1.00)                       | 0.004 (mirror 0.01)     |
    | 4       | 0.019 (turn_left 0.10)                     | 0.017 (turn_left 0.11)  |
    | 5       | 0.013 (turn_right 0.06)                    | 0.004 (mirror 0.01)     |

(With the means alone moved: 0.024, 0.018, 0.023, 0.005, 0.015, 0.005.) With the pipeline's
learned states instead of the true segmentation's, and with the coverage study's model, the
means alone were not enough (``driver_adapted_gaussians``' docstring).

Usage: PYTHONPATH=. python benchmarks/new_driver_decoder.py [--seed 0] [--scale default]
       [--sessions 6]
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
    parser.add_argument("--sessions", type=int, default=0,
                        help="also decode this many more sessions (new drivers), new-driver "
                             "against adapted decoder, per-behaviour errors")
    args = parser.parse_args(argv)

    from inference import pipeline
    from inference.pipeline import testbed
    from inference.segmentation import decode_epochs
    from models import driving
    from models.recordings import standardise

    config = driving.TestbedConfig()
    s = pipeline.scale_settings(args.scale)
    keys = dict(zip(testbed.RUN_KEYS, jax.random.split(jax.random.PRNGKey(args.seed),
                                                        len(testbed.RUN_KEYS))))
    demos = driving.demonstrations(keys["demo"], config, s["num_sequences"], s["num_frames"])
    y, standardiser = standardise(demos.y, demos.mask)
    y = np.where(demos.mask[..., None], y, 0.0)
    nb = len(driving.BEHAVIOURS)
    m = 2 * s["adapt_epochs"]
    log = driving.interaction_log(keys["log"], config, m + s["num_epochs"])
    frames = standardiser.transform(log.frames)

    def epoch_accuracy(params):
        decoded = decode_epochs(frames, log.mask, params, rule=pipeline.EPOCH_RULE)
        return float(np.mean(decoded[m:] == log.behaviour[m:]))

    pooled = pipeline.state_gaussians(y, demos.mask, demos.behaviour, range(nb))
    new = pipeline.new_driver_gaussians(y, demos.mask, demos.behaviour, range(nb))
    half = m // 2  # as session_stage's default adapt_share
    adapted = pipeline.driver_adapted_gaussians(frames[:half], log.mask[:half],
                                                log.behaviour[:half], new, np.arange(nb))
    print(f"seed {args.seed}, scale {args.scale}; behaviours {driving.BEHAVIOURS}")
    print("| decoder | true E diagonal (min) | epoch accuracy (log) |")
    for name, params in (("pooled", pooled), ("new driver", new), ("adapted", adapted)):
        C = testbed.measured_confusion(keys["truth"], params, standardiser, nb,
                                        args.truth_samples, config)
        diag = np.diag(C)
        print(f"| {name} | {' '.join(f'{v:.3f}' for v in diag)} ({diag.min():.3f}) | "
              f"{epoch_accuracy(params):.4f} |")
    if args.sessions:
        print("| session | epoch error, new driver (worst behaviour) | adapted (worst) |")
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(1000 + args.seed),
                                             args.sessions)):
        other = driving.interaction_log(key, config, m + s["num_epochs"])
        x, b = standardiser.transform(other.frames), other.behaviour
        mine = pipeline.driver_adapted_gaussians(x[:half], other.mask[:half], b[:half], new,
                                                 np.arange(nb))
        cells = []
        for params in (new, mine):
            d = decode_epochs(x, other.mask, params, rule=pipeline.EPOCH_RULE)[half:]
            ok, bb = d >= 0, b[half:]
            per = [np.mean(d[ok & (bb == j)] != j) for j in range(nb)]
            worst = int(np.argmax(per))
            cells.append(f"{np.mean(d[ok] != bb[ok]):.3f} ({driving.BEHAVIOURS[worst]} "
                         f"{per[worst]:.2f})")
        print(f"| {i} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
