"""Testbed only, for measurement: a simulated calibration session and the comparisons
against the testbed's truth (the confusion measured on true frames, truth-in-set checks, the
Hungarian match of learned states to true behaviours standing in for the human labeller).
`learn_pomdp` (a user's recordings) calls none of these."""

from __future__ import annotations

import numpy as np

# The random streams of one run, split from the seed in this order.
RUN_KEYS = ("demo", "fit", "obs", "truth", "log", "plan", "plan_true", "calib")


def measured_confusion(key, params, standardiser, num_behaviours, num_samples, config, *,
                       offsets=None):
    """C[b, j] = P(learned decoder says j | true behaviour b), from true frames (Monte Carlo):
    a new driver's (the population law), or with `offsets` that driver's."""
    import jax

    from inference.observation import MISSING, ml_decode
    from models.driving import sample_frames

    K = params.mean.shape[0]
    C = np.zeros((num_behaviours, K))
    for b, kb in enumerate(jax.random.split(key, num_behaviours)):
        y = standardiser.transform(sample_frames(kb, b, num_samples, config, offsets=offsets))
        decoded = np.asarray(ml_decode(y, params.mean, params.cov))
        if np.any(decoded == MISSING):  # settled frames have no dropouts; never count them
            raise ValueError(f"behaviour {b}: {int(np.sum(decoded == MISSING))} frames are "
                             f"not finite and cannot be decoded")
        C[b] = np.bincount(decoded, minlength=K) / num_samples
    return C


def hungarian_labels(segmentation, persistent, num_ids: int, behaviour, mask,
                     num_behaviours: int):
    """The behaviour of each persistent state (in the order of `persistent`): the one-to-one
    matching of the persistent states' frames to the annotated behaviours
    (`inference.segmentation.label_states`); frames of the other states are left out."""
    from inference.segmentation import label_states

    index = np.full(num_ids, -1)
    index[persistent] = np.arange(len(persistent))
    in_s_d = np.asarray(mask) & (index[segmentation] >= 0)
    return label_states(np.maximum(index[segmentation], 0), behaviour, in_s_d, len(persistent),
                        num_behaviours)


def truth_in_set(C, num_samples: int, lower, upper) -> bool:
    """Does the set hold the true E, known only through `num_samples` Monte Carlo frames per
    row (`C`)? Yes when every entry's exact interval at 1e-6 meets [lower, upper]: an entry the
    truth's sample never saw (C = 0) may be positive, as a calibration frame can show."""
    from inference.certificate import clopper_pearson

    lo, hi = clopper_pearson(np.round(np.asarray(C) * num_samples), num_samples, 1e-6)
    return bool(np.all((lower - 1e-12 <= hi) & (lo <= upper + 1e-12)))
